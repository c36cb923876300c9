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
"""

from __future__ import annotations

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
    if not res.found:
        return res, float("nan")
    assert res.x is not None
    return QpResult("optimal", x=res.x[1:]), float(res.x[0])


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
