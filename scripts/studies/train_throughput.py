"""Training throughput, agent-steps/s, of the SB3 and RLlib backends with the same PPO settings.

    python scripts/studies/train_throughput.py [--iterations 3] [--rounds 3] [--out docs/bench]

Every configuration trains PPO on the paper scenario with the collaborative shield and the
defaults of ``training.config`` but for the env copies and rollout length, fixed here so that
the backends compare on equal terms (256 control periods x 4 env copies x 3 robots = 3,072
agent-steps per rollout, 5 epochs of minibatches of 512; ``ccbf train``'s defaults are 32 x 32
x 3): SB3 in this process, and RLlib with 0,
1 and 2 env runners (4 env copies in all). After one warm-up rollout, ``--iterations`` rollouts
(SB3 ``learn``, RLlib ``algo.train()``) are timed; the rounds are interleaved and the medians
reported. For RLlib the sampling phase of each iteration is timed, and the rest of its time
is the serial part (learner update, weight sync, metrics); they give the estimate for K env
runners on a cluster (the shield runs per env copy, so sampling scales with K; the serial part
does not), per round, with the median over the rounds:

    throughput(K) = 1 / (1 / (K * sampling rate of one runner) + 1 / serial rate)

Writes ``train_throughput.json`` and ``train_throughput.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import warnings
from pathlib import Path
from typing import Any

from ccbf_env import ShieldWarning

N_AGENTS = 3  # the paper scenario's robots
COPIES = 4  # env copies in every configuration
N_STEPS = 256  # control periods per slot and rollout: 256 x 4 x 3 = 3,072 agent-steps
CLUSTER_SIZES = (1, 2, 4, 8, 16, 32, 64)


def sb3_round(iterations: int) -> dict[str, float]:
    """Agent-steps/s of ``iterations`` SB3 PPO rollouts after one warm-up rollout."""
    from training.config import TrainConfig
    from training.train import build_model, make_vec_env

    config = TrainConfig(n_envs=COPIES, progress_bar=False, ppo={"n_steps": N_STEPS})
    env = make_vec_env(config, config.n_envs)
    model = build_model(config, env)
    rollout = config.ppo_kwargs["n_steps"] * env.num_envs
    model.learn(rollout)
    start = time.perf_counter()
    model.learn(rollout * iterations, reset_num_timesteps=False)
    wall = time.perf_counter() - start
    env.close()
    return {"agent_steps_per_s": rollout * iterations / wall}


def rllib_round(iterations: int, runners: int) -> dict[str, float]:
    """Agent-steps/s of ``iterations`` RLlib PPO iterations, and its parallel / serial split.

    The sampling phase of each iteration is timed by wrapping the function RLlib's PPO samples
    with (``synchronous_parallel_sample``: the env runners step, the episodes come back); the
    rest of the iteration (learner update, weight sync, metrics) is the serial part. RLlib's own
    timers are moving averages dominated by the warm-up iteration, so they are not used.
    """
    import ray.rllib.algorithms.ppo.ppo as ppo_module

    from training.config import TrainConfig
    from training.rllib_train import build_algorithm

    config = TrainConfig(backend="rllib", env_runners=runners,
                         n_envs=COPIES // max(runners, 1), progress_bar=False,
                         ppo={"n_steps": N_STEPS})
    sample = ppo_module.synchronous_parallel_sample
    sampling_s = [0.0]

    def timed_sample(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return sample(*args, **kwargs)
        finally:
            sampling_s[0] += time.perf_counter() - start

    algo = build_algorithm(config)
    ppo_module.synchronous_parallel_sample = timed_sample
    try:
        first = algo.train()
        sampling_s[0] = 0.0
        start = time.perf_counter()
        for _ in range(iterations):
            result = algo.train()
        wall = time.perf_counter() - start
    finally:
        ppo_module.synchronous_parallel_sample = sample
        algo.stop()
    agent_steps = (result["num_env_steps_sampled_lifetime"]
                   - first["num_env_steps_sampled_lifetime"]) * N_AGENTS
    return {"agent_steps_per_s": agent_steps / wall,
            "sampling_agent_steps_per_s_per_runner":
                agent_steps / sampling_s[0] / max(runners, 1),
            "serial_agent_steps_per_s": agent_steps / (wall - sampling_s[0])}


def cluster_estimate(sampling_per_runner: float, serial: float) -> list[dict[str, float]]:
    """Agent-steps/s with K env runners: sampling in parallel, then the serial part."""
    return [{"env_runners": k,
             "agent_steps_per_s": 1.0 / (1.0 / (k * sampling_per_runner) + 1.0 / serial)}
            for k in CLUSTER_SIZES]


def markdown(report: dict[str, Any]) -> str:
    """The tables of ``docs/training.md``'s throughput section."""
    lines = ["| backend | env runners | env copies | agent-steps/s (median) | runs |",
             "|---|---|---|---|---|"]
    for entry in report["configurations"].values():
        runners = "-" if entry["env_runners"] is None else entry["env_runners"]
        lines.append(f"| {entry['backend']} | {runners} | {COPIES} | "
                     f"{entry['median_agent_steps_per_s']:.0f} | "
                     f"{', '.join(f'{v:.0f}' for v in entry['agent_steps_per_s'])} |")
    one = report["configurations"]["rllib-1"]
    lines += ["", f"RLlib with one env runner: sampling {one['median_sampling']:.0f} "
              f"agent-steps/s in the sampling phase, the rest of an iteration (learner "
              f"update, weight sync, metrics) {one['median_serial']:.0f} agent-steps/s "
              f"(medians). Estimate for K env runners, 1 / (1 / (K x sampling) + 1 / serial), "
              f"per round, median over the rounds:",
              "", "| K | agent-steps/s (estimate) |", "|---|---|"]
    lines += [f"| {row['env_runners']} | {row['agent_steps_per_s']:.0f} |"
              for row in report["cluster_estimate"]]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("docs/bench"))
    parser.add_argument("--quick", action="store_true",
                        help="one iteration, one round, one env runner (for the tests; give "
                             "--out a scratch folder)")
    args = parser.parse_args()
    runner_counts = (1,) if args.quick else (0, 1, 2)
    if args.quick:
        args.iterations, args.rounds = 1, 1
    import ray
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore", ShieldWarning)
    warnings.filterwarnings("ignore", message=".*Overriding environment rllib-multi-agent")
    ray.init(address="local", include_dashboard=False, logging_level="WARNING")
    runs: dict[str, list[dict[str, float]]] = {}
    for _ in range(args.rounds):
        runs.setdefault("sb3", []).append(sb3_round(args.iterations))
        for runners in runner_counts:
            runs.setdefault(f"rllib-{runners}", []).append(rllib_round(args.iterations, runners))
        print({name: round(r[-1]["agent_steps_per_s"]) for name, r in runs.items()}, flush=True)
    ray.shutdown()
    configurations = {}
    for name, rounds in runs.items():
        backend, _, runners = name.partition("-")
        entry: dict[str, Any] = {
            "backend": backend, "env_runners": int(runners) if runners else None,
            "agent_steps_per_s": [r["agent_steps_per_s"] for r in rounds],
            "median_agent_steps_per_s": statistics.median(r["agent_steps_per_s"]
                                                          for r in rounds)}
        if backend == "rllib":
            entry["median_sampling"] = statistics.median(
                r["sampling_agent_steps_per_s_per_runner"] for r in rounds)
            entry["median_serial"] = statistics.median(r["serial_agent_steps_per_s"]
                                                       for r in rounds)
        configurations[name] = entry
    one = configurations["rllib-1"]
    report = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "python": platform.python_version(), "ray": ray.__version__,
                          "torch": torch.__version__},
              "iterations": args.iterations, "rounds": args.rounds,
              "agent_steps_per_iteration": N_STEPS * COPIES * N_AGENTS,
              "configurations": configurations,
              "ratio_rllib1_to_sb3": one["median_agent_steps_per_s"]
              / configurations["sb3"]["median_agent_steps_per_s"],
              "cluster_estimate": [
                  {"env_runners": k, "agent_steps_per_s": statistics.median(
                      cluster_estimate(r["sampling_agent_steps_per_s_per_runner"],
                                       r["serial_agent_steps_per_s"])[i]["agent_steps_per_s"]
                      for r in runs["rllib-1"])}
                  for i, k in enumerate(CLUSTER_SIZES)],
              "rounds_rllib1": runs["rllib-1"]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "train_throughput.json").write_text(json.dumps(report, indent=1) + "\n")
    (args.out / "train_throughput.md").write_text(markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    main()
