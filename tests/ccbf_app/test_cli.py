"""The ``ccbf`` command line and the import-cost guarantee (no torch)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ccbf_app import cli, rollout
from ccbf_env import make_scenario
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


@pytest.mark.parametrize("argv", [[], ["fly"], ["rollout", "--shield", "magic"],
                                  ["rollout", "--steps", "many"]])
def test_usage_errors_exit_2_with_help(argv: list[str],
                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(argv) == 2
    assert "usage: ccbf" in capsys.readouterr().err


def test_config_error_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["rollout", "--steps", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ccbf: error: --steps")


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
