"""What the per-robot modes decide for many robots at once, straight from the batch's rows.

In most steps the shield's work is per robot: a robot whose u = 0 breaks a row solves its own
QP, and the collaborative shield first checks with the capability LP that nobody has a deficit
(docs/math.md §3.3 step 1; in the paper demo's obstacle passage every negotiation ends
there). These functions do exactly that for a list of robots of a :class:`BatchRows` (global
indices ``k * N + i``), with the same solver calls on the same arrays as a robot's
:class:`~ccbf_env.cbf.problems.LocalProblem` would make, so the commands are bit for bit
those of :func:`~ccbf_env.cbf.negotiation.negotiate` and
:func:`~ccbf_env.cbf.final.own_rows_command`, without building problems, agents or
message buses. One LP is skipped where the negotiation would solve it: a robot whose own QP
point already keeps every capability row has gamma* >= 0 (no deficit, ``gamma`` None).
Formations where some robot has a deficit run the full negotiation.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.cbf.constraints import BatchRows
from ccbf_env.cbf.final import ROW_TOL, FinalCommand, qp_with_fallback
from ccbf_env.cbf.negotiation import capability_lps, has_deficit
from ccbf_env.cbf.qp import min_norm_points

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
_NO_ROWS = (np.zeros((0, 2)), np.zeros(0))


def own_rows_commands(rows: BatchRows, robots: IntArray, config: ShieldConfig,
                      ) -> list[FinalCommand]:
    """Each robot's command over its box and own rows (:func:`own_rows_command`), the QPs
    solved together (:func:`~ccbf_env.cbf.qp.min_norm_points`)."""
    if not robots.size:
        return []
    zero_ok = (rows.zero_admissible | rows.zero_within(ROW_TOL)).ravel()
    solving = [g for g in robots.tolist() if not zero_ok[g]]
    problems = [rows.own_rows(g) for g in solving]
    results = iter(min_norm_points(problems, rows.lb[solving], rows.ub[solving], config.solver))
    solved = iter(problems)
    commands = []
    for g in robots.tolist():
        if zero_ok[g]:
            commands.append(FinalCommand(np.zeros(2), True, None))
            continue
        res, (G, h) = next(results), next(solved)
        if res.found:
            assert res.x is not None
            commands.append(FinalCommand(res.x, True, None))
        else:  # the fallback chain (rare: it poses the failed QP once more first)
            commands.append(qp_with_fallback(G, h, G, h, rows.lb[g], rows.ub[g], config))
    return commands


def opening_capabilities(rows: BatchRows, robots: IntArray, config: ShieldConfig,
                         points: FloatArray) -> tuple[list[float | None], NDArray[np.bool_]]:
    """The negotiation's first capability check (§3.3 steps 1-2) of each robot, with nothing
    shared or committed yet: its gamma* (None where no LP was needed, or it found no point)
    and whether it has a deficit (it would send requests, or has nobody to ask).

    ``points`` (K, N, 2): a point of each robot's set (box and own rows), its own-rows
    command, NaN where it has none. With the recommended LP, a point that keeps every
    capability row (B u + q >= 0) proves gamma* >= 0, so no LP is solved: the shortcut of
    :meth:`NegotiatingAgent.capability` (u = 0, q >= 0) for any point of the set.
    """
    in_base = config.own_rows_in_base_set
    needs_lp = rows.n_rows > 0
    if config.capability_lp == "recommended":
        # NegotiatingAgent.capability's shortcut: gamma* >= min q >= 0 when u = 0 is
        # admissible; then its generalisation to the robot's own point (NaN: no witness).
        # Cheapest test first: most robots are settled by the exact flags.
        needs_lp &= ~(rows.q_nonnegative & rows.zero_admissible)
        if needs_lp.any():
            needs_lp &= ~(rows.q_nonnegative & rows.zero_within(ROW_TOL, in_base))
        if needs_lp.any():
            needs_lp &= ~(rows.capability_at(points) >= 0.0)
    slots = np.flatnonzero(needs_lp.ravel()[robots])
    lp_robots = robots[slots]
    lps = [(*rows.capability_rows(g), *(rows.own_rows(g) if in_base else _NO_ROWS))
           for g in lp_robots.tolist()]
    gammas: list[float | None] = [None] * robots.size
    deficit = np.zeros(robots.size, bool)
    for slot, found in zip(slots.tolist(),
                           capability_lps(lps, rows.lb[lp_robots], rows.ub[lp_robots], config),
                           strict=True):
        if found is not None:
            c_bar, gammas[slot] = found
            deficit[slot] = has_deficit(c_bar, c_bar)
    return gammas, deficit
