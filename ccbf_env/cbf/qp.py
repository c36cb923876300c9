"""The sole caller of qpsolvers: the shield's QPs and LPs (ccbf-math §5, §6, §8.8).

Every problem is posed in qpsolvers' symbols

    min_x 1/2 x^T P x + c^T x   s.t.   G x <= h,   lb <= x <= ub

(``c`` here is qpsolvers' ``q``, renamed so it never clashes with the capability ``q_i``).
LPs are QPs with P = 0, solved by daqp (or piqp when selected); quadprog, which needs a positive
definite P, is used for QPs only. Infeasibility is a result (``status="infeasible"``), never an
exception; a backend that raises or returns a non-finite or constraint-violating point gives
``status="error"`` with the reason, so the shield can apply its fallback and report it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import qpsolvers
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
LP_SOLVERS = ("daqp", "piqp")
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


def _solve(P: FloatArray, c: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
           ub: FloatArray, solver: str) -> QpResult:
    if G.shape[0] == 0:
        G_qp, h_qp = None, None
    else:
        G_qp, h_qp = G, h
    try:
        x = qpsolvers.solve_qp(P, c, G_qp, h_qp, lb=lb, ub=ub, solver=solver)
    except Exception as exc:  # backend faults become a reported status, never a crash in step
        return QpResult("error", message=f"{solver} raised {type(exc).__name__}: {exc}")
    if x is None:
        return QpResult("infeasible", message=f"{solver} found no solution")
    x = np.asarray(x, dtype=np.float64)
    if x.shape != c.shape or not np.all(np.isfinite(x)):
        return QpResult("error", message=f"{solver} returned a non-finite or mis-shaped point")
    scale = 1.0 + np.abs(h) if G.shape[0] else 0.0
    viol = max(
        float(np.max((G @ x - h) / scale)) if G.shape[0] else 0.0,
        float(np.max(lb - x)), float(np.max(x - ub)),
    )
    if viol > FEASIBILITY_TOL:
        return QpResult("error", message=f"{solver} returned a point violating a row by {viol:.2e}")
    return QpResult("optimal", x=x)


def min_norm_point(G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray,
                   solver: str = "daqp") -> QpResult:
    """Minimal-modification QP (ccbf-math §6): min 1/2 ||u||^2 s.t. G u <= h, lb <= u <= ub.

    Parameters
    ----------
    G : (K, n) rows, h : (K,), lb, ub : (n,) box. The same call tests feasibility of a set.
    """
    n = lb.shape[0]
    return _solve(np.eye(n), np.zeros(n), G, h, lb, ub, solver)


def _lp_solver(solver: str) -> str:
    return solver if solver in LP_SOLVERS else "daqp"


def max_min_lp(B: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray,
               ub: FloatArray, solver: str = "daqp") -> tuple[QpResult, float]:
    """Max-min capability LP (ccbf-math §5): max_{gamma, u} gamma s.t. gamma <= [B u + q]_k.

    Variables xi = (gamma, u). ``q = 0`` gives the paper-literal form gamma <= B u.
    Returns the result for ``u`` (x = u*) and gamma* (nan unless found).
    """
    K, n = B.shape
    G_lp = np.block([[np.ones((K, 1)), -B], [np.zeros((G.shape[0], 1)), G]])
    h_lp = np.concatenate([q, h])
    lb_lp = np.concatenate([[-np.inf], lb])
    ub_lp = np.concatenate([[np.inf], ub])
    c = np.zeros(n + 1)
    c[0] = -1.0
    res = _solve(np.zeros((n + 1, n + 1)), c, G_lp, h_lp, lb_lp, ub_lp, _lp_solver(solver))
    if not res.found:
        return res, float("nan")
    assert res.x is not None
    return QpResult("optimal", x=res.x[1:]), float(res.x[0])


def least_violation_lp(A: FloatArray, s: FloatArray, G: FloatArray, h: FloatArray,
                       lb: FloatArray, ub: FloatArray,
                       solver: str = "daqp") -> tuple[QpResult, float]:
    """Least-violation point (ccbf-math §3.3 step P): max t s.t. (A_o u + s_o)/||A_o|| >= t.

    The soft rows A u + s >= 0 are normalised so the violation is a distance; the hard rows
    G u <= h and the box stay hard. Rows with ||A_o|| = 0 do not depend on u and are skipped.
    Returns the result for ``u`` and t* (t* < 0: some soft row is violated by -t*).
    """
    norms = np.linalg.norm(A, axis=1)
    live = norms > 1e-12
    A_n, s_n = A[live] / norms[live, None], s[live] / norms[live]
    n = lb.shape[0]
    if not np.any(live):
        res = min_norm_point(G, h, lb, ub, _lp_solver(solver))
        return res, 0.0
    G_lp = np.block([[np.ones((A_n.shape[0], 1)), -A_n], [np.zeros((G.shape[0], 1)), G]])
    h_lp = np.concatenate([s_n, h])
    # t is capped at 0 from above: beyond feasibility, the point closest to the nominal matters
    # more than extra slack, and the LP stays bounded when every soft row can be met.
    lb_lp = np.concatenate([[-np.inf], lb])
    ub_lp = np.concatenate([[0.0], ub])
    c = np.zeros(n + 1)
    c[0] = -1.0
    res = _solve(np.zeros((n + 1, n + 1)), c, G_lp, h_lp, lb_lp, ub_lp, _lp_solver(solver))
    if not res.found:
        return res, float("nan")
    assert res.x is not None
    return QpResult("optimal", x=res.x[1:]), float(res.x[0])
