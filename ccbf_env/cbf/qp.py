"""The sole caller of qpsolvers: the shield's QPs and LPs (docs/shield.md).

Every problem is posed in qpsolvers' symbols

    min_x 1/2 x^T P x + c^T x   s.t.   G x <= h,   lb <= x <= ub

(``c`` here is qpsolvers' ``q``, renamed so it never clashes with the capability ``q_i``).
QPs (P = I) go to the selected solver. LPs are solved as LPs: daqp with no Hessian (its LP mode),
or piqp when selected. They are never passed to daqp as QPs with P = 0: on such problems daqp
can report "no solution" although an optimum exists (on the paper demo under the
``paper_literal`` preset it did on about 7% of the LPs), and the shield would take that for an
infeasible set. ``tests/ccbf_env/test_cbf_qp.py`` checks the LPs against scipy's HiGHS.
Infeasibility is a result (``status="infeasible"``), never an exception; a backend that raises
or returns a non-finite or constraint-violating point gives ``status="error"`` with the reason,
so the shield can apply its fallback and report it.

Solver names: ``"daqp"`` calls daqp's C solver directly (bounds and rows in one call, the way
qpsolvers' own daqp backend does, without its per-call problem checks: measured in
``ccbf bench``), ``"qpsolvers-daqp"`` takes the same solver through qpsolvers for QPs,
``"quadprog"`` and ``"piqp"`` go through qpsolvers. ``tests/ccbf_env/test_cbf_qp.py`` checks that
both daqp paths give the same QP solutions.

:func:`min_norm_points` and :func:`max_min_lps` take many problems at once (the robots of a
batch): each is still solved alone, by the same daqp call on the same arrays, but the bounds
are laid out and the points checked in one array pass, which is most of the per-call cost of a
two-variable problem; the results equal those of the one-problem functions (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import daqp
import numpy as np
import qpsolvers
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
# daqp's "infinite" bound, as qpsolvers passes it.
_DAQP_INF = 1e30
# Residual above which a returned point is rejected as garbage [same units as the rows].
FEASIBILITY_TOL = 1e-6
# Problems from which the batched path beats one call per problem (two-variable QPs and
# capability LPs of ~26 rows, measured: equal at 4 QPs, 5 LPs).
BATCH_FROM = 5
#: Called with each epigraph LP as solved, ``(A, s, G, h, lb, ub, t_max, solver)``, and its
#: result ``(QpResult, t)``: every capability, compromise and least-violation LP of the shield
#: goes through :func:`_epigraph_lp` or :func:`_epigraph_lps`. Empty unless a study appends
#: one (``scripts/studies/lp_solver_check.py`` re-solves them with HiGHS).
LP_OBSERVERS: list[Callable[[tuple, tuple[QpResult, float]], None]] = []


@dataclass
class QpResult:
    """Outcome of one solve: ``x`` is set iff ``status == "optimal"``."""

    status: Literal["optimal", "infeasible", "error"]
    x: FloatArray | None = None
    message: str = ""

    @property
    def found(self) -> bool:
        return self.status == "optimal"


def _daqp_direct(P: FloatArray | None, c: FloatArray, G: FloatArray, h: FloatArray,
                 lb: FloatArray, ub: FloatArray) -> FloatArray | None:
    """One daqp call: box bounds first, then the rows (daqp's convention); ``P=None``: an LP."""
    n, m = c.shape[0], G.shape[0]
    upper = np.empty(n + m)
    lower = np.empty(n + m)
    np.minimum(ub, _DAQP_INF, out=upper[:n])
    np.maximum(lb, -_DAQP_INF, out=lower[:n])
    upper[n:] = h
    lower[n:] = -_DAQP_INF
    x, _, exitflag, _ = daqp.solve(P, c, G, upper, lower, np.zeros(n + m, dtype=np.intc))
    return x if exitflag > 0 else None


def _solve(P: FloatArray | None, c: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
           ub: FloatArray, solver: str) -> QpResult:
    """One QP, or an LP when ``P`` is None (daqp direct or piqp only, see :func:`_lp_solver`)."""
    try:
        if solver == "daqp":
            x = _daqp_direct(P, c, G, h, lb, ub)
        else:
            backend = "daqp" if solver == "qpsolvers-daqp" else solver
            G_qp, h_qp = (None, None) if G.shape[0] == 0 else (G, h)
            # qpsolvers has no LP call; piqp (interior point) takes P = 0 as it is.
            P_qp = np.zeros((c.shape[0], c.shape[0])) if P is None else P
            x = qpsolvers.solve_qp(P_qp, c, G_qp, h_qp, lb=lb, ub=ub, solver=backend)
    except Exception as exc:  # backend faults become a reported status, never a crash in step
        return QpResult("error", message=f"{solver} raised {type(exc).__name__}: {exc}")
    if x is None:
        return QpResult("infeasible", message=f"{solver} found no solution")
    x = np.asarray(x, dtype=np.float64)
    if x.shape != c.shape or not np.isfinite(x).all():
        return QpResult("error", message=f"{solver} returned a non-finite or mis-shaped point")
    viol = max((lb - x).max(), (x - ub).max())
    if G.shape[0]:
        viol = max(viol, ((G @ x - h) / (1.0 + np.abs(h))).max())
    if viol > FEASIBILITY_TOL:
        return QpResult("error", message=f"{solver} returned a point violating a row by {viol:.2e}")
    # The box is the actuator limit: a solver's tolerance must not push a command past it.
    return QpResult("optimal", x=x.clip(lb, ub))


def _solve_many(P: FloatArray | None, c: FloatArray, G: FloatArray, h: FloatArray,
                bounds: NDArray[np.intp], lb: FloatArray, ub: FloatArray,
                solver: str) -> list[QpResult]:
    """:func:`_solve` of M problems sharing ``P`` and ``c``: problem i has the rows
    ``G[bounds[i]:bounds[i + 1]]`` and the box ``lb[i], ub[i]`` ((M, n) arrays).

    Each is solved alone by daqp direct; the bounds of all are laid out at once and the
    points are checked in one array pass, the checks of :func:`_solve` (the tests hold the
    two equal).
    """
    M, n = lb.shape
    X = np.full((M, n), np.nan)
    failed: dict[int, QpResult] = {}
    _daqp_many(P, c, G, h, bounds, lb, ub, X, failed)
    for i in np.flatnonzero(~np.isfinite(X).all(axis=1)).tolist():
        failed.setdefault(i, QpResult("error", message=f"{solver} returned a non-finite or "
                                                        "mis-shaped point"))
    viol = np.maximum(lb - X, X - ub).max(axis=1)
    counts = bounds[1:] - bounds[:-1]
    if G.shape[0]:
        owner = np.repeat(np.arange(M), counts)
        scaled = ((G * X[owner]).sum(axis=1) - h) / (1.0 + np.abs(h))
        rowful = counts > 0
        viol[rowful] = np.maximum(viol[rowful], np.maximum.reduceat(scaled, bounds[:-1][rowful]))
    for i in np.flatnonzero(viol > FEASIBILITY_TOL).tolist():
        failed.setdefault(i, QpResult("error", message=f"{solver} returned a point violating a "
                                                        f"row by {viol[i]:.2e}"))
    # The box is the actuator limit: a solver's tolerance must not push a command past it.
    X = X.clip(lb, ub)
    return [failed[i] if i in failed else QpResult("optimal", x=X[i]) for i in range(M)]


def _daqp_many(P: FloatArray | None, c: FloatArray, G: FloatArray, h: FloatArray,
               bounds: NDArray[np.intp], lb: FloatArray, ub: FloatArray, X: FloatArray,
               failed: dict[int, QpResult]) -> None:
    """One daqp call per problem (box bounds first, then its rows: daqp's convention), the
    bounds of all of them laid out in one pass; points into ``X``, the others into ``failed``.
    daqp leaves its inputs as they were (``tests/ccbf_env/test_cbf_qp.py``), so the problems
    share ``P``, ``c`` and one array of each kind."""
    M, n = lb.shape
    counts = bounds[1:] - bounds[:-1]
    starts = np.zeros(M + 1, dtype=np.intp)
    np.cumsum(counts + n, out=starts[1:])
    upper = np.empty(starts[-1])
    lower = np.empty(starts[-1])
    box = starts[:-1, None] + np.arange(n)
    upper[box] = np.minimum(ub, _DAQP_INF)
    lower[box] = np.maximum(lb, -_DAQP_INF)
    if G.shape[0]:
        rows = np.arange(G.shape[0]) + n * (np.repeat(np.arange(M), counts) + 1)
        upper[rows] = h
        lower[rows] = -_DAQP_INF
    sense = np.zeros(starts[-1], dtype=np.intc)
    for i, (first, last, start, stop) in enumerate(zip(bounds[:-1].tolist(), bounds[1:].tolist(),
                                                       starts[:-1].tolist(), starts[1:].tolist(),
                                                       strict=True)):
        try:
            x, _, exitflag, _ = daqp.solve(P, c, G[first:last], upper[start:stop],
                                           lower[start:stop], sense[start:stop])
        except Exception as exc:  # backend faults become a reported status, never a crash
            failed[i] = QpResult("error", message=f"daqp raised {type(exc).__name__}: {exc}")
            continue
        if exitflag > 0:
            X[i] = x
        else:
            failed[i] = QpResult("infeasible", message="daqp found no solution")


def _epigraph_lp(A: FloatArray, s: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
                 ub: FloatArray, t_max: float, solver: str) -> tuple[QpResult, float]:
    """max t s.t. t <= A u + s (rowwise), G u <= h, lb <= u <= ub, t <= t_max; x = (t, u)."""
    K, n = A.shape
    m = G.shape[0]
    G_lp = np.zeros((K + m, n + 1))
    G_lp[:K, 0] = 1.0
    G_lp[:K, 1:] = -A
    G_lp[K:, 1:] = G
    lb_lp = np.empty(n + 1)
    ub_lp = np.empty(n + 1)
    lb_lp[0], ub_lp[0] = -np.inf, t_max
    lb_lp[1:], ub_lp[1:] = lb, ub
    c = np.zeros(n + 1)
    c[0] = -1.0
    res = _solve(None, c, G_lp, np.concatenate([s, h]), lb_lp, ub_lp, _lp_solver(solver))
    out = (res, float("nan")) if not res.found else (QpResult("optimal", x=res.x[1:]),
                                                      float(res.x[0]))
    for observe in LP_OBSERVERS:
        observe((A, s, G, h, lb, ub, t_max, solver), out)
    return out


def _batched(n_problems: int, backend: str) -> bool:
    """Whether :func:`_solve_many` pays: the backend is daqp direct, and there are
    :data:`BATCH_FROM` problems or more (fewer go one call at a time, which is then cheaper)."""
    return backend == "daqp" and n_problems >= BATCH_FROM


def _epigraph_lps(problems: Sequence[tuple[FloatArray, FloatArray, FloatArray, FloatArray]],
                  lb: FloatArray, ub: FloatArray, t_max: float,
                  solver: str) -> list[tuple[QpResult, float]]:
    """For each problem (A, s, G, h) with its box ``lb[i], ub[i]``: max t s.t. t <= A u + s
    (rowwise), G u <= h, lb <= u <= ub, t <= t_max; x = (t, u). Results for u, and t (nan
    unless found)."""
    M, n = lb.shape
    if not _batched(M, _lp_solver(solver)):
        return [_epigraph_lp(A, s, G, h, lb[i], ub[i], t_max, solver)
                for i, (A, s, G, h) in enumerate(problems)]
    blocks: list[FloatArray] = []
    rhs: list[FloatArray] = []
    sizes = []
    bounds = np.zeros(M + 1, dtype=np.intp)
    for i, (A, s, G, h) in enumerate(problems):
        blocks += (A, G)
        rhs += (s, h)
        sizes += (A.shape[0], G.shape[0])
        bounds[i + 1] = bounds[i] + A.shape[0] + G.shape[0]
    rows = np.concatenate(blocks)
    epigraph = np.repeat(np.tile([1.0, 0.0], M), sizes)  # 1 on the rows t <= A u + s
    G_lp = np.empty((rows.shape[0], n + 1))
    G_lp[:, 0] = epigraph
    G_lp[:, 1:] = np.where(epigraph[:, None] > 0.0, -rows, rows)
    lb_lp = np.empty((M, n + 1))
    ub_lp = np.empty((M, n + 1))
    lb_lp[:, 0], ub_lp[:, 0] = -np.inf, t_max
    lb_lp[:, 1:], ub_lp[:, 1:] = lb, ub
    c = np.zeros(n + 1)
    c[0] = -1.0
    results = _solve_many(None, c, G_lp, np.concatenate(rhs), bounds, lb_lp, ub_lp,
                          _lp_solver(solver))
    outs = [(QpResult("optimal", x=res.x[1:]), float(res.x[0])) if res.x is not None
            else (res, float("nan")) for res in results]
    for observe in LP_OBSERVERS:
        for i, (problem, out) in enumerate(zip(problems, outs, strict=True)):
            observe((*problem, lb[i], ub[i], t_max, solver), out)
    return outs


def min_norm_points(problems: Sequence[tuple[FloatArray, FloatArray]], lb: FloatArray,
                    ub: FloatArray, solver: str = "daqp") -> list[QpResult]:
    """:func:`min_norm_point` of each problem (G, h) with the box ``lb[i], ub[i]`` ((M, n)):
    each solved alone, the same results, with the per-call work shared."""
    M, n = lb.shape
    if not _batched(M, solver):
        return [min_norm_point(G, h, lb[i], ub[i], solver) for i, (G, h) in enumerate(problems)]
    bounds = np.zeros(M + 1, dtype=np.intp)
    np.cumsum([G.shape[0] for G, _ in problems], out=bounds[1:])
    G_all = np.concatenate([G for G, _ in problems])
    h_all = np.concatenate([h for _, h in problems])
    return _solve_many(np.eye(n), np.zeros(n), G_all, h_all, bounds, lb, ub, solver)


def min_norm_point(G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray,
                   solver: str = "daqp") -> QpResult:
    """Minimal-modification QP: min 1/2 ||u||^2 s.t. G u <= h, lb <= u <= ub.

    The final QP of every mode (docs/shield.md).

    Parameters
    ----------
    G : (K, n) rows, h : (K,), lb, ub : (n,) box. The same call tests feasibility of a set.
    """
    n = lb.shape[0]
    return _solve(np.eye(n), np.zeros(n), G, h, lb, ub, solver)


def _lp_solver(solver: str) -> str:
    """The LP path for a configured solver: piqp if chosen, else daqp's LP mode (direct)."""
    return "piqp" if solver == "piqp" else "daqp"


def max_min_lp(B: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
               ub: FloatArray, solver: str = "daqp") -> tuple[QpResult, float]:
    """Max-min capability LP: max_{gamma, u} gamma s.t. gamma <= [B u + q]_k.

    Step 1 of the collaborative algorithm (docs/shield.md). Variables xi = (gamma, u).
    ``q = 0`` gives the paper-literal form gamma <= B u. Returns the result for ``u``
    (x = u*) and gamma* (nan unless found).
    """
    return _epigraph_lp(B, q, G, h, lb, ub, np.inf, solver)


def max_min_lps(problems: Sequence[tuple[FloatArray, FloatArray, FloatArray, FloatArray]],
                lb: FloatArray, ub: FloatArray,
                solver: str = "daqp") -> list[tuple[QpResult, float]]:
    """:func:`max_min_lp` of each problem (B, q, G, h) with the box ``lb[i], ub[i]``
    ((M, n)): each solved alone, the same results, with the per-call work shared."""
    return _epigraph_lps(problems, lb, ub, np.inf, solver)


def least_violation_lp(A: FloatArray, s: FloatArray, G: FloatArray, h: FloatArray,
                       lb: FloatArray, ub: FloatArray,
                       solver: str = "daqp") -> tuple[QpResult, float]:
    """Least-violation compromise: max t s.t. (A_o u + s_o)/||A_o|| >= t.

    Step 4 of the collaborative algorithm (docs/shield.md). The soft rows A u + s >= 0 are
    normalised so the violation is a distance; the hard rows G u <= h and the box stay hard.
    Rows with ||A_o|| = 0 do not depend on u and are skipped. t is capped at 0: beyond
    feasibility extra slack is worth nothing, and the LP stays bounded. Returns the result for
    ``u`` and t* (t* < 0: some soft row is violated by -t*).
    """
    norms = np.sqrt((A * A).sum(axis=1))
    live = norms > 1e-12
    if not np.any(live):  # nothing to trade: the hard set's point, and the dead rows' slack
        return min_norm_point(G, h, lb, ub, solver), float(min(s.min(initial=0.0), 0.0))
    return _epigraph_lp(A[live] / norms[live, None], s[live] / norms[live], G, h, lb, ub, 0.0,
                        solver)


def solve_qp(P: FloatArray, c: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
             ub: FloatArray, solver: str = "daqp") -> QpResult:
    """Strictly convex QP: min 1/2 x^T P x + c^T x s.t. G x <= h, lb <= x <= ub (P > 0).

    The distributed shield's local problems (docs/math.md §9); same checks and statuses as
    :func:`min_norm_point`.
    """
    return _solve(P, c, G, h, lb, ub, solver)
