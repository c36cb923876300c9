"""The Ray backends: ``ccbf eval --backend ray`` and ``ccbf train --backend rllib``.

They need the ``ray`` extra (``pip install -e ".[ray]"``) and skip without it; CI installs it
after the default test run and runs ``pytest -m ray``. The configuration and missing-dependency
tests at the end run everywhere.
"""

from __future__ import annotations

import json
import select
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_app.cli import main
from ccbf_env import ActionError, ConfigError, DependencyNotInstalled
from ccbf_env.cbf.config import SHIELD_MODES
from ccbf_env.env import FormationEnv
from evaluation.evaluate import TIMING_KEYS, expand, parse_list, run_jobs
from policies import ConstantLeaderPolicy
from tests.ccbf_env.test_batch import KW, STEPS, K, _config
from training.config import TrainConfig

pytestmark = pytest.mark.ray

TINY_PPO = '[ppo]\nn_steps = 64\nbatch_size = 128\nn_epochs = 2\n'


@pytest.fixture(scope="module")
def ray_local() -> Any:
    """One local Ray instance (2 CPUs) for the module's tests; the backends reuse it."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.rllib")
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


def _jobs() -> list[Any]:
    scenarios = parse_list("paper:max_cycles=60,random:N=4:max_cycles=60", "scenarios")
    shields = parse_list("independent,collaborative", "shields")
    return expand([(scenarios, shields, parse_list("goal_seeking", "policies"))], 2)


def _without_timings(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in rows]


def _tiny_train(tmp_path: Path, name: str, *flags: str) -> tuple[Path, dict[str, Any]]:
    config = tmp_path / "tiny.toml"
    config.write_text(TINY_PPO)
    out = tmp_path / name
    argv = ["train", "--backend", "rllib", "--config", str(config), "--timesteps", "1000",
            "--n-envs", "2", "--max-cycles", "100", "--eval-episodes", "1", "--no-progress",
            "--out", str(out), *flags]
    assert main(argv) == 0
    return out, json.loads((out / "train_metrics.json").read_text())


# -- ccbf eval --backend ray ---------------------------------------------------------------------
def test_ray_eval_rows_equal_the_local_backend(ray_local: Any, tmp_path: Path) -> None:
    local = run_jobs(_jobs(), progress=False)
    argv = ["eval", "--backend", "ray", "--scenarios", "paper:max_cycles=60,random:N=4:"
            "max_cycles=60", "--shields", "independent,collaborative", "--seeds", "2",
            "--no-plots", "--no-progress", "--out", str(tmp_path)]
    assert main(argv) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["meta"]["backend"] == "ray" and "--backend ray" in results["meta"]["command"]
    assert len(local) == 8
    assert _without_timings(results["episodes"]) == _without_timings(local)
    assert len({row["min_distance_margin"] for row in local}) > 1  # the rows differ


def test_ray_eval_against_a_cluster_address(tmp_path: Path) -> None:
    """``--ray-address`` connects to a running cluster: one started by another process here."""
    pytest.importorskip("ray")
    host = subprocess.Popen(
        [sys.executable, "-c", "import ray, sys; ray.init(address='local', num_cpus=1, "
         "include_dashboard=False); print(ray.get_runtime_context().gcs_address, flush=True); "
         "sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        ready, _, _ = select.select([host.stdout], [], [], 120)
        address = host.stdout.readline().strip() if ready else ""
        assert address, "the Ray host process did not start within 120 s"
        argv = [str(Path(sys.executable).with_name("ccbf")), "eval", "--backend", "ray",
                "--ray-address", address, "--scenarios", "paper:max_cycles=40", "--shields",
                "collaborative", "--seeds", "2", "--no-plots", "--no-progress",
                "--out", str(tmp_path)]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stderr[-2000:]
    finally:
        host.communicate("", timeout=60)  # closing stdin ends the host and its cluster
    rows = json.loads((tmp_path / "results.json").read_text())["episodes"]
    assert [row["seed"] for row in rows] == [0, 1]
    jobs = expand([(parse_list("paper:max_cycles=40", "s"), parse_list("collaborative", "h"),
                    parse_list("goal_seeking", "p"))], 2)
    assert _without_timings(rows) == _without_timings(run_jobs(jobs, progress=False))


# -- the RLlib env -------------------------------------------------------------------------------
@pytest.fixture
def rllib() -> Any:
    """Skip without RLlib (the env tests need no Ray instance)."""
    return pytest.importorskip("ray.rllib")


def _actions(rng: np.random.Generator, n_agents: int, restarting: np.ndarray) -> list[dict]:
    """One action dict per copy, as RLlib's runner sends them (empty for a restarting copy)."""
    return [{} if restart else {f"agent_{i}": rng.uniform(-1, 1, 2).astype(np.float32)
                                for i in range(n_agents)} for restart in restarting]


@pytest.mark.parametrize("mode", SHIELD_MODES)
def test_rllib_vector_env_copies_equal_single_envs_across_autoresets(rllib: Any,
                                                                    mode: str) -> None:
    """Copy c is a FormationEnv seeded seed + c under RLlib's next-step autoreset: the same
    observations, rewards, episode ends, safety dicts and episode records, bit for bit."""
    from training.rllib_env import EPISODE_KEY, RLlibFormationVectorEnv
    from training.safety import SAFETY_KEY, EpisodeRecorder, step_safety

    kwargs = {**KW, "shield": mode, "shield_config": _config(mode)}
    envs = RLlibFormationVectorEnv({**kwargs, "mask_correction": mode == "independent"}, K)
    singles = [FormationEnv(**kwargs) for _ in range(K)]
    observations, infos = envs.reset(seed=11)
    expected = [env.reset(seed=11 + c)[0] for c, env in enumerate(singles)]
    recorders = [EpisodeRecorder() for _ in range(K)]
    restarting = np.zeros(K, dtype=bool)
    rng = np.random.default_rng(7)
    ended = corrected = 0
    for t in range(STEPS):
        for c in range(K):
            for agent, obs in observations[c].items():
                single = expected[c][agent]
                if mode == "independent":  # masked: the correction entries are zero
                    single = single.copy()
                    single[-2:] = 0.0
                np.testing.assert_array_equal(obs, single, err_msg=f"step {t}, copy {c}")
        actions = _actions(rng, KW["n_agents"], restarting)
        observations, rewards, terminations, truncations, infos = envs.step(actions)
        for c, env in enumerate(singles):
            if restarting[c]:
                expected[c] = env.reset()[0]
                recorders[c] = EpisodeRecorder()
                assert rewards[c] == dict.fromkeys(env.possible_agents, 0.0)
                assert not terminations[c]["__all__"] and not truncations[c]["__all__"]
                assert infos[c] == {agent: {} for agent in env.possible_agents}
                continue
            expected[c], s_rewards, s_terms, s_truncs, s_infos = env.step(actions[c])
            assert rewards[c] == s_rewards
            assert terminations[c] == {**s_terms, "__all__": all(s_terms.values())}
            assert truncations[c] == {**s_truncs, "__all__": all(s_truncs.values())}
            certificates = [s_infos[a]["certificate"] for a in env.possible_agents]
            safety = step_safety(env, certificates)
            assert infos[c]["agent_0"][SAFETY_KEY] == safety
            recorders[c].step(safety, s_rewards["agent_0"])
            if terminations[c]["__all__"] or truncations[c]["__all__"]:
                assert infos[c]["agent_0"][EPISODE_KEY] == recorders[c].record(
                    finished=s_terms["agent_0"])
                ended += 1
            else:
                assert EPISODE_KEY not in infos[c]["agent_0"]
            corrected += any(np.any(cert["correction"] != 0) for cert in certificates)
        restarting = np.array([terminations[c]["__all__"] or truncations[c]["__all__"]
                               for c in range(K)])
    assert ended >= K, "no autoreset happened: the comparison misses them"
    if mode != "none":
        assert corrected > 0, "the shield never acted: the comparison proves little"


def test_rllib_vector_env_records_the_episode_as_the_evaluation_does(rllib: Any) -> None:
    from training.rllib_env import EPISODE_KEY, RLlibFormationVectorEnv
    from training.safety import SAFETY_KEY, policy_episodes

    kwargs = {"scenario": "paper", "shield": "collaborative", "max_cycles": 50}
    envs = RLlibFormationVectorEnv({**kwargs, "mask_correction": True}, 2)
    assert envs.possible_agents == ["agent_0", "agent_1", "agent_2"]
    assert envs.envs[1].get_observation_space("agent_2") == envs.single_observation_spaces[
        "agent_2"]
    policy = ConstantLeaderPolicy(envs.scenario)
    observations, _ = envs.reset(seed=3)
    done = False
    while not done:
        observations, _, terminations, truncations, infos = envs.step(
            [policy(obs) for obs in observations])
        assert all(SAFETY_KEY in info["agent_0"] for info in infos)
        assert all(np.all(obs[-2:] == 0.0) for o in observations for obs in o.values())
        done = terminations[0]["__all__"] or truncations[0]["__all__"]
    for c in range(2):
        expected = policy_episodes(FormationEnv(**kwargs), policy, 1, seed=3 + c,
                                   masked=True)[0]
        assert infos[c]["agent_0"][EPISODE_KEY] == expected
        assert expected["length"] == 50 and expected["all_certified_rate"] == 1.0


@pytest.mark.parametrize(("actions", "message"), [
    ([{}], "list of 2 dicts"),
    ("agent_0", "list of 2 dicts"),
    ([{"agent_0": [0, 0], "agent_1": [0, 0]}, {}], r"env copy 1: .*, got \[\]"),
    ([{"agent_0": [0, 0], "agent_1": [0, 0], "agent_2": [0, 0]}] * 2,
     r"env copy 0: .*, got \['agent_0', 'agent_1', 'agent_2'\]"),
    ([{"agent_0": [0, 0], "agent_1": [0, 0, 0]}] * 2,
     r"env copy 0, agent_1: .*shape \(2,\), got \(3,\)"),
    ([{"agent_0": "up", "agent_1": [0, 0]}] * 2,
     "env copy 0, agent_0: action must be numeric, got 'up'"),
    ([{"agent_0": [0, 0], "agent_1": ["1", 0]}] * 2,  # not parsed as a number
     "env copy 0, agent_1: action must be numeric"),
    ([{"agent_0": [0, 0], "agent_1": [0, 0]}, {"agent_0": [0.5 + 1j, 0], "agent_1": [0, 0]}],
     "env copy 1, agent_0: action must be numeric"),  # no imaginary part dropped
    ([{"agent_0": [0, 0], "agent_1": [0, 0]}, {"agent_0": [0, 0], "agent_1": [np.nan, 0]}],
     "formation 1, agent_1: action contains NaN"),
])
def test_rllib_vector_env_bad_actions_name_the_copy(rllib: Any, actions: Any,
                                                    message: str) -> None:
    from training.rllib_env import RLlibFormationVectorEnv

    envs = RLlibFormationVectorEnv({"scenario": "random", "n_agents": 2, "seed": 1}, 2)
    envs.reset(seed=0)
    before = envs.core.positions.copy()
    with pytest.raises(ActionError, match=message):
        envs.step(actions)
    np.testing.assert_array_equal(envs.core.positions, before)  # nothing moved


@pytest.mark.parametrize(("config", "num_envs", "seed", "message"), [
    ({}, 0, None, "num_envs must be an integer >= 1"),
    ({}, True, None, "num_envs must be an integer >= 1"),
    ({}, 2, [1, 2, 3], "a list of 2 seeds"),
    ({"render_mode": "rgb_array"}, 2, None, "render_mode: the RLlib env copies do not render"),
    ({"info_format": "table"}, 2, None, "info_format must be 'nested' or 'flat'"),
])
def test_rllib_vector_env_bad_settings(rllib: Any, config: dict[str, Any], num_envs: Any,
                                       seed: Any, message: str) -> None:
    from training.rllib_env import RLlibFormationVectorEnv

    with pytest.raises(ConfigError, match=message):
        RLlibFormationVectorEnv({"scenario": "paper", **config}, num_envs).reset(seed=seed)


# -- ccbf train --backend rllib ------------------------------------------------------------------
def test_rllib_training_outputs_and_safety_record(ray_local: Any, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from policies import load_rllib_policy
    from training.config import EVAL_SEED_OFFSET
    from training.safety import policy_episodes, summarize

    out, metrics = _tiny_train(tmp_path, "shared", "--eval-freq", "384",
                               "--checkpoint-freq", "768", "--env-runners", "1")
    for name in ("train_metrics.json", "learning_curve.png", "config.json", "episodes.json"):
        assert (out / name).is_file(), name
    # one iteration = 64 control periods x 2 copies x 3 robots = 384 agent-steps
    assert metrics["timesteps"] == 3 * 384 and metrics["iterations"] == 3
    # env_steps is the shield's own count of the steps sampled, timesteps RLlib's.
    assert metrics["env_steps"] == 3 * 128
    assert metrics["slots"] == 6 and metrics["backend"] == "rllib" and metrics["env_runners"] == 1
    episodes = json.loads((out / "episodes.json").read_text())
    assert len(episodes) == metrics["episodes"] == 2  # 2 copies x one 100-step episode
    assert sum(e["contacts"] for e in episodes) <= metrics["contacts_during_training"]
    assert [(h["timesteps"], h["final"]) for h in metrics["eval"]] == [
        (384, False), (768, False), (1152, False), (1152, True)]
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["checkpoint_768_steps"]
    events = EventAccumulator(str(next((out / "tb").rglob("events.out.tfevents.*")).parent))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"safety/contacts_total", "safety/rollout_all_certified_rate", "eval/mean_return",
            "rollout/ep_rew_mean", "train/shared/policy_loss"} <= tags
    # The saved checkpoint is the evaluated policy: the same records from the same seed.
    config = TrainConfig(**{k: v for k, v in json.loads((out / "config.json").read_text())
                            .items() if k != "version"})
    records = policy_episodes(FormationEnv(**config.env_kwargs),
                              load_rllib_policy(out / "checkpoint"), 1,
                              seed=config.seed + EVAL_SEED_OFFSET)
    assert summarize(records) == {k: v for k, v in metrics["final_eval"].items()
                                  if k not in ("timesteps", "final")}


def test_rllib_training_records_a_lone_episode(ray_local: Any, tmp_path: Path) -> None:
    """One env copy in the driver ends one episode an iteration: RLlib then hands over the
    record itself, not a list of one (a full-length default run stopped on it)."""
    out, metrics = _tiny_train(tmp_path, "lone", "--n-envs", "1", "--env-runners", "0",
                               "--max-cycles", "64", "--eval-freq", "0",
                               "--checkpoint-freq", "0")
    episodes = json.loads((out / "episodes.json").read_text())
    assert metrics["episodes"] == len(episodes) >= 2
    assert all(e["length"] == 64 for e in episodes)


def test_rllib_train_metrics_have_the_sb3_fields(ray_local: Any, tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    _, rllib = _tiny_train(tmp_path, "rllib", "--eval-freq", "0", "--checkpoint-freq", "0",
                           "--env-runners", "0")
    config = tmp_path / "tiny.toml"
    assert main(["train", "--config", str(config), "--timesteps", "384", "--n-envs", "2",
                 "--max-cycles", "100", "--eval-freq", "0", "--eval-episodes", "1",
                 "--checkpoint-freq", "0", "--no-progress", "--out", str(tmp_path / "sb3")]) == 0
    sb3 = json.loads((tmp_path / "sb3" / "train_metrics.json").read_text())
    assert set(sb3) - {"backend"} <= set(rllib)
    assert set(sb3["training_safety"]) == set(rllib["training_safety"])
    assert set(sb3["final_eval"]) == set(rllib["final_eval"])
    assert rllib["env_runners"] == 0


def test_rllib_per_role_policies(ray_local: Any, tmp_path: Path) -> None:
    import torch

    from policies import load_rllib_policy

    out, metrics = _tiny_train(tmp_path, "roles", "--policy-mapping", "per_role",
                               "--eval-freq", "0", "--checkpoint-freq", "0")
    assert metrics["policy_mapping"] == "per_role"
    assert metrics["env_runners"] == 2  # the default on the 2-CPU instance
    # 2 runners x 2 copies x 64 control periods per iteration, counted by the shield's log
    assert metrics["env_steps"] == 2 * 256 and metrics["timesteps"] == 3 * metrics["env_steps"]
    assert metrics["episodes"] == 4  # each of the 4 copies ends one 100-step episode
    policy = load_rllib_policy(out / "checkpoint")
    assert set(policy.modules) == {"leader", "follower"}
    leader, follower = (policy.modules[i].state_dict() for i in ("leader", "follower"))
    assert any(not torch.equal(leader[k], follower[k]) for k in leader)  # two policies


def _ignores_shield() -> bool:
    """Whether this process has a filter ignoring ShieldWarning."""
    import warnings

    from ccbf_env import ShieldWarning

    return any(action == "ignore" and category is ShieldWarning
               for action, _, category, *_ in warnings.filters)


def test_rllib_env_runners_step_the_batched_env(ray_local: Any) -> None:
    """Remote env runners hold the batched copies, and their creation callback sees them."""
    from ray.rllib.callbacks.callbacks import RLlibCallback

    from training.rllib_env import FormationEnvRunner, RLlibFormationVectorEnv
    from training.rllib_train import algorithm_config, build_algorithm

    config = TrainConfig(backend="rllib", n_envs=3, env_runners=1, max_cycles=50,
                         ppo={"n_steps": 32, "batch_size": 32})
    algo = build_algorithm(config)
    try:
        envs = algo.env_runner_group.foreach_env_runner(
            lambda runner: (type(runner.env).__name__, runner.env.num_envs, _ignores_shield()),
            local_env_runner=False)
    finally:
        algo.stop()
    assert envs == [("RLlibFormationVectorEnv", 3, True)]  # uncertified steps not warned

    created = []

    class Created(RLlibCallback):
        def on_environment_created(self, *, env: Any, env_context: Any, **kwargs: Any) -> None:
            created.append((env, dict(env_context)))

    runner = FormationEnvRunner(config=algorithm_config(config).callbacks(Created))
    assert isinstance(runner.env, RLlibFormationVectorEnv) and runner.num_envs == 3
    assert created == [(runner.env, runner.config.env_config)]
    episodes = runner.sample(num_timesteps=60, explore=True)
    # 7 vector steps: each is 3 copies x 3 robots, and RLlib stops at the first past 60
    assert len(episodes) == 3 and sum(len(e) for e in episodes) == 7 * 3
    runner.stop()


def test_rllib_policy_acts_as_the_env_runner(ray_local: Any) -> None:
    """RLlibPolicy gives the actions RLlib's env runner takes with explore=False."""
    from policies import RLlibPolicy
    from training.rllib_train import build_algorithm, module_ids

    config = TrainConfig(backend="rllib", n_envs=1, env_runners=0, max_cycles=50,
                         policy_mapping="per_role", ppo={"n_steps": 32, "batch_size": 32})
    algo = build_algorithm(config)
    try:
        algo.train()  # the modules move away from their initial weights
        runner = algo.env_runner
        episodes = runner.sample(num_timesteps=30, explore=False, force_reset=True)  # agent-steps
        policy = RLlibPolicy({i: runner.module[i] for i in module_ids(config)})
        compared = 0
        for episode in episodes:
            for agent, agent_episode in episode.agent_episodes.items():
                observations = agent_episode.get_observations()[:-1]
                for obs, taken in zip(observations, agent_episode.get_actions(), strict=True):
                    np.testing.assert_allclose(policy({agent: obs})[agent],
                                               np.clip(taken, -1, 1), atol=1e-6)
                    compared += 1
    finally:
        algo.stop()
    assert compared >= 30 and compared % 3 == 0  # every robot of every step


def test_eval_takes_an_rllib_checkpoint(ray_local: Any, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    _tiny_train(tmp_path, "ckpt", "--eval-freq", "0", "--checkpoint-freq", "0",
                "--env-runners", "0")
    monkeypatch.chdir(tmp_path)  # a relative path, as a user types it (RLlib wants URIs)
    argv = ["eval", "--scenarios", "paper:max_cycles=50", "--shields", "collaborative",
            "--policies", "rllib:path=ckpt/checkpoint", "--seeds", "1", "--no-plots",
            "--no-progress", "--out", "eval"]
    assert main(argv) == 0
    row = json.loads((tmp_path / "eval" / "results.json").read_text())["episodes"][0]
    assert row["steps"] == 50 and row["policy"] == "rllib:path=ckpt/checkpoint"


def test_settings_rllib_refuses_are_a_config_error(ray_local: Any, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--backend", "rllib", "--timesteps", "100", "--n-envs", "1",
            "--env-runners", "0", "--no-progress", "--out", str(tmp_path)]
    config = tmp_path / "bad.toml"
    config.write_text("[ppo]\nn_steps = 16\nbatch_size = 512\n")
    assert main([*argv, "--config", str(config)]) == 2
    assert "RLlib refused the training configuration" in capsys.readouterr().err
    config.write_text("[ppo]\nn_steps = 16\nuse_sde = true\n")
    assert main([*argv, "--config", str(config)]) == 2
    assert "['use_sde'] have no RLlib equivalent" in capsys.readouterr().err


def test_env_runners_are_checked_against_the_cluster(ray_local: Any, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from training.rllib_train import DEFAULT_ENV_RUNNERS, resolve_env_runners

    rllib = TrainConfig(backend="rllib")
    assert resolve_env_runners(rllib, 1.0).env_runners == 1
    assert resolve_env_runners(rllib, 64.0).env_runners == DEFAULT_ENV_RUNNERS
    assert resolve_env_runners(TrainConfig(backend="rllib", env_runners=0), 1.0).env_runners == 0
    # Ray would wait forever for a third CPU; the command refuses at once instead.
    assert main(["train", "--backend", "rllib", "--env-runners", "3", "--no-progress",
                 "--out", str(tmp_path)]) == 2
    assert "--env-runners 3 needs 3 CPUs" in capsys.readouterr().err


@pytest.mark.parametrize(("address", "message"), [
    ("127.0.0.1:1", "no Ray cluster answers at '127.0.0.1:1'"),
    ("localhost:port", "the port must be a number"),
    ("nonsense", "cannot start or join Ray at 'nonsense'"),
])
def test_bad_ray_addresses_fail_at_once(address: str, message: str, tmp_path: Path) -> None:
    """In a new process, as a user runs it (this one may hold the module's Ray instance)."""
    pytest.importorskip("ray")
    argv = [str(Path(sys.executable).with_name("ccbf")), "eval", "--backend", "ray",
            "--ray-address", address, "--scenarios", "paper:max_cycles=5", "--shields", "none",
            "--seeds", "1", "--no-plots", "--no-progress", "--out", str(tmp_path)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and message in done.stderr, done.stderr[-2000:]


def test_an_address_with_ray_already_initialised_is_refused(ray_local: Any) -> None:
    from evaluation.ray_backend import ray_session

    with pytest.raises(ConfigError, match="already initialised"), ray_session("auto"):
        pass
    with ray_session(None) as ray:  # no address: the running instance, left running
        assert ray.is_initialized()
    assert ray_local.is_initialized()


# -- everywhere: configuration and missing Ray ---------------------------------------------------
@pytest.mark.parametrize(("kwargs", "message"), [
    ({"env_runners": 2}, "need backend 'rllib'"),
    ({"policy_mapping": "per_role"}, "need backend 'rllib'"),
    ({"backend": "rllib", "env": "ccbf_env/LeaderFormation-v0"}, "multi-agent"),
    ({"backend": "rllib", "env_runners": -1}, "env_runners must be an integer >= 0"),
    ({"backend": "rllib", "policy_mapping": "per_robot"}, "policy_mapping must be one of"),
    ({"backend": "mpi"}, "backend must be one of"),
])
def test_backend_options_are_checked(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**kwargs)


@pytest.mark.parametrize(("argv", "message"), [
    (["--backend", "ray", "--workers", "2"], "--workers is for the local backend"),
    (["--ray-address", "auto"], "--ray-address needs --backend ray"),
])
def test_eval_backend_options_are_checked(argv: list[str], message: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--seeds", "1", "--no-plots", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err


def test_missing_ray_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("ray", "ray.rllib", "ray.rllib.core.rl_module.multi_rl_module"):
        monkeypatch.setitem(sys.modules, name, None)  # import fails as if not installed
    monkeypatch.delitem(sys.modules, "training.rllib_train", raising=False)
    assert main(["eval", "--backend", "ray", "--seeds", "1", "--no-plots",
                 "--out", str(tmp_path)]) == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err
    assert main(["train", "--backend", "rllib", "--out", str(tmp_path)]) == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err
    from policies import load_rllib_policy

    with pytest.raises(DependencyNotInstalled, match="ray"):
        load_rllib_policy(tmp_path)

