"""PPO training through the safety shield: vectorised envs, the run, its outputs and figure.

:func:`train` writes to its output folder:

======================  =======================================================================
``config.json``         the resolved :class:`training.config.TrainConfig` and the version
``model.zip``           the final SB3 model (``PPO.load``)
``train_metrics.json``  ``timesteps`` (agent-steps), ``env_steps``, ``episodes``,
                        ``contacts_during_training``, ``mean_return_last`` (mean over the last
                        ``LAST_EPISODES`` training episodes), ``finish_rate_last``,
                        ``wall_s``, ``agent_steps_per_s``, ``env_steps_per_s``,
                        ``training_safety`` (totals over every training step), ``eval``
                        (each evaluation), ``final_eval`` and the library versions
``episodes.json``       every training episode (:mod:`training.callbacks` record, ``timesteps``)
``learning_curve.png``  returns, contacts and shield interventions over training
``checkpoints/``        ``model_<steps>_steps.zip`` every ``checkpoint_freq`` agent-steps
``lagrangian``          (in ``train_metrics.json``, ``ppo_lagrangian`` only) the multiplier and
                        the cost per agent-step after each rollout
``tb/``                 TensorBoard logs (``tensorboard --logdir DIR/tb``)
======================  =======================================================================
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium
import stable_baselines3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from ccbf_env import PETTINGZOO_ID
from ccbf_env.env import FormationEnv
from ccbf_env.errors import ConfigError, ShieldWarning
from policies import Policy, SB3Policy
from policies.sb3 import SB3ViewPolicy
from training.background import background_pays
from training.callbacks import (
    ProgressBarCallback,
    SafetyEvalCallback,
    TrainingSafetyRecorder,
)
from training.config import EVAL_SEED_OFFSET, TrainConfig, save_config
from training.lagrangian import CostPenalty, LagrangeMultiplierCallback
from training.outputs import write_outputs
from training.safety import MaskCorrection, SafetyInfo, policy_episodes, summarize
from training.sb3_vec_env import FormationVecEnv

ALGORITHM_NAMES = {"ppo": "PPO", "ppo_lagrangian": "PPO-Lagrangian"}  # figure titles


def make_vec_env(config: TrainConfig, n_copies: int) -> VecEnv:
    """``n_copies`` env copies as one SB3 VecEnv, as ``config.env`` asks.

    The PettingZoo env gives a :class:`FormationVecEnv` (K * N slots, one shared policy); a
    Gymnasium id gives a ``DummyVecEnv`` of K envs wrapped in :class:`SafetyInfo`,
    :class:`MaskCorrection` (feedback off) and SB3's ``Monitor``.
    """
    kwargs = config.env_kwargs
    if config.env == PETTINGZOO_ID:
        return FormationVecEnv(n_copies, mask_correction=not config.correction_feedback,
                               **kwargs)
    return DummyVecEnv([partial(_make_gym_env, config.env, kwargs, config.correction_feedback)
                        for _ in range(n_copies)])


def _make_gym_env(env_id: str, kwargs: dict[str, Any], correction_feedback: bool) -> Monitor:
    env: gymnasium.Env = SafetyInfo(gymnasium.make(env_id, **kwargs))
    if not correction_feedback:
        env = MaskCorrection(env)
    return Monitor(env)


def build_model(config: TrainConfig, env: VecEnv, tensorboard_log: str | None = None) -> PPO:
    """The PPO model of ``config`` on ``env`` (``torch.set_num_threads`` applied first)."""
    torch.set_num_threads(config.torch_threads)
    try:
        return PPO("MlpPolicy", env, seed=config.seed, device=config.device,
                   tensorboard_log=tensorboard_log, verbose=0, **config.ppo_kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad [ppo] settings {config.ppo}: {exc}") from exc


def eval_in_background(config: TrainConfig, device: torch.device) -> bool:
    """Whether the evaluations of a model on ``device`` run in the background worker:
    ``config.eval_in_background``, or (None) where that pays and the model is on the CPU.

    Raises
    ------
    ConfigError
        For ``eval_in_background=True`` with a model on a GPU: CUDA cannot run in a forked
        process.
    """
    on_cpu = torch.device(device).type == "cpu"
    if config.eval_in_background is None:
        return on_cpu and background_pays()
    if config.eval_in_background and not on_cpu:
        raise ConfigError(f"eval_in_background needs the model on the CPU (CUDA cannot run "
                          f"in a forked process), got device {device}")
    return config.eval_in_background


def train(config: TrainConfig, out: str | Path,
          extra_callbacks: Sequence[BaseCallback] = ()) -> dict[str, Any]:
    """Train as ``config`` says and write the outputs listed in the module docstring.

    Parameters
    ----------
    config : the resolved configuration.
    out : output folder (created).
    extra_callbacks : more SB3 callbacks for ``learn``.

    Returns
    -------
    The content of ``train_metrics.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.json")
    env = make_vec_env(config, config.n_envs)
    multiplier: LagrangeMultiplierCallback | None = None
    if config.algo == "ppo_lagrangian":
        lagrangian = config.lagrangian_config
        env = CostPenalty(env, lagrangian.multiplier_init)
        multiplier = LagrangeMultiplierCallback(env, lagrangian)
    model = build_model(config, env, tensorboard_log=str(out / "tb"))
    recorder = TrainingSafetyRecorder()
    eval_env, eval_policy = model_policy(config, model)
    evaluator = SafetyEvalCallback(eval_env, eval_policy, config.eval_freq, config.eval_episodes,
                                   seed=config.seed + EVAL_SEED_OFFSET,
                                   masked=not config.correction_feedback,
                                   background=eval_in_background(config, model.device))
    callbacks: list[BaseCallback] = [*([] if multiplier is None else [multiplier]), recorder,
                                     evaluator, *extra_callbacks]
    if config.checkpoint_freq:
        callbacks.append(CheckpointCallback(max(config.checkpoint_freq // env.num_envs, 1),
                                            str(out / "checkpoints"), name_prefix="model"))
    if config.progress_bar:
        callbacks.append(ProgressBarCallback(recorder))
    start = time.perf_counter()
    with warnings.catch_warnings():
        # Uncertified steps are counted (training_safety, eval/certified_fraction), not warned
        # once per episode, which would be hundreds of lines.
        warnings.simplefilter("ignore", ShieldWarning)
        try:
            model.learn(config.timesteps, callback=CallbackList(callbacks),
                        tb_log_name=config.algo)
        finally:
            evaluator.close()  # a learn that raised leaves no worker behind
    wall_s = time.perf_counter() - start
    model.save(out / "model.zip")
    env.close()

    return write_outputs(out, config, timesteps=int(model.num_timesteps),
                         totals=recorder.totals, episodes=recorder.episodes,
                         history=evaluator.history, wall_s=wall_s, slots=env.num_envs,
                         library={"stable_baselines3": stable_baselines3.__version__},
                         extra=None if multiplier is None else {"lagrangian": multiplier.history},
                         algorithm=ALGORITHM_NAMES[config.algo])


def load_model(path: str | Path) -> PPO:
    """A saved model (``model.zip``) on the CPU."""
    return PPO.load(path, device="cpu")


def model_policy(config: TrainConfig, model: PPO) -> tuple[FormationEnv, Policy]:
    """A new parallel env of ``config`` and ``model`` as a deterministic policy acting in it.

    On the PettingZoo env the model acts for every robot (:class:`policies.SB3Policy`); on a
    Gymnasium view, the env is the view's parallel env and the model acts through the view
    (:class:`policies.sb3.SB3ViewPolicy`). Evaluations run it with
    :func:`training.safety.policy_episodes`, masked when the correction feedback is off.
    """
    if config.env == PETTINGZOO_ID:
        return FormationEnv(**config.env_kwargs), SB3Policy(model)
    view = gymnasium.make(config.env, **config.env_kwargs).unwrapped
    return view.parallel, SB3ViewPolicy(model, view)


def evaluate_model(config: TrainConfig, model: PPO, n_episodes: int,
                   seed: int) -> dict[str, Any]:
    """:func:`training.safety.summarize` of ``n_episodes`` deterministic episodes of ``model``
    in the env of ``config`` (first reset seeded with ``seed``; uncertified steps counted, not
    warned)."""
    env, policy = model_policy(config, model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShieldWarning)
        episodes = policy_episodes(env, policy, n_episodes, seed,
                                   masked=not config.correction_feedback)
    env.close()
    return summarize(episodes)

