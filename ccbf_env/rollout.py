"""A general episode runner and the evaluation metrics, as pure functions of a trajectory.

:func:`run_episode` drives any policy through a :class:`ccbf_env.env.FormationEnv` (or a
wrapper whose ``unwrapped`` is one) and returns an :class:`EpisodeRecord`: positions at every
step, the commands, the certificates' aggregates, the contacts and the timings. The metric
functions below take arrays (hand-built trajectories work as well as recorded ones) and
:func:`episode_metrics` combines them into the row that ``ccbf eval`` writes.

Conventions: a *margin* is a centre distance minus its safety distance [m] (robot-obstacle:
``r_io``; robot-robot: ``agent_safety_distance``), over every obstacle and robot regardless of
the sensing radius; it is the barrier in distance form, d - r (the shield's h is d^2 - r^2).
A step *violates* safety when its smallest margin is below -:data:`SAFETY_TOLERANCE`.

>>> import numpy as np
>>> positions = np.array([[[0.0, 0.0], [3.0, 0.0]], [[0.0, 0.0], [0.9, 0.0]]])  # (T+1, N, 2)
>>> margins = distance_margins(positions, np.zeros((0, 3)), agent_safety_distance=1.0)
>>> margins.round(3).tolist(), violation_steps(margins)
([2.0, -0.1], 1)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ccbf_env.scenarios import Scenario
from ccbf_env.shield import ShieldOutput

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

SAFETY_TOLERANCE = 1e-3  # m: a distance below the safety distance minus this is a violation


class EpisodePolicy(Protocol):
    """What :func:`run_episode` needs of a policy (structurally ``policies.Policy``; ccbf_env
    does not import the ``policies`` package)."""

    def __call__(self, observations: Mapping[str, Any]) -> Mapping[str, Any]:
        """Actions for the agents present in ``observations``."""
        ...

    def reset(self, seed: int | None = None) -> None:
        """Start an episode."""
        ...


@dataclass
class EpisodeRecord:
    """Everything recorded in one episode of T control periods with N robots.

    Attributes
    ----------
    scenario : the env's scenario (obstacles, safety distances, graph, rest lengths).
    shield : the shield mode.
    seed : the reset seed.
    positions : (T + 1, N, 2) robot centres [m], the initial state first.
    u_nominal, u_applied, corrections : (T, N, 2) commands [N]; applied = nominal - correction.
    certified, converged, fallback : (T, N) bool, per robot and step: the certificate holds,
        the negotiation ended before the round cap, a fallback stage was used.
    rounds, rounds_checked : (T,) int, the largest certificate ``rounds`` and
        ``rounds_checked`` over the robots.
    requests, compromises : (T,) int, requests sent and compromises made, summed over robots.
    messages_sent, messages_lost : (T,) int, negotiation messages sent, and of those lost by a
        faulty bus (``ShieldConfig.message_loss``), summed over robots.
    termination : (T,) str, how each step's negotiation ended (the certificate's
        ``termination``: converged, stalled, round_cap, or none without a shield).
    contacts : (T,) int, contacts (robot-obstacle and robot-robot pairs) that began each step.
    terminated : the formation's centroid reached the goal; truncated: ``max_cycles`` ran out.
    shield_ms, step_ms : (T,) wall time of each shield call and of each whole ``env.step`` [ms].
    desired_distances : (N, N) reference of the formation error [m]: the policy's
        ``desired_distances`` if it has one, else the scenario's rest lengths.
    """

    scenario: Scenario
    shield: str
    seed: int | None
    positions: FloatArray
    u_nominal: FloatArray
    u_applied: FloatArray
    corrections: FloatArray
    certified: BoolArray
    converged: BoolArray
    fallback: BoolArray
    rounds: IntArray
    rounds_checked: IntArray
    requests: IntArray
    compromises: IntArray
    messages_sent: IntArray
    messages_lost: IntArray
    termination: NDArray[np.str_]
    contacts: IntArray
    terminated: bool
    truncated: bool
    shield_ms: FloatArray
    step_ms: FloatArray
    desired_distances: FloatArray

    @property
    def steps(self) -> int:
        """Control periods simulated, T."""
        return int(self.u_applied.shape[0])


class _TimedFilter:
    """Wraps a shield's ``filter`` to record the wall time of every call [ms]."""

    def __init__(self, filter_: Callable[..., ShieldOutput]) -> None:
        self._filter = filter_
        self.ms: list[float] = []

    def __call__(self, positions: FloatArray, velocities: FloatArray,
                 u_nominal: FloatArray) -> ShieldOutput:
        start = time.perf_counter()
        out = self._filter(positions, velocities, u_nominal)
        self.ms.append(1e3 * (time.perf_counter() - start))
        return out


def run_episode(env: Any, policy: EpisodePolicy, seed: int | None = None,
                on_step: Callable[[], None] | None = None) -> EpisodeRecord:
    """Run one episode of ``policy`` in ``env`` from ``reset(seed=seed)`` to its end.

    Parameters
    ----------
    env : a parallel :class:`ccbf_env.env.FormationEnv`, or a wrapper of one (``env.unwrapped``
        gives the scenario, the shield and the contact counter).
    policy : called with the observation dict each step; ``policy.reset(seed)`` first.
    seed : the reset seed of the env and the policy.
    on_step : called after every step (progress reporting).

    Notes
    -----
    The shield's wall time is measured by wrapping ``env.unwrapped.shield.filter`` for the
    duration of the episode (restored afterwards).
    """
    base = env.unwrapped
    shield = base.shield
    timer = _TimedFilter(shield.filter)
    shield.filter = timer  # type: ignore[method-assign]  # time the shield alone
    try:
        observations, infos = env.reset(seed=seed)
        policy.reset(seed)
        agents = list(base.possible_agents)
        positions = [np.array([infos[a]["position"] for a in agents])]
        columns: dict[str, list[Any]] = {key: [] for key in (
            "u_nominal", "u_applied", "certified", "converged", "fallback", "rounds",
            "rounds_checked", "requests", "compromises", "messages_sent", "messages_lost",
            "termination", "contacts", "step_ms")}
        terminated = truncated = False
        contacts_before = base.contacts_total
        while env.agents:
            actions = policy(observations)
            start = time.perf_counter()
            observations, _, terminations, truncations, infos = env.step(dict(actions))
            columns["step_ms"].append(1e3 * (time.perf_counter() - start))
            certificates = [infos[a]["certificate"] for a in agents]
            positions.append(np.array([infos[a]["position"] for a in agents]))
            columns["u_nominal"].append([infos[a]["u_nominal"] for a in agents])
            columns["u_applied"].append([infos[a]["u_applied"] for a in agents])
            columns["certified"].append([c["certified"] for c in certificates])
            columns["converged"].append([c["converged"] for c in certificates])
            columns["fallback"].append([c["fallback"] is not None for c in certificates])
            columns["rounds"].append(max(c["rounds"] for c in certificates))
            columns["rounds_checked"].append(
                max(c["rounds_checked"] for c in certificates))
            columns["requests"].append(sum(c["requests_sent"] for c in certificates))
            columns["compromises"].append(sum(c["compromises"] for c in certificates))
            columns["messages_sent"].append(sum(c["messages_sent"] for c in certificates))
            columns["messages_lost"].append(sum(c["messages_lost"] for c in certificates))
            columns["termination"].append(certificates[0]["termination"])
            columns["contacts"].append(base.contacts_total - contacts_before)
            contacts_before = base.contacts_total
            terminated = any(terminations.values())
            truncated = any(truncations.values())
            if on_step is not None:
                on_step()
    finally:
        shield.filter = timer._filter  # type: ignore[method-assign]
    n = len(agents)
    u_nominal = np.asarray(columns["u_nominal"], dtype=np.float64).reshape(-1, n, 2)
    u_applied = np.asarray(columns["u_applied"], dtype=np.float64).reshape(-1, n, 2)
    desired = getattr(policy, "desired_distances", None)
    return EpisodeRecord(
        scenario=base.scenario, shield=shield.mode, seed=seed,
        positions=np.asarray(positions, dtype=np.float64),
        u_nominal=u_nominal, u_applied=u_applied, corrections=u_nominal - u_applied,
        certified=np.asarray(columns["certified"], dtype=bool).reshape(-1, n),
        converged=np.asarray(columns["converged"], dtype=bool).reshape(-1, n),
        fallback=np.asarray(columns["fallback"], dtype=bool).reshape(-1, n),
        rounds=np.asarray(columns["rounds"], dtype=np.int64),
        rounds_checked=np.asarray(columns["rounds_checked"], dtype=np.int64),
        requests=np.asarray(columns["requests"], dtype=np.int64),
        compromises=np.asarray(columns["compromises"], dtype=np.int64),
        messages_sent=np.asarray(columns["messages_sent"], dtype=np.int64),
        messages_lost=np.asarray(columns["messages_lost"], dtype=np.int64),
        termination=np.asarray(columns["termination"], dtype=str),
        contacts=np.asarray(columns["contacts"], dtype=np.int64),
        terminated=bool(terminated), truncated=bool(truncated),
        shield_ms=np.asarray(timer.ms, dtype=np.float64),
        step_ms=np.asarray(columns["step_ms"], dtype=np.float64),
        desired_distances=base.scenario.rest_lengths.copy() if desired is None
        else np.asarray(desired, dtype=np.float64),
    )


# -- metrics: pure functions of arrays -----------------------------------------------------------

def distance_margins(positions: FloatArray, obstacles: FloatArray,
                     agent_safety_distance: float) -> FloatArray:
    """(T,) smallest margin at each sample of ``positions`` (T, N, 2) [m].

    The margin is min over robots i and obstacles o of ||p_i - p_o|| - r_io and over pairs of
    robots of ||p_i - p_j|| - ``agent_safety_distance``; +inf with nothing to keep apart.
    ``obstacles`` is (M, 3): x, y, r_io.
    """
    positions = np.asarray(positions, dtype=np.float64)
    steps, n = positions.shape[:2]
    margins = np.full(steps, np.inf)
    if obstacles.shape[0]:
        to_obstacles = np.linalg.norm(positions[:, :, None] - obstacles[None, None, :, :2],
                                      axis=-1) - obstacles[None, None, :, 2]
        margins = np.minimum(margins, to_obstacles.reshape(steps, -1).min(axis=1))
    if n > 1:
        i, j = np.triu_indices(n, k=1)
        pairs = np.linalg.norm(positions[:, i] - positions[:, j], axis=-1)
        margins = np.minimum(margins, pairs.min(axis=1) - agent_safety_distance)
    return margins


def violation_steps(margins: FloatArray, tolerance: float = SAFETY_TOLERANCE) -> int:
    """Samples whose smallest margin is below ``-tolerance``."""
    return int(np.count_nonzero(np.asarray(margins) < -tolerance))


def is_safe(margins: FloatArray, contacts: int, tolerance: float = SAFETY_TOLERANCE) -> bool:
    """No contact and no margin below ``-tolerance``."""
    return contacts == 0 and violation_steps(margins, tolerance) == 0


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


def capped_steps(termination: NDArray[np.str_]) -> int:
    """Steps whose negotiation hit the round cap (``termination`` (T,), the certificates')."""
    return int(np.count_nonzero(np.asarray(termination) == "round_cap"))


def stalled_steps(termination: NDArray[np.str_]) -> int:
    """Steps whose negotiation stopped at a fixed point with a deficit left (``"stalled"``)."""
    return int(np.count_nonzero(np.asarray(termination) == "stalled"))


def episode_metrics(record: EpisodeRecord) -> dict[str, Any]:
    """The evaluation row of one episode (plain Python types).

    Keys: ``success`` (goal reached without any contact; a margin below -1e-3 m without contact
    does not count against it, it does against ``safe``), ``safe`` (no contact and no margin
    below -1e-3 m), ``finished`` (goal reached), ``contacts``, ``min_distance_margin`` [m],
    ``formation_error`` [m], ``intervention`` [N], ``certified_fraction`` (of robot-steps),
    ``rounds_mean`` (mean over steps of the largest rounds), ``ms_per_step`` (mean shield wall
    time per step [ms]), ``env_ms_per_step`` (mean wall time of ``env.step``, physics and
    observations included [ms]), ``steps``, ``violation_steps``, ``fallback_steps`` (steps with
    any robot in a fallback stage), ``requests``, ``compromises``, ``capped_steps`` (the
    negotiation hit the round cap), ``stalled_steps`` (it stopped at a fixed point with a deficit
    left) and ``final_goal_distance`` (centroid to goal at the end [m], None without a goal).
    """
    scen = record.scenario
    margins = distance_margins(record.positions, scen.obstacles, scen.agent_safety_distance)
    after_start = margins[1:]
    contacts = int(record.contacts.sum())
    safe = is_safe(margins, contacts)
    final_goal = None if scen.goal is None else float(
        np.linalg.norm(record.positions[-1].mean(axis=0) - scen.goal))
    return {
        "success": bool(record.terminated and contacts == 0),
        "safe": bool(safe),
        "finished": bool(record.terminated),
        "contacts": contacts,
        "min_distance_margin": float(margins.min()) if np.isfinite(margins.min()) else None,
        "formation_error": formation_error(record.positions, record.desired_distances,
                                           scen.graph),
        "intervention": intervention(record.corrections),
        "certified_fraction": float(record.certified.mean()) if record.steps else 0.0,
        "rounds_mean": float(record.rounds.mean()) if record.steps else 0.0,
        "ms_per_step": float(record.shield_ms.mean()) if record.steps else 0.0,
        "env_ms_per_step": float(record.step_ms.mean()) if record.steps else 0.0,
        "steps": record.steps,
        "violation_steps": violation_steps(after_start),
        "fallback_steps": int(np.count_nonzero(record.fallback.any(axis=1))),
        "requests": int(record.requests.sum()),
        "compromises": int(record.compromises.sum()),
        "capped_steps": capped_steps(record.termination),
        "stalled_steps": stalled_steps(record.termination),
        "final_goal_distance": final_goal,
    }
