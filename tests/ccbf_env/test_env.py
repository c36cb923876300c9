"""The PettingZoo formation env: PettingZoo's own checks, determinism, actions, infos, reward."""

from __future__ import annotations

import pickle
from typing import Any

import gymnasium
import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    render_test,
    seed_test,
    state_test,
)

import ccbf_env
from ccbf_env import formation_v0
from ccbf_env.actions import stacked_actions
from ccbf_env.certificates import Certificate, flat_code
from ccbf_env.env import FormationEnv, agent_observations, observation_size, rest_length_error
from ccbf_env.errors import ActionError, ConfigError
from ccbf_env.scenarios import Scenario, make_scenario
from ccbf_env.shield import ShieldOutput

INFO_KEYS = {"position", "velocity", "u_nominal", "u_applied", "contacts", "cost", "certificate"}
SMALL = [  # (scenario, keywords) tables for the PettingZoo helpers
    ("paper", {}),
    ("random", {"n_agents": 5, "seed": 1}),
    ("corridor", {"sensing_radius": 4.0}),
]


def _zeros(env: FormationEnv) -> dict[str, np.ndarray]:
    return {agent: np.zeros(2, dtype=np.float32) for agent in env.agents}


def _rollout(env: FormationEnv, seed: int, steps: int) -> np.ndarray:
    """Positions over a seeded rollout with seeded random actions."""
    env.reset(seed=seed)
    rng = np.random.default_rng(123)
    trajectory = []
    for _ in range(steps):
        actions = {agent: rng.uniform(-1, 1, 2).astype(np.float32) for agent in env.agents}
        env.step(actions)
        trajectory.append(env.state())
    return np.asarray(trajectory)


# -- PettingZoo's checks ----------------------------------------------------------------------

@pytest.mark.parametrize(("scenario", "kwargs"), SMALL)
def test_parallel_api(scenario: str, kwargs: dict) -> None:
    parallel_api_test(formation_v0.parallel_env(scenario=scenario, **kwargs), num_cycles=200)


@pytest.mark.parametrize(("scenario", "kwargs"), SMALL)
def test_aec_api(scenario: str, kwargs: dict) -> None:
    api_test(formation_v0.env(scenario=scenario, **kwargs), num_cycles=200)


def test_seed() -> None:
    seed_test(lambda: formation_v0.env(init_noise=0.3), num_cycles=100)


def test_max_cycles() -> None:
    max_cycles_test(formation_v0)


def test_render() -> None:
    render_test(formation_v0.env)


def test_state() -> None:
    state_test(formation_v0.env(), formation_v0.parallel_env())


@pytest.mark.skipif(not hasattr(pettingzoo, "make"), reason="PettingZoo < 1.27 has no registry")
def test_registered_in_pettingzoo() -> None:
    par = pettingzoo.make("parallel", "ccbf_env/formation-v0", max_cycles=7, sensing_radius=5.0)
    aec = pettingzoo.make("aec", "ccbf_env/formation-v0", scenario="corridor")
    assert isinstance(par, FormationEnv) and par.scenario.max_cycles == 7
    assert par.scenario.sensing_radius == 5.0
    assert aec.unwrapped.scenario.name == "corridor"
    assert ccbf_env.PETTINGZOO_ID in pettingzoo.aec_registry


# -- determinism --------------------------------------------------------------------------------

def test_whole_rollout_deterministic() -> None:
    env = FormationEnv(init_noise=0.2)
    first = _rollout(env, seed=5, steps=300)
    again = _rollout(FormationEnv(init_noise=0.2), seed=5, steps=300)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(_rollout(env, seed=5, steps=300), first)  # reset restores


def test_seeds_differ_with_init_noise_only() -> None:
    noisy = FormationEnv(init_noise=0.2)
    assert not np.array_equal(_rollout(noisy, 1, 50), _rollout(noisy, 2, 50))
    plain = FormationEnv()
    np.testing.assert_array_equal(_rollout(plain, 1, 50), _rollout(plain, 2, 50))


def test_message_faults_follow_the_reset_seed_and_continue_without_one() -> None:
    env = FormationEnv(scenario="tow_help", shield="collaborative", max_cycles=220,
                       shield_config=ccbf_env.ShieldConfig.authors(message_loss=0.5))
    pull = {a: (env.scenario.leader_command / env.scenario.u_max if a == "agent_0"
                else np.zeros(2)) for a in env.possible_agents}

    def lost(seed: int | None) -> list[int]:
        env.reset(seed=seed)
        per_step = []
        while env.agents:
            infos = env.step(pull)[4]
            per_step.append(sum(info["certificate"]["messages_lost"] for info in infos.values()))
        return per_step

    one, unseeded, unseeded_again, two = (lost(seed) for seed in (1, None, None, 2))
    assert sum(one) > 0 and sum(unseeded) > 0
    assert one != two and unseeded != unseeded_again
    assert lost(1) == one


def test_random_scenarios_differ_by_generator_seed() -> None:
    a = FormationEnv(scenario="random", n_agents=4, seed=0).reset(seed=0)[0]
    b = FormationEnv(scenario="random", n_agents=4, seed=1).reset(seed=0)[0]
    assert not np.array_equal(a["agent_0"], b["agent_0"])


def test_init_noise_keeps_safety_distances() -> None:
    # Robot 0 starts 1.3 m from an obstacle with safety distance 1.0 and 1.6 m from robot 1:
    # a jitter of up to 0.4 m per coordinate can break either distance, so draws get redrawn.
    scen = Scenario(name="tight", initial_positions=[[0.0, 0.0], [1.6, 0.0]],
                    obstacles=[[0.0, 1.3, 1.0]], goal=None)
    env = FormationEnv(scenario=scen, init_noise=0.4)
    for seed in range(20):
        env.reset(seed=seed)
        start = env.sim.positions
        assert 0 < np.abs(start - scen.initial_positions).max() <= 0.4
        assert np.linalg.norm(start[0] - start[1]) >= scen.agent_safety_distance
        assert np.all(np.linalg.norm(start - scen.obstacles[0, :2], axis=1) >= 1.0)


def test_impossible_init_noise_raises() -> None:
    # A robot caged by 16 obstacles just outside their safety distance: any jitter enters one.
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    radius = 1.000001
    obstacles = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.ones(16)])
    caged = Scenario(name="caged", initial_positions=np.zeros((1, 2)), obstacles=obstacles)
    env = FormationEnv(scenario=caged, init_noise=0.1)
    with pytest.raises(ConfigError, match="init_noise"):
        env.reset(seed=0)


# -- construction -------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [
    {"shield": "magic"}, {"render_mode": "ansi"}, {"n_obs_neighbors": -1},
    {"init_noise": -0.1}, {"goal_bonus": float("nan")}, {"scenario": "nowhere"},
    {"not_a_field": 1},
])
def test_bad_arguments_raise_config_error(bad: dict) -> None:
    with pytest.raises(ConfigError):
        FormationEnv(**bad)


def test_spaces_built_once_and_sized() -> None:
    env = FormationEnv(n_obs_neighbors=2, n_obs_obstacles=3)
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.observation_space(agent).shape == (observation_size(2, 3),)
    assert env.observation_space("agent_0") is not env.observation_space("agent_1")
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    assert env.metadata["render_fps"] == 100 and env.metadata["is_parallelizable"]


def test_pickle_round_trip() -> None:
    env = FormationEnv(scenario="random", n_agents=4, seed=3, init_noise=0.1)
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(_rollout(env, 0, 20), _rollout(clone, 0, 20))


# -- actions ------------------------------------------------------------------------------------

@pytest.mark.parametrize(("change", "message"), [
    ({"agent_1": np.array([np.nan, 0.0])}, "agent_1.*NaN"),
    ({"agent_2": np.array([np.inf, 0.0])}, "agent_2.*NaN or inf"),
    ({"agent_0": np.zeros(3)}, r"agent_0.*shape \(2,\)"),
    ({"agent_0": "left"}, "agent_0.*numeric"),
    ({"agent_1": np.array(["1", "0"])}, "agent_1.*numeric"),  # not parsed as numbers
    ({"agent_2": np.array([0.5 + 1j, 0.0])}, "agent_2.*numeric"),  # no imaginary part dropped
    ({"agent_1": [0.5, "0"]}, "agent_1.*numeric"),
    ({"agent_9": np.zeros(2)}, "unknown agent.*agent_9"),
])
def test_invalid_actions_raise_and_leave_state(change: dict, message: str) -> None:
    env = FormationEnv()
    env.reset(seed=0)
    env.step(_zeros(env))
    before = env.state()
    with pytest.raises(ActionError, match=message):
        env.step({**_zeros(env), **change})
    np.testing.assert_array_equal(env.state(), before)
    env.step(_zeros(env))  # still usable


@pytest.mark.parametrize("bad", ["1", np.array(["1", "0"]), np.array([0.5 + 1j, 0.0]), None])
def test_stacked_actions_name_where_and_the_agent(bad: Any) -> None:
    # The RLlib env copies' path (training/rllib_env.py), checked here without Ray.
    with pytest.raises(ActionError, match="env copy 3, agent_1: action must be numeric"):
        stacked_actions({"agent_0": [0.0, 0.0], "agent_1": bad}, ["agent_0", "agent_1"],
                        "env copy 3, ")
    stacked = stacked_actions({"agent_0": [1, 2], "agent_1": np.zeros(2, np.float32)},
                              ["agent_0", "agent_1"])
    assert stacked.dtype == np.float64 and stacked.tolist() == [[1, 2], [0, 0]]


def test_missing_agent_raises() -> None:
    env = FormationEnv()
    env.reset(seed=0)
    actions = _zeros(env)
    del actions["agent_1"]
    with pytest.raises(ActionError, match="missing.*agent_1"):
        env.step(actions)


def test_out_of_range_actions_are_clipped() -> None:
    big, clipped = FormationEnv(), FormationEnv()
    big.reset(seed=0)
    clipped.reset(seed=0)
    _, _, _, _, infos = big.step({a: np.array([5.0, -7.0]) for a in big.agents})
    clipped.step({a: np.array([1.0, -1.0]) for a in clipped.agents})
    np.testing.assert_array_equal(big.state(), clipped.state())
    np.testing.assert_allclose(infos["agent_0"]["u_nominal"], [15.0, -15.0])


def test_step_needs_reset() -> None:
    env = FormationEnv(max_cycles=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    env.step(_zeros(env))
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


# -- observations, infos, episode end --------------------------------------------------------------

def test_infos_at_reset_and_step() -> None:
    env = FormationEnv()
    _, infos = env.reset(seed=0)
    assert set(infos) == set(env.possible_agents)
    for info in infos.values():
        assert set(info) == INFO_KEYS
        assert info["certificate"]["mode"] == "none" and not info["certificate"]["certified"]
        np.testing.assert_array_equal(info["u_applied"], 0.0)
    np.testing.assert_array_equal(infos["agent_1"]["position"], [-15.0, 2.0])
    actions = _zeros(env)
    actions["agent_0"] = np.array([14 / 15, 1 / 15], dtype=np.float32)
    _, _, _, _, infos = env.step(actions)
    np.testing.assert_allclose(infos["agent_0"]["u_nominal"], [14.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(infos["agent_0"]["u_applied"], infos["agent_0"]["u_nominal"])
    np.testing.assert_array_equal(infos["agent_2"]["position"], env.sim.positions[2])
    assert isinstance(infos["agent_0"]["contacts"], int)


@pytest.mark.parametrize("info_format", ["nested", "flat"])
def test_the_reset_certificate_is_an_unfiltered_steps(info_format: str) -> None:
    """At reset nothing has been filtered: the certificate is the one a shield="none" step
    gives (not certified, termination "none", failure "unfiltered"), in the parallel env, both
    info formats and the vector env, whatever the shield."""
    unfiltered = FormationEnv(shield="none", info_format=info_format)
    unfiltered.reset(seed=0)
    *_, stepped = unfiltered.step(_zeros(unfiltered))
    _, reset = FormationEnv(shield="collaborative", info_format=info_format).reset(seed=0)
    key = "certificate" if info_format == "nested" else None
    for agent in unfiltered.possible_agents:
        got = reset[agent][key] if key else {k: v for k, v in reset[agent].items()
                                             if k.startswith("certificate_")}
        want = stepped[agent][key] if key else {k: v for k, v in stepped[agent].items()
                                                if k.startswith("certificate_")}
        assert got.keys() == want.keys()
        for field in got:
            np.testing.assert_array_equal(got[field], want[field], err_msg=field)
    vector = gymnasium.make_vec("ccbf_env/CentralFormation-v0", num_envs=2,
                                vectorization_mode="vector_entry_point", shield="collaborative")
    _, infos = vector.reset(seed=0)
    assert infos["certificate_termination"][0].tolist() == [flat_code("termination", "none")] * 3
    assert infos["certificate_failure"][0].tolist() == [flat_code("failure", "unfiltered")] * 3
    vector.close()


def test_observation_layout() -> None:
    scen = make_scenario("paper", sensing_radius=3.5)
    p = scen.initial_positions
    v = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, -2.0]])
    obs = agent_observations(p, v, scen, np.full((3, 2), 0.5), n_neighbors=2, n_obstacles=1)
    assert obs.dtype == np.float32 and obs.shape == (3, observation_size(2, 1))
    leader = obs[0]
    np.testing.assert_allclose(leader[0:2], [1.0, 0.0])
    np.testing.assert_allclose(leader[2:4], scen.goal - p[0])
    # Both followers are sqrt(13) = 3.61 m away: outside the 3.5 m sensing radius.
    np.testing.assert_array_equal(leader[4:14], 0.0)
    np.testing.assert_allclose(leader[-2:], 0.5)
    follower = obs[1]  # agent_2 is 4 m away: unsensed; agent_0 too (3.61 m)
    np.testing.assert_array_equal(follower[4:14], 0.0)
    wide = agent_observations(p, v, make_scenario("paper"), np.zeros((3, 2)), 2, 1)
    # Without a sensing radius agent_1 sees agent_0 (3.61 m) first, then agent_2 (4 m).
    np.testing.assert_allclose(wide[1][4:9], [3.0, -2.0, 1.0, -2.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(wide[1][9:14], [0.0, -4.0, 0.0, -4.0, 1.0], rtol=1e-6)
    nearest = scen.obstacles[np.argmin(np.linalg.norm(scen.obstacles[:, :2] - p[0], axis=1))]
    np.testing.assert_allclose(wide[0][14:18], [*(nearest[:2] - p[0]), nearest[2], 1.0],
                               rtol=1e-6)


def test_observations_stay_in_space_with_sensing_radius() -> None:
    env = FormationEnv(scenario="random", n_agents=6, seed=2, n_obs_neighbors=6,
                       n_obs_obstacles=8)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        for agent, o in obs.items():
            assert env.observation_space(agent).contains(o)
        obs, *_ = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})


def test_truncation_at_max_cycles() -> None:
    env = FormationEnv(max_cycles=5)
    env.reset(seed=0)
    for step in range(5):
        _, rewards, terminations, truncations, _ = env.step(_zeros(env))
        assert all(type(flag) is bool for flag in (*terminations.values(),
                                                   *truncations.values()))
        assert all(truncations.values()) == (step == 4)
        assert not any(terminations.values())
    assert env.agents == []


def test_goal_terminates_with_bonus() -> None:
    scen = make_scenario("paper").replace(goal=np.array([-12.0, 0.0]), goal_radius=0.5)
    env = FormationEnv(scenario=scen, goal_bonus=7.0)
    env.reset(seed=0)
    terminations: dict[str, bool] = {}
    reward = 0.0
    pull = {**_zeros(env), "agent_0": np.array([1.0, 0.0])}
    for _ in range(300):
        _, rewards, terminations, _, _ = env.step(pull)
        reward = rewards["agent_0"]
        if not env.agents:
            break
    assert all(terminations.values())
    assert reward > 6.0
    assert np.linalg.norm(env.sim.positions.mean(axis=0) - scen.goal) <= 0.5


def test_reward_components() -> None:
    scen = make_scenario("paper").replace(obstacles=np.zeros((0, 3)), goal=None)
    zero_weights = dict(progress_weight=0.0, formation_weight=0.0, effort_weight=0.0,
                        correction_weight=0.0, contact_penalty=0.0, goal_bonus=0.0)
    env = FormationEnv(scenario=scen, **zero_weights)
    env.reset()
    assert env.step(_zeros(env))[1]["agent_0"] == 0.0
    env = FormationEnv(scenario=scen, **{**zero_weights, "formation_weight": 2.0})
    env.reset()
    _, rewards, *_ = env.step(_zeros(env))
    expected = -scen.dt * 2.0 * rest_length_error(env.sim.positions, scen)
    assert rewards["agent_0"] == pytest.approx(expected)
    assert len(set(rewards.values())) == 1  # shared
    # No shield: the total box would trim a full command on top of the springs' pull.
    env = FormationEnv(scenario=scen, shield="none", **{**zero_weights, "effort_weight": 1.0})
    env.reset()
    _, rewards, *_ = env.step({a: np.array([1.0, 0.0]) for a in env.agents})
    assert rewards["agent_0"] == pytest.approx(-scen.dt * 1.0)


def test_contacts_reported_and_penalised() -> None:
    env = FormationEnv(shield="none", contact_penalty=10.0)
    env.reset(seed=0)
    lead = {"agent_0": np.array([14 / 15, 1 / 15]), "agent_1": np.zeros(2),
            "agent_2": np.zeros(2)}
    seen = 0
    while env.agents:
        _, rewards, _, _, infos = env.step(lead)
        step_contacts = sum(info["contacts"] for info in infos.values())
        seen += step_contacts
        if step_contacts:
            assert rewards["agent_0"] < -9.0
    assert env.contacts_total > 0 and seen >= env.contacts_total


def test_rest_length_error_zero_at_rest_lengths() -> None:
    scen = make_scenario("tow_help")
    assert rest_length_error(scen.initial_positions, scen) == pytest.approx(0.0, abs=1e-12)
    single = Scenario(name="single", initial_positions=np.zeros((1, 2)))
    assert rest_length_error(single.initial_positions, single) == 0.0


# -- the shield interface -----------------------------------------------------------------------

class _HalvingShield:
    """Stands in for SafetyShield: applies half the nominal command."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.calls = 0

    def reset(self, seed: int | None = None) -> None:
        self.calls = 0

    def filter(self, positions: np.ndarray, velocities: np.ndarray,
               u_nominal: np.ndarray) -> ShieldOutput:
        self.calls += 1
        certs = [Certificate(mode="halving", correction=0.5 * u_nominal[i])
                 for i in range(self.n)]
        return ShieldOutput(0.5 * u_nominal, 0.5 * u_nominal, certs)


def test_env_applies_what_the_shield_returns() -> None:
    env, reference = FormationEnv(), FormationEnv(shield="none")
    env.shield = _HalvingShield(3)
    env.reset(seed=0)
    reference.reset(seed=0)
    action = {a: np.array([0.8, -0.4], dtype=np.float32) for a in env.agents}
    obs, _, _, _, infos = env.step(action)
    reference.step({a: 0.5 * x for a, x in action.items()})
    np.testing.assert_array_equal(env.state(), reference.state())
    assert env.shield.calls == 1
    np.testing.assert_allclose(infos["agent_1"]["u_applied"], [6.0, -3.0], rtol=1e-6)
    assert infos["agent_1"]["certificate"]["mode"] == "halving"
    np.testing.assert_allclose(obs["agent_1"][-2:], [0.4, -0.2], rtol=1e-6)


@pytest.mark.parametrize("mode", ccbf_env.SHIELD_MODES)
def test_every_shield_mode_is_wired(mode: str) -> None:
    env = FormationEnv(shield=mode, max_cycles=3)
    assert env.shield.mode == mode
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.array([1.0, 0.5]) for a in env.agents})
    for info in infos.values():
        assert info["certificate"]["mode"] == mode
        np.testing.assert_allclose(info["u_applied"],
                                   info["u_nominal"] - info["certificate"]["correction"],
                                   atol=1e-9)


# -- rendering ----------------------------------------------------------------------------------

def test_rgb_array_frame() -> None:
    pytest.importorskip("pygame")
    env = FormationEnv(render_mode="rgb_array", sensing_radius=4.0)
    env.reset(seed=0)
    env.step({a: np.array([1.0, 0.0]) for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5  # something was drawn
    env.close()
