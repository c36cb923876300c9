"""Shield modes as a table (ccbf_env/modes.py): a sixth mode is one class and one registry line,
and every env, ``ccbf eval`` and the certificates then take it."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import ccbf_env  # noqa: F401  (registers the Gymnasium ids)
from ccbf_app import cli
from ccbf_env import ConfigError, SafetyShield, ShieldConfig, make_scenario
from ccbf_env.cbf.final import own_rows_command
from ccbf_env.certificates import FLAT_CODES, MODE_NAMES, flat_code
from ccbf_env.formation_v0 import parallel_env
from ccbf_env.modes import MODES, Mode, ModeOutcome, get_mode, register_mode


class OwnRowsToy(Mode):
    """A toy mode: each robot's own rows, decided formation by formation, counting its calls."""

    name = "own_rows_toy"
    calls = 0

    def decide(self, step, config, state):
        type(self).calls += 1
        return ModeOutcome([own_rows_command(p, config) for p in step.problems()],
                           rounds=7)


@pytest.fixture
def toy():
    register_mode(OwnRowsToy())  # the one line a new mode needs
    OwnRowsToy.calls = 0
    yield OwnRowsToy.name
    MODES.pop(OwnRowsToy.name)
    MODE_NAMES.remove(OwnRowsToy.name)


def test_the_bundled_modes_are_the_table():
    assert tuple(MODES) == ccbf_env.SHIELD_MODES
    assert all(get_mode(name).name == name for name in MODES)


def test_a_registered_mode_runs_in_the_shield_and_its_certificates(toy):
    scen = make_scenario("paper")
    P = scen.initial_positions + np.array([4.0, 0.0])  # the leader close to a post
    V = np.tile([8.0, 0.0], (3, 1))
    out = SafetyShield(scen, toy).filter(P, V, np.zeros((3, 2)))
    ref = SafetyShield(scen, "independent").filter(P, V, np.zeros((3, 2)))
    assert OwnRowsToy.calls == 1
    np.testing.assert_allclose(out.u_applied, ref.u_applied, rtol=0, atol=1e-12)
    assert {c.mode for c in out.certificates} == {toy}
    assert {c.rounds for c in out.certificates} == {7}
    assert flat_code("mode", toy) == FLAT_CODES["mode"].index(toy) == len(ccbf_env.SHIELD_MODES)


def test_a_registered_mode_runs_in_every_env(toy):
    env = parallel_env(scenario="paper", shield=toy, max_cycles=40, info_format="flat")
    env.reset(seed=0)
    for _ in range(40):
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert OwnRowsToy.calls > 0
    assert {int(i["certificate_mode"]) for i in infos.values()} == {flat_code("mode", toy)}
    vec = gymnasium.make_vec("ccbf_env/LeaderFormation-v0", num_envs=2, shield=toy,
                             vectorization_mode="vector_entry_point")
    vec.reset(seed=0)
    _, _, _, _, info = vec.step(vec.action_space.sample())
    assert (info["certificate_mode"] == flat_code("mode", toy)).all()
    single = gymnasium.make("ccbf_env/LeaderFormation-v0", shield=toy)
    single.reset(seed=0)
    _, _, _, _, info = single.step(single.action_space.sample())
    assert {c["mode"] for c in info["certificates"]} == {toy}


@pytest.mark.parametrize("workers", [1, 2])
def test_ccbf_eval_takes_a_registered_mode(toy, tmp_path: Path, workers: int):
    out = tmp_path / "eval"
    assert cli.main(["eval", "--scenarios", "tow_help", "--shields", f"none,{toy}",
                     "--policies", "constant_leader", "--seeds", "1", "--out", str(out),
                     "--workers", str(workers), "--no-progress", "--no-plots"]) == 0
    results = json.loads((out / "results.json").read_text())
    rows = results["episodes"]
    assert [r["shield"] for r in rows] == ["none", toy]
    assert rows[1]["certified_fraction"] > 0
    assert OwnRowsToy.calls > 0 or workers > 1  # the workers' calls stay in the workers
    assert [r["shield"] for r in results["shields"]] == ["none", toy]
    assert f"`{toy}`" in (out / "results.md").read_text()


def test_a_mode_refuses_what_it_cannot_enforce(toy):
    with pytest.raises(ConfigError, match="formation_stop_row.*own_rows_toy"):
        SafetyShield(make_scenario("paper"), toy, ShieldConfig(formation_stop_row=True))
    SafetyShield(make_scenario("paper"), "centralized", ShieldConfig(formation_stop_row=True))


def test_register_mode_and_get_mode_name_the_problem(toy):
    with pytest.raises(ConfigError, match="already registered"):
        register_mode(OwnRowsToy())
    with pytest.raises(ConfigError, match="Mode instance with a name"):
        register_mode(Mode())
    with pytest.raises(ConfigError, match=r"unknown shield 'nope'.*own_rows_toy"):
        get_mode("nope")
    with pytest.raises(ConfigError, match="unknown shield"):
        parallel_env(scenario="paper", shield="nope")


def test_the_docs_example_registers_a_mode():
    import re

    docs = (Path(__file__).resolve().parents[2] / "docs" / "shield.md").read_text()
    section = docs.split("### Adding a mode", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    try:
        exec(compile(code, "docs/shield.md", "exec"), namespace)
        assert namespace["shield"].mode == "own_rows_only" and "own_rows_only" in MODES
        out = namespace["shield"].filter(make_scenario("paper").initial_positions,
                                         np.zeros((3, 2)), np.zeros((3, 2)))
        assert out.certified and out.certificates[0].mode == "own_rows_only"
    finally:
        MODES.pop("own_rows_only", None)
        if "own_rows_only" in MODE_NAMES:
            MODE_NAMES.remove("own_rows_only")
