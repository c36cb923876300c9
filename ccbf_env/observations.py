"""The observations: what each robot sees, for K formations in one pass (the layout is stated in
:class:`ccbf_env.env.FormationEnv`'s docstring, Observation Space)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ccbf_env.cbf.compiled import compiled
from ccbf_env.cbf.sensing import DENSE_MAX_PAIRS, nearest_within
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]

UNBOUNDED = float(np.finfo(np.float32).max)  # finite stand-in for +inf in space bounds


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
