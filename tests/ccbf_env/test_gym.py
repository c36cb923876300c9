"""The Gymnasium views: registration, Gymnasium's and SB3's checkers, make_vec, semantics."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ccbf_env
from ccbf_env.errors import ActionError, ConfigError
from ccbf_env.gym_envs import CentralFormationEnv, LeaderFormationEnv

IDS = sorted(ccbf_env.GYMNASIUM_IDS)
STACKED_KEYS = {"position", "velocity", "u_nominal", "u_applied", "contacts", "cost",
                "certificates"}


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id: str) -> None:
    check_env(gymnasium.make(env_id).unwrapped)


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env_rendering(env_id: str) -> None:
    pytest.importorskip("pygame")
    check_env(gymnasium.make(env_id, render_mode="rgb_array", scenario="corridor").unwrapped)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id: str) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(gymnasium.make(env_id).unwrapped)


@pytest.mark.parametrize("env_id", IDS)
def test_make_vec_sync(env_id: str) -> None:
    vec = gymnasium.make_vec(env_id, num_envs=2, vectorization_mode="sync",
                             scenario="random", n_agents=4, seed=1, init_noise=0.1)
    observations, infos = vec.reset(seed=0)
    assert observations.shape == (2, *vec.single_observation_space.shape)
    assert not np.array_equal(observations[0], observations[1])  # seeds 0 and 1
    for _ in range(3):
        observations, rewards, terminations, truncations, infos = vec.step(
            vec.action_space.sample())
    assert rewards.shape == (2,) and infos["u_applied"].shape == (2, 4, 2)
    vec.close()


def test_leader_commands_only_the_leader() -> None:
    env = gymnasium.make("ccbf_env/LeaderFormation-v0", shield="none", max_cycles=50)
    observation, info = env.reset(seed=0)
    assert set(info) == STACKED_KEYS and info["position"].shape == (3, 2)
    assert observation.shape == (42,)
    observation, reward, terminated, truncated, info = env.step(np.array([1.0, -0.5]))
    np.testing.assert_allclose(info["u_nominal"], [[15.0, -7.5], [0.0, 0.0], [0.0, 0.0]])
    assert len(info["certificates"]) == 3 and info["certificates"][0]["mode"] == "none"
    assert type(terminated) is bool and type(truncated) is bool and isinstance(reward, float)
    np.testing.assert_allclose(observation[0:2], info["velocity"][0], rtol=1e-6)


def test_leader_matches_parallel_env() -> None:
    leader = LeaderFormationEnv()
    parallel = ccbf_env.FormationEnv()
    leader.reset(seed=3)
    parallel.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(50):
        action = rng.uniform(-1, 1, 2)
        _, reward, *_ = leader.step(action)
        _, rewards, *_ = parallel.step({"agent_0": action, "agent_1": np.zeros(2),
                                        "agent_2": np.zeros(2)})
        assert reward == rewards["agent_0"]
    np.testing.assert_array_equal(leader.parallel.state(), parallel.state())


def test_central_commands_every_robot() -> None:
    env = CentralFormationEnv(scenario="random", n_agents=4, seed=0)
    observation, _ = env.reset(seed=0)
    assert env.action_space.shape == (8,) and observation.shape == (4 * 42,)
    _, _, _, _, info = env.step(np.linspace(-1, 1, 8))
    expected = np.linspace(-1, 1, 8) * env.scenario.u_max
    np.testing.assert_allclose(info["u_nominal"].ravel(), expected, rtol=1e-6)
    with pytest.raises(ActionError, match=r"shape \(8,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ActionError, match="agent_1"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0, 0]))
    for text_or_complex in (np.array(["0.5"] * 8), np.zeros(8, dtype=complex)):
        with pytest.raises(ActionError, match="numeric"):
            env.step(text_or_complex)


def test_episode_ends_like_the_parallel_env() -> None:
    env = gymnasium.make("ccbf_env/CentralFormation-v0", max_cycles=4)
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[3] for _ in range(4)]
    assert flags == [False, False, False, True]


def test_gym_seeding_reproducible() -> None:
    env = gymnasium.make("ccbf_env/LeaderFormation-v0", init_noise=0.3)
    first, _ = env.reset(seed=11)
    second, _ = env.reset(seed=11)
    other, _ = env.reset(seed=12)
    np.testing.assert_array_equal(first, second)
    assert not np.array_equal(first, other)


def test_unseeded_resets_draw_new_starts_like_the_parallel_env() -> None:
    view = gymnasium.make("ccbf_env/LeaderFormation-v0", init_noise=0.3)
    parallel = ccbf_env.FormationEnv(init_noise=0.3)
    starts = []
    for env, inner in ((view, view.unwrapped.parallel), (parallel, parallel)):
        runs = []
        for seed in (5, None, None):
            env.reset(seed=seed)
            runs.append(inner.sim.positions.copy())
        starts.append(runs)
    assert not np.array_equal(starts[0][0], starts[0][1])
    assert not np.array_equal(starts[0][1], starts[0][2])
    np.testing.assert_array_equal(starts[0], starts[1])  # the same draws as the parallel env


def lost_messages(env: gymnasium.Env, seed: int | None) -> list[int]:
    """Messages lost per step over one episode of the constant leader pull."""
    env.reset(seed=seed)
    pull = env.unwrapped.scenario.leader_command / env.unwrapped.scenario.u_max
    lost, done = [], False
    while not done:
        _, _, terminated, truncated, info = env.step(pull)
        lost.append(sum(c["messages_lost"] for c in info["certificates"]))
        done = terminated or truncated
    return lost


def test_reset_seed_drives_the_message_faults() -> None:
    # S-TOW-HELP negotiates from step 150 on under the authors' choices: 70 steps of lossy
    # negotiation per episode.
    env = gymnasium.make("ccbf_env/LeaderFormation-v0", scenario="tow_help",
                         shield="collaborative", max_cycles=220,
                         shield_config=ccbf_env.ShieldConfig.authors(message_loss=0.5))
    one, unseeded, unseeded_again, two = (lost_messages(env, seed) for seed in (1, None, None, 2))
    assert sum(one) > 0 and sum(unseeded) > 0 and sum(unseeded_again) > 0
    assert one != two  # the reset seed reaches the shield
    assert unseeded != unseeded_again  # automatic resets continue the generator
    assert lost_messages(env, 1) == one  # and a seed reproduces


def test_keywords_reach_the_parallel_env() -> None:
    env = gymnasium.make("ccbf_env/LeaderFormation-v0", scenario="corridor", shield="none",
                         sensing_radius=4.0, n_obs_obstacles=2)
    assert env.unwrapped.scenario.sensing_radius == 4.0
    assert env.observation_space.shape == (4 + 5 * 4 + 4 * 2 + 2,)
    with pytest.raises(ConfigError, match="unknown shield"):
        gymnasium.make("ccbf_env/CentralFormation-v0", shield="magic")
