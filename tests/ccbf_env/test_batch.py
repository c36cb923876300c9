"""The batched core and the vector envs: K formations stepped together equal K single envs."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import ccbf_env  # noqa: F401  (registers the ids)
from ccbf_env import ActionError, ConfigError, ShieldConfig
from ccbf_env.cbf.config import SHIELD_MODES
from ccbf_env.cbf.constraints import ConstraintBuilder
from ccbf_env.env import make_core
from ccbf_env.gym_envs import CentralFormationEnv, LeaderFormationEnv
from ccbf_env.scenarios import make_scenario
from ccbf_env.vector_envs import SAME_STEP, CentralFormationVectorEnv, LeaderFormationVectorEnv

# A small random field where every shield acts within a few steps: robots start close to
# obstacles and random actions push them around. Short episodes force autoresets.
KW = dict(scenario="random", n_agents=4, seed=3, max_cycles=12, init_noise=0.3,
          sensing_radius=6.0)
K = 3
STEPS = 40


def _config(mode: str) -> ShieldConfig | None:
    # Message loss draws from each formation's own fault generator: the batch must keep them
    # apart (the authors' choices negotiate at tow_limit; the default's braking rows do not).
    # The distributed shield runs its ADMM rounds; the cap keeps the test short.
    if mode == "collaborative":
        return ShieldConfig.authors(message_loss=0.2)
    if mode == "distributed":
        return ShieldConfig(admm_max_rounds=5, admm_extra_rounds=5)
    return None


def _single_rollout(mode, actions, seed):
    """K single CentralFormationEnvs stepped with Gymnasium's next-step autoreset by hand."""
    envs = [CentralFormationEnv(shield=mode, shield_config=_config(mode), info_format="flat",
                                **KW) for _ in range(K)]
    records = []
    first = [env.reset(seed=seed + k) for k, env in enumerate(envs)]
    pending = [False] * K
    for t in range(STEPS):
        step = []
        for k, env in enumerate(envs):
            if pending[k]:
                obs, info = env.reset()
                step.append((obs, 0.0, False, False, info, env.contacts_total))
                pending[k] = False
            else:
                obs, reward, term, trunc, info = env.step(actions[t, k])
                step.append((obs, reward, term, trunc, info, env.contacts_total))
                pending[k] = term or trunc
        records.append(step)
    return first, records


@pytest.mark.parametrize("mode", SHIELD_MODES)
def test_vector_env_equals_single_envs_across_autoresets(mode):
    rng = np.random.default_rng(7)
    actions = rng.uniform(-1, 1, size=(STEPS, K, 2 * KW["n_agents"])).astype(np.float32)
    seed = 11
    first, records = _single_rollout(mode, actions, seed)
    envs = gymnasium.make_vec("ccbf_env/CentralFormation-v0", num_envs=K,
                              vectorization_mode="vector_entry_point", shield=mode,
                              shield_config=_config(mode), **KW)
    obs, infos = envs.reset(seed=seed)
    for k in range(K):
        np.testing.assert_array_equal(obs[k], first[k][0])
    ended = corrected = 0
    for t in range(STEPS):
        obs, rewards, terms, truncs, infos = envs.step(actions[t])
        for k in range(K):
            s_obs, s_reward, s_term, s_trunc, s_info, s_contacts = records[t][k]
            np.testing.assert_allclose(obs[k], s_obs, rtol=0, atol=1e-6)  # float32
            assert rewards[k] == pytest.approx(s_reward, abs=1e-9)
            assert (terms[k], truncs[k]) == (s_term, s_trunc)
            assert infos["contacts_total"][k] == s_contacts
            # The same keys as the single env's flat infos (and each one's mask).
            assert {key for key in infos if not key.startswith("_")} == {*s_info,
                                                                          "contacts_total"}
            for key, value in s_info.items():
                np.testing.assert_allclose(infos[key][k], value, rtol=0, atol=1e-9,
                                           err_msg=f"step {t}, sub-env {k}, {key}")
            ended += s_term or s_trunc
            corrected += bool(np.any(s_info["certificate_correction"] != 0))
    assert ended >= K, "no autoreset happened: the comparison misses them"
    if mode != "none":
        assert corrected > 0, "the shield never acted: the comparison proves little"


# tow_limit under the leader's pull: the negotiation exchanges messages from about step 200
# on (the random field above rarely needs any); a 230-step episode ends with them.
TOW = dict(scenario="tow_limit", max_cycles=230, init_noise=0.02)


@pytest.mark.parametrize("mode", SHIELD_MODES)
def test_leader_vector_env_equals_single_envs_while_negotiating(mode):
    steps = 260
    scen = make_scenario("tow_limit")
    rng = np.random.default_rng(3)
    actions = (scen.leader_command / scen.u_max
               + rng.normal(0, 0.05, size=(steps, K, 2))).astype(np.float32)
    config = _config(mode)
    singles = [LeaderFormationEnv(shield=mode, shield_config=config, info_format="flat", **TOW)
               for _ in range(K)]
    for k, env in enumerate(singles):
        env.reset(seed=5 + k)
    envs = LeaderFormationVectorEnv(num_envs=K, shield=mode, shield_config=config, **TOW)
    envs.reset(seed=5)
    pending, messages = [False] * K, 0
    for t in range(steps):
        obs, rewards, terms, truncs, infos = envs.step(actions[t])
        for k, env in enumerate(singles):
            if pending[k]:
                s_obs, s_info = env.reset()
                s_reward, done = 0.0, False
            else:
                s_obs, s_reward, term, trunc, s_info = env.step(actions[t, k])
                done = term or trunc
            pending[k] = done
            np.testing.assert_allclose(obs[k], s_obs, rtol=0, atol=1e-6)
            assert rewards[k] == pytest.approx(s_reward, abs=1e-9)
            for key, value in s_info.items():
                np.testing.assert_allclose(infos[key][k], value, rtol=0, atol=1e-9,
                                           err_msg=f"step {t}, sub-env {k}, {key}")
            messages += int(s_info["certificate_messages"].sum())
    if mode in ("collaborative", "distributed"):
        assert messages > 0, "no message was exchanged: the comparison misses the protocol"


def test_same_step_autoreset_returns_the_final_observation():
    kw = {**KW, "max_cycles": 5}
    envs = CentralFormationVectorEnv(num_envs=2, autoreset_mode="SameStep", **kw)
    single = CentralFormationEnv(**kw)
    envs.reset(seed=0)
    single.reset(seed=0)
    action = np.zeros((2, 8), np.float32)
    for _ in range(4):
        envs.step(action)
        single.step(action[0])
    obs, _, _, truncs, infos = envs.step(action)
    s_obs, _, _, s_trunc, _ = single.step(action[0])
    assert truncs.all() and s_trunc
    np.testing.assert_array_equal(infos["final_obs"][0], s_obs)
    assert infos["_final_obs"].all()
    np.testing.assert_array_equal(obs[0], single.reset()[0])  # the next episode's start
    assert envs.metadata["autoreset_mode"] == SAME_STEP


def test_make_vec_defaults_to_the_batched_env_and_passes_keywords():
    envs = gymnasium.make_vec("ccbf_env/LeaderFormation-v0", num_envs=2, shield="none")
    assert isinstance(envs, LeaderFormationVectorEnv)
    assert envs.core.shield.mode == "none"
    assert envs.observation_space.shape == (2, 42) and envs.action_space.shape == (2, 2)
    sync = gymnasium.make_vec("ccbf_env/LeaderFormation-v0", num_envs=2,
                              vectorization_mode="sync", shield="none")
    assert sync.single_observation_space == envs.single_observation_space


def test_bad_actions_and_arguments_name_the_problem():
    envs = CentralFormationVectorEnv(num_envs=2, shield="none")
    envs.reset(seed=0)
    bad = np.zeros((2, 6))
    bad[1, 3] = np.nan
    with pytest.raises(ActionError, match="formation 1"):
        envs.step(bad)
    with pytest.raises(ActionError, match=r"shape \(2, 6\)"):
        envs.step(np.zeros((3, 6)))
    with pytest.raises(ConfigError, match="num_envs"):
        CentralFormationVectorEnv(num_envs=0)
    with pytest.raises(ConfigError, match="info_format"):
        CentralFormationVectorEnv(num_envs=1, info_format="nested")
    with pytest.raises(ConfigError, match="2 seeds"):
        envs.reset(seed=[1, 2, 3])
    with pytest.raises(ConfigError, match="autoreset_mode"):
        CentralFormationVectorEnv(num_envs=1, autoreset_mode="Sometimes")


@pytest.mark.parametrize("bad", ["1", 0.5 + 1j, None])  # "1" not parsed, no imaginary part dropped
def test_vector_envs_refuse_actions_that_are_not_real_numbers_naming_formation_and_agent(bad):
    zeros = [0.0] * 8
    cases = [(CentralFormationVectorEnv(num_envs=2, **KW),
              [zeros, [0.0, 0.0, 0.0, bad, *zeros[4:]]], "formation 1, agent_1"),
             (LeaderFormationVectorEnv(num_envs=2, **KW), [[0.0, 0.0], [bad, 0.0]],
              "formation 1, agent_0")]
    for envs, actions, where in cases:
        envs.reset(seed=0)
        before = envs.core.positions.copy()
        for given in (actions, np.array(actions, dtype=object)):
            with pytest.raises(ActionError, match=f"{where}: action must be numeric"):
                envs.step(given)
        np.testing.assert_array_equal(envs.core.positions, before)
    core_actions = np.zeros((2, 4, 2), dtype=object)
    core_actions[1, 2, 0] = bad
    with pytest.raises(ActionError, match="formation 1, agent_2: action must be numeric"):
        make_core(2, **KW).checked_actions(core_actions)


@pytest.mark.parametrize("actions", [np.full((2, 8), "0"), np.zeros((2, 8), dtype=complex)])
def test_vector_envs_refuse_arrays_of_strings_or_complex_numbers(actions):
    envs = CentralFormationVectorEnv(num_envs=2, **KW)
    envs.reset(seed=0)
    with pytest.raises(ActionError, match="formation 0, agent_0: action must be numeric"):
        envs.step(actions)


@pytest.mark.parametrize("config", [ShieldConfig(), ShieldConfig(braking_rows=True),
                                    ShieldConfig(formation_stop_row=True, braking_rows=True)])
@pytest.mark.parametrize("name", ["paper", "random"])
def test_build_batch_rows_equal_each_formation_built_alone(name, config):
    scen = make_scenario(name, n_agents=5, seed=1) if name == "random" else make_scenario(name)
    builder = ConstraintBuilder.from_setting(scen, config)
    rng = np.random.default_rng(0)
    n = scen.n_agents
    P = scen.initial_positions[None] + rng.normal(0, 1.5, (4, n, 2))
    V, W = rng.normal(0, 1, (4, n, 2)), rng.normal(0, 5, (4, n, 2))
    rows = builder.build_batch(P, V, W)
    for k in range(4):
        alone, view = builder.build(P[k], V[k], W[k]), rows.formation(k)
        np.testing.assert_array_equal(alone.zero_admissible, rows.zero_admissible[k])
        for i in range(n):
            a, b = alone.problem(i), view.problem(i)
            for name_ in ("lb", "ub", "G1", "h1", "B", "q", "h", "labels", "A", "own_G",
                          "stop_G", "stop_h"):
                np.testing.assert_array_equal(getattr(a, name_), getattr(b, name_))


def test_one_large_formation_senses_as_the_dense_batch_pass():
    # One formation of N = 150 takes sensing.py's k-d tree path (observations and rows); the
    # same formation twice in a batch takes the dense pass: the answers must be identical.
    from ccbf_env.observations import batch_observations

    scen = make_scenario("random", n_agents=150, seed=4)
    rng = np.random.default_rng(1)
    P = scen.initial_positions + rng.normal(0, 0.3, (150, 2))
    V, W, C = (rng.normal(0, 1, (150, 2)) for _ in range(3))
    alone = batch_observations(P[None], V[None], scen, C[None], 4, 4)[0]
    pair = batch_observations(np.stack([P, P]), np.stack([V, V]), scen, np.stack([C, C]), 4, 4)
    np.testing.assert_array_equal(alone, pair[1])
    builder = ConstraintBuilder.from_setting(scen, ShieldConfig())
    one = builder.build(P, V, W)
    two = builder.build_batch(np.stack([P, P]), np.stack([V, V]), np.stack([W, W])).formation(1)
    assert one.n_rows.sum() > 150  # robots sense obstacles and each other
    for i in range(150):
        for name in ("G1", "h1", "B", "q", "labels"):
            np.testing.assert_array_equal(getattr(one.problem(i), name),
                                          getattr(two.problem(i), name))


# -- what a review found (each test failed before its fix) -------------------------------------
def test_stepping_env_sim_directly_moves_the_env_and_old_worlds_keep_their_state():
    from ccbf_env.formation_v0 import parallel_env

    env = parallel_env(scenario="paper", shield="none")
    env.reset(seed=0)
    env.sim.step(np.ones((3, 2)))  # through the env's batch: the env sees it
    np.testing.assert_array_equal(env.state()[:6], env.sim.positions.ravel().astype(np.float32))
    _, _, _, _, infos = env.step({a: np.array([0.5, 0.0]) for a in env.agents})
    np.testing.assert_array_equal(infos["agent_0"]["position"], env.sim.positions[0])
    assert infos["agent_0"]["velocity"][0] > 0
    old = env.sim
    last = old.positions
    env.reset(seed=0)
    np.testing.assert_array_equal(old.positions, last)  # not the new episode's start
    np.testing.assert_array_equal(old.positions[0], tuple(old._robot_bodies[0].position))


def test_same_step_final_info_has_sync_vector_env_layout():
    if not hasattr(gymnasium.vector, "AutoresetMode"):
        pytest.skip("Gymnasium 1.0's SyncVectorEnv has next-step autoreset only")
    kw = {**KW, "max_cycles": 3}
    sync = gymnasium.make_vec("ccbf_env/CentralFormation-v0", num_envs=2,
                              vectorization_mode="sync", info_format="flat",
                              vector_kwargs={"autoreset_mode": SAME_STEP}, **kw)
    ours = CentralFormationVectorEnv(num_envs=2, autoreset_mode=SAME_STEP, **kw)
    sync.reset(seed=1)
    ours.reset(seed=1)
    action = np.zeros((2, 8))
    for _ in range(3):
        *_, s_info = sync.step(action)
        *_, o_info = ours.step(action)
    assert isinstance(o_info["final_info"], dict)
    for key, value in s_info["final_info"].items():
        np.testing.assert_allclose(o_info["final_info"][key], value, atol=1e-9, err_msg=key)
    np.testing.assert_allclose(np.stack(o_info["final_obs"]), np.stack(s_info["final_obs"]))


def test_make_vec_max_episode_steps_is_max_cycles():
    envs = gymnasium.make_vec("ccbf_env/LeaderFormation-v0", num_envs=2, shield="none",
                              max_episode_steps=3)
    envs.reset(seed=0)
    for _ in range(3):
        _, _, _, truncated, _ = envs.step(np.zeros((2, 2)))
    assert truncated.all()
    with pytest.raises(ConfigError, match="disagree"):
        LeaderFormationVectorEnv(num_envs=1, max_episode_steps=3, max_cycles=5)


def test_reset_mask_restarts_only_the_masked_sub_envs_and_autoreset_can_be_disabled():
    envs = CentralFormationVectorEnv(num_envs=2, autoreset_mode="Disabled", **KW)
    envs.reset(seed=0)
    for _ in range(3):
        envs.step(np.ones((2, 8)))
    before = envs.core.positions.copy()
    _, infos = envs.reset(options={"reset_mask": np.array([False, True])})
    np.testing.assert_array_equal(envs.core.positions[0], before[0])
    assert not np.array_equal(envs.core.positions[1], before[1])
    assert infos["_position"].tolist() == [False, True]
    assert infos["_position"] is not infos["_velocity"]
    for _ in range(KW["max_cycles"]):
        *_, truncated, _ = envs.step(np.zeros((2, 8)))
    assert envs.core.cycles[0] == 3 + KW["max_cycles"]  # never reset on its own


def test_a_nan_action_is_ignored_for_a_sub_env_being_reset_and_named_otherwise():
    envs = CentralFormationVectorEnv(num_envs=2, **{**KW, "max_cycles": 1})
    envs.reset(seed=0)
    envs.step(np.zeros((2, 8)))  # both end: the next step resets them
    envs.step(np.full((2, 8), np.nan))
    with pytest.raises(ActionError, match="formation 1, agent_2"):
        bad = np.zeros((2, 8))
        bad[1, 5] = np.inf
        envs.step(bad)


def test_after_a_divergence_the_vector_env_asks_for_a_reset():
    from ccbf_env.sim import FormationWorld

    envs = CentralFormationVectorEnv(num_envs=2, shield="none", **KW)
    envs.reset(seed=0)
    scen = envs.scenario
    envs.core.physics.replace(1, FormationWorld(scen, scen.initial_positions,
                                                np.full((4, 2), 1e17)))
    with pytest.raises(ConfigError, match="formation 1: agent_0's state diverged"):
        envs.step(np.zeros((2, 8)))
    with pytest.raises(RuntimeError, match="call reset"):
        envs.step(np.zeros((2, 8)))
    envs.reset(seed=0)
    envs.step(np.zeros((2, 8)))


def test_shield_batch_refuses_arrays_of_the_wrong_shape():
    from ccbf_env.shield import ShieldBatch

    scen = make_scenario("paper")
    batch = ShieldBatch(scen, "collaborative", n_formations=3)
    P = np.repeat(scen.initial_positions[None], 3, axis=0)
    with pytest.raises(ConfigError, match=r"positions must have shape \(3, 3, 2\)"):
        batch.filter(P[0], P[0], P[0])
    with pytest.raises(ConfigError, match="u_nominal"):
        batch.filter(P, P, P[None])


def test_a_custom_shields_own_termination_and_fallback_words_reach_the_infos():
    from ccbf_env import Certificate, FormationEnv, ShieldOutput

    class Braking:
        def reset(self, seed=None):
            pass

        def filter(self, P, V, W):
            certs = [Certificate(mode="braking", termination="timeout", fallback="my_brake")
                     for _ in range(len(P))]
            return ShieldOutput(np.zeros_like(W), np.asarray(W, float), certs)

    env = FormationEnv()
    env.shield = Braking()
    env.reset(seed=0)
    *_, infos = env.step({a: np.zeros(2) for a in env.agents})
    cert = infos["agent_0"]["certificate"]
    assert (cert["mode"], cert["termination"], cert["fallback"]) == ("braking", "timeout",
                                                                      "my_brake")


def test_vector_env_renders_one_frame_per_sub_env():
    pytest.importorskip("pygame")
    envs = CentralFormationVectorEnv(num_envs=2, render_mode="rgb_array", shield="none")
    envs.reset(seed=0)
    frames = envs.render()
    assert len(frames) == 2 and frames[0].dtype == np.uint8 and frames[0].ndim == 3
    envs.close()


def test_batch_rewards_equal_single_formation_rewards_bit_for_bit():
    # Nine robots: at least eight edges, where a sum's order shows in its last bits (a
    # formation's edge errors were once summed in a different order alone than in a batch).
    kw = dict(scenario="random", n_agents=9, seed=2, shield="none", max_cycles=10**6,
              init_noise=0.2)
    batch = make_core(3, **kw)
    alone = [make_core(1, **kw) for _ in range(3)]
    assert np.count_nonzero(np.triu(batch.scenario.graph)) > 8
    for k in range(3):
        batch.reset(k, seed=k)
        alone[k].reset(0, seed=k)
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = rng.uniform(-1, 1, (3, 9, 2))
        rewards = batch.step(actions).rewards
        for k in range(3):
            assert rewards[k] == alone[k].step(actions[k:k + 1]).rewards[0]
