"""What other libraries need: flat infos (``info_format``), the Gymnasium views' contact counter,
and TorchRL's PettingZoo wrapper (marker ``torchrl``; skipped without the ``torchrl`` extra)."""

from __future__ import annotations

import dataclasses
import math
import pickle
import warnings
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test, seed_test

import ccbf_env
from ccbf_env import formation_v0
from ccbf_env.certificates import Certificate, CertificateArrays
from ccbf_env.env import (
    FLAT_CODES,
    FLAT_DROPPED,
    FLAT_OPTIONAL,
    UNKNOWN_CODE,
    FormationEnv,
)
from ccbf_env.errors import ConfigError

GYM_IDS = sorted(ccbf_env.GYMNASIUM_IDS)
NESTED_KEYS = {"position", "velocity", "u_nominal", "u_applied", "contacts", "cost",
               "certificate"}
FLAT_KEYS = (NESTED_KEYS - {"certificate"}) | {
    f"certificate_{f.name}" for f in dataclasses.fields(Certificate)
    if f.name not in FLAT_DROPPED} | {f"certificate_has_{name}" for name in FLAT_OPTIONAL}
# The gate under the collaborative shield: LPs from step 133, rounds from 181, fallbacks from 190.
# The authors' choices negotiate and fall back at the gate (the default's braking rows do not).
BUSY = {"scenario": "gate", "shield": "collaborative", "shield_config": "authors",
        "max_cycles": 200}


def _decoded(flat: dict[str, Any]) -> dict[str, Any]:
    """The nested certificate back from a flat info (codes to strings, unset numbers to None)."""
    certificate = {}
    for key, value in flat.items():
        name = key.removeprefix("certificate_")
        if name == key or name.startswith("has_"):
            continue
        if name in FLAT_CODES:
            value = FLAT_CODES[name][value]
        elif name in FLAT_OPTIONAL and not flat[f"certificate_has_{name}"]:
            assert value == 0.0
            value = None
        certificate[name] = value
    return certificate


def _is_numeric_leaf(value: Any) -> bool:
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "biuf" and bool(np.isfinite(value).all())
    return isinstance(value, (bool, int, float)) and math.isfinite(value)


def _leader_pull(env: FormationEnv) -> dict[str, np.ndarray]:
    """The scenario's leader command, zero for the followers."""
    scen = env.scenario
    pull = (scen.leader_command / scen.u_max).astype(np.float32)
    return {agent: pull if agent == "agent_0" else np.zeros(2, dtype=np.float32)
            for agent in env.agents}


# -- info_format --------------------------------------------------------------------------------

def test_nested_is_the_default_and_unchanged() -> None:
    env = FormationEnv()
    assert env.info_format == "nested"
    _, infos = env.reset(seed=0)
    assert set(infos["agent_0"]) == NESTED_KEYS
    assert isinstance(infos["agent_0"]["certificate"], dict)


def test_flat_infos_carry_the_nested_ones_in_numbers() -> None:
    nested_env = FormationEnv(**BUSY)
    flat_env = FormationEnv(**BUSY, info_format="flat")
    seen = set()
    _, nested = nested_env.reset(seed=3)
    _, flat = flat_env.reset(seed=3)
    while True:
        for agent in nested_env.possible_agents:
            assert set(flat[agent]) == FLAT_KEYS
            assert all(_is_numeric_leaf(v) for v in flat[agent].values()), flat[agent]
            for key in NESTED_KEYS - {"certificate"}:
                np.testing.assert_array_equal(flat[agent][key], nested[agent][key])
            certificate = {k: v for k, v in nested[agent]["certificate"].items()
                           if k not in FLAT_DROPPED}
            decoded = _decoded(flat[agent])
            correction = decoded.pop("correction")
            np.testing.assert_array_equal(correction, certificate.pop("correction"))
            assert decoded == certificate
            seen |= {name for name, value in certificate.items()
                     if value not in (None, 0, False, "converged", "collaborative", "")}
        if not nested_env.agents:
            break
        nested = nested_env.step(_leader_pull(nested_env))[-1]
        flat = flat_env.step(_leader_pull(flat_env))[-1]
    # The rollout exercised the codes, the NaNs and the counters, not just their defaults.
    assert {"rounds", "gamma", "fallback", "failure", "termination", "compromises"} <= seen, seen


def test_string_and_optional_fields_are_all_handled() -> None:
    """A new str or None-able Certificate field must get codes, a has_ flag or be dropped."""
    types = {f.name: str(f.type) for f in dataclasses.fields(Certificate)}
    textual = {name for name, kind in types.items() if "str" in kind}
    optional = {name for name, kind in types.items() if "None" in kind} - textual
    assert textual == set(FLAT_CODES) | set(FLAT_DROPPED)
    assert optional == set(FLAT_OPTIONAL)
    assert tuple(FLAT_CODES["mode"]) == ccbf_env.SHIELD_MODES


@pytest.mark.parametrize("mode", ccbf_env.SHIELD_MODES)
def test_mode_code_is_its_index(mode: str) -> None:
    env = FormationEnv(shield=mode, info_format="flat", max_cycles=3)
    env.reset(seed=0)
    infos = env.step(_leader_pull(env))[-1]
    assert {info["certificate_mode"] for info in infos.values()} == {
        ccbf_env.SHIELD_MODES.index(mode)}


def test_unlisted_strings_get_the_unknown_code() -> None:
    certificate = Certificate(mode="halving", termination="odd", fallback="my_own")
    flat = CertificateArrays.from_certificates([certificate]).flat_rows(0)[0]
    assert flat["certificate_mode"] == flat["certificate_termination"] == UNKNOWN_CODE
    assert flat["certificate_fallback"] == UNKNOWN_CODE
    assert "certificate_message" not in flat
    assert flat["certificate_gamma"] == 0.0 and flat["certificate_has_gamma"] is False


@pytest.mark.parametrize("make", [
    formation_v0.parallel_env, formation_v0.env, formation_v0.raw_env,
    *(lambda env_id=env_id, **kw: gymnasium.make(env_id, **kw) for env_id in GYM_IDS)])
@pytest.mark.parametrize("bad", ["Flat", "json", None, 1])
def test_bad_info_format_is_a_config_error(make: Any, bad: Any) -> None:
    with pytest.raises(ConfigError, match=r"info_format must be one of \['nested', 'flat'\]"):
        make(info_format=bad)


def test_pettingzoo_checks_pass_with_flat_infos() -> None:
    parallel_api_test(formation_v0.parallel_env(info_format="flat", shield="collaborative"),
                      num_cycles=100)
    api_test(formation_v0.env(info_format="flat"), num_cycles=100)
    # Compares infos for equality: a NaN for a missing gamma would fail it.
    seed_test(lambda: formation_v0.env(info_format="flat", shield="collaborative",
                                       init_noise=0.3), num_cycles=50)


def test_flat_survives_pickling() -> None:
    env = pickle.loads(pickle.dumps(FormationEnv(info_format="flat")))
    assert env.info_format == "flat"
    assert "certificate_certified" in env.reset(seed=0)[1]["agent_0"]


@pytest.mark.parametrize("env_id", GYM_IDS)
def test_gym_view_stacks_flat_infos(env_id: str) -> None:
    env = gymnasium.make(env_id, info_format="flat", shield="collaborative")
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert set(info) == FLAT_KEYS
    n = env.unwrapped.scenario.n_agents
    for key, value in info.items():
        assert isinstance(value, np.ndarray) and value.shape[0] == n, key
        assert value.dtype.kind in "biuf", key
    assert info["certificate_correction"].shape == (n, 2)
    assert info["certificate_certified"].dtype == np.bool_
    check_env(gymnasium.make(env_id, info_format="flat").unwrapped, skip_render_check=True)


# -- contacts_total on the Gymnasium views ------------------------------------------------------

def test_gym_view_counts_contacts_like_the_parallel_env() -> None:
    gym = gymnasium.make("ccbf_env/LeaderFormation-v0", shield="none")
    par = FormationEnv(shield="none")
    pull = np.array([14 / 15, 1 / 15], dtype=np.float32)  # the unshielded paper run hits
    for episode in range(2):
        gym.reset(seed=episode)
        par.reset(seed=episode)
        assert gym.get_wrapper_attr("contacts_total") == 0
        done = False
        while not done:
            _, _, terminated, truncated, _ = gym.step(pull)
            par.step({agent: pull if agent == "agent_0" else np.zeros(2, np.float32)
                      for agent in par.agents})
            assert gym.unwrapped.contacts_total == par.contacts_total
            done = terminated or truncated
        assert gym.get_wrapper_attr("contacts_total") == par.contacts_total > 0


# -- TorchRL ------------------------------------------------------------------------------------

@pytest.fixture
def torchrl_wrap() -> Any:
    """TorchRL's ``PettingZooWrapper`` of a parallel env: (wrapped, the env inside)."""
    pytest.importorskip("torchrl")
    from torchrl.envs import PettingZooWrapper

    def wrap(**kwargs: Any) -> tuple[Any, FormationEnv]:
        env = formation_v0.parallel_env(**kwargs)
        with warnings.catch_warnings():
            # TorchRL warns on every PettingZoo but the one it tests with (1.24.3).
            warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
            return PettingZooWrapper(env), env

    return wrap


@pytest.mark.torchrl
def test_torchrl_specs_pass_with_flat_infos(torchrl_wrap: Any) -> None:
    from torchrl.envs.utils import check_env_specs

    wrapped, _ = torchrl_wrap(info_format="flat", shield="collaborative", max_cycles=20)
    check_env_specs(wrapped)
    with pytest.raises(RuntimeError, match="Could not infer dtype of dict"):
        torchrl_wrap(shield="collaborative")  # the nested certificate: why "flat" exists


@pytest.mark.torchrl
def test_torchrl_rollout_matches_the_env(torchrl_wrap: Any) -> None:
    import torch

    wrapped, env = torchrl_wrap(info_format="flat", shield="collaborative", max_cycles=25)
    rollout = wrapped.rollout(100, break_when_any_done=True)
    assert rollout.batch_size == torch.Size([25])  # truncated at max_cycles
    assert bool(rollout["next", "truncated"][-1].all())
    (group,) = wrapped.group_map
    info = rollout["next", group, "info"]
    assert info["certificate_correction"].shape == (25, 3, 2)
    assert info["certificate_mode"].unique().tolist() == [
        ccbf_env.SHIELD_MODES.index("collaborative")]
    # TorchRL's last record is the environment's own final state.
    np.testing.assert_allclose(info["position"][-1].numpy(), env.sim.positions, atol=1e-5)
