"""``ccbf rollout``: the paper's nominal policy through the shield, summarised.

The constant leader pull (:class:`policies.ConstantLeaderPolicy`; followers idle) runs one
episode through the episode runner; the summary (steps, contacts, the smallest margins) is
printed, ``--out DIR`` saves it as ``summary.json`` (with the resolved configuration, the
version and the seed) and ``--gif`` a rendered ``rollout.gif`` there. ``--scenario`` takes a
spec as ``ccbf eval`` does (``paper:N=5:shape=line``); the shield is the collaborative one
unless ``--shield`` says otherwise (``none`` is the unfiltered baseline). ``--shield`` takes the
run names of ``ccbf demo`` (:data:`ccbf_app.demo.runs.DEMO_RUNS`: a shield mode, or
``collaborative_paper_literal`` and ``collaborative_input_aware``, the collaborative shield with
that preset); ``--shield-config PRESET`` starts any other shield from a preset, as in
``ccbf eval``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_app.cli import integer
from ccbf_app.demo.runs import DEMO_RUNS
from ccbf_app.evaluate import parse_scenario_option
from ccbf_env import __version__
from ccbf_env.cbf.config import PRESETS
from ccbf_env.errors import ConfigError, missing_dependency
from ccbf_env.formation_v0 import parallel_env
from ccbf_env.metrics import (
    closest_robot_distances,
    episode_return,
    finite_or_none,
    obstacle_margins,
)
from ccbf_env.runner import Step, run_episode
from policies import ConstantLeaderPolicy

ROLLOUT_OUT = Path("runs/rollout")  # the output folder with --gif and no --out
GIF_FPS = 25  # frames per second of the written GIF (every k-th control period is drawn)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ccbf rollout`` (run them with :func:`command`)."""
    parser.description = ("Run the paper's nominal policy (leader pull, followers idle) "
                          "through the shield; print steps, contacts and minimum distances.")
    parser.add_argument("--scenario", default="paper", metavar="SPEC",
                        help="a named scenario with overrides, NAME[:KEY=VALUE...] as in ccbf "
                             "eval (paper, random:N=5, tow_help:shape=line; default: paper)")
    parser.add_argument("--shield", default="collaborative", choices=list(DEMO_RUNS),
                        metavar="MODE", help="shield, among " + ", ".join(DEMO_RUNS) + " (the "
                        "run names of ccbf demo; none is the unfiltered baseline; default: "
                        "collaborative)")
    parser.add_argument("--shield-config", default=None, choices=sorted(PRESETS),
                        metavar="PRESET", help="start the shield from a ShieldConfig preset, "
                        "among " + ", ".join(sorted(PRESETS)) + " (default: the mode's own)")
    parser.add_argument("--steps", type=integer(1), default=None, metavar="N",
                        help="control periods to run (default: the scenario's max_cycles)")
    parser.add_argument("--seed", type=integer(0), default=0, metavar="S",
                        help="reset seed (default: 0)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help=f"output directory for summary.json and rollout.gif "
                             f"(default with --gif: {ROLLOUT_OUT})")
    parser.add_argument("--gif", action="store_true", help="render and write rollout.gif")


def command(args: argparse.Namespace) -> int:
    """Run ``ccbf rollout`` from parsed arguments; print the summary; return 0."""
    summary = rollout(scenario=args.scenario, shield=args.shield,
                      shield_config=args.shield_config, steps=args.steps, seed=args.seed,
                      out=args.out, gif=args.gif)
    print(format_summary(summary))
    out = output_folder(args.out, args.gif)
    if out is not None:
        print(f"wrote summary.json{' and ' + summary['gif'] if args.gif else ''} in {out}")
    return 0


def output_folder(out: Path | None, gif: bool) -> Path | None:
    """Where the rollout writes: ``out``, or :data:`ROLLOUT_OUT` for a GIF; None: nowhere."""
    return ROLLOUT_OUT if out is None and gif else out


def rollout(scenario: str = "paper", shield: str = "collaborative",
            shield_config: str | None = None, steps: int | None = None, seed: int = 0,
            out: Path | None = None, gif: bool = False) -> dict[str, Any]:
    """Run the constant-leader policy for ``steps`` control periods; returns the summary.

    ``scenario`` is a spec (``NAME[:KEY=VALUE...]``), ``shield`` a run name of ``ccbf demo``
    (a key of :data:`~ccbf_app.demo.runs.DEMO_RUNS`), ``shield_config`` a preset name or None.
    With ``gif`` (or ``out``) the summary is written to ``out/summary.json``; with ``gif`` the
    frames go to ``out/rollout.gif`` at ``GIF_FPS`` (named in the summary relative to
    ``out``). ``goal_reached`` is None when the scenario has no goal.

    Raises
    ------
    ConfigError
        If ``steps`` is below 1, the scenario spec or the shield is unknown, or ``shield``
        names a preset and ``shield_config`` another.
    """
    if steps is not None and steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {steps}")
    mode, preset = shield_run(shield, shield_config)
    name, overrides = parse_scenario_option(scenario)
    if gif:
        imageio = _import_imageio()
    out = output_folder(out, gif)
    env = parallel_env(scenario=name, shield=mode, shield_config=preset, max_cycles=steps,
                       render_mode="rgb_array" if gif else None, **overrides)
    scen = env.scenario
    frame_stride = max(1, round(1.0 / (scen.dt * GIF_FPS)))
    frames = []

    def draw(step: Step) -> None:
        if gif and step.t % frame_stride == 0:
            frames.append(env.render())

    record = run_episode(env, ConstantLeaderPolicy(scen), seed=seed, on_step=draw)
    env.close()
    after_start = record.positions[1:]
    summary: dict[str, Any] = {
        "version": __version__,
        "config": {"scenario": scenario, "shield": shield, "shield_config": preset,
                   "steps": steps, "seed": seed},
        "steps": record.steps,
        "time_s": record.steps * scen.dt,
        "goal_reached": None if scen.goal is None else record.terminated,
        "return": episode_return(record.rewards),
        "contacts_robot_obstacle": env.sim.obstacle_contacts_total,
        "contacts_robot_robot": env.sim.robot_contacts_total,
        "min_obstacle_margin_m": finite_or_none(
            obstacle_margins(after_start, scen.obstacles).min()),
        "min_robot_distance_m": finite_or_none(closest_robot_distances(after_start).min()),
        "agent_safety_distance_m": scen.agent_safety_distance,
        "certified_steps": int(np.count_nonzero(record.certified.all(axis=1))),
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if gif:
            gif_path = out / "rollout.gif"
            imageio.imwrite(gif_path, np.stack(frames), duration=1000.0 / GIF_FPS, loop=0)
            summary["gif"] = gif_path.name  # relative to out, where summary.json is
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def shield_run(shield: str, shield_config: str | None) -> tuple[str, str | None]:
    """The shield mode and preset of ``ccbf rollout --shield MODE [--shield-config PRESET]``.

    Raises
    ------
    ConfigError
        If ``shield`` is not a run name, or names a preset other than ``shield_config``.
    """
    if shield not in DEMO_RUNS:
        raise ConfigError(f"--shield must be one of {list(DEMO_RUNS)}, got {shield!r}")
    mode, preset = DEMO_RUNS[shield]
    if preset is not None and shield_config not in (None, preset):
        raise ConfigError(f"--shield {shield} is the {mode} shield with the {preset} preset; "
                          f"--shield-config {shield_config} asks for another (give one of them)")
    return mode, preset if shield_config is None else shield_config


def format_summary(summary: dict[str, Any]) -> str:
    """The rollout summary as a few human-readable lines."""
    config = summary["config"]
    goal = "the scenario has no goal" if summary["goal_reached"] is None else \
        f"goal reached: {summary['goal_reached']}"
    shield = config["shield"]
    if config["shield_config"] not in (None, DEMO_RUNS[shield][1]):
        shield += f" ({config['shield_config']} preset)"
    lines = [
        f"scenario {config['scenario']}, shield {shield}: {summary['steps']} steps "
        f"({summary['time_s']:.2f} s), {goal}, return {summary['return']:.3f}",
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
    return "\n".join(lines)


def _import_imageio() -> Any:
    try:
        import imageio.v3 as imageio
    except ImportError as exc:
        raise missing_dependency("writing a GIF needs imageio", "render") from exc
    return imageio
