"""The training evaluations' batched episodes (:func:`training.safety.policy_episodes` through
:func:`ccbf_env.runner.run_episodes`) equal the same episodes one after the other in one env."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pytest

from ccbf_env import GYMNASIUM_IDS, PETTINGZOO_ID
from ccbf_env.env import FormationEnv

LEADER, CENTRAL = sorted(GYMNASIUM_IDS, reverse=True)  # the Leader and the Central views
# The shield experiment's field (training/hyperparams/shield_experiment.toml), shorter.
KWARGS = {"scenario": "random", "n_agents": 3, "n_obstacles": 6, "seed": 0, "dt": 0.02,
          "physics_substeps": 2, "damping": 1.0, "init_noise": 0.3, "max_cycles": 150}


@pytest.fixture(scope="module")
def models() -> dict[str, Any]:
    """An untrained PPO per env id whose mean action pushes the robots towards the goal (+x),
    so that the shield acts (or, without it, robots touch obstacles)."""
    pytest.importorskip("stable_baselines3")
    import torch

    from training.config import TrainConfig
    from training.train import build_model, make_vec_env

    torch.set_num_threads(1)
    out = {}
    for env_id in (PETTINGZOO_ID, LEADER, CENTRAL):
        config = TrainConfig(env=env_id, scenario="random", scenario_kwargs=_scenario_kwargs(),
                             max_cycles=KWARGS["max_cycles"], init_noise=KWARGS["init_noise"],
                             n_envs=1, ppo={"n_steps": 32, "batch_size": 32,
                                            "policy_kwargs": {"net_arch": [16]}})
        model = build_model(config, make_vec_env(config, 1))
        with torch.no_grad():
            bias = model.policy.action_net.bias
            bias[:] = torch.tensor([0.9, 0.0] * (bias.shape[0] // 2))
        out[env_id] = (config, model)
    return out


def _scenario_kwargs() -> dict[str, Any]:
    return {key: KWARGS[key] for key in ("n_agents", "n_obstacles", "seed", "dt",
                                         "physics_substeps", "damping")}


def _one_at_a_time(policy: Any) -> Any:
    """``policy`` as a plain callable: :func:`policy_episodes` runs it in the env, one episode
    after the other (the evaluation as it was before the batched core)."""
    return lambda observations: policy(observations)


def _assert_same_records(batched: Sequence[Mapping[str, Any]],
                         single: Sequence[Mapping[str, Any]]) -> None:
    assert len(batched) == len(single)
    for k, (b, s) in enumerate(zip(batched, single, strict=True)):
        assert b.keys() == s.keys()
        for key, value in s.items():
            if isinstance(value, float):
                assert b[key] == pytest.approx(value, rel=0, abs=1e-9), (k, key)
            else:
                assert b[key] == value, (k, key)


def _forbid_env_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the batched evaluation stepped the env")

    monkeypatch.setattr("training.safety.run_steps", fail)


@pytest.mark.parametrize(("env_id", "shield", "masked"), [
    (PETTINGZOO_ID, "collaborative", False),
    (PETTINGZOO_ID, "collaborative", True),
    (PETTINGZOO_ID, "none", False),
    (LEADER, "collaborative", False),
    (CENTRAL, "centralized", True),
])
def test_batched_episodes_equal_the_episodes_one_after_the_other(
        models: dict[str, Any], monkeypatch: pytest.MonkeyPatch, env_id: str, shield: str,
        masked: bool) -> None:
    from dataclasses import replace

    from training.safety import policy_episodes
    from training.train import model_policy

    config, model = models[env_id]
    config = replace(config, shield=shield)
    env, policy = model_policy(config, model)
    single = policy_episodes(env, _one_at_a_time(policy), 3, seed=5, masked=masked)
    env, policy = model_policy(config, model)
    with monkeypatch.context() as patch:
        _forbid_env_steps(patch)
        batched = policy_episodes(env, policy, 3, seed=5, masked=masked)
    _assert_same_records(batched, single)
    # Each episode starts elsewhere (init_noise): a shuffled or repeated seed would fail above.
    returns = [record["return"] for record in single]
    assert min(abs(a - b) for a, b in zip(returns, returns[1:] + returns[:1], strict=True)) > 1e-3
    if env_id == PETTINGZOO_ID:  # every robot pushes: the shield acts, or robots touch
        if shield == "none":
            assert sum(record["contacts"] for record in single) > 0
        else:
            assert min(record["intervention_rate"] for record in single) > 0


def test_episodes_from_the_same_start_run_once(models: dict[str, Any],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Without start jitter every episode is the same one: the batch runs it once, and the
    records equal the episodes one after the other."""
    from dataclasses import replace

    import training.safety
    from training.safety import policy_episodes
    from training.train import model_policy

    config, model = models[PETTINGZOO_ID]
    config = replace(config, init_noise=0.0)
    env, policy = model_policy(config, model)
    single = policy_episodes(env, _one_at_a_time(policy), 3, seed=5)
    run = training.safety.run_episodes
    sizes = []

    def counting(core: Any, *args: Any) -> Any:
        sizes.append(core.n_formations)
        return run(core, *args)

    env, policy = model_policy(config, model)
    with monkeypatch.context() as patch:
        _forbid_env_steps(patch)
        patch.setattr("training.safety.run_episodes", counting)
        batched = policy_episodes(env, policy, 3, seed=5)
    _assert_same_records(batched, single)
    assert sizes == [1]
    assert batched[0] == batched[2] and batched[0] is not batched[2]  # copies
    assert min(record["intervention_rate"] for record in single) > 0


def test_unseeded_evaluations_continue_the_env_generator(models: dict[str, Any]) -> None:
    """With ``seed=None`` every evaluation continues the env's generator, batched or not."""
    from training.safety import policy_episodes
    from training.train import model_policy

    config, model = models[PETTINGZOO_ID]
    single_env, policy = model_policy(config, model)
    batched_env = FormationEnv(**config.env_kwargs)
    single_env.reset(seed=11)
    batched_env.reset(seed=11)
    evaluations = []
    for _ in range(2):
        single = policy_episodes(single_env, _one_at_a_time(policy), 2, seed=None)
        batched = policy_episodes(batched_env, policy, 2, seed=None)
        _assert_same_records(batched, single)
        evaluations.append(batched)
    assert evaluations[0] != evaluations[1]
    assert single_env.np_random.random() == batched_env.np_random.random()


def test_safety_eval_callback_logs_the_one_at_a_time_evaluation(
        models: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    from stable_baselines3.common.logger import KVWriter, Logger

    from training.callbacks import SafetyEvalCallback
    from training.safety import policy_episodes, summarize
    from training.train import model_policy

    config, model = models[PETTINGZOO_ID]
    env, policy = model_policy(config, model)
    expected = summarize(policy_episodes(env, _one_at_a_time(policy), 3, seed=4, masked=True))
    env, policy = model_policy(config, model)
    callback = SafetyEvalCallback(env, policy, eval_freq=0, n_episodes=3, seed=4, masked=True)
    callback.init_callback(model)
    logged: dict[str, Any] = {}
    steps: list[int] = []

    class Recording(KVWriter):
        def write(self, key_values: dict[str, Any], key_excluded: Any, step: int = 0) -> None:
            logged.update(key_values)
            steps.append(step)

    model.set_logger(Logger(None, [Recording()]))
    with monkeypatch.context() as patch:
        _forbid_env_steps(patch)
        summary = callback.evaluate()
    assert callback.history == [summary] and summary["final"] is False
    for key, value in expected.items():
        assert summary[key] == pytest.approx(value, rel=0, abs=1e-9), key
    assert set(logged) == {f"eval/{key}" for key in (
        "mean_return", "mean_length", "safe_rate", "finish_rate", "success_rate", "contacts",
        "mean_cost", "min_margin", "all_certified_rate", "intervention_rate",
        "mean_correction")} | {
        "time/total_timesteps"}
    assert steps == [model.num_timesteps]  # written once, at the evaluation's step


def test_batch_predict_is_one_model_call_per_step(models: dict[str, Any]) -> None:
    """``batch_predict``: one ``model.predict`` per step for all episodes; the actions round
    differently in the larger product, so the records agree only closely."""
    from training.safety import policy_episodes
    from training.train import model_policy

    config, model = models[PETTINGZOO_ID]
    env, policy = model_policy(config, model)
    single = policy_episodes(env, _one_at_a_time(policy), 3, seed=5)
    calls = []
    predict = model.predict

    def counted(observation: Any, **kwargs: Any) -> Any:
        calls.append(np.shape(observation))
        return predict(observation, **kwargs)

    model.predict = counted
    try:
        batched = policy_episodes(FormationEnv(**config.env_kwargs), policy, 3, seed=5,
                                  batch_predict=True)
    finally:
        del model.predict
    assert calls == [(9, calls[0][1])] * KWARGS["max_cycles"]
    for b, s in zip(batched, single, strict=True):
        assert b["length"] == s["length"] and b["contacts"] == s["contacts"]
        assert b["return"] == pytest.approx(s["return"], rel=1e-6)


def test_policies_without_batch_actions_run_one_episode_after_the_other() -> None:
    from policies import ConstantLeaderPolicy
    from training.safety import policy_episodes

    env = FormationEnv(**KWARGS)
    policy = ConstantLeaderPolicy(env.scenario)
    records = policy_episodes(env, policy, 2, seed=3)
    assert [r["length"] for r in records] == [KWARGS["max_cycles"]] * 2
    assert records == policy_episodes(FormationEnv(**KWARGS), _one_at_a_time(policy), 2, 3)
