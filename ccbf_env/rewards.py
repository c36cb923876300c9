"""The shared reward and the goal distance (stated in :class:`ccbf_env.env.FormationEnv`'s
docstring, Rewards), for K formations in one compiled pass."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.compiled import compiled
from ccbf_env.errors import ConfigError
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the shared reward (see :class:`FormationEnv`, Rewards); the field names are
    the env's keyword arguments."""

    progress_weight: float = 1.0
    formation_weight: float = 1.0
    effort_weight: float = 0.1
    correction_weight: float = 1.0
    contact_penalty: float = 10.0
    goal_bonus: float = 10.0

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"reward weight {name} must be a finite number >= 0, "
                                  f"got {value!r}")

    def values(self) -> tuple[float, ...]:
        """The weights as floats, in :data:`REWARD_KEYS` order."""
        return tuple(float(getattr(self, key)) for key in REWARD_KEYS)


REWARD_KEYS = tuple(f.name for f in fields(RewardWeights))
"""The reward-weight keywords of :class:`FormationEnv` (and of ``TrainConfig.reward``)."""


def rest_length_errors(positions: FloatArray, scenario: Scenario,
                       edges: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
                       ) -> FloatArray:
    """(K,) RMS over formation edges of L_ij - R_ij at K states (K, N, 2) (the reward's e_t)
    [m], in float64 and summed in edge order; 0 without edges. (The evaluation metric against
    a policy's shape is :func:`ccbf_env.metrics.formation_error`.)

    ``edges`` (i, j) with i < j may be passed precomputed (the env does, once).
    """
    i, j = np.nonzero(np.triu(scenario.graph)) if edges is None else edges
    P = np.asarray(positions, dtype=np.float64)
    return np.array([_rest_length_error(P[k], i, j, scenario.rest_lengths)
                     for k in range(P.shape[0])])


@compiled
def _rest_length_error(P: FloatArray, i: NDArray[np.intp], j: NDArray[np.intp],
                       rest: FloatArray) -> float:
    """One state's RMS of L_ij - R_ij over the edges (i, j), summed in edge order; 0.0
    without edges."""
    if i.size == 0:
        return 0.0
    total = 0.0
    for e in range(i.size):
        dx, dy = P[i[e], 0] - P[j[e], 0], P[i[e], 1] - P[j[e], 1]
        error = np.sqrt(dx * dx + dy * dy) - rest[i[e], j[e]]
        total += error * error
    return np.sqrt(total / i.size)


@compiled
def _pairwise_sum(a: FloatArray) -> float:
    """The sum of a contiguous float64 array in numpy's order (its pairwise summation), so
    that compiled reductions give ``a.sum()`` bit for bit."""
    n = a.size
    if n < 8:
        total = 0.0
        for x in a:
            total += x
        return total
    if n <= 128:
        r = a[:8].copy()
        i = 8
        while i < n - n % 8:
            for j in range(8):
                r[j] += a[i + j]
            i += 8
        total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < n:
            total += a[i]
            i += 1
        return total
    half = n // 2
    half -= half % 8
    return _pairwise_sum(a[:half]) + _pairwise_sum(a[half:])


@compiled
def shared_rewards(P: FloatArray, scaled_u: FloatArray, scaled_corrections: FloatArray,
             ei: NDArray[np.intp], ej: NDArray[np.intp], rest: FloatArray,
             weights: tuple[float, ...], dt: float, contacts: NDArray[np.int64], has_goal: bool,
             before: FloatArray, after: FloatArray, reached: NDArray[np.bool_],
             out: FloatArray) -> None:
    """Each formation's reward (:class:`~ccbf_env.env.FormationEnv`, Rewards) into ``out``
    (K,): ``weights`` in :data:`REWARD_KEYS` order, (K, N, 2) applied commands and
    corrections over u_max, the (K,) contact events and goal distances before and after."""
    progress, formation, effort, correction, contact, goal = weights
    n = P.shape[1]
    per_robot = np.empty(n)
    for k in range(P.shape[0]):
        error = _rest_length_error(P[k], ei, ej, rest)
        for i in range(n):
            u = scaled_u[k, i]
            per_robot[i] = u[0] * u[0] + u[1] * u[1]
        effort_sum = _pairwise_sum(per_robot)
        for i in range(n):
            c = scaled_corrections[k, i]
            per_robot[i] = np.sqrt(c[0] * c[0] + c[1] * c[1])
        reward = (-dt * (formation * error + effort * effort_sum / n
                         + correction * _pairwise_sum(per_robot) / n)
                  - contact * contacts[k])
        if has_goal:
            reward = reward + progress * (before[k] - after[k])
        out[k] = reward + goal * (1.0 if reached[k] else 0.0)


def rest_length_error(positions: FloatArray, scenario: Scenario,
                      edges: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None) -> float:
    """:func:`rest_length_errors` of one state (N, 2) [m]."""
    return float(rest_length_errors(np.asarray(positions)[None], scenario, edges)[0])


def goal_distances(positions: FloatArray, scenario: Scenario) -> FloatArray | None:
    """(K,) distances [m] from each formation's centroid to the goal, or None without a goal."""
    if scenario.goal is None:
        return None
    offset = positions.mean(axis=1) - scenario.goal
    return np.sqrt(offset[:, 0] ** 2 + offset[:, 1] ** 2)


def goal_distance(positions: FloatArray, scenario: Scenario) -> float | None:
    """:func:`goal_distances` of one state (N, 2) [m], or None without a goal."""
    distances = goal_distances(np.asarray(positions)[None], scenario)
    return None if distances is None else float(distances[0])
