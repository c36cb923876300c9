"""``python -m training.compare``: the comparison pipeline in its quick form (the outcome is a
recorded run in docs/training.md, not a test)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.compare import DEPLOYED, HAND_WRITTEN, LEARNED, SAVED, main, task_spec
from training.config import TRAIN_SCENARIO_KWARGS, TrainConfig

# BenchMARL's and TorchRL's deprecation notices, where the BenchMARL rows train.
pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"),
              pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")]


def test_the_task_spec_is_the_training_task() -> None:
    from ccbf_app.evaluate import parse_scenario_option

    name, overrides = parse_scenario_option(task_spec(0))
    config = TrainConfig()
    assert name == config.scenario
    assert {**overrides, "n_agents": overrides.pop("n_agents")} == TRAIN_SCENARIO_KWARGS
    assert "seed" not in parse_scenario_option(task_spec(None))[1]


def test_quick_comparison_trains_evaluates_and_tabulates(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str],
                                                         ) -> None:
    pytest.importorskip("stable_baselines3")
    _quick_comparison(tmp_path, capsys)


@pytest.mark.benchmarl
def test_quick_comparison_with_the_benchmarl_rows(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("benchmarl")
    _quick_comparison(tmp_path, capsys)


def _quick_comparison(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--quick", "--out", str(tmp_path), "--seeds", "1", "--workers", "1",
                 "--no-progress"]) == 0
    # The BenchMARL rows train where BenchMARL is installed (CI's benchmarl block).
    try:
        import benchmarl  # noqa: F401
        backends = {"sb3", "benchmarl"}
    except ImportError:
        backends = {"sb3"}
    configs = {name: TrainConfig(**settings) for name, settings in LEARNED.items()}
    models = {name: tmp_path / name / SAVED[config.backend][0]
              for name, config in configs.items() if config.backend in backends}
    assert all(path.is_file() for path in models.values())
    assert not any((tmp_path / name).exists() for name in set(LEARNED) - set(models))
    lagrangian = json.loads((tmp_path / "ppo_lagrangian" / "train_metrics.json").read_text())
    assert lagrangian["lagrangian"]  # the multiplier's history: PPO-Lagrangian trained it
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())["episodes"]
    policies = len(models) + len(HAND_WRITTEN)
    assert len(rows) == policies * len(DEPLOYED) * 2  # seen and unseen, one seed each
    unseen = [r for r in rows if ":seed=" not in r["scenario"]]
    assert {r["seed"] for r in unseen} == {1}  # field seed 1: not the training field 0
    table = (tmp_path / "comparison.md").read_text().splitlines()
    assert len(table) == 2 + policies * len(DEPLOYED)
    # The cells are the rows' own numbers: the unshielded PPO deployed without a shield.
    cells = [c.strip() for c in table[2 + len(DEPLOYED)].strip("|").split("|")]
    assert cells[:3] == ["`ppo_unshielded`", "`none`", "`none`"]
    seen = next(r for r in rows if r["policy"].endswith("ppo_unshielded/model.zip")
                and r["shield"] == "none" and ":seed=" in r["scenario"])
    assert cells[3] == ("100%" if seen["safe"] else "0%")
    assert cells[6:8] == [f"{seen['contacts']:.1f}", f"{seen['cost']:.1f}"]
    assert "comparison.md" in capsys.readouterr().out
    # A second run reuses the models.
    stamps = {name: path.stat().st_mtime_ns for name, path in models.items()}
    assert main(["--quick", "--out", str(tmp_path), "--seeds", "1", "--workers", "1",
                 "--no-progress"]) == 0
    assert stamps == {name: path.stat().st_mtime_ns for name, path in models.items()}
