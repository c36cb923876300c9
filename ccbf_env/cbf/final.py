"""The final command of one robot: the minimal correction over its box and rows, and the
fallback chain when no point keeps them all (docs/math.md §6, §10.5).

Every mode ends here: the independent filter solves a robot's own rows alone
(:func:`own_rows_command`), the negotiation, the centralized QP and the distributed rounds apply
it when their coupled rows cannot be kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.problems import LocalProblem
from ccbf_env.cbf.qp import least_violation_lp, min_norm_point

FloatArray = NDArray[np.float64]
# Slack [same units as the rows] within which a point counts as satisfying a row.
ROW_TOL = 1e-7


def satisfies(G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray, u: FloatArray) -> bool:
    """``u`` keeps the rows ``G u <= h`` and the box, within :data:`ROW_TOL`."""
    # ndarray methods, not np.all: this runs several times per robot and step.
    return bool((u >= lb - ROW_TOL).all() and (u <= ub + ROW_TOL).all()
                and (G @ u <= h + ROW_TOL * (1.0 + np.abs(h))).all())


@dataclass
class FinalCommand:
    """An agent's applied correction and how it was obtained."""

    u: FloatArray
    feasible: bool
    fallback: str | None
    solver_message: str = ""


def solve_with_fallback(G: FloatArray, h: FloatArray, own_G: FloatArray, own_h: FloatArray,
                        lb: FloatArray, ub: FloatArray, config: ShieldConfig,
                        zero_ok: bool = False) -> FinalCommand:
    """Final per-agent QP (§6) with the documented fallback chain.

    1. min ||u||^2 over the box, the own first-order rows and every extra row in (G, h);
    2. ``"drop_neighbor_constraints"``: the box and own rows only (skipped if there are none);
    3. ``config.final_fallback``: ``"box_only"``, min ||u||^2 over the box alone (the clipped
       nominal), or ``"least_violation"``, the point in the box that violates the own rows
       least. The box alone is always feasible, so a command always exists and is finite.

    ``zero_ok``: u = 0 is already known to keep (G, h) and the box (it skips that check).
    """
    zero = np.zeros(lb.shape[0])
    if zero_ok or satisfies(G, h, lb, ub, zero):
        return FinalCommand(zero, True, None)
    return qp_with_fallback(G, h, own_G, own_h, lb, ub, config)


def qp_with_fallback(G: FloatArray, h: FloatArray, own_G: FloatArray, own_h: FloatArray,
                     lb: FloatArray, ub: FloatArray, config: ShieldConfig) -> FinalCommand:
    """:func:`solve_with_fallback` for a point u = 0 known to break (G, h) or the box."""
    res = min_norm_point(G, h, lb, ub, config.solver)
    if res.found:
        assert res.x is not None
        return FinalCommand(res.x, True, None)
    message = res.message
    if G.shape[0] > own_G.shape[0]:
        res = min_norm_point(own_G, own_h, lb, ub, config.solver)
        if res.found:
            assert res.x is not None
            return FinalCommand(res.x, False, "drop_neighbor_constraints", message)
    if config.final_fallback == "least_violation":
        res, _ = least_violation_lp(-own_G, own_h, np.zeros((0, lb.shape[0])), np.zeros(0), lb,
                                    ub, config.solver)
        if res.found and res.x is not None:
            return FinalCommand(res.x, False, "least_violation", message)
    return FinalCommand(np.clip(np.zeros(lb.shape[0]), lb, ub), False, "box_only", message)


def own_rows_command(p: LocalProblem, config: ShieldConfig) -> FinalCommand:
    """The agent's command over its box and own rows alone (the independent filter, and the
    joint modes' fallback once the coupled rows are dropped)."""
    return solve_with_fallback(p.own_G, p.own_h, p.own_G, p.own_h, p.lb, p.ub, config,
                               p.zero_admissible)
