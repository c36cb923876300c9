"""Test problems shared by several test files: ``from tests.problems import ...``.

``tests`` is a package (its folders mirror the project's packages), so pytest puts the repository
root on the path and ``tests/policies`` cannot shadow the ``policies`` package.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ccbf_env import Scenario, formation_v0
from ccbf_env.metrics import episode_metrics
from ccbf_env.runner import EpisodeRecord, run_episode
from policies import ConstantLeaderPolicy

NO_OBSTACLES = np.zeros((0, 3))
PUSH = np.array([1.0, 0.0], dtype=np.float32)  # every robot pushes +x at u_max


def two_robot_record(**changes: object) -> EpisodeRecord:
    """A 2-robot, 3-step record near one obstacle at (0, 0) with r = 1 (rest length 3 m)."""
    scen = Scenario(name="two", initial_positions=np.array([[-1.5, 0.0], [-4.5, 0.0]]),
                    obstacles=np.array([[0.0, 0.0, 1.0]]), rest_length=3.0)
    positions = np.array([
        [[-1.5, 0.0], [-4.5, 0.0]],  # margins 0.5 (obstacle), 2.0 (pair): min 0.5
        [[-1.2, 0.0], [-4.2, 0.0]],  # 0.2
        [[-0.9995, 0.0], [-3.9, 0.0]],  # -0.0005: inside r, but within the 1e-3 tolerance
        [[-0.9, 0.0], [-3.0, 0.0]],  # -0.1: a violation; the pair is 2.1 apart
    ])
    steps = positions.shape[0] - 1
    corrections = np.zeros((steps, 2, 2))
    corrections[0, 0] = (3.0, 4.0)  # norm 5 once in 6 robot-steps
    fields: dict[str, object] = dict(
        scenario=scen, shield="collaborative", seed=0, positions=positions,
        u_nominal=corrections.copy(), u_applied=np.zeros((steps, 2, 2)), corrections=corrections,
        certified=np.array([[True, True], [True, False], [False, False]]),
        converged=np.array([[True, True], [False, True], [True, True]]),
        fallback=np.array([[False, False], [False, True], [True, True]]),
        # least_violation twice, drop_second_order once (FLAT_CODES["fallback"])
        fallback_kind=np.array([[0, 0], [0, 4], [2, 4]]),
        rounds=np.array([0, 3, 1]), rounds_checked=np.array([1, 4, 2]),
        requests=np.array([0, 2, 0]),
        compromises=np.array([0, 1, 0]), messages_sent=np.array([0, 4, 0]),
        messages_lost=np.array([0, 1, 0]),
        termination=np.array(["converged", "round_cap", "converged"]), contacts=np.array([0, 0, 1]),
        cost=np.array([[0, 0], [0, 0], [1, 0]]),
        rewards=np.zeros(steps), terminated=True, truncated=False,
        shield_ms=np.array([1.0, 2.0, 3.0]),
        step_ms=np.array([2.0, 3.0, 4.0]), desired_distances=scen.rest_lengths,
    )
    fields.update(changes)
    return EpisodeRecord(**fields)  # type: ignore[arg-type]


@dataclass
class Rollout:
    min_margin: float  # smallest (distance - safety distance) to any obstacle or robot [m]
    violation_steps: int
    contacts: int
    fallback_steps: int
    requests: int
    capped_steps: int
    steps: int
    final_positions: np.ndarray


def rollout(scenario, shield, shield_config=None, **overrides) -> Rollout:
    """One episode of the paper's policy (constant leader pull) through the env."""
    env = formation_v0.parallel_env(scenario=scenario, shield=shield,
                                    shield_config=shield_config, **overrides)
    record = run_episode(env, ConstantLeaderPolicy(env.unwrapped.scenario), seed=0)
    m = episode_metrics(record)
    return Rollout(m["min_distance_margin"], m["violation_steps"], m["contacts"],
                   m["fallback_steps"], m["requests"], m["capped_steps"], m["steps"],
                   record.positions[-1])
