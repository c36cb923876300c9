"""Training: the SB3 adapter (slots, truncations, seeding, masking), ``train`` and ``ccbf train``.

Tests that need stable-baselines3 (and so torch) skip without it: CI's default install has
neither. The configuration tests run everywhere.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_app.cli import main
from ccbf_env import ConfigError, make_scenario
from ccbf_env.env import FormationEnv
from ccbf_env.metrics import safety_margin
from tests.problems import PUSH
from training.background import background_available
from training.config import (
    TRAIN_SCENARIO,
    TRAIN_SCENARIO_KWARGS,
    TrainConfig,
    load_config_file,
    resolve_train_config,
)
from training.safety import correction_mask


@pytest.fixture
def sb3() -> Any:
    """Skip without stable-baselines3; set one torch thread."""
    module = pytest.importorskip("stable_baselines3")
    import torch

    torch.set_num_threads(1)
    return module


def _vec_env(n_copies: int = 2, mask_correction: bool = False, **kwargs: Any) -> Any:
    from training.sb3_vec_env import FormationVecEnv

    return FormationVecEnv(n_copies, mask_correction=mask_correction, **kwargs)


# -- configuration (no SB3 needed) ---------------------------------------------------------------
def test_config_file_then_flags(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('scenario = "random"\ntimesteps = 5000\n[scenario_kwargs]\nn_agents = 4\n'
                    '[reward]\ncontact_penalty = 20.0\n[ppo]\nn_steps = 64\n')
    config = resolve_train_config(path, timesteps=7000, shield=None)
    assert config.scenario == "random" and config.timesteps == 7000
    assert config.shield == "collaborative"  # the default survives a None flag
    assert config.ppo_kwargs["n_steps"] == 64 and config.ppo_kwargs["n_epochs"] == 5
    assert config.env_kwargs["contact_penalty"] == 20.0 and config.env_kwargs["n_agents"] == 4
    saved = tmp_path / "config.json"
    saved.write_text(json.dumps({"version": "0", **config.to_dict()}))
    assert resolve_train_config(saved) == TrainConfig(**{**load_config_file(saved)})


def test_the_default_task_goes_with_its_scenario() -> None:
    # The default is the learnable task: 3 robots, 6 obstacles, 0.02 s periods, 10 s episodes,
    # jittered starts; another scenario starts from its own keywords and episode length.
    default = TrainConfig()
    assert (default.scenario, default.scenario_kwargs) == (TRAIN_SCENARIO, TRAIN_SCENARIO_KWARGS)
    assert default.scenario_kwargs is not TRAIN_SCENARIO_KWARGS  # a run's copy
    scenario = FormationEnv(**default.env_kwargs).scenario
    assert (scenario.n_agents, len(scenario.obstacles), scenario.dt, scenario.max_cycles) == (
        3, 6, 0.02, 500)
    assert default.init_noise == 0.3
    paper = TrainConfig(scenario="paper")
    assert paper.scenario_kwargs == {} and "max_cycles" not in paper.env_kwargs
    assert FormationEnv(**paper.env_kwargs).scenario.max_cycles == make_scenario(
        "paper").max_cycles
    assert TrainConfig(max_cycles=120).env_kwargs["max_cycles"] == 120  # the flag wins
    with pytest.raises(ConfigError, match="scenario_kwargs must be a table"):
        TrainConfig(scenario_kwargs=[("n_agents", 3)])  # type: ignore[arg-type]


def test_the_benchmarl_backend_defaults_to_mappo() -> None:
    assert resolve_train_config(backend="benchmarl").algo == "mappo"
    assert resolve_train_config(backend="benchmarl", algo="ippo").algo == "ippo"
    assert resolve_train_config().algo == "ppo"


def test_no_correction_feedback_zeroes_the_penalty() -> None:
    config = TrainConfig(reward={"correction_weight": 3.0}, correction_feedback=False)
    assert config.env_kwargs["correction_weight"] == 0.0
    assert TrainConfig().env_kwargs.get("correction_weight") is None  # the env's default, 1.0


@pytest.mark.parametrize("settings, word", [
    ({"shield": "magic"}, "shield"), ({"timesteps": 0}, "timesteps"),
    ({"reward": {"speed": 1.0}}, "speed"), ({"n_envs": 1.5}, "n_envs"),
    ({"eval_in_background": "yes"}, "eval_in_background must be true, false or null"),
    ({"eval_in_background": 1}, "eval_in_background must be true, false or null"),
    ({"eval_in_background": True, "backend": "rllib"}, "eval_in_background needs backend"),
    ({"backend": "benchmarl"}, "backend 'benchmarl' trains mappo, ippo, masac"),
    ({"algo": "mappo"}, "got algo 'mappo' with backend 'sb3'"),
    ({"algo": "mappo", "backend": "benchmarl", "env": "ccbf_env/LeaderFormation-v0"},
     "backend 'benchmarl' trains on ccbf_env/formation-v0"),
    ({"algo": "ippo", "backend": "benchmarl", "env_runners": 2}, "need backend 'rllib'"),
    ({"algo": "masac", "backend": "benchmarl", "eval_in_background": True},
     "eval_in_background needs backend 'sb3'"),
])
def test_bad_config_names_the_setting(settings: dict[str, Any], word: str) -> None:
    with pytest.raises(ConfigError, match=word):
        TrainConfig(**settings)


def test_unknown_config_key_is_a_one_line_cli_error(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{"timestep": 10}')
    assert main(["train", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown key(s) ['timestep']" in err


def test_correction_mask_and_margin() -> None:
    mask = correction_mask(12, 6)
    assert np.flatnonzero(mask).tolist() == [4, 5, 10, 11]
    with pytest.raises(ValueError, match="multiple"):
        correction_mask(13, 6)
    scen = make_scenario("paper")
    p = scen.initial_positions
    to_obstacles = [np.linalg.norm(q - o[:2]) - o[2] for q in p for o in scen.obstacles]
    between = [np.linalg.norm(p[i] - p[j]) - 1.0 for i in range(3) for j in range(i)]
    expected = min(*to_obstacles, *between)  # robots 0 and 1, sqrt(13) - 1 m apart
    assert safety_margin(scen.initial_positions, scen) == pytest.approx(expected)


# -- the adapter ---------------------------------------------------------------------------------
def test_adapter_maps_agents_to_slots(sb3: Any) -> None:
    venv = _vec_env(n_copies=2, scenario="paper", shield="none", init_noise=0.2)
    assert venv.num_envs == 6 and venv.n_agents == 3
    assert venv.slot(1, "agent_2") == 5 and venv.slot_pair(4) == (1, "agent_1")
    venv.seed(7)
    observations = venv.reset()
    for copy, seed in ((0, 7), (1, 8)):  # copy c is reset with seed + c
        direct, _ = FormationEnv(scenario="paper", shield="none", init_noise=0.2).reset(seed=seed)
        for agent, obs in direct.items():
            np.testing.assert_array_equal(observations[venv.slot(copy, agent)], obs)
    actions = np.linspace(-0.9, 0.9, 12, dtype=np.float32).reshape(6, 2)
    _, rewards, dones, infos = venv.step(actions)
    u_max = venv.scenario.u_max
    np.testing.assert_allclose(venv.last_step.shield.u_applied.reshape(6, 2), actions * u_max,
                               rtol=1e-6)  # shield "none": the nominal commands
    assert set(infos[1]) == {"TimeLimit.truncated", "cost"}  # the robot's own, nothing copied
    assert rewards[0] == rewards[1] == rewards[2] and not dones.any()
    assert ["safety" in info for info in infos] == [True, False, False, True, False, False]
    assert venv.last_safety["min_margin"].shape == (2,)
    assert venv.last_positions.shape == (2, 3, 2)


def test_adapter_attribute_access_goes_to_the_shared_core(sb3: Any) -> None:
    venv = _vec_env(n_copies=2, scenario="paper", shield="none")
    venv.reset()
    assert venv.get_attr("n_obs_neighbors", [0, 4]) == [4, 4]
    assert venv.get_attr("render_mode") == [None] * 6  # the VecEnv's own, read by SB3
    totals = venv.env_method("contacts_total", 1, indices=[0, 3])
    assert totals == [0, 0]
    observations = venv.env_method("observations", indices=[2])
    assert observations[0].shape == (2, 3, 42)
    venv.set_attr("init_noise", 0.1)
    assert venv.core.init_noise == 0.1
    with pytest.raises(ValueError, match="every slot"):
        venv.set_attr("init_noise", 0.2, indices=[0])
    assert venv.env_is_wrapped(FormationEnv) == [False] * 6
    with pytest.raises(ConfigError, match="n_copies"):
        _vec_env(n_copies=0)


def _reference_rollout(n_copies: int, seed: int, actions: np.ndarray, mask: bool,
                       **kwargs: Any) -> list[tuple[Any, ...]]:
    """The adapter as it was before the batched core: K FormationEnvs stepped one by one,
    reset in the step that ends their episode, with :func:`training.safety.step_safety`."""
    from training.safety import mask_correction, step_safety

    def masked(o: np.ndarray) -> np.ndarray:
        return mask_correction(o) if mask else o

    envs = [FormationEnv(**kwargs) for _ in range(n_copies)]
    agents = envs[0].possible_agents
    n = len(agents)
    obs = np.zeros((n_copies * n, 42), np.float32)
    for c, env in enumerate(envs):
        first, _ = env.reset(seed=seed + c)
        obs[c * n:(c + 1) * n] = [masked(first[a]) for a in agents]
    out = [(obs.copy(),)]
    for step_actions in actions:
        rewards = np.zeros(n_copies * n, np.float32)
        dones = np.zeros(n_copies * n, bool)
        infos: list[dict[str, Any]] = [{} for _ in range(n_copies * n)]
        for c, env in enumerate(envs):
            o, r, term, trunc, info = env.step(
                {a: step_actions[c * n + i] for i, a in enumerate(agents)})
            done = not env.agents
            for i, a in enumerate(agents):
                rewards[c * n + i], dones[c * n + i] = r[a], done
                infos[c * n + i]["TimeLimit.truncated"] = bool(trunc[a] and not term[a])
                infos[c * n + i]["cost"] = info[a]["cost"]
                if done:
                    infos[c * n + i]["terminal_observation"] = masked(o[a])
            infos[c * n]["safety"] = step_safety(env, [info[a]["certificate"] for a in agents])
            if done:
                infos[c * n]["is_success"] = bool(term[agents[0]])
                o, _ = env.reset()
            obs[c * n:(c + 1) * n] = [masked(o[a]) for a in agents]
        out.append((obs.copy(), rewards, dones, infos))
    return out


@pytest.mark.parametrize("shield, mask", [("none", False), ("collaborative", False),
                                          ("collaborative", True)])
def test_adapter_equals_k_formation_envs(sb3: Any, shield: str, mask: bool) -> None:
    """The batched adapter gives what K FormationEnvs gave (the old adapter) to 1e-9: seeded
    starts, observations, rewards, dones, truncation flags, terminal observations and the
    safety info, across automatic resets (time limits, and goals reached at different steps
    in the none run; the collaborative shield intervenes on many steps)."""
    kwargs = {"scenario": "paper", "shield": shield, "max_cycles": 100, "init_noise": 0.3}
    if shield == "none":
        kwargs.update(goal=(-13.2, 0.0), goal_radius=0.5)  # 0.8 m ahead: episodes end early
    k, steps = 3, 210
    rng = np.random.default_rng(0)
    actions = np.clip(PUSH + rng.uniform(-0.3, 0.3, size=(steps, k * 3, 2)), -1, 1)
    actions = actions.astype(np.float32)
    reference = _reference_rollout(k, 5, actions, mask, **kwargs)
    venv = _vec_env(n_copies=k, mask_correction=mask, **kwargs)
    venv.seed(5)
    np.testing.assert_allclose(venv.reset(), reference[0][0], atol=1e-9, rtol=0)
    ends = terminations = interventions = 0
    for t, (obs_ref, rew_ref, done_ref, infos_ref) in enumerate(reference[1:]):
        obs, rew, done, infos = venv.step(actions[t])
        np.testing.assert_allclose(obs, obs_ref, atol=1e-9, rtol=0)
        np.testing.assert_allclose(rew, rew_ref, atol=1e-9, rtol=0)
        np.testing.assert_array_equal(done, done_ref)
        for info, ref in zip(infos, infos_ref, strict=True):
            assert info["TimeLimit.truncated"] == ref["TimeLimit.truncated"]
            assert info["cost"] == ref["cost"]
            assert ("terminal_observation" in info) == ("terminal_observation" in ref)
            if "terminal_observation" in ref:
                np.testing.assert_allclose(info["terminal_observation"],
                                           ref["terminal_observation"], atol=1e-9, rtol=0)
            assert ("safety" in info) == ("safety" in ref)
            if "safety" in ref:
                assert info["safety"].keys() == ref["safety"].keys()
                for key, value in ref["safety"].items():
                    assert info["safety"][key] == pytest.approx(value, abs=1e-9), key
                interventions += ref["safety"]["intervened"]
            if "is_success" in ref:
                assert info["is_success"] == ref["is_success"]
                terminations += ref["is_success"]
        ends += int(done_ref.sum()) // 3
    assert ends >= 6 and (terminations >= 5) == (shield == "none")
    assert (interventions > 50) == (shield == "collaborative")


def test_adapter_marks_truncations_and_resets(sb3: Any) -> None:
    venv = _vec_env(n_copies=2, scenario="paper", shield="none", max_cycles=3)
    venv.reset()
    for _ in range(2):
        _, _, dones, infos = venv.step(np.zeros((6, 2), dtype=np.float32))
        assert not dones.any() and not any(info["TimeLimit.truncated"] for info in infos)
    observations, _, dones, infos = venv.step(np.tile(PUSH, (6, 1)))
    assert dones.all()
    assert all(info["TimeLimit.truncated"] for info in infos)
    assert all("terminal_observation" in info for info in infos)
    assert [("episode" in info) for info in infos] == [True, False, False, True, False, False]
    assert infos[0]["episode"]["l"] == 3 and infos[0]["is_success"] is False
    assert not np.array_equal(infos[0]["terminal_observation"], observations[0])  # reset
    np.testing.assert_array_equal(observations[0], venv.reset()[0])  # back at the start


def test_adapter_termination_is_not_a_truncation(sb3: Any) -> None:
    scen = make_scenario("paper")
    venv = _vec_env(n_copies=1, scenario="paper", shield="none",
                    goal=scen.initial_positions.mean(axis=0), goal_radius=5.0)
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((3, 2), dtype=np.float32))
    assert dones.all() and not any(info["TimeLimit.truncated"] for info in infos)
    assert infos[0]["is_success"] is True


def test_adapter_masks_the_correction(sb3: Any) -> None:
    seen = {}
    for mask in (False, True):
        venv = _vec_env(n_copies=1, mask_correction=mask, scenario="paper",
                        shield="collaborative", max_cycles=100)
        venv.reset()
        largest = 0.0
        for _ in range(90):  # the shield starts correcting after about 70 steps of pushing
            observations, _, _, infos = venv.step(np.tile(PUSH, (3, 1)))
            largest = max(largest, float(np.abs(observations[:, -2:]).max()))
        seen[mask] = largest
        assert infos[0]["safety"]["intervened"]
    assert seen[False] > 0.05 and seen[True] == 0.0


def test_seed_reproduces_the_first_rollout(sb3: Any) -> None:
    def first_rollout(seed: int) -> tuple[np.ndarray, np.ndarray]:
        venv = _vec_env(n_copies=2, scenario="paper", shield="none", init_noise=0.3)
        model = sb3.PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=seed,
                        device="cpu")
        model.learn(32 * venv.num_envs)
        buffer = model.rollout_buffer
        return buffer.observations.copy(), buffer.actions.copy()

    obs_a, act_a = first_rollout(3)
    obs_b, act_b = first_rollout(3)
    obs_c, _ = first_rollout(4)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(act_a, act_b)
    assert not np.array_equal(obs_a, obs_c)


def test_sb3_refuses_make_vec_and_takes_its_own_make_vec_env(sb3: Any) -> None:
    """What the README and docs/ecosystem.md tell SB3 users: gymnasium.make_vec's env is refused
    (with a message about OpenAI Gym), SB3's make_vec_env over the same id works."""
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    kwargs = {"shield": "collaborative", "max_cycles": 50}
    with pytest.raises(ValueError, match="not a Gymnasium environment.*OpenAI Gym"):
        PPO("MlpPolicy", gymnasium.make_vec("ccbf_env/LeaderFormation-v0", num_envs=2, **kwargs))
    venv = make_vec_env("ccbf_env/LeaderFormation-v0", n_envs=2, env_kwargs=kwargs)
    assert PPO("MlpPolicy", venv, n_steps=16, batch_size=32).n_envs == 2


# -- training runs -------------------------------------------------------------------------------
def test_train_saves_reloads_and_evaluates(sb3: Any, tmp_path: Path) -> None:
    from training.train import evaluate_model, load_model, train

    config = TrainConfig(scenario="paper", shield="collaborative", max_cycles=120,
                         timesteps=3000, n_envs=2, eval_freq=1536, eval_episodes=1,
                         checkpoint_freq=1500, progress_bar=False,
                         ppo={"n_steps": 128, "batch_size": 256, "n_epochs": 2})
    metrics = train(config, tmp_path)
    for name in ("model.zip", "train_metrics.json", "learning_curve.png", "config.json",
                 "episodes.json"):
        assert (tmp_path / name).is_file(), name
    assert list((tmp_path / "checkpoints").glob("model_*_steps.zip"))
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    saved = json.loads((tmp_path / "train_metrics.json").read_text())
    for key in ("timesteps", "episodes", "contacts_during_training", "mean_return_last",
                "wall_s", "agent_steps_per_s"):
        assert key in saved, key
    assert saved["timesteps"] == 3072 and saved["env_steps"] == 1024  # 2 rollouts of 6 x 128
    assert saved["episodes"] == 2 * (1024 // 2 // 120) and saved["contacts_during_training"] == 0
    assert [(h["timesteps"], h["final"]) for h in metrics["eval"]] == [
        (1536, False), (3072, False), (3072, True)]
    assert metrics["final_eval"]["all_certified_rate"] > 0.9
    again = evaluate_model(config, load_model(tmp_path / "model.zip"), 1,
                           seed=config.seed + 10_000)
    assert again["mean_return"] == pytest.approx(metrics["final_eval"]["mean_return"], rel=1e-6)


def _eval_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(next(folder.rglob("events.out.tfevents.*")).parent))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)]
            for tag in events.Tags()["scalars"] if tag.startswith("eval/")}


@pytest.mark.skipif(not background_available(), reason="needs fork (Linux)")
def test_background_evaluations_equal_the_in_process_ones(sb3: Any, tmp_path: Path) -> None:
    """Evaluating in the forked worker gives the same records, logged at the same steps, and
    leaves the training as it was."""
    from training.train import train

    config = TrainConfig(scenario="paper", shield="collaborative", max_cycles=120,
                         timesteps=3000, n_envs=2, eval_freq=768, eval_episodes=2,
                         init_noise=0.05, checkpoint_freq=0, progress_bar=False,
                         ppo={"n_steps": 128, "batch_size": 256, "n_epochs": 2})
    runs = {}
    for background in (False, True):
        out = tmp_path / str(background)
        runs[background] = train(replace(config, eval_in_background=background), out)
    assert [(h["timesteps"], h["final"]) for h in runs[True]["eval"]] == [
        (768, False), (1536, False), (2304, False), (3072, False), (3072, True)]
    assert runs[True]["eval"] == runs[False]["eval"]
    assert runs[True]["final_eval"] == runs[False]["final_eval"]
    assert len({h["mean_return"] for h in runs[True]["eval"]}) > 1  # the policy changed
    scalars = _eval_scalars(tmp_path / "True")
    assert scalars == _eval_scalars(tmp_path / "False")
    assert [step for step, _ in scalars["eval/mean_return"]] == [768, 1536, 2304, 3072, 3072]
    weights = [sb3.PPO.load(tmp_path / str(b) / "model.zip").policy.state_dict()
               for b in (False, True)]
    assert all(np.array_equal(weights[0][k], weights[1][k]) for k in weights[0])


@pytest.mark.skipif(not background_available(), reason="needs fork (Linux)")
@pytest.mark.parametrize("eval_freq", [0, 192])  # the final evaluation; a periodic one
def test_a_failed_background_evaluation_stops_the_training(sb3: Any, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           eval_freq: int) -> None:
    import multiprocessing

    import training.callbacks
    from training.train import train

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise ValueError("evaluation refused")

    monkeypatch.setattr(training.callbacks, "policy_episodes", refuse)  # the fork inherits it
    config = TrainConfig(max_cycles=60, timesteps=384 * 8, n_envs=2, eval_freq=eval_freq,
                         checkpoint_freq=0, progress_bar=False, eval_in_background=True,
                         ppo={"n_steps": 64, "batch_size": 128, "n_epochs": 1})
    with pytest.raises(RuntimeError, match=r"(?s)background evaluation process failed.*"
                                           r"ValueError: evaluation refused"):
        train(config, tmp_path)
    assert multiprocessing.active_children() == []  # no worker left behind


@pytest.mark.skipif(not background_available(), reason="needs fork (Linux)")
def test_a_background_callback_serves_successive_learn_calls(sb3: Any) -> None:
    from training.callbacks import SafetyEvalCallback
    from training.train import build_model, make_vec_env, model_policy

    config = TrainConfig(max_cycles=60, n_envs=2, ppo={"n_steps": 64, "batch_size": 128,
                                                       "n_epochs": 1})
    model = build_model(config, make_vec_env(config, config.n_envs))
    env, policy = model_policy(config, model)
    callback = SafetyEvalCallback(env, policy, eval_freq=384, n_episodes=1, background=True)
    model.learn(768, callback=callback)
    model.learn(384, callback=callback, reset_num_timesteps=False)
    assert [(h["timesteps"], h["final"]) for h in callback.history] == [
        (384, False), (768, False), (768, True), (1152, False), (1152, True)]
    assert callback._worker is None


def test_where_the_evaluations_run() -> None:
    import torch

    from training.background import background_pays
    from training.train import eval_in_background

    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert eval_in_background(TrainConfig(), cpu) is background_pays()
    assert eval_in_background(TrainConfig(), gpu) is False  # CUDA cannot run in a fork
    assert eval_in_background(TrainConfig(eval_in_background=False), cpu) is False
    if background_available():
        assert eval_in_background(TrainConfig(eval_in_background=True), cpu) is True
        with pytest.raises(ConfigError, match="needs the model on the CPU"):
            eval_in_background(TrainConfig(eval_in_background=True), gpu)


def test_cli_trains_a_gymnasium_view(sb3: Any, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "leader"
    (tmp_path / "ppo.toml").write_text("[ppo]\nn_steps = 256\n")  # 256 x 2 copies: 1 rollout
    argv = ["train", "--env", "ccbf_env/LeaderFormation-v0", "--shield", "none",
            "--config", str(tmp_path / "ppo.toml"), "--timesteps", "1024", "--n-envs", "2",
            "--max-cycles", "200", "--eval-freq", "0",
            "--eval-episodes", "1", "--checkpoint-freq", "0", "--no-correction-feedback",
            "--no-progress", "--out", str(out),
            "--eval-in-background" if background_available() else "--no-eval-in-background"]
    assert main(argv) == 0
    assert "final evaluation" in capsys.readouterr().out
    metrics = json.loads((out / "train_metrics.json").read_text())
    assert metrics["timesteps"] == 1024 and metrics["slots"] == 2 and metrics["episodes"] == 4
    config = json.loads((out / "config.json").read_text())
    assert config["env"] == "ccbf_env/LeaderFormation-v0"
    assert config["correction_feedback"] is False
    assert config["eval_in_background"] is background_available()


def test_cli_defaults_train_the_default_task(sb3: Any, tmp_path: Path) -> None:
    # The default run in a short form: the pipeline (the default task, its episodes ending
    # within the run, the outputs), not the outcome, which docs/training.md records.
    out = tmp_path / "default"
    assert main(["train", "--timesteps", str(3072 * 6), "--eval-freq", "0", "--eval-episodes",
                 "1", "--checkpoint-freq", "0", "--no-eval-in-background", "--no-progress",
                 "--max-cycles", "40", "--out", str(out)]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert (saved["scenario"], saved["scenario_kwargs"]) == (TRAIN_SCENARIO,
                                                             TRAIN_SCENARIO_KWARGS)
    assert saved["max_cycles"] == 40 and saved["init_noise"] == 0.3
    metrics = json.loads((out / "train_metrics.json").read_text())
    assert metrics["timesteps"] == 3072 * 6 and metrics["episodes"] == 32 * 4  # 192 periods
    assert metrics["finish_rate_last"] is not None
    assert (out / "learning_curve.png").is_file() and (out / "model.zip").is_file()


def test_cli_takes_a_scenario_spec_and_says_what_it_trains(
        sb3: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--scenario random:N=5``-style specs as in ccbf eval; the rounding to whole rollouts is
    printed before the run; a short run still draws its learning curve."""
    out = tmp_path / "spec"
    (tmp_path / "ppo.toml").write_text("[ppo]\nn_steps = 256\n")
    argv = ["train", "--scenario", "tow_help:n_agents=4", "--config", str(tmp_path / "ppo.toml"),
            "--timesteps", "1000", "--n-envs", "1",
            "--max-cycles", "60", "--eval-freq", "0", "--eval-episodes", "1",
            "--checkpoint-freq", "0", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("training 1,024 agent-steps: --timesteps 1,000 rounded up to 1 "
                              "whole PPO rollout of 1,024 agent-steps (256 control periods x "
                              "1 env copy x 4 robots)")
    metrics = json.loads((out / "train_metrics.json").read_text())
    assert metrics["timesteps"] == 1024 and metrics["slots"] == 4 and metrics["episodes"] >= 4
    config = json.loads((out / "config.json").read_text())
    assert config["scenario"] == "tow_help" and config["scenario_kwargs"] == {"n_agents": 4}
    assert main(["train", "--scenario", "moon:N=2", "--no-progress"]) == 2
    assert "unknown scenario 'moon'" in capsys.readouterr().err


def test_summary_rates_are_ccbf_evals() -> None:
    from training.safety import summarize

    base = {"return": 1.0, "length": 10, "all_certified_rate": 1.0, "intervention_rate": 0.5,
            "mean_correction": 0.1, "cost": 3}
    episodes = [
        {**base, "finished": True, "contacts": 0, "min_margin": 0.2},  # safe, success
        {**base, "finished": True, "contacts": 0, "min_margin": -0.0005},  # within 1e-3 m
        {**base, "finished": True, "contacts": 0, "min_margin": -0.01},  # unsafe, success
        {**base, "finished": True, "contacts": 2, "min_margin": -0.2},  # finished only
        {**base, "finished": False, "contacts": 0, "min_margin": None},  # safe, not finished
    ]
    s = summarize(episodes)
    assert (s["safe_rate"], s["finish_rate"], s["success_rate"]) == (0.6, 0.8, 0.6)
    assert s["contacts"] == 2 and s["min_margin"] == -0.2 and s["mean_cost"] == 3.0


def test_policy_episodes_match_the_training_vec_env(sb3: Any) -> None:
    """The evaluations' runner gives the records the training VecEnv gives for the same seed."""
    from training.callbacks import EpisodeTracker
    from training.safety import policy_episodes

    kwargs = {"scenario": "paper", "shield": "collaborative", "max_cycles": 80,
              "init_noise": 0.05}
    venv = _vec_env(1, mask_correction=True, **kwargs)
    venv.seed(7)
    venv.reset()
    tracker = EpisodeTracker()
    while len(tracker.episodes) < 2:
        _, _, dones, infos = venv.step(np.tile(PUSH, (venv.num_envs, 1)))
        tracker.update(infos, dones)
    vec_records = tracker.episodes[:2]
    loop_records = policy_episodes(FormationEnv(**kwargs), lambda obs: dict.fromkeys(obs, PUSH),
                                   2, seed=7, masked=True)
    assert loop_records == vec_records
    assert loop_records[0] != loop_records[1]  # the second episode starts elsewhere


def test_adapter_names_the_slot_of_a_bad_action_and_clips_the_rest(sb3: Any) -> None:
    from ccbf_env import ActionError

    venv = _vec_env(n_copies=2, scenario="paper", shield="none")
    venv.reset()
    actions = np.zeros((6, 2))
    actions[4, 1] = np.nan
    with pytest.raises(ActionError, match=r"slot 4 \(copy 1\), agent_1: .*NaN"):
        venv.step(actions)
    for bad in ("1", 0.5 + 1j):  # not parsed, no imaginary part dropped
        strange = np.zeros((6, 2), dtype=object)
        strange[4, 1] = bad
        with pytest.raises(ActionError, match=r"slot 4 \(copy 1\), agent_1: .*numeric"):
            venv.step(strange)
    with pytest.raises(ActionError, match=r"slot 0 \(copy 0\), agent_0: .*numeric"):
        venv.step(np.full((6, 2), "0"))
    with pytest.raises(ActionError, match="one per slot"):
        venv.step(np.zeros((5, 2)))
    venv.step(np.full((6, 2), 7.0))
    np.testing.assert_allclose(venv.core.u_nominal, venv.core.scenario.u_max)  # clipped to 1


def test_the_progress_bar_says_episodes_ended_and_their_finish_rate(sb3: Any) -> None:
    from types import SimpleNamespace

    from training.callbacks import ProgressBarCallback
    from training.outputs import LAST_EPISODES

    labels: list[str] = []
    recorder = SimpleNamespace(episodes=[])
    bar = ProgressBarCallback(recorder)  # type: ignore[arg-type]
    bar.pbar = SimpleNamespace(label=labels.append)
    bar._on_rollout_end()
    recorder.episodes.extend({"finished": k % 4 != 0} for k in range(LAST_EPISODES + 5))
    bar._on_rollout_end()
    recorder.episodes[:] = [{"finished": True}]
    bar._on_rollout_end()
    assert labels == ["no episode ended yet",
                      f"{LAST_EPISODES + 5} episodes, 75% of the last {LAST_EPISODES} finished",
                      "1 episode, 100% of the last 1 finished"]
