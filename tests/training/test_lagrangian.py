"""PPO-Lagrangian (``training.lagrangian``): the cost-penalised reward on a known contact, the
dual ascent of the multiplier in a real run, and its configuration errors."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_app.cli import main
from ccbf_env import ConfigError
from tests.ccbf_env.test_cost import LAUNCH
from training.config import LagrangianConfig, TrainConfig


@pytest.mark.parametrize("settings, word", [
    ({"lagrangian": {"cost_limit": 0.1}}, "need algo 'ppo_lagrangian'"),
    ({"algo": "ppo_lagrangian", "lagrangian": {"cost_limt": 0.1}}, r"\['cost_limt'\]"),
    ({"algo": "ppo_lagrangian", "lagrangian": {"multiplier_lr": -1.0}}, "multiplier_lr"),
    ({"algo": "ppo_lagrangian", "lagrangian": {"cost_limit": float("nan")}}, "cost_limit"),
    ({"algo": "ppo_lagrangian", "lagrangian": {"multiplier_init": 5.0,
                                               "multiplier_max": 1.0}}, "exceeds"),
    ({"algo": "ppo_lagrangian", "lagrangian": [1.0]}, "must be a table"),
    ({"algo": "ppo_lagrangian", "backend": "rllib"}, "needs backend 'sb3'"),
])
def test_bad_lagrangian_settings_name_the_setting(settings: dict[str, Any], word: str) -> None:
    with pytest.raises(ConfigError, match=word):
        TrainConfig(**settings)


def test_the_cli_refuses_lagrangian_on_rllib_in_one_line(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--algo", "ppo_lagrangian", "--backend", "rllib"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs backend 'sb3'" in err


def test_the_penalty_subtracts_the_multiplier_times_each_robots_cost() -> None:
    """On a known contact (robot 0 launched into a post, robot 1 idle) the wrapped VecEnv's
    reward is the adapter's less multiplier x that robot's cost, and the rate it hands the
    callback is the cost per slot-step."""
    pytest.importorskip("stable_baselines3")
    from training.lagrangian import CostPenalty
    from training.sb3_vec_env import FormationVecEnv

    plain = FormationVecEnv(1, scenario=LAUNCH, shield="none")
    penalised = CostPenalty(FormationVecEnv(1, scenario=LAUNCH, shield="none"), 2.5)
    plain.seed(0)
    penalised.seed(0)
    plain.reset()
    penalised.reset()
    zero = np.zeros((2, 2), np.float32)
    costs = []
    for _ in range(LAUNCH.max_cycles):
        _, rewards, _, infos = plain.step(zero)
        _, penalised_rewards, _, _ = penalised.step(zero)
        cost = np.array([info["cost"] for info in infos])
        np.testing.assert_allclose(penalised_rewards, rewards - 2.5 * cost, atol=1e-6, rtol=0)
        assert infos[0]["safety"]["cost"] == cost.sum()
        costs.append(cost)
    costs = np.array(costs)
    assert costs[:, 0].sum() >= 3 and not costs[:, 1].any()  # the launched robot only
    assert penalised.take_cost_rate() == pytest.approx(costs.sum() / costs.size)
    assert penalised.take_cost_rate() == 0.0  # the count restarts


def test_a_run_takes_one_dual_ascent_step_per_rollout(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    from training.train import train

    limits = LagrangianConfig(cost_limit=0.001, multiplier_init=0.5, multiplier_lr=40.0,
                              multiplier_max=3.0)
    config = TrainConfig(algo="ppo_lagrangian", shield="none", timesteps=9000, n_envs=8,
                         eval_freq=0, eval_episodes=1, checkpoint_freq=0, progress_bar=False,
                         max_cycles=100, ppo={"n_steps": 128}, lagrangian=asdict(limits))
    metrics = train(config, tmp_path)
    history = metrics["lagrangian"]
    rollout = 128 * 8 * 3
    assert [h["timesteps"] for h in history] == [rollout, 2 * rollout, 3 * rollout]
    multiplier = limits.multiplier_init
    for h in history:
        multiplier = min(max(multiplier + limits.multiplier_lr * (h["cost_rate"]
                                                                  - limits.cost_limit), 0.0),
                         limits.multiplier_max)
        assert h["multiplier"] == pytest.approx(multiplier, abs=1e-12)
    # The rates count every robot's cost of every step, as the training record does.
    total = sum(h["cost_rate"] * rollout for h in history)
    assert total == pytest.approx(metrics["training_safety"]["cost"]) and total > 0
    assert json.loads((tmp_path / "config.json").read_text())["lagrangian"] == asdict(limits)
