"""The episode runner: per-step records, their collection, and what it asks of a policy."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from ccbf_env import ActionError, formation_v0
from ccbf_env.env import make_core
from ccbf_env.metrics import episode_metrics
from ccbf_env.runner import EpisodeRecord, run_episode, run_episodes, run_steps
from policies import ConsensusFormationPolicy, ConstantLeaderPolicy, make_policy
from tests.problems import PUSH


def test_run_episode_records_the_env() -> None:
    env = formation_v0.parallel_env(scenario="paper", shield="collaborative", max_cycles=40)
    record = run_episode(env, ConstantLeaderPolicy(env.scenario), seed=0)
    assert record.steps == 40 and record.truncated and not record.terminated
    assert record.positions.shape == (41, 3, 2) and record.u_applied.shape == (40, 3, 2)
    np.testing.assert_array_equal(record.positions[0], env.scenario.initial_positions)
    np.testing.assert_allclose(record.u_nominal[:, 0], np.tile([14.0, 1.0], (40, 1)), atol=1e-5)
    np.testing.assert_allclose(record.corrections, record.u_nominal - record.u_applied)
    assert record.certified.all() and record.shield_ms.shape == (40,)
    assert (record.shield_ms > 0).all() and (record.shield_ms < record.step_ms).all()
    np.testing.assert_array_equal(record.desired_distances, env.scenario.rest_lengths)
    row = episode_metrics(record)
    assert row["safe"] and row["certified_fraction"] == 1.0 and row["requests"] == 0


def test_run_episode_takes_the_policy_shape_as_reference() -> None:
    env = formation_v0.parallel_env(scenario="paper", max_cycles=5)
    policy = ConsensusFormationPolicy(env.scenario, shape="line")
    record = run_episode(env, policy, seed=0)
    np.testing.assert_array_equal(record.desired_distances, policy.desired_distances)


@pytest.mark.parametrize(("shield", "safe"), [("none", False), ("collaborative", True)])
def test_crossing_needs_the_inter_agent_rows(shield: str, safe: bool) -> None:
    env = formation_v0.parallel_env(scenario="crossing", shield=shield)
    record = run_episode(env, ConstantLeaderPolicy(env.scenario), seed=0)
    row = episode_metrics(record)
    assert row["safe"] is safe and row["finished"]
    assert row["contacts"] == int(record.contacts.sum()) == env.contacts_total
    assert (row["contacts"] > 0) is not safe


def test_run_steps_yields_the_reset_then_each_step_lazily() -> None:
    env = formation_v0.parallel_env(scenario="paper", shield="independent", max_cycles=3)
    steps = run_steps(env, lambda observations: dict.fromkeys(observations, PUSH), seed=0)
    reset = next(steps)
    assert reset.t == 0 and reset.reward == 0.0 and reset.shield_s == 0.0
    np.testing.assert_array_equal(reset.positions, env.scenario.initial_positions)
    first = next(steps)
    assert first.t == 1 and env.sim.positions.tolist() == first.positions.tolist()
    assert first.shield_s == env.step_timings["shield_total"] > 0
    assert len(first.certificates) == 3 and first.step_s > first.shield_s
    rest = list(steps)
    assert [s.t for s in rest] == [2, 3] and rest[-1].truncated and not env.agents


def test_plain_callables_need_no_reset() -> None:
    env = formation_v0.parallel_env(scenario="paper", max_cycles=4)
    record = run_episode(env, lambda observations: dict.fromkeys(observations, PUSH), seed=1)
    assert record.steps == 4 and record.rewards.shape == (4,)
    np.testing.assert_allclose(record.u_nominal[:, :, 0], env.scenario.u_max)


def _assert_records_equal(single: EpisodeRecord, batched: EpisodeRecord) -> None:
    """Every field equal (floats to 1e-9) but the timings; the scenario is the same object's
    value."""
    for field in fields(EpisodeRecord):
        if field.name in ("shield_ms", "step_ms", "scenario"):
            continue
        a, b = getattr(single, field.name), getattr(batched, field.name)
        if isinstance(a, np.ndarray):
            assert a.shape == b.shape and a.dtype == b.dtype, field.name
            if a.dtype.kind == "f":
                np.testing.assert_allclose(b, a, rtol=0, atol=1e-9, err_msg=field.name)
            else:
                np.testing.assert_array_equal(b, a, err_msg=field.name)
        else:
            assert a == b, field.name
    assert batched.scenario.name == single.scenario.name
    assert batched.shield_ms.shape == batched.step_ms.shape == (batched.steps,)


@pytest.mark.parametrize(("kwargs", "policy", "params"), [
    # Episodes that end at different steps (the start jitter), reaching the goal.
    ({"scenario": "crossing", "shield": "centralized"}, "consensus",
     {"shape": "wedge", "assign": "index"}),
    ({"scenario": "crossing", "shield": "collaborative"}, "goal_seeking", {}),
    ({"scenario": "crossing", "shield": "none"}, "constant_leader", {}),
    # Truncated together; a policy with its own draws.
    ({"scenario": "paper", "shield": "independent", "max_cycles": 30}, "random", {}),
    ({"scenario": "tow_help", "shield": "distributed", "max_cycles": 20}, "goal_seeking", {}),
])
def test_run_episodes_equals_one_run_episode_per_seed(kwargs: dict, policy: str,
                                                      params: dict) -> None:
    kwargs = {**kwargs, "init_noise": 0.05}
    seeds = [0, 1, 2]
    single = []
    for seed in seeds:
        env = formation_v0.parallel_env(**kwargs)
        single.append(run_episode(env, make_policy(policy, env.scenario, **params), seed=seed))
    core = make_core(len(seeds), **kwargs)
    batched = run_episodes(core, [make_policy(policy, core.scenario, **params) for _ in seeds],
                           seeds)
    for a, b in zip(single, batched, strict=True):
        _assert_records_equal(a, b)
    if kwargs["scenario"] == "crossing":
        assert all(r.terminated for r in batched)
        if kwargs["shield"] != "none":  # the shielded episodes end at different steps
            assert len({r.steps for r in batched}) > 1


def test_run_episodes_checks_its_arguments_and_the_actions() -> None:
    core = make_core(2, scenario="paper", shield="none", max_cycles=3)
    idle = ConstantLeaderPolicy(core.scenario)
    with pytest.raises(ValueError, match="2 formations"):
        run_episodes(core, [idle], [0, 1])
    with pytest.raises(ActionError, match="formation 1"):
        run_episodes(core, [idle, lambda observations: {"agent_0": [0.0, 0.0]}], [0, 1])
    with pytest.raises(ActionError, match="formation 0"):
        run_episodes(core, [lambda observations: dict.fromkeys(observations, [np.nan, 0.0]),
                            idle], [0, 1])


class _PushOwnObservation:
    """A stateless policy from each agent's own observation, per formation or in batches."""

    def __init__(self) -> None:
        self.batch_calls: list[int] = []

    def __call__(self, observations):
        return {agent: 0.8 - 0.5 * obs[:2] for agent, obs in observations.items()}

    def batch_actions(self, observations):
        self.batch_calls.append(len(observations))
        return 0.8 - 0.5 * observations[..., :2]


def test_run_episodes_calls_one_shared_batch_policy_once_per_step() -> None:
    kwargs = {"scenario": "crossing", "shield": "collaborative", "init_noise": 0.05,
              "max_cycles": 60}
    seeds = [0, 1, 2]
    per_formation = run_episodes(make_core(3, **kwargs), [_PushOwnObservation() for _ in seeds],
                                 seeds)
    shared = _PushOwnObservation()
    batched = run_episodes(make_core(3, **kwargs), [shared] * 3, seeds)
    for a, b in zip(per_formation, batched, strict=True):
        _assert_records_equal(a, b)
    assert shared.batch_calls == [3] * 60
    assert per_formation[0].rewards.tolist() != per_formation[1].rewards.tolist()


def test_run_episodes_checks_batch_actions() -> None:
    class Wrong(_PushOwnObservation):
        def batch_actions(self, observations):
            return np.zeros((len(observations), 2))

    wrong = Wrong()
    with pytest.raises(ActionError, match=r"formations \[0, 1\].*\(2, 3, 2\)"):
        run_episodes(make_core(2, scenario="paper", max_cycles=3), [wrong, wrong], [0, 1])
