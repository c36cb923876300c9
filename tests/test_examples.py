"""The scripts in examples/ run and show what they claim (CI also runs each as a script)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

from ccbf_env.errors import DependencyNotInstalled

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_custom_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    _load("custom_scenario").main()
    lines = capsys.readouterr().out.splitlines()
    assert "finished True" in lines[0] and "safe False" in lines[0]  # no shield: contacts
    assert "finished True, contacts 0" in lines[1] and "safe True" in lines[1]
    assert "5 robots in a line" in lines[2]


def test_own_simulator_loop() -> None:
    example = _load("own_simulator")
    world = example.setting()
    unfiltered = example.simulate(world, None)
    assert unfiltered["closest_obstacle"] < 0.5  # drives through the post
    for mode in ("collaborative", "centralized", "distributed"):
        shielded = example.simulate(world, example.SafetyShield(world, mode=mode))
        assert shielded["closest_obstacle"] >= 1.0 - 1e-3
        assert shielded["closest_robot"] >= world.barrier.agent_safety_distance - 1e-3
        assert shielded["final_error"] < 0.5  # and still gets there
        # The joint modes certify every step; the paper's negotiation hits its round cap on a
        # few steps between the posts, and says so.
        assert (shielded["uncertified_steps"] == 0) == (mode != "collaborative")


def test_train_then_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("stable_baselines3")
    _load("train_then_evaluate").main(tmp_path)
    out = capsys.readouterr().out
    assert out.startswith("trained 4608 agent-steps")
    assert "goal_seeking under collaborative: safe 100%, finished 100%" in out
    assert (tmp_path / "train" / "learning_curve.png").is_file()
    assert (tmp_path / "eval" / "results.json").is_file()


def test_train_then_evaluate_without_the_train_extra_names_its_install_command(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import fails as if missing
    for module in ("training.train", "training.sb3_vec_env", "training.callbacks"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    with pytest.raises(DependencyNotInstalled, match=r"stable_baselines3 is missing\): "
                                                     r"pip install .*\.\[train\]"):
        _load("train_then_evaluate")
