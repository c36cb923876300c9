"""The ``ccbf`` command line and the import-cost guarantee (no torch)."""

from __future__ import annotations

import argparse
import importlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ccbf_app import cli, rollout
from ccbf_env import ConfigError, make_scenario
from ccbf_env.formation_v0 import parallel_env
from policies import ConstantLeaderPolicy


def test_rollout_prints_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["rollout", "--steps", "30"]) == 0
    out = capsys.readouterr().out
    assert "30 steps" in out and "contacts: 0 robot-obstacle" in out
    assert "min distance to obstacles" in out


def test_rollout_writes_summary_and_gif(tmp_path: Path) -> None:
    pytest.importorskip("imageio")
    pytest.importorskip("pygame")
    out = tmp_path / "run"
    assert cli.main(["rollout", "--steps", "12", "--out", str(out), "--gif"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 12 and summary["config"]["shield"] == "collaborative"
    assert summary["version"] and summary["config"]["seed"] == 0
    assert summary["gif"] == "rollout.gif"  # relative to the folder of summary.json
    import imageio.v3 as iio

    frames = iio.imread(out / "rollout.gif", index=None)
    assert frames.shape[0] == 1 + 12 // 4  # the first frame, then one per 4 control periods


def test_full_paper_rollout_without_shield_hits_obstacles() -> None:
    summary = rollout.rollout(shield="none", steps=None)
    assert summary["goal_reached"] and summary["steps"] < make_scenario("paper").max_cycles
    assert summary["contacts_robot_obstacle"] > 0 and summary["min_obstacle_margin_m"] < 0


def test_default_rollout_reaches_the_goal_safely(capsys: pytest.CaptureFixture[str]) -> None:
    """The README's ``ccbf rollout``: the collaborative shield by default, the goal reached."""
    assert cli.main(["rollout"]) == 0
    out = capsys.readouterr().out
    assert "shield collaborative" in out and "goal reached: True" in out
    assert "contacts: 0 robot-obstacle, 0 robot-robot" in out and "(kept)" in out


def test_rollout_takes_a_scenario_spec_and_says_when_there_is_no_goal(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["rollout", "--scenario", "gate:N=4:shape=line", "--steps", "5"]) == 0
    out = capsys.readouterr().out
    assert "scenario gate:N=4:shape=line" in out and "the scenario has no goal" in out
    summary = rollout.rollout(scenario="tow_help:n_agents=5", steps=3, shield="none")
    assert summary["goal_reached"] is False
    assert rollout.rollout(scenario="gate", steps=3, shield="none")["goal_reached"] is None


def test_rollout_scenario_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["rollout", "--scenario", "moon:N=3"]) == 2
    assert "unknown scenario 'moon'" in capsys.readouterr().err
    assert cli.main(["rollout", "--scenario", "paper:colour=red", "--steps", "2"]) == 2
    assert "unknown keyword(s) ['colour']" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "flag"), [
    (["fly"], "COMMAND"),
    (["rollout", "--shield", "magic"], "--shield"),
    (["rollout", "--steps", "many"], "--steps"),
    (["rollout", "--steps", "0"], "--steps"),
    (["rollout", "--seed", "-1"], "--seed"),  # was gymnasium's traceback
    (["rollout", "--shield-config", "nope"], "--shield-config"),
    (["demo", "--shield", "magic"], "--shield"),
    (["demo", "--steps", "-1"], "--steps"),
    (["train", "--shield", "magic"], "--shield"),
    (["train", "--seed", "-1"], "--seed"),
    (["train", "--n-envs", "0"], "--n-envs"),
    (["train", "--timesteps", "lots"], "--timesteps"),
    (["eval", "--seeds", "0"], "--seeds"),
    (["eval", "--workers", "x"], "--workers"),
    (["eval", "--suite", "nope"], "--suite"),
    (["bench", "--batch", "0"], "--batch"),
    (["bench", "--batch", "x"], "--batch"),
    (["bench", "--shield", "magic"], "--shield"),
])
def test_usage_errors_are_one_line_naming_the_flag(argv: list[str], flag: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 and one line on stderr, no help dump, for every subcommand."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    command = "ccbf" if argv == ["fly"] else f"ccbf {argv[0]}"
    assert err.count("\n") == 1 and err.startswith(f"{command}: error: argument {flag}: ")
    assert err.rstrip().endswith(f"(see {command} --help)") and "usage:" not in err


@pytest.mark.parametrize(("argv", "minimum"), [
    (["rollout", "--steps", "many"], 1),
    (["train", "--seed", "-1"], 0),
    (["bench", "--batch", "x"], 1),
    (["bench", "--batch", "0"], 1),
])
def test_integer_flags_say_what_they_take(argv: list[str], minimum: int,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """One refusal (``cli.integer``) for a non-integer and an integer below the minimum."""
    assert cli.main(argv) == 2
    assert (f"argument {argv[1]}: must be an integer >= {minimum}, got {argv[2]!r}"
            in capsys.readouterr().err)


@pytest.mark.parametrize(("argv", "start"), [
    (["rollout", "--scenario", "moon"], "--scenario: unknown scenario 'moon'"),
    (["train", "--scenario", "moon"], "--scenario: unknown scenario 'moon'"),
    (["eval", "--scenarios", "paper,nosuch"], "--scenarios: unknown scenario 'nosuch'"),
    (["eval", "--shields", "collab"], "--shields: unknown shield 'collab'"),
    (["eval", "--policies", "magic"], "--policies: unknown policy 'magic'"),
    (["eval", "--scenarios", "paper:mass=-1"], "--scenarios paper:mass=-1: mass must be in"),
    (["eval", "--shields", "none,collaborative:safety_margin=inf"],
     "--shields collaborative:safety_margin=inf: safety_margin must be"),
    (["eval", "--shields", "collaborative:tau=-1"], "--shields collaborative:tau=-1: tau must"),
    (["eval", "--policies", "consensus:shape=star"],
     "--policies consensus:shape=star: unknown formation shape 'star'"),
    (["eval", "--scenarios", "paper,gate"],  # the default policy needs a goal
     "--policies goal_seeking: GoalSeekingLeaderPolicy needs a scenario with a goal"),
    (["rollout", "--shield", "collaborative_input_aware", "--shield-config", "paper_literal"],
     "--shield collaborative_input_aware is the collaborative shield with the input_aware"),
])
def test_configuration_errors_are_one_line_naming_the_option(
        argv: list[str], start: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"ccbf {argv[0]}: error: {start}")


def test_no_command_prints_the_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert "usage: ccbf" in capsys.readouterr().err


def test_the_rollout_call_refuses_steps_below_one() -> None:
    with pytest.raises(ConfigError, match="--steps must be >= 1"):
        rollout.rollout(steps=0)  # the library call; the command line refuses it when parsing


def test_rollout_takes_the_demo_run_names_and_a_preset(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """``--shield collaborative_input_aware`` (as ``ccbf demo``) is the collaborative shield
    started from the input_aware preset, as ``--shield-config input_aware`` makes it."""
    shields: list[tuple[str, str | None]] = []

    def env_spy(**kwargs: object) -> object:
        shields.append((kwargs["shield"], kwargs["shield_config"]))
        return parallel_env(**kwargs)

    monkeypatch.setattr(rollout, "parallel_env", env_spy)
    assert cli.main(["rollout", "--shield", "collaborative_input_aware", "--steps", "5"]) == 0
    assert cli.main(["rollout", "--shield", "collaborative", "--shield-config", "input_aware",
                     "--steps", "5"]) == 0
    assert cli.main(["rollout", "--shield", "centralized", "--shield-config", "input_aware",
                     "--steps", "5"]) == 0
    assert cli.main(["rollout", "--steps", "5"]) == 0
    assert shields == [("collaborative", "input_aware"), ("collaborative", "input_aware"),
                       ("centralized", "input_aware"), ("collaborative", None)]
    out = capsys.readouterr().out
    assert "shield collaborative_input_aware: 5 steps" in out
    assert "shield centralized (input_aware preset): 5 steps" in out


def test_the_readme_synopses_use_the_help_s_metavars() -> None:
    """``ccbf demo [--shield MODE ...]`` in the README is what ``ccbf demo --help`` says."""
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    synopses = re.findall(r"`ccbf (\w+) (\[[^`]*\])`", readme)
    assert {name for name, _ in synopses} >= {"demo", "rollout"}
    for name, synopsis in synopses:
        parser = argparse.ArgumentParser()
        importlib.import_module(cli.COMMANDS[name][0]).add_arguments(parser)
        metavars = {option: action.metavar for action in parser._actions
                    for option in action.option_strings}
        for option, metavar in re.findall(r"(--[\w-]+) ([A-Z]+)\b", synopsis):
            assert metavars[option] == metavar, (name, option)


def test_shared_options_have_one_metavar() -> None:
    """An option of several subcommands reads the same in each one's help (``--shield MODE``,
    ``--steps N``, ``--seed S``, ``--out DIR``)."""
    metavars: dict[str, set[object]] = {}
    for name in cli.COMMANDS:
        parser = argparse.ArgumentParser()
        importlib.import_module(cli.COMMANDS[name][0]).add_arguments(parser)
        for action in parser._actions:
            for option in action.option_strings:
                metavars.setdefault(option, set()).add(action.metavar)
    assert {option: found for option, found in metavars.items() if len(found) > 1} == {}
    assert metavars["--shield"] == {"MODE"} and metavars["--steps"] == {"N"}
    assert metavars["--seed"] == {"S"} and metavars["--out"] == {"DIR"}


def test_help_and_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--help"]) == 0
    help_text = capsys.readouterr().out
    assert "rollout" in help_text and "demo" in help_text and "bench" in help_text
    assert "train" in help_text and "eval" in help_text
    assert "stable-baselines3" in help_text and "RLlib" in help_text  # both train backends
    assert cli.main(["bench", "--help"]) == 0
    bench_help = capsys.readouterr().out
    assert "Measure env steps per second" in bench_help and "``" not in bench_help
    assert cli.main(["--version"]) == 0
    assert "ccbf-env" in capsys.readouterr().out


def test_constant_leader_policy() -> None:
    scen = make_scenario("paper")
    actions = ConstantLeaderPolicy(scen)({"agent_0": None, "agent_1": None, "agent_2": None})
    np.testing.assert_allclose(actions["agent_0"] * scen.u_max, scen.leader_command, rtol=1e-6)
    np.testing.assert_array_equal(actions["agent_1"], 0.0)
    assert all(a.dtype == np.float32 for a in actions.values())
    strong = scen.replace(leader_command=np.array([40.0, -1.0]))
    np.testing.assert_allclose(ConstantLeaderPolicy(strong)({"agent_0": None})["agent_0"],
                               [1.0, -1 / 15], rtol=1e-6)


def test_import_does_not_load_torch() -> None:
    code = ("import sys, ccbf_env, ccbf_app.cli, ccbf_env.gym_envs, ccbf_env.formation_v0, "
            "policies, evaluation, training; import gymnasium; "
            "gymnasium.make('ccbf_env/LeaderFormation-v0');"
            " bad = [m for m in ('torch', 'stable_baselines3', 'pygame') if m in sys.modules];"
            " print(bad); sys.exit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


def test_console_module_runs() -> None:
    result = subprocess.run([sys.executable, "-m", "ccbf_app.cli", "rollout", "--steps", "5"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "5 steps" in result.stdout


def test_training_plan_says_how_many_agent_steps_and_why() -> None:
    from ccbf_app.train import training_plan
    from training.config import TrainConfig

    steps, why = training_plan(TrainConfig(timesteps=4000))
    assert steps == 6144  # 2 rollouts of 32 periods x 32 copies x 3 robots
    assert why == ("training 6,144 agent-steps: --timesteps 4,000 rounded up to 2 whole PPO "
                   "rollouts of 3,072 agent-steps (32 control periods x 32 env copies x 3 "
                   "robots)")
    assert training_plan(TrainConfig(timesteps=3072))[1].startswith(
        "training 3,072 agent-steps: 1 whole PPO rollout")
    view = TrainConfig(timesteps=1000, env="ccbf_env/LeaderFormation-v0", n_envs=1)
    assert training_plan(view)[0] == 1024  # 32 rollouts of 32 periods x 1 copy x 1 slot
    five = TrainConfig(timesteps=100, scenario="random", scenario_kwargs={"n_agents": 5})
    assert training_plan(five)[0] == 32 * 32 * 5
    rllib = TrainConfig(timesteps=100, backend="rllib")
    assert training_plan(rllib, env_runners=2)[0] == 32 * 32 * 2 * 3
