"""The ``ccbf`` command line.

``ccbf rollout`` runs the paper's nominal policy (constant leader pull, followers idle) through
the shield and prints a summary; ``--out DIR`` saves ``summary.json`` (with the resolved
configuration, the version and the seed) and ``--gif`` a rendered ``rollout.gif`` there.
``ccbf demo`` reproduces the paper's demo under every shield (:mod:`ccbf_env.demo`).
``ccbf train`` trains a policy with stable-baselines3, or RLlib with ``--backend rllib``, through
the shield (:mod:`training.config`; torch, SB3 and Ray are imported only when it runs).
``ccbf eval`` compares shields and policies over scenarios and seeds (:mod:`training.evaluate`),
locally or as Ray tasks (``--backend ray``).

Exit codes: 0 success, 2 usage or configuration error (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from ccbf_env import __version__
from ccbf_env.bench import add_bench_parser, bench_command
from ccbf_env.demo import add_demo_parser, demo_command
from ccbf_env.errors import ConfigError, DependencyNotInstalled
from ccbf_env.scenarios import SCENARIOS
from ccbf_env.shield import SHIELD_MODES
from ccbf_env.sim import obstacle_distances, robot_distances
from training.config import add_train_parser, train_command
from training.evaluate import add_eval_parser, eval_command

DEFAULT_OUT = Path("runs/rollout")
GIF_FPS = 25  # frames per second of the written GIF (every k-th control period is drawn)


class _Parser(argparse.ArgumentParser):
    """Prints the full help with the error, then exits with code 2."""

    def error(self, message: str) -> NoReturn:
        self.print_help(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``ccbf`` argument parser with its subcommands."""
    parser = _Parser(prog="ccbf", description="Formation control under a collaborative CBF "
                     "safety shield (Butler, Leung & Pare, arXiv:2311.11156).")
    parser.add_argument("--version", action="version", version=f"ccbf-env {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    rollout = commands.add_parser(
        "rollout", help="run the constant-leader policy and summarise the episode",
        description="Run the paper's nominal policy (leader pull, followers idle) through the "
                    "shield; print steps, contacts and minimum distances.")
    rollout.add_argument("--scenario", default="paper", choices=sorted(SCENARIOS),
                         help="named scenario (default: paper)")
    rollout.add_argument("--shield", default="none", choices=SHIELD_MODES,
                         help="shield mode (default: none)")
    rollout.add_argument("--steps", type=int, default=None,
                         help="control periods to run (default: the scenario's max_cycles)")
    rollout.add_argument("--seed", type=int, default=0, help="reset seed (default: 0)")
    rollout.add_argument("--out", type=Path, default=None,
                         help=f"output directory for summary.json and rollout.gif "
                              f"(default with --gif: {DEFAULT_OUT})")
    rollout.add_argument("--gif", action="store_true", help="render and write rollout.gif")
    add_demo_parser(commands)
    add_bench_parser(commands)
    add_train_parser(commands)
    add_eval_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``ccbf``; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help, --version and usage errors
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        if args.command == "demo":
            return demo_command(args)
        if args.command == "bench":
            return bench_command(args)
        if args.command == "train":
            return train_command(args)
        if args.command == "eval":
            return eval_command(args)
        summary = rollout(scenario=args.scenario, shield=args.shield, steps=args.steps,
                          seed=args.seed, out=args.out, gif=args.gif)
    except (ConfigError, DependencyNotInstalled) as exc:
        print(f"ccbf: error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    return 0


def rollout(scenario: str = "paper", shield: str = "none", steps: int | None = None,
            seed: int = 0, out: Path | None = None, gif: bool = False) -> dict[str, Any]:
    """Run the constant-leader policy for ``steps`` control periods; returns the summary.

    With ``gif`` (or ``out``) the summary is written to ``out/summary.json``; with ``gif`` the
    frames go to ``out/rollout.gif`` at ``GIF_FPS``.
    """
    from ccbf_env.env import FormationEnv
    from policies import ConstantLeaderPolicy

    if steps is not None and steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {steps}")
    if gif:
        imageio = _import_imageio()
        out = DEFAULT_OUT if out is None else out
    env = FormationEnv(scenario=scenario, shield=shield, max_cycles=steps,
                       render_mode="rgb_array" if gif else None)
    scen = env.scenario
    policy = ConstantLeaderPolicy(scen)
    frame_stride = max(1, round(1.0 / (scen.dt * GIF_FPS)))
    observations, _ = env.reset(seed=seed)
    frames = [env.render()] if gif else []
    min_obstacle_margin = np.inf
    min_robot_distance = np.inf
    certified_steps = 0
    total_reward = 0.0
    n_steps = 0
    terminated = False
    while env.agents:
        observations, rewards, terminations, _, infos = env.step(policy(observations))
        n_steps += 1
        positions = env.sim.positions
        if scen.n_obstacles:
            margins = obstacle_distances(positions, scen.obstacles) - scen.obstacles[:, 2]
            min_obstacle_margin = min(min_obstacle_margin, float(margins.min()))
        if scen.n_agents > 1:
            min_robot_distance = min(min_robot_distance, float(robot_distances(positions).min()))
        certified_steps += all(info["certificate"]["certified"] for info in infos.values())
        total_reward += rewards["agent_0"]
        terminated = terminations["agent_0"]
        if gif and n_steps % frame_stride == 0:
            frames.append(env.render())
    env.close()
    summary: dict[str, Any] = {
        "version": __version__,
        "config": {"scenario": scenario, "shield": shield, "steps": steps, "seed": seed},
        "steps": n_steps,
        "time_s": n_steps * scen.dt,
        "goal_reached": bool(terminated),
        "return": total_reward,
        "contacts_robot_obstacle": env.sim.obstacle_contacts_total,
        "contacts_robot_robot": env.sim.robot_contacts_total,
        "min_obstacle_margin_m": _finite_or_none(min_obstacle_margin),
        "min_robot_distance_m": _finite_or_none(min_robot_distance),
        "agent_safety_distance_m": scen.agent_safety_distance,
        "certified_steps": certified_steps,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if gif:
            gif_path = out / "rollout.gif"
            imageio.imwrite(gif_path, np.stack(frames), duration=1000.0 / GIF_FPS, loop=0)
            summary["gif"] = str(gif_path)
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    """The rollout summary as a few human-readable lines."""
    config = summary["config"]
    lines = [
        f"scenario {config['scenario']}, shield {config['shield']}: {summary['steps']} steps "
        f"({summary['time_s']:.2f} s), goal reached: {summary['goal_reached']}, "
        f"return {summary['return']:.3f}",
        f"contacts: {summary['contacts_robot_obstacle']} robot-obstacle, "
        f"{summary['contacts_robot_robot']} robot-robot; certified steps: "
        f"{summary['certified_steps']}",
    ]
    margin = summary["min_obstacle_margin_m"]
    if margin is not None:
        lines.append(f"min distance to obstacles minus safety distance r_io: {margin:.4f} m "
                     f"({'violated' if margin < 0 else 'kept'})")
    distance = summary["min_robot_distance_m"]
    if distance is not None:
        lines.append(f"min distance between robots: {distance:.4f} m (safety distance "
                     f"{summary['agent_safety_distance_m']} m)")
    if "gif" in summary:
        lines.append(f"wrote {summary['gif']}")
    return "\n".join(lines)


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _import_imageio() -> Any:
    try:
        import imageio.v3 as imageio
    except ImportError as exc:
        raise DependencyNotInstalled(
            'writing a GIF needs imageio: pip install "ccbf-env[render]"') from exc
    return imageio


if __name__ == "__main__":
    sys.exit(main())
