"""Displacement-based consensus formation: every robot tracks its offset in a desired shape.

Robot i has an offset c_i in the shape (centred on the shape's centroid, rotated so that the
shape's front faces from the starting centroid to the goal g). With p_i, v_i its position and
velocity, m_i its mass and N_i its neighbours in the scenario's graph, it commands the force

    a_i = sat_A( k_p (g + c_i - p_i) - k_d v_i )
          + k_f sum_{j in N_i} [ (p_j - c_j) - (p_i - c_i) ] + k_v sum_{j in N_i} (v_j - v_i)
    u_i = m_i a_i - f_i^spring(p)

(the first term moves its slot toward the goal with a saturated PD, the sums are the
displacement consensus, and f_i^spring is the formation's spring force, known from the scenario
and cancelled, so the shape is kept by the law and not by the springs' rest lengths; with
``spring_compensation=False`` the law acts on top of the springs). The force is scaled down
along its direction to fit the action box. The episode ends when the centroid reaches the goal,
which is where the slots' centroid is driven.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_env.env import ObservationLayout
from ccbf_env.errors import ConfigError
from ccbf_env.formations import SHAPES as FORMATION_SHAPES
from ccbf_env.formations import formation_shape
from ccbf_env.scenarios import Scenario
from ccbf_env.sim import scenario_formation_acceleration
from policies.base import (
    Action,
    agent_index,
    require_goal,
    saturate,
    to_action,
)

SHAPES: tuple[str, ...] = (*FORMATION_SHAPES, "start")
"""The geometric shapes of :mod:`ccbf_env.formations`, and ``start`` (the starting
arrangement, resolved by :class:`ConsensusFormationPolicy`)."""


def _assign_slots(start: NDArray[np.float64], slots: NDArray[np.float64]) -> NDArray[np.intp]:
    """Slot index of each robot minimising the summed squared distance start -> slot."""
    from scipy.optimize import linear_sum_assignment  # scipy is a core dependency

    cost = np.sum((start[:, None, :] - slots[None, :, :]) ** 2, axis=-1)
    _, columns = linear_sum_assignment(cost)
    return columns


class ConsensusFormationPolicy:
    """Each robot tracks its slot of a shape by displacement consensus (module docstring).

    Assumes the observation layout of :class:`ccbf_env.env.FormationEnv` and reads every
    robot's observation: robot i's own velocity (indices 0-1) and its vector to the goal (2-3),
    from which its absolute position is recovered as p_i = g - (g - p_i). It is a centralised
    evaluation of a distributed law: robot i's force uses its own state and the positions and
    velocities of its graph neighbours (which a real robot would receive by communication), not
    the neighbour slots of the observation (those carry no identities). The scenario is read
    once, at construction: goal, start, graph, masses, damping, springs and ``u_max``.

    Gains (defaults tuned per robot): the goal pull saturates at A = ``goal_share`` u_max / m_i
    beyond ``slow_radius`` metres, k_p = A / slow_radius [1/s^2]; k_d = max(0, 2 sqrt(k_p) -
    b_i / m_i) [1/s] critically damps a single robot against its own drag; k_f = k_p and
    k_v = k_d unless given.

    Parameters
    ----------
    scenario : the formation; must have a goal.
    shape : one of :data:`SHAPES`; ``"start"`` keeps the starting arrangement (offsets from the
        starting centroid, not rotated: for scenarios whose rest lengths are the starting
        distances, the springs' own shape).
    spacing : neighbour distance in the shape [m]; default 2.5 agent safety distances (unused
        with ``"start"``).
    slow_radius : distance [m] inside which the goal pull is proportional.
    goal_share : share of ``u_max`` the goal pull may use (the rest is left for the formation).
    formation_gain, formation_damping : k_f [1/s^2] and k_v [1/s].
    spring_compensation : cancel the springs' force (default) or act on top of it.
    assign : ``"nearest"`` (default) gives robot i the slot that minimises the total squared
        distance from the starting arrangement to the shape (both centred), so that robots do
        not have to cross each other to form it; ``"index"`` gives robot i slot i of
        :func:`formation_shape` (robot 0 at the apex of the wedge, in front of the column).

    Attributes
    ----------
    offsets : (N, 2) slot offsets c_i in the world frame [m].
    desired_distances : (N, N) distances between slots [m] (the formation error's reference).

    Raises
    ------
    ConfigError
        If the scenario has no goal, or the shape or a gain is invalid.
    """

    def __init__(self, scenario: Scenario, shape: str = "start", spacing: float | None = None,
                 slow_radius: float = 5.0, goal_share: float = 0.8,
                 formation_gain: float | None = None, formation_damping: float | None = None,
                 spring_compensation: bool = True, assign: str = "nearest") -> None:
        self.goal = require_goal(scenario, "ConsensusFormationPolicy").copy()
        if assign not in ("nearest", "index"):
            raise ConfigError(f"assign must be 'nearest' or 'index', got {assign!r}")
        if not 0 < goal_share <= 1 or not slow_radius > 0:
            raise ConfigError(f"goal_share must be in (0, 1] and slow_radius > 0, got "
                              f"{goal_share} and {slow_radius}")
        n = scenario.n_agents
        spacing = 2.5 * scenario.agent_safety_distance if spacing is None else float(spacing)
        start = scenario.initial_positions
        heading = self.goal - start.mean(axis=0)
        heading = heading / np.linalg.norm(heading) if np.linalg.norm(heading) > 0 \
            else np.array([1.0, 0.0])
        rotation = np.array([[heading[0], -heading[1]], [heading[1], heading[0]]])
        if shape == "start":
            self.offsets = start - start.mean(axis=0)
        else:
            slots = formation_shape(shape, n, spacing) @ rotation.T
            self.offsets = slots[_assign_slots(start - start.mean(axis=0), slots)] \
                if assign == "nearest" else slots
        self.desired_distances = np.linalg.norm(self.offsets[:, None] - self.offsets[None],
                                                axis=-1)
        self.scenario = scenario
        self.spring_compensation = bool(spring_compensation)
        mass = scenario.mass
        self.max_accel = goal_share * scenario.u_max / mass  # A per robot, (N,)
        self.kp = self.max_accel / slow_radius
        self.kd = np.maximum(0.0, 2.0 * np.sqrt(self.kp) - scenario.agent_damping / mass)
        self.kf = self.kp if formation_gain is None else np.full(n, float(formation_gain))
        self.kv = self.kd if formation_damping is None else np.full(n, float(formation_damping))
        self._laplacian = np.diag(scenario.graph.sum(axis=1)) - scenario.graph.astype(float)

    def __call__(self, observations: Mapping[str, Any]) -> dict[str, Action]:
        """Actions of every robot; ``observations`` must hold all of them.

        Raises
        ------
        ConfigError
            If a robot of the scenario is missing from ``observations``.
        """
        n = self.scenario.n_agents
        agents = list(observations)
        if sorted(agent_index(a) for a in agents) != list(range(n)):
            raise ConfigError(f"ConsensusFormationPolicy needs the observations of all {n} "
                              f"robots, got {agents}")
        order = np.array([agent_index(a) for a in agents])
        obs = np.zeros((n, np.asarray(observations[agents[0]]).shape[-1]))
        obs[order] = np.asarray([observations[a] for a in agents], dtype=np.float64)
        velocities = obs[:, ObservationLayout.VELOCITY]
        positions = self.goal - obs[:, ObservationLayout.GOAL_VECTOR]
        slots = positions - self.offsets
        goal_pull = saturate(self.kp[:, None] * (self.goal + self.offsets - positions)
                             - self.kd[:, None] * velocities, self.max_accel)
        accel = (goal_pull - self.kf[:, None] * (self._laplacian @ slots)
                 - self.kv[:, None] * (self._laplacian @ velocities))
        force = self.scenario.mass[:, None] * accel
        if self.spring_compensation:
            springs = scenario_formation_acceleration(positions, np.zeros_like(velocities),
                                                      self.scenario)
            force -= self.scenario.mass[:, None] * springs
        actions = to_action(force, self.scenario.u_max)
        return {agent: actions[agent_index(agent)] for agent in agents}

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (the law is stateless)."""
