"""``ccbf train``: the command line of :mod:`training` (PPO through the shield with
stable-baselines3, or RLlib with ``--backend rllib``); torch, SB3 and Ray are imported only
when it runs. The settings resolve as :func:`training.config.resolve_train_config` says;
``--scenario`` takes a spec as ``ccbf eval`` does (``random:N=5``), its overrides added to the
configuration's ``scenario_kwargs``.

PPO collects whole rollouts: the run trains ``--timesteps`` rounded up to a whole number of
rollouts of ``n_steps`` control periods x env copies x robots agent-steps (SB3 on the PettingZoo
env; one agent-step per copy and period on a Gymnasium view; times the env runners with
RLlib), and says so before it starts (:func:`training_plan`)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from ccbf_app.cli import integer
from ccbf_app.evaluate import parse_scenario_option
from ccbf_env import PETTINGZOO_ID
from ccbf_env.env import FormationEnv
from ccbf_env.errors import INSTALL_COMMANDS, missing_dependency
from ccbf_env.modes import MODES
from evaluation.ray_backend import add_ray_address_argument
from training.config import (
    ALGOS,
    ENV_IDS,
    POLICY_MAPPINGS,
    PPO_DEFAULTS,
    TRAIN_BACKENDS,
    TRAIN_SCENARIO,
    TRAIN_SCENARIO_KWARGS,
    TrainConfig,
    resolve_train_config,
)

N_ENVS = TrainConfig.n_envs  # the default env copies
DEFAULT = TrainConfig()  # the help's defaults, read from the configuration they describe


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ccbf train`` (run them with :func:`command`)."""
    parser.description = ("Train PPO (shared by every robot, or a Gymnasium single-agent view) "
                          "while the shield filters every action; writes model.zip, "
                          "train_metrics.json, learning_curve.png, config.json, TensorBoard "
                          "logs and checkpoints to --out. Needs the train extra: "
                          + INSTALL_COMMANDS["train"])
    parser.add_argument("--algo", choices=ALGOS, default=None,
                        help="ppo (sb3, rllib); ppo_lagrangian: PPO with the cost penalised by "
                             "a Lagrange multiplier (sb3; the constrained-RL baseline, usually "
                             "with --shield none); mappo, ippo, masac (benchmarl) (default: "
                             "ppo; mappo with --backend benchmarl)")
    parser.add_argument("--backend", choices=TRAIN_BACKENDS, default=None,
                        help="sb3: stable-baselines3 in this process; rllib: Ray RLlib, the "
                             "shield inside every env runner (needs the ray extra: "
                             + INSTALL_COMMANDS["ray"] + "); benchmarl: BenchMARL's MAPPO, "
                             "IPPO, MASAC (needs the benchmarl extra: "
                             + INSTALL_COMMANDS["benchmarl"] + ") (default: sb3)")
    parser.add_argument("--env", choices=ENV_IDS, default=None, metavar="ID",
                        help=f"environment, among {', '.join(ENV_IDS)} (default: "
                             f"{PETTINGZOO_ID}, parameter-shared)")
    parser.add_argument("--scenario", default=None, metavar="SPEC",
                        help="a named scenario with overrides, NAME[:KEY=VALUE...] as in ccbf "
                             "eval (paper, random:N=5, tow_help:shape=line; default: the learnable "
                             f"task, {TRAIN_SCENARIO} with {TRAIN_SCENARIO_KWARGS['n_agents']} "
                             "robots, docs/training.md)")
    parser.add_argument("--shield", choices=tuple(MODES), default=None, metavar="MODE",
                        help="shield mode during training, among " + ", ".join(MODES)
                        + f" (default: {DEFAULT.shield})")
    parser.add_argument("--timesteps", type=integer(1), default=None, metavar="N",
                        help="agent-steps to train for, rounded up to whole PPO rollouts of "
                             "n_steps control periods x env copies x robots agent-steps "
                             f"({PPO_DEFAULTS['n_steps']} x {N_ENVS} x 3 = "
                             f"{PPO_DEFAULTS['n_steps'] * N_ENVS * 3:,} with the defaults on 3 "
                             "robots; with --backend rllib times the env runners); "
                             f"the run says how many it will train (default: {DEFAULT.timesteps})")
    parser.add_argument("--n-envs", type=integer(1), default=None, metavar="K",
                        help=f"env copies (default: {N_ENVS})")
    parser.add_argument("--seed", type=integer(0), default=None, metavar="S",
                        help=f"seed (default: {DEFAULT.seed})")
    parser.add_argument("--max-cycles", type=integer(1), default=None, metavar="N",
                        help="episode length in control periods (default: the scenario's; "
                             f"{TRAIN_SCENARIO_KWARGS['max_cycles']} for the default task)")
    parser.add_argument("--correction-feedback", action=argparse.BooleanOptionalAction,
                        default=None, help="observe the shield's last correction and penalise "
                        "it (default: on)")
    parser.add_argument("--eval-freq", type=integer(0), default=None, metavar="N",
                        help="agent-steps between safety evaluations (default: "
                             f"{DEFAULT.eval_freq})")
    parser.add_argument("--eval-episodes", type=integer(1), default=None, metavar="N",
                        help=f"episodes per evaluation (default: {DEFAULT.eval_episodes})")
    parser.add_argument("--eval-in-background", action=argparse.BooleanOptionalAction,
                        default=None, help="sb3: run the evaluations in a forked worker "
                        "process, on another CPU core, while PPO goes on (the same records; "
                        "default: on Linux with more than one core)")
    parser.add_argument("--checkpoint-freq", type=integer(0), default=None, metavar="N",
                        help="agent-steps between checkpoints, 0 for none (default: "
                             f"{DEFAULT.checkpoint_freq})")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="TOML or JSON settings, overridden by the flags given")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder (default: runs/train/<shield>-seed<S>, with "
                             "-rllib appended for --backend rllib, -ALGO for --backend benchmarl)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--env-runners", type=integer(0), default=None, metavar="R",
                        help="rllib: env runner processes (one CPU each), each with --n-envs "
                             "env copies; 0 samples in the driver (default: 2, at most the "
                             "cluster's CPUs)")
    parser.add_argument("--policy-mapping", choices=POLICY_MAPPINGS, default=None,
                        help="rllib: one policy shared by every robot, or leader / follower "
                             "policies (default: shared)")
    add_ray_address_argument(parser, "--backend rllib")


def training_plan(config: TrainConfig, env_runners: int = 1) -> tuple[int, str]:
    """The agent-steps a run of ``config`` trains, and why, in words.

    PPO stops at the first whole rollout at or past ``config.timesteps``; a rollout is
    ``n_steps`` control periods of every env copy's slots (its robots on the PettingZoo env,
    one on a Gymnasium view), and of every env runner's copies with RLlib (``env_runners``,
    at least 1).

    >>> steps, why = training_plan(TrainConfig(timesteps=4000))
    >>> steps
    6144
    """
    n_steps = int(config.ppo_kwargs["n_steps"])
    robots = len(FormationEnv(**config.env_kwargs).possible_agents) \
        if config.env == PETTINGZOO_ID else 1
    runners = max(env_runners, 1)
    rollout = n_steps * config.n_envs * runners * robots
    rollouts = -(-config.timesteps // rollout)
    parts = [f"{n_steps} control periods",
             f"{config.n_envs} env cop{'ies' if config.n_envs > 1 else 'y'}"]
    if config.backend == "rllib":
        parts.append(f"{runners} env runner{'s' * (runners > 1)}")
    parts.append(f"{robots} robots" if config.env == PETTINGZOO_ID else "1 agent-step per copy")
    unit, units = {"sb3": ("PPO rollout", "PPO rollouts"),
                   "rllib": ("RLlib iteration", "RLlib iterations"),
                   "benchmarl": ("BenchMARL batch", "BenchMARL batches")}[config.backend]
    size = f"{rollouts} whole {units if rollouts > 1 else unit} of {rollout:,} agent-steps " \
        f"({' x '.join(parts)})"
    trained = rollouts * rollout
    if trained == config.timesteps:
        return trained, f"training {trained:,} agent-steps: {size}"
    return trained, (f"training {trained:,} agent-steps: --timesteps {config.timesteps:,} "
                     f"rounded up to {size}")


def command(args: argparse.Namespace) -> int:
    """Run ``ccbf train`` from parsed arguments; print the metrics summary; return 0."""
    scenario, scenario_overrides = (None, {}) if args.scenario is None \
        else parse_scenario_option(args.scenario)
    config = resolve_train_config(
        args.config, algo=args.algo, backend=args.backend, env=args.env, scenario=scenario,
        shield=args.shield, timesteps=args.timesteps, n_envs=args.n_envs, seed=args.seed,
        max_cycles=args.max_cycles, correction_feedback=args.correction_feedback,
        eval_freq=args.eval_freq, eval_episodes=args.eval_episodes,
        eval_in_background=args.eval_in_background, checkpoint_freq=args.checkpoint_freq,
        progress_bar=False if args.no_progress else None,
        env_runners=args.env_runners, policy_mapping=args.policy_mapping,
        ray_address=args.ray_address)
    if scenario_overrides:
        config = replace(config, scenario_kwargs={**config.scenario_kwargs,
                                                  **scenario_overrides})
    suffix = {"sb3": "", "rllib": "-rllib", "benchmarl": f"-{config.algo}"}[config.backend]
    out = args.out or Path("runs/train") / f"{config.shield}-seed{config.seed}{suffix}"
    if config.backend == "benchmarl":
        try:
            from training.benchmarl_train import train_benchmarl as train
        except ImportError as exc:
            raise missing_dependency(f"ccbf train --backend benchmarl needs BenchMARL and "
                                     f"torch ({exc.name} is missing)", "benchmarl") from exc
        _, plan = training_plan(config)
    elif config.backend == "rllib":
        try:
            from training.rllib_train import env_runners
            from training.rllib_train import train_rllib as train
        except ImportError as exc:
            raise missing_dependency(f"ccbf train --backend rllib needs ray[rllib] and torch "
                                     f"({exc.name} is missing)", "ray") from exc
        runners = env_runners(config)
        _, plan = training_plan(config, runners)
        if config.env_runners is None:
            plan += f" ({runners} env runners unless the Ray cluster has fewer CPUs)"
    else:
        try:
            from training.train import train
        except ImportError as exc:
            raise missing_dependency(f"ccbf train needs torch and stable-baselines3 "
                                     f"({exc.name} is missing)", "train") from exc
        _, plan = training_plan(config)
    print(plan, flush=True)
    metrics = train(config, out)
    final = metrics["final_eval"]
    print(f"trained {metrics['timesteps']} agent-steps ({metrics['episodes']} episodes) in "
          f"{metrics['wall_s']:.1f} s, {metrics['agent_steps_per_s']:.0f} agent-steps/s; "
          f"contacts during training: {metrics['contacts_during_training']}")
    print(f"final evaluation ({final['episodes']} episodes): return {final['mean_return']:.2f}, "
          f"safe {final['safe_rate']:.2f}, finished {final['finish_rate']:.2f}, success "
          f"{final['success_rate']:.2f}, contacts {final['contacts']}")
    model = {"sb3": "model.zip", "rllib": "checkpoint/", "benchmarl": "policy.pt"}[config.backend]
    print(f"wrote {model}, train_metrics.json, learning_curve.png, config.json in {out}")
    return 0
