"""PPO through the safety shield on Ray RLlib: ``ccbf train --backend rllib``.

Every env runner (:class:`training.rllib_env.FormationEnvRunner`) holds ``n_envs`` formation
env copies stepped as one batched core (:class:`training.rllib_env.RLlibFormationVectorEnv`),
so every action of every robot is filtered by the shield where it is sampled. One policy is
shared by every robot (``policy_mapping="shared"``, the default), or agent_0 has a ``leader``
policy and the other robots a ``follower`` policy (``"per_role"``); :func:`policy_mapping_fn`
maps them.

:func:`train_rllib` writes to its output folder what :func:`training.train.train` writes, with
RLlib checkpoints in place of SB3 zips:

======================  =======================================================================
``config.json``         the resolved :class:`training.config.TrainConfig` and the version
``checkpoint/``         the final algorithm checkpoint (``Algorithm.from_checkpoint``; the
                        policy alone: :func:`policies.rllib.load_rllib_policy`)
``train_metrics.json``  the fields of the SB3 backend (``timesteps`` in agent-steps, ...,
                        ``training_safety``, ``eval``, ``final_eval``) plus ``backend``,
                        ``iterations``, ``env_runners`` and ``policy_mapping``
``episodes.json``       every training episode; ``timesteps`` is the agent-step count at the
                        end of the training iteration in which it ended
``learning_curve.png``  returns, contacts and shield interventions over training
``checkpoints/``        ``checkpoint_<steps>_steps/`` every ``checkpoint_freq`` agent-steps
``tb/``                 TensorBoard logs (``tensorboard --logdir DIR/tb``)
======================  =======================================================================

PPO settings are the SB3 names of ``TrainConfig.ppo`` translated by :func:`ppo_training`, with
RLlib's extras that SB3 lacks switched off (KL penalty, value-loss clipping), so both backends
optimise the same objective. The evaluations run in the driver on a separate env copy seeded
as the SB3 backend's (deterministic actions, :func:`training.safety.policy_episodes`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec

from ccbf_env.env import FormationEnv
from ccbf_env.errors import ConfigError, ShieldWarning
from ccbf_env.progress import Progress
from evaluation.ray_backend import ray_session
from policies.rllib import FOLLOWER, LEADER, LEADER_AGENT, SHARED, RLlibPolicy
from training.config import EVAL_SEED_OFFSET, TrainConfig, save_config
from training.outputs import episodes_progress, write_outputs
from training.rllib_env import EPISODE_KEY, FormationEnvRunner, RLlibFormationVectorEnv
from training.safety import (
    SAFETY_KEY,
    EpisodeStats,
    policy_episodes,
    summarize,
)

DEFAULT_ENV_RUNNERS = 2  # at most the cluster's CPUs; on 2 cores as fast as 0, faster than 1
METRIC = "ccbf"  # prefix of the safety metrics the env runners log
# SB3 PPO keyword -> RLlib PPOConfig.training keyword, for the ones that are the same thing
PPO_NAMES = {"learning_rate": "lr", "gamma": "gamma", "gae_lambda": "lambda_",
             "clip_range": "clip_param", "ent_coef": "entropy_coeff", "n_epochs": "num_epochs",
             "batch_size": "minibatch_size", "vf_coef": "vf_loss_coeff",
             "max_grad_norm": "grad_clip"}


class SafetyMetricsCallback(RLlibCallback):
    """Logs the shield's safety record of every sampled step, from inside every env runner.

    Once per ``sample()`` call, from the leader's infos of the returned episode chunks: sums
    ``ccbf/steps``, ``ccbf/contacts``, ``ccbf/all_certified``, ``ccbf/intervened``,
    ``ccbf/correction``, the minimum ``ccbf/min_margin``, and the record of every finished
    episode in ``ccbf/episodes``. Nothing runs per step.
    """

    def on_sample_end(self, *, metrics_logger: Any = None, samples: Any = (),
                      **kwargs: Any) -> None:
        """Log the safety totals of the chunks just sampled and their finished episodes."""
        part = EpisodeStats()
        for episode in samples:
            infos = episode.agent_episodes[LEADER_AGENT].get_infos()
            # infos[0] is the reset's, or the previous chunk's last step (counted there).
            for info in infos[1:]:
                part.update(info[SAFETY_KEY])
            if episode.is_done:
                metrics_logger.log_value(f"{METRIC}/episodes", infos[-1][EPISODE_KEY],
                                         reduce="item_series")
        for key, value in (("steps", part.steps), ("contacts", part.contacts),
                           ("all_certified", part.all_certified_steps),
                           ("intervened", part.intervened_steps),
                           ("correction", part.correction_sum)):
            metrics_logger.log_value(f"{METRIC}/{key}", value, reduce="sum")
        metrics_logger.log_value(f"{METRIC}/min_margin", part.min_margin, reduce="min")


def ended_episodes(runners: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The episode records the env runners logged in an iteration (``ccbf/episodes``): RLlib
    gives a list of them, or the record itself when one episode ended."""
    logged = runners.get(f"{METRIC}/episodes", [])
    return [logged] if isinstance(logged, Mapping) else list(logged)


def policy_mapping_fn(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    """``per_role`` mapping: agent_0 to ``leader``, every other robot to ``follower``."""
    return LEADER if agent_id == LEADER_AGENT else FOLLOWER


def shared_mapping_fn(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    """``shared`` mapping: every robot to the one ``shared`` policy."""
    return SHARED


def module_ids(config: TrainConfig) -> tuple[str, ...]:
    """The policy (RLModule) ids of ``config.policy_mapping``."""
    return (LEADER, FOLLOWER) if config.policy_mapping == "per_role" else (SHARED,)


def env_runners(config: TrainConfig) -> int:
    """Env runner processes (``config.env_runners`` or :data:`DEFAULT_ENV_RUNNERS`)."""
    return DEFAULT_ENV_RUNNERS if config.env_runners is None else config.env_runners


def resolve_env_runners(config: TrainConfig, cluster_cpus: float) -> TrainConfig:
    """``config`` with ``env_runners`` set: the given number, or :data:`DEFAULT_ENV_RUNNERS`
    capped at the cluster's CPUs.

    Raises
    ------
    ConfigError
        If more env runners are asked for than the cluster has CPUs (each takes one; Ray would
        wait for them forever).
    """
    if config.env_runners is None:
        return replace(config, env_runners=int(min(DEFAULT_ENV_RUNNERS, cluster_cpus)))
    if config.env_runners > cluster_cpus:
        raise ConfigError(f"--env-runners {config.env_runners} needs {config.env_runners} CPUs "
                          f"(one per env runner); the Ray cluster has {cluster_cpus:g}")
    return config


def n_agents(config: TrainConfig) -> int:
    """Robots of the configured env."""
    return len(FormationEnv(**config.env_kwargs).possible_agents)


def ppo_training(config: TrainConfig) -> tuple[dict[str, Any], list[int]]:
    """``PPOConfig.training`` keywords and the hidden layer sizes from the SB3 names of
    ``config.ppo_kwargs``.

    Batches count agent-steps (``count_steps_by="agent_steps"``, set in
    :func:`algorithm_config`), the unit of RLlib's per-module minibatches and of SB3's
    ``batch_size``: ``n_steps`` (control periods per env copy and rollout) becomes the train
    batch of ``n_steps * n_envs * max(env_runners, 1) * n_agents`` agent-steps, as many as an SB3
    rollout holds; ``policy_kwargs.net_arch`` the policy and value networks' layers.

    Raises
    ------
    ConfigError
        For a PPO setting without an RLlib equivalent.
    """
    ppo = dict(config.ppo_kwargs)
    n_steps = ppo.pop("n_steps")
    net_arch = ppo.pop("policy_kwargs", {}).get("net_arch", [64, 64])
    unknown = sorted(set(ppo) - set(PPO_NAMES))
    if unknown:
        raise ConfigError(f"[ppo] settings {unknown} have no RLlib equivalent; the rllib "
                          f"backend takes {['n_steps', 'policy_kwargs', *PPO_NAMES]}")
    training = {"train_batch_size_per_learner": n_steps * config.n_envs
                * max(env_runners(config), 1) * n_agents(config),
                "use_kl_loss": False, "vf_clip_param": math.inf,
                "vf_loss_coeff": 0.5, "grad_clip": 0.5, "grad_clip_by": "global_norm"}
    training.update({PPO_NAMES[key]: value for key, value in ppo.items()})
    return training, list(net_arch)


def algorithm_config(config: TrainConfig) -> PPOConfig:
    """The RLlib ``PPOConfig`` of a training configuration."""
    training, hidden = ppo_training(config)
    ids = module_ids(config)
    env_config = {**config.env_kwargs, "mask_correction": not config.correction_feedback}
    return (
        PPOConfig()
        .environment(RLlibFormationVectorEnv, env_config=env_config)
        .multi_agent(policies=set(ids), policy_mapping_fn=(
            policy_mapping_fn if config.policy_mapping == "per_role" else shared_mapping_fn),
            count_steps_by="agent_steps")
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(rl_module_specs={i: RLModuleSpec() for i in ids}),
            model_config=DefaultModelConfig(fcnet_hiddens=hidden, fcnet_activation="tanh",
                                            free_log_std=True))
        .env_runners(env_runner_cls=FormationEnvRunner, num_env_runners=env_runners(config),
                     num_envs_per_env_runner=config.n_envs)
        .learners(num_gpus_per_learner=_learner_gpus(config.device))
        .training(**training)
        .callbacks(SafetyMetricsCallback)
        .debugging(seed=config.seed)
    )


def _learner_gpus(device: str) -> int:
    """GPUs of the (local) learner for a torch device name: ``cpu``, ``cuda[:i]`` or ``auto``."""
    if device == "cpu":
        return 0
    if device.startswith("cuda"):
        return 1
    if device == "auto":
        return int(torch.cuda.is_available())
    raise ConfigError(f"device must be cpu, cuda, cuda:<i> or auto for the rllib backend, got "
                      f"{device!r}")


def build_algorithm(config: TrainConfig) -> Algorithm:
    """The RLlib PPO algorithm of ``config`` on the running Ray.

    Raises
    ------
    ConfigError
        If RLlib's own validation refuses the settings (batch sizes, ...).
    """
    try:
        return algorithm_config(config).build_algo()
    except ValueError as exc:
        raise ConfigError(f"RLlib refused the training configuration: {exc}") from exc


def train_rllib(config: TrainConfig, out: str | Path) -> dict[str, Any]:
    """Train as ``config`` says on RLlib and write the outputs listed in the module docstring.

    Ray is connected to ``config.ray_address`` (or started locally) for the run and shut down
    afterwards unless it was running before; ``env_runners`` is resolved against the cluster
    (:func:`resolve_env_runners`) and saved so in ``config.json``. Returns the content of
    ``train_metrics.json``.
    """
    if config.backend != "rllib":
        raise ConfigError(f"train_rllib needs backend 'rllib', got {config.backend!r}")
    out = Path(out).resolve()  # RLlib checkpoints need absolute paths
    torch.set_num_threads(config.torch_threads)
    with ray_session(config.ray_address), warnings.catch_warnings():
        config = resolve_env_runners(config, ray.cluster_resources().get("CPU", 0.0))
        out.mkdir(parents=True, exist_ok=True)
        save_config(config, out / "config.json")
        # Uncertified steps are counted (training_safety), not warned once per episode.
        warnings.simplefilter("ignore", ShieldWarning)
        algo = build_algorithm(config)
        try:
            return _train(algo, config, out)
        finally:
            algo.stop()


def _train(algo: Algorithm, config: TrainConfig, out: Path) -> dict[str, Any]:
    from tensorboardX import SummaryWriter

    robots = n_agents(config)
    writer = SummaryWriter(str(out / "tb" / "rllib_1"))
    totals = EpisodeStats()
    episodes: list[dict[str, Any]] = []
    history: list[dict[str, Any]] = []
    eval_env = FormationEnv(**config.env_kwargs)
    next_eval = config.eval_freq or math.inf
    next_checkpoint = config.checkpoint_freq or math.inf
    bar = _progress(config)
    agent_steps = iterations = 0
    start = time.perf_counter()
    while agent_steps < config.timesteps:
        result = algo.train()
        iterations += 1
        previous = agent_steps
        agent_steps = int(result["num_env_steps_sampled_lifetime"]) * robots
        bar.update(agent_steps - previous)
        runners = result["env_runners"]
        rollout = _iteration_stats(runners)
        totals.add(rollout)
        ended = [{**record, "timesteps": agent_steps} for record in ended_episodes(runners)]
        episodes.extend(ended)
        bar.label(episodes_progress(episodes))
        _log_iteration(writer, result, rollout, totals, ended, agent_steps, config)
        if agent_steps >= next_eval:
            while next_eval <= agent_steps:
                next_eval += config.eval_freq
            history.append(_evaluate(algo, config, eval_env, agent_steps, writer))
        if agent_steps >= next_checkpoint:
            while next_checkpoint <= agent_steps:
                next_checkpoint += config.checkpoint_freq
            algo.save_to_path(str(out / "checkpoints" / f"checkpoint_{agent_steps}_steps"))
    wall_s = time.perf_counter() - start
    bar.close()
    algo.save_to_path(str(out / "checkpoint"))
    history.append(_evaluate(algo, config, eval_env, agent_steps, writer, final=True))
    writer.close()
    return write_outputs(
        out, config, timesteps=agent_steps, totals=totals, episodes=episodes, history=history,
        wall_s=wall_s, slots=max(env_runners(config), 1) * config.n_envs * robots,
        library={"ray": ray.__version__}, algorithm="PPO (RLlib)",
        extra={"backend": "rllib", "iterations": iterations, "env_runners": env_runners(config),
               "policy_mapping": config.policy_mapping or "shared"})


def _iteration_stats(runners: dict[str, Any]) -> EpisodeStats:
    """The safety totals the env runners logged in one training iteration."""
    def get(key: str, default: float = 0.0) -> float:
        return float(runners.get(f"{METRIC}/{key}", default))

    return EpisodeStats(steps=int(get("steps")), contacts=int(get("contacts")),
                        min_margin=get("min_margin", math.inf),
                        all_certified_steps=int(get("all_certified")),
                        intervened_steps=int(get("intervened")),
                        correction_sum=get("correction"))


def _evaluate(algo: Algorithm, config: TrainConfig, env: FormationEnv, agent_steps: int,
              writer: Any, final: bool = False) -> dict[str, Any]:
    """One evaluation of the current policy (deterministic), logged under ``eval/``."""
    policy = RLlibPolicy({i: algo.get_module(i) for i in module_ids(config)})
    records = policy_episodes(env, policy, config.eval_episodes,
                              seed=config.seed + EVAL_SEED_OFFSET,
                              masked=not config.correction_feedback)
    summary = {"timesteps": agent_steps, "final": final, **summarize(records)}
    for key, value in summary.items():
        if key not in ("timesteps", "final", "episodes") and value is not None:
            writer.add_scalar(f"eval/{key}", value, agent_steps)
    return summary


def _log_iteration(writer: Any, result: dict[str, Any], rollout: EpisodeStats,
                   totals: EpisodeStats, ended: list[dict[str, Any]], agent_steps: int,
                   config: TrainConfig) -> None:
    """TensorBoard scalars of one iteration, with the SB3 backend's tags where they exist."""
    if ended:
        writer.add_scalar("rollout/ep_rew_mean", np.mean([e["return"] for e in ended]),
                          agent_steps)
        writer.add_scalar("rollout/ep_len_mean", np.mean([e["length"] for e in ended]),
                          agent_steps)
    stats = rollout.as_dict()
    writer.add_scalar("safety/contacts_total", totals.contacts, agent_steps)
    writer.add_scalar("safety/rollout_contacts", stats["contacts"], agent_steps)
    if stats["min_margin"] is not None:
        writer.add_scalar("safety/rollout_min_margin", stats["min_margin"], agent_steps)
    for key in ("all_certified_rate", "intervention_rate", "mean_correction"):
        writer.add_scalar(f"safety/rollout_{key}", stats[key], agent_steps)
    writer.add_scalar("time/iteration_s", result["time_this_iter_s"], agent_steps)
    for module_id in module_ids(config):
        learner = result.get("learners", {}).get(module_id, {})
        for key in ("policy_loss", "vf_loss", "entropy"):
            if key in learner:
                writer.add_scalar(f"train/{module_id}/{key}", float(learner[key]), agent_steps)


def _progress(config: TrainConfig) -> Progress:
    """The progress bar over agent-steps; training stops at the first whole iteration past
    ``timesteps``."""
    batch = ppo_training(config)[0]["train_batch_size_per_learner"]
    return Progress(-(-config.timesteps // batch) * batch, "training (rllib)", "step",
                    config.progress_bar)
