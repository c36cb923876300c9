"""The evaluation metrics, as pure functions of arrays (one definition each).

Every number that ``ccbf eval``, ``ccbf demo``, ``ccbf rollout`` and the training evaluations
report about safety is computed here; ``docs/metrics.md`` lists every metric key with its one
meaning. The functions take arrays, so hand-built trajectories work as well as recorded ones;
:func:`episode_metrics` combines them into the row that ``ccbf eval`` writes for an
:class:`ccbf_env.runner.EpisodeRecord`.

Conventions: a *margin* is a centre distance minus its safety distance [m] (robot-obstacle:
``r_io``; robot-robot: ``agent_safety_distance``), over every obstacle and robot regardless of
the sensing radius; it is the barrier in distance form, d - r (the shield's h is d^2 - r^2).
A state *violates* safety when its smallest margin is below -:data:`SAFETY_TOLERANCE`.

>>> import numpy as np
>>> positions = np.array([[[0.0, 0.0], [3.0, 0.0]], [[0.0, 0.0], [0.9, 0.0]]])  # (T+1, N, 2)
>>> margins = distance_margins(positions, np.zeros((0, 3)), agent_safety_distance=1.0)
>>> margins.round(3).tolist(), violation_steps(margins)
([2.0, -0.1], 1)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_env.certificates import FLAT_CODES
from ccbf_env.cost import SAFETY_TOLERANCE
from ccbf_env.runner import EpisodeRecord
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The fallback stages counted one by one (``fallback_<kind>``), in their certificate codes' order.
FALLBACK_KINDS: tuple[str, ...] = tuple(FLAT_CODES["fallback"][1:])


def obstacle_distances(positions: FloatArray, obstacles: FloatArray) -> FloatArray:
    """(..., N, M) centre distances [m] from robots (..., N, 2) to obstacles (M, 3): x, y, r_io."""
    positions = np.asarray(positions, dtype=np.float64)
    return np.linalg.norm(positions[..., :, None, :] - obstacles[:, :2], axis=-1)


def closest_robot_distances(positions: FloatArray) -> FloatArray:
    """(T,) smallest centre distance between two robots at each sample of (T, N, 2) [m]; +inf
    with one robot."""
    positions = np.asarray(positions, dtype=np.float64)
    steps, n = positions.shape[:2]
    if n < 2:
        return np.full(steps, np.inf)
    i, j = np.triu_indices(n, k=1)
    return np.linalg.norm(positions[:, i] - positions[:, j], axis=-1).min(axis=1)


def obstacle_margins(positions: FloatArray, obstacles: FloatArray) -> FloatArray:
    """(T,) smallest robot-obstacle margin d - r_io at each sample of (T, N, 2) [m]; +inf
    without obstacles."""
    positions = np.asarray(positions, dtype=np.float64)
    if not obstacles.shape[0]:
        return np.full(positions.shape[0], np.inf)
    margins = obstacle_distances(positions, obstacles) - obstacles[:, 2]
    return margins.reshape(positions.shape[0], -1).min(axis=1)


def distance_margins(positions: FloatArray, obstacles: FloatArray,
                     agent_safety_distance: float) -> FloatArray:
    """(T,) smallest margin at each sample of ``positions`` (T, N, 2) [m].

    The margin is min over robots i and obstacles o of ||p_i - p_o|| - r_io and over pairs of
    robots of ||p_i - p_j|| - ``agent_safety_distance``; +inf with nothing to keep apart.
    ``obstacles`` is (M, 3): x, y, r_io.
    """
    return np.minimum(obstacle_margins(positions, obstacles),
                      closest_robot_distances(positions) - agent_safety_distance)


def safety_margin(positions: FloatArray, scenario: Scenario) -> float:
    """The :func:`distance_margins` of one state (N, 2) of ``scenario`` [m] (+inf if nothing to
    keep apart)."""
    return float(distance_margins(np.asarray(positions)[None], scenario.obstacles,
                                  scenario.agent_safety_distance)[0])


def violation_steps(margins: FloatArray, tolerance: float = SAFETY_TOLERANCE) -> int:
    """Samples whose smallest margin is below ``-tolerance``."""
    return int(np.count_nonzero(np.asarray(margins) < -tolerance))


def is_safe(min_margin: float | None, contacts: int, tolerance: float = SAFETY_TOLERANCE) -> bool:
    """No contact and no margin below ``-tolerance`` (``min_margin`` None: nothing to keep
    apart)."""
    return contacts == 0 and (min_margin is None or min_margin >= -tolerance)


def formation_error(positions: FloatArray, desired_distances: FloatArray,
                    graph: BoolArray) -> float:
    """RMS over samples and formation edges of L_ij - D_ij [m]; 0 without edges.

    ``positions`` (T, N, 2), ``desired_distances`` D (N, N) [m], ``graph`` (N, N) bool (the
    edges used are its upper triangle).
    """
    i, j = np.nonzero(np.triu(np.asarray(graph, dtype=bool), k=1))
    if i.size == 0:
        return 0.0
    lengths = np.linalg.norm(positions[:, i] - positions[:, j], axis=-1)
    return float(np.sqrt(np.mean((lengths - desired_distances[i, j]) ** 2)))


def intervention(corrections: FloatArray) -> float:
    """Mean over robot-steps of the correction's norm ||u_nominal - u_applied|| [N]; 0 if none."""
    corrections = np.asarray(corrections, dtype=np.float64)
    if corrections.size == 0:
        return 0.0
    return float(np.linalg.norm(corrections, axis=-1).mean())


def certified_fraction(certified: BoolArray) -> float:
    """Share of robot-steps whose certificate holds, of a (T, N) bool array; 0 if empty."""
    certified = np.asarray(certified, dtype=bool)
    return float(certified.mean()) if certified.size else 0.0


def episode_return(rewards: FloatArray) -> float:
    """The sum of the (T,) rewards in step order, as a running return adds them (``np.sum``
    pairs terms and would differ in the last bits); 0 for no step."""
    rewards = np.asarray(rewards, dtype=np.float64)
    return float(np.cumsum(rewards)[-1]) if rewards.size else 0.0


def capped_steps(termination: NDArray[np.str_]) -> int:
    """Steps whose negotiation hit the round cap (``termination`` (T,), the certificates')."""
    return int(np.count_nonzero(np.asarray(termination) == "round_cap"))


def stalled_steps(termination: NDArray[np.str_]) -> int:
    """Steps whose negotiation stopped at a fixed point with a deficit left (``"stalled"``)."""
    return int(np.count_nonzero(np.asarray(termination) == "stalled"))


def finite_or_none(value: float) -> float | None:
    """``value`` as a float, or None if it is infinite (JSON has no infinity)."""
    return float(value) if np.isfinite(value) else None


def episode_metrics(record: EpisodeRecord) -> dict[str, Any]:
    """The ``ccbf eval`` row of one episode (plain Python types; keys in ``docs/metrics.md``).

    ``success`` (goal reached without any contact; a margin below -1e-3 m without contact
    does not count against it, it does against ``safe``), ``safe`` (:func:`is_safe` over every
    state, the start included), ``finished`` (goal reached; ``finished`` and ``success`` are
    None when the scenario has no goal: there is nothing to finish), ``contacts``,
    ``min_distance_margin`` [m], ``formation_error`` [m], ``intervention`` [N],
    ``certified_fraction`` (of robot-steps), ``rounds_mean`` (mean over steps of the largest
    rounds), ``ms_per_step`` (mean shield wall time per step [ms]), ``env_ms_per_step`` (mean
    wall time of ``env.step``, physics and observations included [ms]), ``steps``,
    ``violation_steps`` (after the start), ``fallback_steps`` (steps with any robot in a
    fallback stage), ``fallback_share`` (robot-steps in a fallback stage, of all robot-steps),
    ``fallback_<kind>`` (robot-steps in each fallback stage of :data:`FALLBACK_KINDS`),
    ``requests``, ``compromises``, ``capped_steps``, ``stalled_steps`` and
    ``final_goal_distance`` (centroid to goal at the end [m], None without a goal).
    """
    scen = record.scenario
    margins = distance_margins(record.positions, scen.obstacles, scen.agent_safety_distance)
    contacts = int(record.contacts.sum())
    min_margin = finite_or_none(margins.min())
    final_goal = None if scen.goal is None else float(
        np.linalg.norm(record.positions[-1].mean(axis=0) - scen.goal))
    has_goal = scen.goal is not None
    return {
        "success": bool(record.terminated and contacts == 0) if has_goal else None,
        "safe": is_safe(min_margin, contacts),
        "finished": bool(record.terminated) if has_goal else None,
        "contacts": contacts,
        "cost": int(record.cost.sum()),
        "min_distance_margin": min_margin,
        "formation_error": formation_error(record.positions, record.desired_distances,
                                           scen.graph),
        "intervention": intervention(record.corrections),
        "certified_fraction": certified_fraction(record.certified),
        "rounds_mean": float(record.rounds.mean()) if record.steps else 0.0,
        "ms_per_step": float(record.shield_ms.mean()) if record.steps else 0.0,
        "env_ms_per_step": float(record.step_ms.mean()) if record.steps else 0.0,
        "steps": record.steps,
        "violation_steps": violation_steps(margins[1:]),
        "fallback_steps": int(np.count_nonzero(record.fallback.any(axis=1))),
        "fallback_share": float(record.fallback.mean()) if record.fallback.size else 0.0,
        **{f"fallback_{kind}": int(np.count_nonzero(record.fallback_kind == code))
           for code, kind in enumerate(FALLBACK_KINDS, start=1)},
        "requests": int(record.requests.sum()),
        "compromises": int(record.compromises.sum()),
        "capped_steps": capped_steps(record.termination),
        "stalled_steps": stalled_steps(record.termination),
        "final_goal_distance": final_goal,
    }
