"""Robustness of env + shield: degenerate geometry, fuzzed episodes, disconnected graphs, soak."""

from __future__ import annotations

import dataclasses
import importlib.util
import re
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ccbf_env import SHIELD_MODES, ConfigError, Scenario, ShieldConfig, formation_v0, make_scenario
from ccbf_env.cbf.constraints import build_local_problems
from ccbf_env.env import FormationEnv
from ccbf_env.scenarios import FIELD_RANGES
from ccbf_env.sim import FormationWorld

SHIELDS = [m for m in SHIELD_MODES if m != "none"]


def finite_step_outputs(obs, rewards, infos) -> bool:
    values = [*obs.values(), *rewards.values()]
    for info in infos.values():
        values += [info[k] for k in ("position", "velocity", "u_nominal", "u_applied")]
        cert = info["certificate"]
        values.append(cert["correction"])
        values += [cert[k] for k in ("gamma", "min_h") if cert[k] is not None]
    return all(np.all(np.isfinite(np.asarray(v, dtype=np.float64))) for v in values)


@pytest.mark.parametrize("shield", SHIELD_MODES)
def test_coincident_robots_on_an_obstacle_at_huge_speed_stay_finite(shield):
    env = formation_v0.parallel_env(scenario="paper", shield=shield)
    env.reset(seed=0)
    scen = env.unwrapped.scenario
    P = scen.initial_positions.copy()
    P[2] = P[1]  # robots 1 and 2 exactly on top of each other
    P[0] = scen.obstacles[0, :2]  # robot 0 on an obstacle's centre
    env.unwrapped.sim = FormationWorld(scen, P, np.array([[1e6, 0.0], [0.0, -1e6], [0.0, 0.0]]))
    for _ in range(20):
        obs, rewards, _, _, infos = env.step({a: np.ones(2, np.float32) for a in env.agents})
        assert finite_step_outputs(obs, rewards, infos)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n_agents=st.integers(2, 6), field_seed=st.integers(0, 50),
       shield=st.sampled_from(SHIELDS), action_seed=st.integers(0, 2**31 - 1),
       sensing=st.sampled_from([None, 4.0]))
# daqp's solution lay 1.05e-7 past the box until solutions were clipped into it (qp._solve).
@example(n_agents=4, field_seed=20, shield="centralized", action_seed=73, sensing=None)
def test_fuzzed_episodes_never_raise_and_certified_steps_hold_every_row(
        n_agents, field_seed, shield, action_seed, sensing):
    env = formation_v0.parallel_env(scenario="random", n_agents=n_agents, seed=field_seed,
                                    shield=shield, sensing_radius=sensing, max_cycles=40)
    _, infos = env.reset(seed=action_seed)
    scen, cfg = env.unwrapped.scenario, ShieldConfig()
    rng = np.random.default_rng(action_seed)
    while env.agents:
        P = np.array([infos[a]["position"] for a in env.possible_agents])
        V = np.array([infos[a]["velocity"] for a in env.possible_agents])
        # Out-of-range values are part of the fuzz: the env clips them to [-1, 1].
        actions = {a: rng.uniform(-3, 3, size=2).astype(np.float32) for a in env.agents}
        obs, rewards, _, _, infos = env.step(actions)
        assert finite_step_outputs(obs, rewards, infos)
        u_nom = np.array([infos[a]["u_nominal"] for a in env.possible_agents])
        assert np.all(np.abs(u_nom) <= scen.u_max + 1e-9)
        for p in build_local_problems(P, V, u_nom, scen, cfg):
            cert = infos[f"agent_{p.agent}"]["certificate"]
            u_s = cert["correction"] / scen.mass[p.agent]
            assert np.all(u_s >= p.lb - 1e-9) and np.all(u_s <= p.ub + 1e-9)
            if cert["certified"]:
                assert np.all(p.G1 @ u_s <= p.h1 + 1e-6 * (1 + np.abs(p.h1)))


BAD_VALUES = [0, -1, 1e308, -1e308, np.nan, np.inf, -np.inf, None, "abc", np.ones(5),
              np.ones((4, 5)), True, 1e-300, 1e19, 10**19]
FIELDS = [f.name for f in dataclasses.fields(Scenario)]


@pytest.mark.parametrize("field", FIELDS)
def test_every_field_fuzzed_with_bad_values_fails_cleanly_or_stays_finite(field):
    """Each value is refused with a ConfigError naming the field, or the collaborative env runs
    20 random steps with finite observations, rewards and infos (or stops with a ConfigError
    naming the robot whose state diverged). Nothing else: no other exception, no NaN."""
    rng = np.random.default_rng(0)
    for value in BAD_VALUES:
        try:
            env = FormationEnv(scenario="paper", shield="collaborative", **{field: value})
        except ConfigError as exc:
            assert field in str(exc), (field, value, str(exc))
            continue
        env.reset(seed=0)
        start = time.perf_counter()
        try:
            for _ in range(20):
                actions = {a: rng.uniform(-1, 1, 2) for a in env.agents}
                obs, rewards, _, _, infos = env.step(actions)
                assert finite_step_outputs(obs, rewards, infos), (field, value)
                if not env.agents:
                    break
        except ConfigError as exc:
            assert "agent_" in str(exc), (field, value, str(exc))
        assert time.perf_counter() - start < 10.0, (field, value)  # no step may stall


def test_documented_ranges_are_the_validated_ones():
    text = (Path(__file__).resolve().parents[2] / "docs" / "robustness.md").read_text()
    for name, (low, high, unit) in FIELD_RANGES.items():
        assert f"| `{name}` | {low:g} | {high:g} | {unit} |" in text, name
        with pytest.raises(ConfigError, match=re.escape(f"{name} must be in [{low:g}, {high:g}]")):
            make_scenario("paper").replace(**{name: _beyond(name, high)})


def _table_rows(text):
    """(where, bad input) -> what it got, from the markdown table of bad inputs in ``text``,
    with what varies between runs or machines blanked: object addresses and the diverged
    state's digits."""
    header = "| where | bad input | what it got |\n|---|---|---|\n"
    table = text[text.index(header) + len(header):text.index("\nTried: ")]
    rows = {}
    for line in table.strip().splitlines():
        where, name, got = line.strip("| ").split(" | ")
        got = re.sub(r"0x[0-9a-f]+", "0x...", got)
        rows[where, name] = re.sub(r"\(position .*", "(position ...", got)
    return rows


def test_the_bad_input_table_in_the_docs_is_what_the_script_gets():
    """docs/robustness.md's table is the output of scripts/studies/bad_input_table.py as the code
    stands: a message that changes (the unknown-shield error listing 4 modes, then 5) must be
    regenerated."""
    root = Path(__file__).resolve().parents[2]
    path = root / "scripts" / "studies" / "bad_input_table.py"
    spec = importlib.util.spec_from_file_location("bad_input_table", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    got = _table_rows(script.table())
    documented = _table_rows((root / "docs" / "robustness.md").read_text())
    assert list(documented) == list(got)
    machine = {("SafetyShield / ShieldConfig", "solver not installed (piqp)")}  # installed?
    assert {key: documented[key] for key in got if key not in machine} == \
        {key: got[key] for key in got if key not in machine}


def _beyond(name, high):
    """A value of ``name``'s shape just above its range."""
    value = getattr(make_scenario("paper"), name)
    above = high * 10 if high > 0 else 1.0
    if isinstance(value, np.ndarray):
        return np.full_like(value, above)
    return int(above) if isinstance(value, int) else above


def test_a_diverging_simulation_stops_with_an_error_naming_the_robot():
    # Within every range, but springs far too stiff for the robots' mass at dt = 0.01 s:
    # semi-implicit Euler blows up within a few steps.
    env = FormationEnv(scenario="paper", shield="collaborative", spring_constant=1e5, mass=1e-3)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError, match=r"agent_\d's state diverged in step \d+"):
        for _ in range(50):
            obs, rewards, _, _, infos = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
            assert finite_step_outputs(obs, rewards, infos)  # never passed on before the error
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_disconnected_formation_is_two_independent_groups():
    """Documented behaviour: a disconnected graph is allowed; components negotiate apart."""
    scen = make_scenario("random", n_agents=4, seed=2)
    graph = np.zeros((4, 4), dtype=bool)
    graph[0, 1] = graph[1, 0] = graph[2, 3] = graph[3, 2] = True
    env = formation_v0.parallel_env(scenario=scen.replace(graph=graph), shield="collaborative",
                                    max_cycles=200)
    env.reset(seed=0)
    while env.agents:
        _, _, _, _, infos = env.step({a: np.full(2, 0.5, np.float32) for a in env.agents})
        assert finite_step_outputs({}, {}, infos)
    assert env.unwrapped.contacts_total == 0


@pytest.mark.slow
def test_soak_ten_thousand_steps_no_leak_no_contacts():
    """10,000+ collaborative steps over random resets of feasible scenarios."""
    envs = [formation_v0.parallel_env(scenario="paper", shield="collaborative", max_cycles=400,
                                      init_noise=0.3),
            formation_v0.parallel_env(scenario="random", n_agents=5, seed=1,
                                      shield="collaborative", max_cycles=400, init_noise=0.3)]
    rng = np.random.default_rng(0)
    steps, contacts, snapshots = 0, 0, []
    tracemalloc.start()
    try:
        while steps < 10_400:
            env = envs[int(rng.integers(len(envs)))]
            env.reset(seed=int(rng.integers(2**31)))
            scen = env.unwrapped.scenario
            lead = np.zeros((scen.n_agents, 2), np.float32)
            lead[0] = scen.leader_command / scen.u_max
            while env.agents:
                env.step({a: lead[i] for i, a in enumerate(env.possible_agents)})
                steps += 1
            contacts += env.unwrapped.contacts_total
            snapshots.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
    assert contacts == 0
    # Memory after the first few episodes stays flat (no per-step accumulation).
    warm = snapshots[3]
    assert max(snapshots[3:]) - warm < 2_000_000, snapshots
