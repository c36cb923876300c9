"""The batched core: K formations of one scenario stepped together in array passes.

:class:`FormationBatch` holds K formation episodes (each its own Pymunk space, message-fault
generator and start generator) and steps them as one: the formation forces, the shield's rows
and skip checks, the observations, the rewards and the certificates are each one array pass
over all K * N robots, and the shield's solvers run only in the formations that need them
(:class:`ccbf_env.shield.ShieldBatch`). Formation k's trajectory, rewards and certificates
equal those of one :class:`ccbf_env.env.FormationEnv` reset with the same seed: the
PettingZoo env is this core with K = 1, and the vector envs (:mod:`ccbf_env.vector_envs`)
and the SB3 ``FormationVecEnv`` are it with K > 1.

The observation, reward and episode-end definitions live here; :class:`FormationEnv`'s
docstring states them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray

from ccbf_env.cbf.compiled import compiled
from ccbf_env.cbf.sensing import DENSE_MAX_PAIRS, nearest_within
from ccbf_env.cost import step_costs
from ccbf_env.errors import ActionError, ConfigError
from ccbf_env.scenarios import Scenario, real_array
from ccbf_env.shield import BatchShieldOutput, ShieldBatch
from ccbf_env.sim import FormationWorld, WorldBatch

FloatArray = NDArray[np.float64]

UNBOUNDED = float(np.finfo(np.float32).max)  # finite stand-in for +inf in space bounds
INIT_NOISE_ATTEMPTS = 100
# A robot farther out [m] or faster [m/s] than this has a diverged state (the integration blew
# up); far below float32's range, so observations and rewards of any state within it are finite.
DIVERGED = 1e15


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


@dataclass(frozen=True)
class ObservationLayout:
    """Where each feature sits in one agent's observation vector (the table of
    :class:`FormationEnv`, Observation Space): the one definition that the env, the policies
    and the training code read.

    >>> layout = ObservationLayout(n_neighbors=4, n_obstacles=4)
    >>> layout.size, layout.neighbors, layout.correction
    (42, slice(4, 24, None), slice(40, 42, None))
    """

    n_neighbors: int = 4
    n_obstacles: int = 4

    VELOCITY: ClassVar[slice] = slice(0, 2)  # own velocity v_i [m/s]
    GOAL_VECTOR: ClassVar[slice] = slice(2, 4)  # goal - p_i [m]
    NEIGHBOR_FEATURES: ClassVar[int] = 5  # p_j - p_i (2), v_j - v_i (2), mask
    OBSTACLE_FEATURES: ClassVar[int] = 4  # p_o - p_i (2), safety distance r_io, mask
    CORRECTION_FEATURES: ClassVar[int] = 2  # the last entries: last correction / u_max

    @property
    def size(self) -> int:
        """Length D of one agent's observation."""
        return (4 + self.NEIGHBOR_FEATURES * self.n_neighbors
                + self.OBSTACLE_FEATURES * self.n_obstacles + self.CORRECTION_FEATURES)

    @property
    def neighbors(self) -> slice:
        """The neighbour slots, ``NEIGHBOR_FEATURES`` entries each, nearest first."""
        return slice(4, 4 + self.NEIGHBOR_FEATURES * self.n_neighbors)

    @property
    def obstacles(self) -> slice:
        """The obstacle slots, ``OBSTACLE_FEATURES`` entries each, nearest first."""
        return slice(self.neighbors.stop,
                     self.neighbors.stop + self.OBSTACLE_FEATURES * self.n_obstacles)

    @property
    def correction(self) -> slice:
        """The last safety correction / u_max (the last ``CORRECTION_FEATURES`` entries)."""
        return slice(self.size - self.CORRECTION_FEATURES, self.size)

    def neighbor_slots(self, observation: NDArray[Any]) -> NDArray[Any]:
        """(k, NEIGHBOR_FEATURES) view of one observation's neighbour slots: p_j - p_i, v_j -
        v_i, mask."""
        return observation[self.neighbors].reshape(self.n_neighbors, self.NEIGHBOR_FEATURES)


def observation_size(n_neighbors: int, n_obstacles: int) -> int:
    """Length of one agent's observation vector (:attr:`ObservationLayout.size`)."""
    return ObservationLayout(n_neighbors, n_obstacles).size


def observation_bounds(scenario: Scenario, n_neighbors: int,
                       n_obstacles: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(low, high) of one agent's observation; see the layout in :class:`FormationEnv`."""
    reach = UNBOUNDED if scenario.sensing_radius is None else float(scenario.sensing_radius)
    neighbor_high = [reach, reach, UNBOUNDED, UNBOUNDED, 1.0]
    neighbor_low = [-reach, -reach, -UNBOUNDED, -UNBOUNDED, 0.0]
    obstacle_high = [reach, reach, UNBOUNDED, 1.0]
    obstacle_low = [-reach, -reach, 0.0, 0.0]
    high = ([UNBOUNDED] * 4 + neighbor_high * n_neighbors + obstacle_high * n_obstacles
            + [UNBOUNDED] * 2)
    low = ([-UNBOUNDED] * 4 + neighbor_low * n_neighbors + obstacle_low * n_obstacles
           + [-UNBOUNDED] * 2)
    return np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32)


class ObservationBuilder:
    """:func:`batch_observations` for K formations of one scenario and one layout, with the
    scenario's constant arrays prepared once: the batched core calls it every step.

    K small formations go through one compiled pass (:func:`_observe`) that senses each
    robot's targets (its formation's robots, then the obstacles) densely; one large formation
    (more than ``DENSE_MAX_PAIRS`` pairs) senses through sensing.py's k-d trees. Both give the
    same slots.
    """

    def __init__(self, scenario: Scenario, n_formations: int, n_neighbors: int,
                 n_obstacles: int) -> None:
        self.scenario = scenario
        self.layout = layout = ObservationLayout(n_neighbors, n_obstacles)
        n, m = scenario.n_agents, scenario.n_obstacles
        self.shape = (n_formations, n, layout.size)
        self._tree = n_formations == 1 and n * (n + m) > DENSE_MAX_PAIRS
        radius = scenario.sensing_radius
        self._radius_sq = np.inf if radius is None else float(radius) * float(radius)
        self._goal = np.zeros(2) if scenario.goal is None else np.asarray(scenario.goal, float)
        self._obstacles = np.ascontiguousarray(scenario.obstacles, dtype=np.float64)
        # The tree path fills the slots itself; the compiled pass then writes none.
        self._slots = (0, 0) if self._tree else (min(n_neighbors, n), min(n_obstacles, m))
        self._places = (layout.VELOCITY.start, layout.GOAL_VECTOR.start, layout.neighbors.start,
                        layout.NEIGHBOR_FEATURES, layout.obstacles.start,
                        layout.OBSTACLE_FEATURES, layout.correction.start)

    def __call__(self, positions: FloatArray, velocities: FloatArray,
                 scaled_corrections: FloatArray) -> NDArray[np.float32]:
        """(K, N, D) float32 observations (a new array) of states (K, N, 2) [m], [m/s] and the
        last corrections / u_max (K, N, 2)."""
        layout = self.layout
        robots = self.shape[0] * self.shape[1]
        obs = np.zeros((robots, layout.size), dtype=np.float32)  # float64 values cast on write
        P = np.asarray(positions, dtype=np.float64).reshape(robots, 2)
        V = np.asarray(velocities, dtype=np.float64).reshape(robots, 2)
        C = np.asarray(scaled_corrections, dtype=np.float64).reshape(robots, 2)
        _observe(P, V, C, self.shape[1], self._obstacles, self._goal,
                 self.scenario.goal is not None, self._radius_sq, *self._slots, self._places,
                 obs)
        if self._tree:
            _fill_tree_observation_slots(obs, layout, P, V, self.scenario)
        return obs.reshape(self.shape)


@compiled
def _observe(P: FloatArray, V: FloatArray, corrections: FloatArray, n: int,
             obstacles: FloatArray, goal: FloatArray, has_goal: bool, radius_sq: float,
             neighbor_slots: int, obstacle_slots: int, places: tuple[int, ...],
             obs: NDArray[np.float32]) -> None:
    """Write every robot's observation into the zeroed (K N, D) ``obs``: own velocity, goal
    vector, last correction, and (with slots) its nearest sensed robots of its own formation
    (n robots each, formation-major) and obstacles, nearest first. ``places``: where the
    velocity, goal vector, neighbour slots (and their width), obstacle slots (and their
    width) and correction start (:class:`ObservationLayout`). Squared distances as
    sensing.py computes them; ties go to the lower index (a stable argsort's order); a NaN
    or unsensed target is never a slot, and padding slots stay +0.0."""
    velocity, goal_at, neighbors_at, neighbor_width, obstacles_at, obstacle_width, last = places
    robot_keys, obstacle_keys = np.empty(n), np.empty(obstacles.shape[0])
    for r in range(P.shape[0]):
        px, py = P[r, 0], P[r, 1]
        obs[r, velocity], obs[r, velocity + 1] = V[r, 0], V[r, 1]
        if has_goal:
            obs[r, goal_at], obs[r, goal_at + 1] = goal[0] - px, goal[1] - py
        obs[r, last], obs[r, last + 1] = corrections[r, 0], corrections[r, 1]
        first = r - r % n  # the formation's first robot
        if neighbor_slots:
            for t in range(n):
                dx, dy = P[first + t, 0] - px, P[first + t, 1] - py
                key = dx * dx + dy * dy
                robot_keys[t] = key if key <= radius_sq and first + t != r else np.inf
            for s in range(neighbor_slots):
                t = _nearest(robot_keys)
                if t < 0:
                    break
                at = neighbors_at + neighbor_width * s
                obs[r, at] = P[first + t, 0] - px
                obs[r, at + 1] = P[first + t, 1] - py
                obs[r, at + 2] = V[first + t, 0] - V[r, 0]
                obs[r, at + 3] = V[first + t, 1] - V[r, 1]
                obs[r, at + 4] = 1.0
        if obstacle_slots:
            for t in range(obstacles.shape[0]):
                dx, dy = obstacles[t, 0] - px, obstacles[t, 1] - py
                key = dx * dx + dy * dy
                obstacle_keys[t] = key if key <= radius_sq else np.inf
            for s in range(obstacle_slots):
                t = _nearest(obstacle_keys)
                if t < 0:
                    break
                at = obstacles_at + obstacle_width * s
                obs[r, at] = obstacles[t, 0] - px
                obs[r, at + 1] = obstacles[t, 1] - py
                obs[r, at + 2] = obstacles[t, 2]
                obs[r, at + 3] = 1.0


@compiled
def _nearest(keys: FloatArray) -> int:
    """Index of the smallest finite key, the lowest on ties, then marked taken (inf); -1 if
    none is left."""
    best, best_key = -1, np.inf
    for t in range(keys.size):
        if keys[t] < best_key:
            best, best_key = t, keys[t]
    if best >= 0:
        keys[best] = np.inf
    return best


def batch_observations(positions: FloatArray, velocities: FloatArray, scenario: Scenario,
                       scaled_corrections: FloatArray, n_neighbors: int, n_obstacles: int,
                       ) -> NDArray[np.float32]:
    """Every agent's observation in K formations, (K, N, D) float32 (layout of
    :class:`ccbf_env.env.FormationEnv`); formation k's rows depend on formation k alone.

    Parameters
    ----------
    positions, velocities : (K, N, 2) robot states [m], [m/s].
    scenario : obstacles, goal and sensing radius.
    scaled_corrections : (K, N, 2) last safety correction divided by ``u_max``.
    n_neighbors, n_obstacles : slots k for robots and for obstacles (zero-padded).
    """
    builder = ObservationBuilder(scenario, positions.shape[0], n_neighbors, n_obstacles)
    return builder(positions, velocities, scaled_corrections)


def _fill_tree_observation_slots(obs: NDArray[np.float32], layout: ObservationLayout, P: FloatArray,
                            V: FloatArray, scenario: Scenario) -> None:
    """The neighbour and obstacle slots of one formation's observations, sensed through
    :func:`~ccbf_env.cbf.sensing.nearest_within` (the same slots as the dense pass)."""
    n = P.shape[0]
    if layout.n_neighbors:
        order, mask = nearest_within(P, P, scenario.sensing_radius, layout.n_neighbors,
                                     exclude_self=True)
        slots, on = order.shape[1], mask[..., None]
        block = obs[:, layout.neighbors].reshape(n, layout.n_neighbors, layout.NEIGHBOR_FEATURES)
        block[:, :slots, 0:2] = np.where(on, P[order] - P[:, None, :], 0.0)
        block[:, :slots, 2:4] = np.where(on, V[order] - V[:, None, :], 0.0)
        block[:, :slots, 4] = mask
    if layout.n_obstacles and scenario.n_obstacles:
        centres = scenario.obstacles[:, :2]
        order, mask = nearest_within(P, centres, scenario.sensing_radius, layout.n_obstacles)
        slots = order.shape[1]
        block = obs[:, layout.obstacles].reshape(n, layout.n_obstacles,
                                                 layout.OBSTACLE_FEATURES)
        block[:, :slots, 0:2] = np.where(mask[..., None], centres[order] - P[:, None, :], 0.0)
        block[:, :slots, 2] = np.where(mask, scenario.obstacles[order, 2], 0.0)
        block[:, :slots, 3] = mask


def agent_observations(positions: FloatArray, velocities: FloatArray, scenario: Scenario,
                       scaled_corrections: FloatArray, n_neighbors: int,
                       n_obstacles: int) -> NDArray[np.float32]:
    """One formation's observations, (N, D) float32: :func:`batch_observations` with K = 1."""
    return batch_observations(positions[None], velocities[None], scenario,
                              scaled_corrections[None], n_neighbors, n_obstacles)[0]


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
def _rewards(P: FloatArray, scaled_u: FloatArray, scaled_corrections: FloatArray,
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


RowNames = Callable[[int], tuple[str, list[str]]]
"""Row k of an action array -> the prefix naming its formation or env copy (``"formation 3, "``)
and the agents whose (2,) actions fill that row, in order."""


def diagnose_actions(actions: dict[str, Any], agents: list[str], where: str = "") -> None:
    """Raise the ActionError naming the first of ``agents`` whose action in ``actions`` is not
    a finite (2,) array of real numbers (:func:`~ccbf_env.scenarios.real_array`: no string
    or complex number); ``where`` prefixes the message (``"env copy 3, "``)."""
    for agent in agents:
        try:
            action = real_array(actions[agent])
        except (TypeError, ValueError) as exc:
            raise ActionError(f"{where}{agent}: action must be numeric, got "
                              f"{actions[agent]!r}") from exc
        if action.shape != (2,):
            raise ActionError(f"{where}{agent}: action must have shape (2,), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ActionError(f"{where}{agent}: action contains NaN or inf: {action}")


def stacked_actions(actions: dict[str, Any], agents: list[str], where: str = "") -> FloatArray:
    """The (len(agents), 2) float64 actions of ``agents`` (each a key of ``actions``); the
    ActionError of :func:`diagnose_actions` if one is not a (2,) array of real numbers.
    Finiteness is left to :meth:`FormationBatch.checked_actions`."""
    try:  # the common case in one array operation; diagnose per agent otherwise
        stacked = real_array([actions[agent] for agent in agents])
    except (TypeError, ValueError):
        stacked = None
    if stacked is None or stacked.shape != (len(agents), 2):
        diagnose_actions(actions, agents, where)
        raise ActionError(f"{where}actions must stack to ({len(agents)}, 2) values")
    return stacked


def action_array(actions: Any, shape: tuple[int, ...], axes: str, names: RowNames,
                 ) -> FloatArray:
    """``actions`` as a new float64 array of ``shape``; an ActionError says what was wrong: the
    formation (or copy) and agent of an entry that is not a real number (``names``), else the
    shape (``axes`` names the dimensions in the message). Finiteness is left to
    :meth:`FormationBatch.checked_actions`, which knows the formations being reset."""
    try:
        array = real_array(actions)
    except (TypeError, ValueError) as exc:
        _diagnose_rows(actions, shape, names)
        raise ActionError(f"actions must be numeric, got {actions!r}") from exc
    if array.shape != shape:
        raise ActionError(f"actions must have shape {shape} ({axes}), got {array.shape}")
    return array


def _diagnose_rows(actions: Any, shape: tuple[int, ...], names: RowNames) -> None:
    """Raise :func:`diagnose_actions`'s ActionError for the first row of ``actions`` holding an
    entry that is not a real number; nothing if ``actions`` is ragged or not of ``shape``
    (no row to name)."""
    try:
        rows = np.asarray(actions, dtype=object)  # each entry as given: "1" stays a string
    except ValueError:
        return
    if rows.shape != shape:
        return
    for k, row in enumerate(rows.reshape(shape[0], -1, 2).tolist()):
        try:
            real_array(row)
        except (TypeError, ValueError):  # this row alone: a NaN elsewhere may be ignored (reset)
            where, agents = names(k)
            diagnose_actions(dict(zip(agents, row, strict=True)), agents, where)


@dataclass
class BatchStep:
    """What one :meth:`FormationBatch.step` gives, per formation.

    rewards (K,) float64; terminated, truncated (K,) bool; shield: the
    :class:`~ccbf_env.shield.BatchShieldOutput` of the commands applied; contact_events (K,)
    int64: each formation's contacts that began in the step (robot-obstacle or robot-robot
    pairs, each once).
    """

    rewards: FloatArray
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    shield: BatchShieldOutput
    contact_events: NDArray[np.int64]


class FormationBatch:
    """K episodes of one scenario, stepped together (see the module docstring).

    Parameters
    ----------
    scenario : the scenario every formation runs.
    shield : the :class:`~ccbf_env.shield.ShieldBatch` of K formations that filters the
        commands.
    n_obs_neighbors, n_obs_obstacles, init_noise, reward_weights : as in
        :class:`~ccbf_env.env.FormationEnv`.

    Attributes
    ----------
    positions, velocities : (K, N, 2) current states [m], [m/s].
    u_nominal, u_applied : (K, N, 2) last step's commands [N] (zero after a reset).
    scaled_corrections : (K, N, 2) last correction / u_max.
    cycles : (K,) control periods elapsed in each episode.
    worlds : the K :class:`~ccbf_env.sim.FormationWorld` s (contact counts).
    np_random : the K start generators.
    step_timings : wall time [s] of the last step's ``physics`` and shield call (``shield_rows``,
        ``shield_solve``, ``shield_total``) for the whole batch.
    """

    def __init__(self, scenario: Scenario, shield: ShieldBatch, n_obs_neighbors: int = 4,
                 n_obs_obstacles: int = 4, init_noise: float = 0.0,
                 reward_weights: RewardWeights | None = None) -> None:
        if shield.model.n_agents != scenario.n_agents:
            raise ConfigError(f"the shield has {shield.model.n_agents} robots, the scenario "
                              f"{scenario.n_agents}")
        for name, value in (("n_obs_neighbors", n_obs_neighbors),
                            ("n_obs_obstacles", n_obs_obstacles)):
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ConfigError(f"{name} must be an integer >= 0, got {value!r}")
        if not (isinstance(init_noise, (int, float)) and np.isfinite(init_noise)
                and init_noise >= 0):
            raise ConfigError(f"init_noise must be a finite number >= 0, got {init_noise!r}")
        self.scenario = scenario
        self.shield = shield
        self.n_obs_neighbors, self.n_obs_obstacles = int(n_obs_neighbors), int(n_obs_obstacles)
        self.init_noise = float(init_noise)
        self.reward_weights = reward_weights or RewardWeights()
        k, n = shield.n_formations, scenario.n_agents
        self.n_formations, self.n_agents = k, n
        self._edges = np.nonzero(np.triu(scenario.graph))
        self._no_goal = np.zeros(k)  # the rewards' goal distances without a goal
        self._observe = ObservationBuilder(scenario, k, self.n_obs_neighbors,
                                           self.n_obs_obstacles)
        self.np_random: list[np.random.Generator | None] = [None] * k
        self.physics = WorldBatch(scenario, [FormationWorld(scenario) for _ in range(k)])
        self.u_nominal = np.zeros((k, n, 2))
        self.u_applied = np.zeros((k, n, 2))
        self.scaled_corrections = np.zeros((k, n, 2))
        self.cycles = np.zeros(k, dtype=np.int64)
        self._goal_distance = goal_distances(self.physics.positions, scenario)
        self.step_timings: dict[str, float] = {}
        self._renderer: Any = None

    @property
    def positions(self) -> FloatArray:
        return self.physics.positions

    @property
    def velocities(self) -> FloatArray:
        return self.physics.velocities

    @property
    def worlds(self) -> list[FormationWorld]:
        return self.physics.worlds

    def generator(self, k: int) -> np.random.Generator:
        """Formation k's start generator (an unseeded one if never seeded)."""
        if self.np_random[k] is None:
            self.np_random[k], _ = seeding.np_random()
        return self.np_random[k]

    def reset(self, k: int, seed: int | None = None) -> None:
        """Start formation k's episode; ``seed`` reseeds its start generator and its shield's
        message-fault generator (without one both continue)."""
        if seed is not None:
            self.np_random[k], _ = seeding.np_random(seed)
        scen = self.scenario
        positions = scen.initial_positions
        if self.init_noise > 0:
            positions = self._jittered_start(self.generator(k))
        self.physics.replace(k, FormationWorld(scen, positions))
        self.shield.reset(k, seed)
        self.cycles[k] = 0
        self.u_nominal[k] = self.u_applied[k] = self.scaled_corrections[k] = 0.0
        if self._goal_distance is not None:
            self._goal_distance[k] = goal_distances(self.positions[k:k + 1], scen)[0]
        self.step_timings = {}

    def step(self, actions: FloatArray, active: NDArray[np.bool_] | None = None) -> BatchStep:
        """One control period of every formation; ``actions`` (K, N, 2), clipped to [-1, 1],
        times ``u_max`` the nominal forces.

        Formations where ``active`` (K,) is False (a vector env's just-reset sub-envs) stand
        still: no shield decision, no physics, no cycle; their rewards and flags are not
        meaningful and their commands stay as they were.

        Raises
        ------
        ActionError
            If ``actions`` is not (K, N, 2) or an active formation's action is NaN or inf
            (the formation and the agent are named), before anything moves.
        ConfigError
            If the physics left a robot's state non-finite or beyond :data:`DIVERGED` (the
            formation and the agent are named); the step's state is not passed on.
        """
        scen = self.scenario
        u_nominal = self.checked_actions(actions, active) * scen.u_max
        # Warnings point at the caller of the env's step (core.step <- env.step <- caller).
        out = self.shield.certify(self.positions, self.velocities, u_nominal, active, 3)
        physics_start = time.perf_counter()
        self.physics.step(out.u_applied, active)
        self.step_timings = {"physics": time.perf_counter() - physics_start,
                             **{f"shield_{key}": value for key, value in out.timings.items()}}
        self._check_state()
        scaled_corrections = out.corrections / scen.u_max
        if active is None:
            self.cycles += 1
            self.u_nominal, self.u_applied = u_nominal, out.u_applied
            self.scaled_corrections = scaled_corrections
        else:
            self.cycles += active
            moved = active[:, None, None]
            self.u_nominal = np.where(moved, u_nominal, self.u_nominal)
            self.u_applied = np.where(moved, out.u_applied, self.u_applied)
            self.scaled_corrections = np.where(moved, scaled_corrections,
                                               self.scaled_corrections)

        positions = self.positions
        before, after = self._goal_distance, goal_distances(positions, scen)
        self._goal_distance = after
        reached = (after <= scen.goal_radius if after is not None
                   else np.zeros(self.n_formations, bool))
        truncated = self.cycles >= scen.max_cycles
        contacts = np.array([world.contact_events_this_step for world in self.worlds])
        rewards = np.empty(self.n_formations)
        no_goal = self._no_goal
        _rewards(positions, out.u_applied / scen.u_max, scaled_corrections, *self._edges,
                 scen.rest_lengths, self.reward_weights.values(), scen.dt, contacts,
                 after is not None, no_goal if before is None else before,
                 no_goal if after is None else after, reached, rewards)
        return BatchStep(rewards, reached, truncated, out, contacts)

    def checked_actions(self, actions: Any, active: NDArray[np.bool_] | None = None,
                        ) -> FloatArray:
        """``actions`` as (K, N, 2) float64 clipped to [-1, 1], an inactive formation's
        ignored (0); an ActionError names the formation and agent of a NaN, an inf or an entry
        that is not a real number."""
        array = action_array(actions, (self.n_formations, self.n_agents, 2),
                             "formations, robots, xy", self.row_names)
        if active is not None:
            array = np.where(active[:, None, None], array, 0.0)
        if not np.isfinite(array).all():
            k = int(np.argmin(np.isfinite(array).all(axis=(1, 2))))
            where, agents = self.row_names(k)
            diagnose_actions(dict(zip(agents, array[k], strict=True)), agents, where)
        return array.clip(-1.0, 1.0)

    def row_names(self, k: int) -> tuple[str, list[str]]:
        """Formation k's prefix and agents in an ActionError (:data:`RowNames`)."""
        return f"formation {k}, ", [f"agent_{i}" for i in range(self.n_agents)]

    def observations(self) -> NDArray[np.float32]:
        """(K, N, D) float32 observations of the current states."""
        return self._observe(self.positions, self.velocities, self.scaled_corrections)

    def frames(self) -> list[NDArray[np.uint8]]:
        """One (H, W, 3) frame per formation (the ``render`` extra; the renderer is made on
        the first call and kept until :meth:`close`)."""
        if self._renderer is None:
            from ccbf_env.render import FormationRenderer

            self._renderer = FormationRenderer(self.scenario)
        frames = []
        for k in range(self.n_formations):
            self._renderer.draw(self.positions[k].copy(), self.u_nominal[k].copy(),
                                self.u_applied[k].copy())
            frames.append(self._renderer.rgb_array())
        return frames

    def close(self) -> None:
        """Close the renderer of :meth:`frames`, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def contacts(self) -> NDArray[np.int64]:
        """(K, N) contacts of each robot that began in the last step."""
        return np.stack([world.contacts_this_step for world in self.worlds])

    def costs(self) -> NDArray[np.int64]:
        """(K, N) safe-RL costs of the last step (:mod:`ccbf_env.cost`): 1 where a robot's
        contact began in it or it ended it inside a safety distance."""
        scen = self.scenario
        return step_costs(self.contacts(), self.positions, scen.obstacles,
                          scen.agent_safety_distance)

    def contacts_total(self, k: int) -> int:
        """Contacts (robot-obstacle plus robot-robot pairs) of formation k's episode."""
        world = self.worlds[k]
        return world.obstacle_contacts_total + world.robot_contacts_total

    def _jittered_start(self, rng: np.random.Generator) -> FloatArray:
        """Initial positions jittered by +-init_noise, redrawn until the scenario accepts them."""
        start = self.scenario.initial_positions
        for _ in range(INIT_NOISE_ATTEMPTS):
            candidate = start + rng.uniform(-self.init_noise, self.init_noise, size=start.shape)
            try:
                self.scenario.replace(initial_positions=candidate)
            except ConfigError:
                continue
            return candidate
        raise ConfigError(f"init_noise={self.init_noise}: no jittered start kept every safety "
                          f"distance in {INIT_NOISE_ATTEMPTS} draws; lower init_noise")

    def _check_state(self) -> None:
        """Raise a ConfigError naming the first robot whose state the physics step left
        non-finite or beyond :data:`DIVERGED`."""
        if np.abs(self.physics.state).max() <= DIVERGED:  # NaN fails the comparison
            return
        state = np.concatenate([self.positions, self.velocities], axis=2)
        bad = ~np.all(np.abs(state) <= DIVERGED, axis=2)
        k, i = (int(x) for x in np.argwhere(bad)[0])
        where = f"formation {k}: " if self.n_formations > 1 else ""  # a vector env's sub-env k
        raise ConfigError(
            f"{where}agent_{i}'s state diverged in step {self.cycles[k] + 1} (position "
            f"{state[k, i, :2]}, velocity {state[k, i, 2:]}): the physics is unstable for this "
            "scenario (springs too stiff or robots too light for dt; lower dt or raise "
            "physics_substeps); the episode ended, call reset()")
