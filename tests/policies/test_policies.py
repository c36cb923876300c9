"""Hand-written policies behave as documented; the SB3 wrapper batches one shared model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_env import ConfigError, formation_v0, make_scenario
from ccbf_env.runner import run_episode
from policies import (
    POLICIES,
    SHAPES,
    ConsensusFormationPolicy,
    ConstantLeaderPolicy,
    GoalSeekingLeaderPolicy,
    RandomPolicy,
    SB3Policy,
    formation_shape,
    load_sb3_policy,
    make_policy,
)

FREE_PAPER = {"obstacles": np.zeros((0, 3))}


def _observations(scenario_name: str = "paper", **overrides: Any) -> dict[str, np.ndarray]:
    env = formation_v0.parallel_env(scenario=scenario_name, **overrides)
    return env.reset(seed=0)[0]


def test_every_policy_follows_the_interface() -> None:
    scen = make_scenario("paper")
    obs = _observations()
    for name in sorted(set(POLICIES) - {"sb3", "rllib", "torchrl"}):  # these load a file
        policy = make_policy(name, scen)
        policy.reset(0)
        actions = policy(obs)
        assert set(actions) == set(obs), name
        for action in actions.values():
            assert action.shape == (2,) and action.dtype == np.float32, name
            assert np.all(np.abs(action) <= 1.0), name


def test_make_policy_names_bad_input() -> None:
    scen = make_scenario("paper")
    with pytest.raises(ConfigError, match="unknown policy"):
        make_policy("magic", scen)
    with pytest.raises(ConfigError, match="consensus"):
        make_policy("consensus", scen, colour="red")
    with pytest.raises(ConfigError, match="goal"):
        make_policy("goal_seeking", scen.replace(goal=None))
    with pytest.raises(ConfigError, match="shape"):
        make_policy("consensus", scen, shape="star")


def test_constant_leader_reset_is_a_no_op() -> None:
    policy = ConstantLeaderPolicy(make_scenario("paper"))
    before = policy({"agent_0": None})["agent_0"]
    policy.reset(3)
    np.testing.assert_array_equal(policy({"agent_0": None})["agent_0"], before)


def test_goal_seeking_pulls_the_leader_only_and_saturates() -> None:
    scen = make_scenario("paper")
    policy = GoalSeekingLeaderPolicy(scen)
    actions = policy(_observations())
    np.testing.assert_array_equal(actions["agent_1"], 0.0)
    np.testing.assert_array_equal(actions["agent_2"], 0.0)
    lead = actions["agent_0"].astype(np.float64)
    direction = scen.goal - scen.initial_positions.mean(axis=0)  # at rest: pull g - c
    np.testing.assert_allclose(lead / np.linalg.norm(lead), direction / np.linalg.norm(direction),
                               atol=1e-6)
    assert np.linalg.norm(lead) == pytest.approx(1.0, abs=1e-6)  # 34 m away: saturated


@pytest.mark.parametrize(("scenario", "overrides"), [
    ("paper", {"max_cycles": 2500, **FREE_PAPER}), ("crossing", {})])
def test_goal_seeking_brings_the_centroid_to_the_goal(scenario: str,
                                                      overrides: dict[str, Any]) -> None:
    # crossing: the towed formation turns round, the centroid still ends on the goal.
    env = formation_v0.parallel_env(scenario=scenario, **overrides)
    record = run_episode(env, GoalSeekingLeaderPolicy(env.scenario), seed=0)
    assert record.terminated and record.steps < env.scenario.max_cycles


@pytest.mark.parametrize("n", range(1, 9))
@pytest.mark.parametrize("shape", SHAPES[:4])
def test_formation_shapes_are_centred_and_spaced(shape: str, n: int) -> None:
    offsets = formation_shape(shape, n, 2.5)
    assert offsets.shape == (n, 2)
    np.testing.assert_allclose(offsets.mean(axis=0), 0.0, atol=1e-12)
    if n > 1:
        distances = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1)
        distances[np.diag_indices(n)] = np.inf
        assert distances.min() == pytest.approx(2.5)


def test_wedge_apex_and_equilateral_front() -> None:
    offsets = formation_shape("wedge", 3, 2.0)
    assert offsets[0, 0] > offsets[1, 0] and offsets[1, 1] > 0 > offsets[2, 1]
    sides = [np.linalg.norm(offsets[i] - offsets[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    np.testing.assert_allclose(sides, 2.0)


@pytest.mark.parametrize(("shape", "spring_constant"), [
    ("line", 3.0), ("line", 0.0), ("circle", 3.0), ("wedge", 3.0), ("column", 0.0)])
def test_consensus_converges_to_the_shape_without_obstacles(shape: str,
                                                            spring_constant: float) -> None:
    # Goal 5 m ahead of the start: the slots must form and their centroid stop on the goal,
    # with the springs cancelled (k = 3) or absent (k = 0).
    scen = make_scenario("paper", spring_constant=spring_constant, max_cycles=600, **FREE_PAPER)
    scen = scen.replace(goal=scen.initial_positions.mean(axis=0) + [5.0, 0.0], goal_radius=1e-3)
    policy = ConsensusFormationPolicy(scen, shape=shape)
    record = run_episode(formation_v0.parallel_env(scenario=scen), policy, seed=0)
    final = record.positions[-1]
    np.testing.assert_allclose(final - final.mean(axis=0), policy.offsets, atol=1e-3)
    assert record.terminated
    distances = np.linalg.norm(final[:, None] - final[None], axis=-1)
    np.testing.assert_allclose(distances, policy.desired_distances, atol=2e-3)


def test_consensus_offsets_face_the_goal_and_keep_the_start_by_default() -> None:
    scen = make_scenario("crossing")  # goal behind the formation (-x)
    line = ConsensusFormationPolicy(scen, shape="column", assign="index")
    assert line.offsets[0, 0] < line.offsets[1, 0]  # robot 0 in front, i.e. toward -x
    start = ConsensusFormationPolicy(scen)
    np.testing.assert_allclose(start.offsets,
                               scen.initial_positions - scen.initial_positions.mean(axis=0))
    np.testing.assert_allclose(start.desired_distances, scen.rest_lengths)  # full graph


def test_consensus_needs_every_robot() -> None:
    policy = ConsensusFormationPolicy(make_scenario("paper"))
    obs = _observations()
    del obs["agent_1"]
    with pytest.raises(ConfigError, match="all 3 robots"):
        policy(obs)


def test_random_policy_is_reproducible_from_its_seed() -> None:
    obs = {f"agent_{i}": None for i in range(4)}
    policy = RandomPolicy(scale=0.5)
    policy.reset(7)
    first = [policy(obs) for _ in range(3)]
    policy.reset(7)
    again = [policy(obs) for _ in range(3)]
    for a, b in zip(first, again, strict=True):
        for agent in obs:
            np.testing.assert_array_equal(a[agent], b[agent])
            assert np.all(np.abs(a[agent]) <= 0.5)
    policy.reset(8)
    assert not np.array_equal(policy(obs)["agent_0"], first[0]["agent_0"])
    with pytest.raises(ConfigError, match="scale"):
        RandomPolicy(scale=2.0)


class _FakeModel:
    """Stands in for an SB3 algorithm: the action is the first two observation entries."""

    def __init__(self) -> None:
        self.batches: list[np.ndarray] = []

    def predict(self, batch: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        self.batches.append(batch)
        return 3.0 * batch[:, :2], None


def test_sb3_policy_applies_one_model_to_every_agent() -> None:
    model = _FakeModel()
    obs = _observations()
    actions = SB3Policy(model)(obs)
    assert len(model.batches) == 1 and model.batches[0].shape == (3, 42)
    for agent, observation in obs.items():
        np.testing.assert_allclose(actions[agent], np.clip(3.0 * observation[:2], -1, 1))


def test_load_sb3_policy_names_a_missing_file(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    with pytest.raises(ConfigError, match="no SB3 model"):
        load_sb3_policy(tmp_path / "missing.zip")
    with pytest.raises(ConfigError, match="algo"):
        load_sb3_policy(tmp_path / "missing.zip", algo="DQN")


@pytest.mark.slow
def test_sb3_round_trip(tmp_path: Path) -> None:
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium

    env = formation_v0.parallel_env(scenario="paper")

    class OneAgent(gymnasium.Env):
        observation_space = env.observation_space("agent_0")
        action_space = env.action_space("agent_0")

    model = sb3.PPO("MlpPolicy", OneAgent(), n_steps=8, batch_size=8, device="cpu", seed=0)
    model.save(tmp_path / "ppo")
    policy = load_sb3_policy(tmp_path / "ppo")
    obs = env.reset(seed=0)[0]
    actions = policy(obs)
    expected, _ = model.predict(np.stack(list(obs.values())), deterministic=True)
    for k, agent in enumerate(obs):
        np.testing.assert_allclose(actions[agent], np.clip(expected[k], -1, 1), atol=1e-6)
