"""BenchMARL's algorithms through the shield (``training.benchmarl_task``,
``training.benchmarl_train``, ``ccbf train --backend benchmarl``); marker ``benchmarl``, skipped
without the ``benchmarl`` extra."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_app.cli import main
from ccbf_env import formation_v0

pytestmark = [pytest.mark.benchmarl,
              pytest.mark.filterwarnings("ignore::DeprecationWarning"),
              pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")]
TINY = ["--timesteps", "600", "--n-envs", "2", "--max-cycles", "40", "--eval-episodes", "1",
        "--no-progress"]


@pytest.fixture
def benchmarl() -> Any:
    """Skip without BenchMARL; one torch thread."""
    module = pytest.importorskip("benchmarl")
    import torch

    torch.set_num_threads(1)
    return module


def test_the_task_passes_torchrl_checks_and_keeps_the_envs_infos(benchmarl: Any) -> None:
    from torchrl.envs.utils import check_env_specs

    from training.benchmarl_task import GROUP, INFO_KEYS, FormationTask

    kwargs = {"scenario": "paper", "shield": "collaborative", "max_cycles": 30}
    task = FormationTask.FORMATION.get_task(kwargs)
    env = task.get_env_fun(1, True, 3, "cpu")()
    check_env_specs(env)
    assert task.max_steps(env) == 30 and list(task.group_map(env)) == [GROUP]
    assert set(task.info_spec(env)[GROUP, "info"].keys()) == set(INFO_KEYS)
    rollout = env.rollout(30, break_when_any_done=True)
    # The same actions in the env itself give the same infos.
    own = formation_v0.parallel_env(**kwargs, info_format="flat")
    own.reset(seed=3)
    actions = rollout[GROUP, "action"].numpy()
    for t in range(len(actions)):
        _, _, _, _, infos = own.step({f"agent_{i}": actions[t, i] for i in range(3)})
        for key in INFO_KEYS:
            np.testing.assert_allclose(
                rollout["next", GROUP, "info", key][t].numpy(),
                np.array([infos[f"agent_{i}"][key] for i in range(3)]), atol=1e-5)


@pytest.mark.parametrize("algo", ["mappo", "ippo", "masac"])
def test_cli_trains_and_the_policy_deploys_in_ccbf_eval(benchmarl: Any, tmp_path: Path,
                                                        algo: str) -> None:
    out = tmp_path / algo
    assert main(["train", "--backend", "benchmarl", "--algo", algo, "--out", str(out),
                 "--eval-freq", "384", *TINY]) == 0
    metrics = json.loads((out / "train_metrics.json").read_text())
    # 600 agent-steps round up to 4 batches of 32 periods x 2 copies x 3 robots.
    assert metrics["timesteps"] == 4 * 192 and metrics["backend"] == "benchmarl"
    assert metrics["iterations"] == 4
    assert [(h["timesteps"], h["final"]) for h in metrics["eval"]] == [
        (384, False), (768, False), (768, True)]
    assert metrics["training_safety"]["length"] == 4 * 32 * 2  # periods of every copy
    episodes = json.loads((out / "episodes.json").read_text())
    assert len(episodes) == 2 * (4 * 32 // 40) and all(e["length"] == 40 for e in episodes)
    assert metrics["contacts_during_training"] == 0
    # The saved policy acts in ccbf eval as it did in the final evaluation.
    final = metrics["final_eval"]
    assert main(["eval", "--scenarios", "paper:max_cycles=40:init_noise=0.3", "--shields",
                 "collaborative", "--policies", f"torchrl:path={out / 'policy.pt'}",
                 "--seeds", "1", "--out", str(tmp_path / "eval"), "--no-plots",
                 "--no-progress"]) == 0
    assert final["episodes"] == 1 and final["safe_rate"] == 1.0


def test_the_policy_gives_the_modules_deterministic_actions(benchmarl: Any,
                                                            tmp_path: Path) -> None:
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from policies import load_torchrl_policy
    from training.benchmarl_task import GROUP

    out = tmp_path / "mappo"
    assert main(["train", "--backend", "benchmarl", "--algo", "mappo", "--out", str(out),
                 *TINY]) == 0
    policy = load_torchrl_policy(out / "policy.pt")
    env = formation_v0.parallel_env(scenario="paper")
    observations, _ = env.reset(seed=0)
    actions = policy(observations)
    from tensordict import TensorDict

    stacked = torch.as_tensor(np.stack([observations[a] for a in env.agents]))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = policy.module(TensorDict({GROUP: TensorDict({"observation": stacked},
                                                                [3])}, []))[GROUP, "action"]
    np.testing.assert_allclose(np.stack([actions[a] for a in env.agents]),
                               np.clip(expected.numpy(), -1, 1), atol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert policy.batch_actions(np.stack([stacked.numpy()] * 2)).shape == (2, 3, 2)


def test_no_correction_feedback_masks_what_the_task_observes(benchmarl: Any) -> None:
    from ccbf_env.observations import ObservationLayout
    from training.benchmarl_task import LeanInfos

    kwargs = {"scenario": "tow_help", "shield": "collaborative", "info_format": "flat"}
    plain, masked = (LeanInfos(formation_v0.parallel_env(**kwargs), mask) for mask in (False, True))
    plain.reset(seed=0)
    masked.reset(seed=0)
    corrections = ObservationLayout(4, 4).correction
    seen = 0.0
    for _ in range(40):
        actions = {a: np.array([1.0, 0.0], np.float32) for a in plain.agents}
        shown, *_ = plain.step(actions)
        hidden, *_ = masked.step(actions)
        for agent in shown:
            seen = max(seen, float(np.abs(shown[agent][corrections]).max()))
            assert not hidden[agent][corrections].any()
            np.testing.assert_array_equal(np.delete(hidden[agent], corrections),
                                          np.delete(shown[agent], corrections))
    assert seen > 0.0  # the shield corrected, and the plain task showed it


def test_a_missing_policy_file_is_a_config_error(tmp_path: Path) -> None:
    pytest.importorskip("torchrl")
    from ccbf_env import ConfigError
    from policies import load_torchrl_policy

    with pytest.raises(ConfigError, match="no TorchRL policy"):
        load_torchrl_policy(tmp_path / "nothing.pt")


def test_a_policy_whose_classes_are_missing_names_the_package(tmp_path: Path,
                                                              monkeypatch: Any) -> None:
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    import sys
    import types

    from ccbf_env import DependencyNotInstalled
    from policies import load_torchrl_policy

    package = types.ModuleType("gone_package")

    class Net(torch.nn.Module):
        pass

    Net.__module__, Net.__qualname__ = package.__name__, "Net"
    package.Net = Net
    monkeypatch.setitem(sys.modules, "gone_package", package)
    torch.save(Net(), tmp_path / "policy.pt")
    monkeypatch.delitem(sys.modules, "gone_package")
    with pytest.raises(DependencyNotInstalled, match="needs gone_package.*benchmarl"):
        load_torchrl_policy(tmp_path / "policy.pt")
