"""Leader-follower policies: only the leader (``agent_0``) commands a force, the springs tow the
followers (the setting of the paper)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ccbf_env.scenarios import Scenario
from policies.base import (
    GOAL_VECTOR,
    VELOCITY,
    Action,
    PerAgentPolicy,
    require_goal,
    saturate,
    to_action,
)


class ConstantLeaderPolicy(PerAgentPolicy):
    """The paper's nominal policy: the leader pulls with ``leader_command``, followers idle.

    The leader's action is ``leader_command / u_max`` clipped to [-1, 1] (the env scales actions
    by ``u_max``), every other agent's action is zero. Reads no observation (any value, even
    ``None``, is accepted).

    Parameters
    ----------
    scenario : gives ``leader_command`` [N] and ``u_max`` [N].
    """

    def __init__(self, scenario: Scenario) -> None:
        self.leader_action = np.clip(scenario.leader_command / scenario.u_max, -1.0, 1.0
                                     ).astype(np.float32)

    def act(self, agent: str, observation: Any) -> Action:
        """``leader_command / u_max`` for ``agent_0``, zero for everyone else."""
        if agent == "agent_0":
            return self.leader_action.copy()
        return np.zeros(2, dtype=np.float32)


class GoalSeekingLeaderPolicy(PerAgentPolicy):
    """A saturated PD pull of the leader toward the goal; the followers idle (spring-towed).

    The leader commands the force

        u_0 = sat_{F}( k_p (g + o - p_0) - k_d v_0 ),   o = p_0(0) - mean_i p_i(0),

    where sat_F scales a vector down along its direction to norm F (``max_force``). The offset o
    (the leader's place in the starting formation relative to its centroid) makes the leader
    aim where it stands when the formation's centroid is on the goal g, which ends the episode
    (the env terminates on the centroid); this assumes the springs keep the starting shape and
    heading, and is approximate otherwise. Every follower commands 0.

    Assumes the observation layout of :class:`ccbf_env.env.FormationEnv`: it reads the leader's
    own velocity (indices 0-1) and its vector to the goal (2-3), nothing else; the scenario is
    read once, at construction, for the goal, the start, the masses, the damping and ``u_max``.

    Gains (defaults tuned to the scenario): the pull saturates beyond ``slow_radius`` metres,
    k_p = F / slow_radius [N/m]; k_d [N s/m] critically damps the formation moved as one rigid
    body of total mass M = sum_i m_i with its own drag B = sum_i b_i: k_d = max(0, 2 sqrt(k_p M)
    - B).

    Parameters
    ----------
    scenario : the formation; must have a goal.
    slow_radius : distance to the target [m] inside which the pull is proportional.
    max_force : saturation F [N]; default ``scenario.u_max``.
    kd : derivative gain [N s/m]; default the critical value above.

    Raises
    ------
    ConfigError
        If the scenario has no goal.
    """

    def __init__(self, scenario: Scenario, slow_radius: float = 5.0,
                 max_force: float | None = None, kd: float | None = None) -> None:
        require_goal(scenario, "GoalSeekingLeaderPolicy")
        start = scenario.initial_positions
        self.offset = start[0] - start.mean(axis=0)  # o [m]
        self.u_max = float(scenario.u_max)
        self.max_force = self.u_max if max_force is None else float(max_force)
        self.kp = self.max_force / float(slow_radius)
        total_mass = float(np.sum(scenario.mass))
        drag = float(np.sum(scenario.agent_damping))
        self.kd = max(0.0, 2.0 * np.sqrt(self.kp * total_mass) - drag) if kd is None \
            else float(kd)

    def act(self, agent: str, observation: Any) -> Action:
        """The saturated PD action for ``agent_0``, zero for the followers."""
        if agent != "agent_0":
            return np.zeros(2, dtype=np.float32)
        obs = np.asarray(observation, dtype=np.float64)
        error = obs[GOAL_VECTOR] + self.offset  # g + o - p_0
        force = saturate(self.kp * error - self.kd * obs[VELOCITY], self.max_force)
        return to_action(force, self.u_max)
