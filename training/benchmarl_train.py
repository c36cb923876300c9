"""MAPPO, IPPO and MASAC through the safety shield on BenchMARL: ``ccbf train --backend
benchmarl --algo mappo``.

The env copies are BenchMARL's (a TorchRL ``SerialEnv`` of ``n_envs`` wrapped formation envs,
:mod:`training.benchmarl_task`), each with its own shield, so every sampled action is filtered.
One policy is shared by every robot (BenchMARL's ``share_policy_params``); MAPPO's critic sees
every robot's observation, IPPO's only the robot's own. The settings are BenchMARL's defaults
for the algorithm, with what ``ccbf train`` sets (:func:`experiment_config`): the agent-step
budget, the env copies, the control periods per batch (``ppo.n_steps``), the learning rate, the
discount and the MLP's layers.

:func:`train_benchmarl` writes what :func:`training.train.train` writes, with the policy in place
of the SB3 zip:

======================  =======================================================================
``config.json``         the resolved :class:`training.config.TrainConfig` and the version
``policy.pt``           the trained policy module (``policies.load_torchrl_policy``; in
                        ``ccbf eval --policies torchrl:path=DIR/policy.pt``)
``train_metrics.json``  the fields of the SB3 backend plus ``backend`` and ``iterations``
``episodes.json``       every training episode; ``timesteps`` is the agent-step count at the
                        end of the batch in which it ended
``learning_curve.png``  returns, finish rate, contacts and shield interventions over training
``benchmarl/``          BenchMARL's own experiment folder: its CSV logs, and its checkpoints
                        every ``checkpoint_freq`` agent-steps (rounded to whole batches)
======================  =======================================================================

The training records come from the collected batches: a copy's ``contacts`` there is the sum of
its robots' contacts begun (a robot-robot contact counts for both robots); the evaluations run
the SB3 backend's (:func:`training.safety.policy_episodes`, deterministic actions, one env copy
seeded ``seed + EVAL_SEED_OFFSET``), at the end and every ``eval_freq`` agent-steps.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path
from typing import Any

import benchmarl
import numpy as np
import torch
from benchmarl.algorithms import IppoConfig, MappoConfig, MasacConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import MlpConfig
from tensordict import TensorDictBase

from ccbf_env.env import FormationEnv
from ccbf_env.errors import ShieldWarning
from ccbf_env.scenarios import Scenario
from policies.torchrl import TorchRLPolicy
from training.benchmarl_task import GROUP, FormationTask
from training.config import EVAL_SEED_OFFSET, TrainConfig, save_config
from training.outputs import write_outputs
from training.safety import (
    EpisodeRecorder,
    EpisodeStats,
    batch_safety,
    policy_episodes,
    safety_dicts,
    summarize,
)

ALGORITHMS = {"mappo": MappoConfig, "ippo": IppoConfig, "masac": MasacConfig}


def experiment_config(config: TrainConfig, n_agents: int, out: Path) -> ExperimentConfig:
    """BenchMARL's default experiment with ``config``'s budget, copies, batch and optimiser."""
    experiment = ExperimentConfig.get_from_yaml()
    ppo = config.ppo_kwargs
    frames = int(ppo["n_steps"]) * config.n_envs  # control periods of all copies per batch
    experiment.max_n_frames = frames * math.ceil(config.timesteps / (n_agents * frames))
    for kind in ("on_policy", "off_policy"):
        setattr(experiment, f"{kind}_collected_frames_per_batch", frames)
        setattr(experiment, f"{kind}_n_envs_per_worker", config.n_envs)
    experiment.on_policy_minibatch_size = min(int(ppo["batch_size"]), frames)
    experiment.on_policy_n_minibatch_iters = int(ppo["n_epochs"])
    # MASAC: one gradient step per off_policy_train_batch_size frames collected (at least one).
    experiment.off_policy_n_optimizer_steps = max(
        frames // experiment.off_policy_train_batch_size, 1)
    experiment.lr = float(ppo["learning_rate"])
    experiment.gamma = float(ppo["gamma"])
    experiment.sampling_device = experiment.train_device = experiment.buffer_device = \
        config.device
    experiment.evaluation = False  # the evaluations are the SB3 backend's (module docstring)
    experiment.render = False
    experiment.loggers = ["csv"]
    experiment.create_json = False
    # checkpoint_freq agent-steps as whole batches (BenchMARL checkpoints the experiment)
    experiment.checkpoint_interval = frames * max(
        round(config.checkpoint_freq / (n_agents * frames)), 1) if config.checkpoint_freq else 0
    experiment.save_folder = str(out)
    return experiment


class SafetyRecorder(Callback):
    """Training episodes from the collected batches, and the evaluations every ``eval_freq``
    agent-steps (:func:`evaluate`)."""

    def __init__(self, config: TrainConfig, scenario: Scenario) -> None:
        super().__init__()
        self.config = config
        self.scenario = scenario
        self.n_agents = scenario.n_agents
        self.running: dict[int, EpisodeRecorder] = {}
        self.episodes: list[dict[str, Any]] = []
        self.history: list[dict[str, Any]] = []
        self.agent_steps = 0
        self.iterations = 0
        self.totals = EpisodeStats()

    def on_batch_collected(self, batch: TensorDictBase) -> None:
        """Add the batch's steps to each copy's running episode; close the finished ones."""
        following = batch["next"]
        info = following[GROUP, "info"]
        copies, steps = batch.batch_size
        rewards = following[GROUP, "reward"][..., 0, 0].numpy()  # shared by the robots
        done = following["done"].reshape(copies, steps).numpy()
        terminated = following["terminated"].reshape(copies, steps).numpy()
        def by_step(key: str) -> Any:  # (steps * copies, ...) in step-major order
            value = info[key].transpose(0, 1).numpy()
            return value.reshape(steps * copies, *value.shape[2:])

        # One array pass over every (step, copy) of the batch, each a formation.
        safety = safety_dicts(batch_safety(
            self.scenario, by_step("position").astype(np.float64),
            by_step("contacts").sum(-1), by_step("certificate_certified").astype(bool),
            by_step("certificate_correction").astype(np.float64), by_step("cost")))
        for t in range(steps):
            for c in range(copies):
                step = safety[t * copies + c]
                recorder = self.running.setdefault(c, EpisodeRecorder())
                recorder.step(step, float(rewards[c, t]))
                self.totals.update(step)
                if done[c, t]:
                    record = recorder.record(finished=bool(terminated[c, t]))
                    record["timesteps"] = self.agent_steps + (t + 1) * copies * self.n_agents
                    self.episodes.append(record)
                    del self.running[c]
        self.agent_steps += copies * steps * self.n_agents
        self.iterations += 1
        if self.config.eval_freq and self.agent_steps // self.config.eval_freq > len(
                self.history):
            self.history.append(evaluate(self.config, self.experiment.policy,
                                         self.agent_steps, final=False))


def evaluate(config: TrainConfig, module: Any, timesteps: int, final: bool) -> dict[str, Any]:
    """:func:`training.safety.summarize` of ``config.eval_episodes`` deterministic episodes of
    ``module`` in a separate env copy (uncertified steps counted, not warned)."""
    env = FormationEnv(**config.env_kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShieldWarning)
        records = policy_episodes(env, TorchRLPolicy(module), config.eval_episodes,
                                  config.seed + EVAL_SEED_OFFSET,
                                  masked=not config.correction_feedback)
    env.close()
    return {"timesteps": timesteps, "final": final, **summarize(records)}


def train_benchmarl(config: TrainConfig, out: str | Path) -> dict[str, Any]:
    """Train ``config.algo`` on BenchMARL as ``config`` says; write the outputs listed in the
    module docstring and return the content of ``train_metrics.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.json")
    torch.set_num_threads(config.torch_threads)
    scenario = FormationEnv(**config.env_kwargs).scenario
    experiment_settings = experiment_config(config, scenario.n_agents, out / "benchmarl")
    (out / "benchmarl").mkdir(exist_ok=True)
    model = MlpConfig.get_from_yaml()
    model.num_cells = list(config.ppo_kwargs["policy_kwargs"]["net_arch"])
    recorder = SafetyRecorder(config, scenario)
    task = FormationTask.FORMATION.get_task({**config.env_kwargs,
                                             "mask_correction": not config.correction_feedback})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShieldWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        # BenchMARL warns after every batch in which no episode ended (most batches of 500-step
        # episodes); the training records count the episodes that did.
        warnings.filterwarnings("ignore", message="No episode terminated this iteration")
        experiment = Experiment(task=task, algorithm_config=ALGORITHMS[config.algo]
                                .get_from_yaml(), model_config=model,
                                critic_model_config=model, seed=config.seed,
                                config=experiment_settings, callbacks=[recorder])
        start = time.perf_counter()
        experiment.run()
        wall_s = time.perf_counter() - start
    torch.save(experiment.policy, out / "policy.pt")
    recorder.history.append(evaluate(config, experiment.policy, recorder.agent_steps,
                                     final=True))
    return write_outputs(out, config, timesteps=recorder.agent_steps,
                         totals=recorder.totals, episodes=recorder.episodes,
                         history=recorder.history, wall_s=wall_s,
                         slots=config.n_envs * scenario.n_agents,
                         library={"benchmarl": benchmarl.__version__},
                         extra={"backend": "benchmarl", "iterations": recorder.iterations},
                         algorithm=config.algo.upper())

