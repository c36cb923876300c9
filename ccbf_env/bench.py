"""``ccbf bench``: env steps per second, the split of a step, and solver share, per shield and N.

Every case runs the PettingZoo env with the scenario's nominal leader pull: warm-up steps, then
``repeats`` timed blocks of ``steps`` steps; the median and the spread (min-max over blocks) of
steps/s are reported. Within the timed blocks the env's physics step, the shield, the shield's
row construction and every solver call are timed by wrapping them (the wrappers cost about a
microsecond per call); the rest of a step is observation, reward and infos.

    ccbf bench --quick --out bench-out
    python -m ccbf_env.bench --out bench-out

Writes ``bench.json`` (one row per case plus machine information), ``bench.md`` and
``bench_scaling.png`` (time per step vs N, log-log; needs the ``render`` extra).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_env.cbf import constraints, qp
from ccbf_env.errors import DependencyNotInstalled
from ccbf_env.formation_v0 import parallel_env
from ccbf_env.shield import SHIELD_MODES

FULL_SIZES = (3, 10, 30, 100)
QUICK_SIZES = (3, 10)


class _Clock:
    """Accumulates wall time and calls of one wrapped function."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.calls = 0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start
                self.calls += 1
        return timed


@contextmanager
def _instrumented(env: Any) -> Iterator[dict[str, _Clock]]:
    """Time physics, shield, row construction and solver calls of ``env`` while inside."""
    clocks = {name: _Clock() for name in ("physics", "shield", "rows", "solver")}
    solve, build = qp._solve, constraints.ConstraintBuilder.build
    env.sim.step = clocks["physics"].wrap(env.sim.step)
    env.shield.filter = clocks["shield"].wrap(env.shield.filter)
    qp._solve = clocks["solver"].wrap(solve)
    constraints.ConstraintBuilder.build = clocks["rows"].wrap(build)  # type: ignore[method-assign]
    try:
        yield clocks
    finally:
        qp._solve = solve
        constraints.ConstraintBuilder.build = build  # type: ignore[method-assign]
        del env.sim.step, env.shield.filter


def _case_env(scenario: str, n_agents: int | None, shield: str) -> Any:
    overrides: dict[str, Any] = {"goal": None}  # never terminate inside a timed block
    if n_agents is not None:
        overrides.update(n_agents=n_agents, seed=0)
    return parallel_env(scenario=scenario, shield=shield, max_cycles=10**9, **overrides)


def run_case(scenario: str, n_agents: int | None, shield: str, steps: int, repeats: int,
             warmup: int) -> dict[str, Any]:
    """Measure one (scenario, N, shield) case; see the module docstring."""
    env = _case_env(scenario, n_agents, shield)
    env.reset(seed=0)
    scen = env.unwrapped.scenario
    actions = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    actions["agent_0"] = (scen.leader_command / scen.u_max).astype(np.float32)
    for _ in range(warmup):
        env.step(actions)
    rates = []
    with _instrumented(env) as clocks:
        start_total = time.perf_counter()
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(steps):
                env.step(actions)
            rates.append(steps / (time.perf_counter() - start))
        total = time.perf_counter() - start_total
    n_steps = steps * repeats
    per_step_us = {name: 1e6 * c.seconds / n_steps for name, c in clocks.items()}
    shield_us = per_step_us["shield"]
    return {
        "scenario": scenario, "n_agents": scen.n_agents, "n_obstacles": scen.n_obstacles,
        "sensing_radius": scen.sensing_radius, "shield": shield,
        "steps_per_s_median": float(np.median(rates)), "steps_per_s_min": float(min(rates)),
        "steps_per_s_max": float(max(rates)), "step_us": 1e6 * total / n_steps,
        "physics_us": per_step_us["physics"], "shield_us": shield_us,
        "shield_rows_us": per_step_us["rows"], "shield_solver_us": per_step_us["solver"],
        "shield_rounds_us": max(shield_us - per_step_us["rows"] - per_step_us["solver"], 0.0),
        "obs_reward_us": max(1e6 * total / n_steps - shield_us - per_step_us["physics"], 0.0),
        "solver_calls_per_step": clocks["solver"].calls / n_steps,
        "solver_share_of_shield": per_step_us["solver"] / shield_us if shield_us else 0.0,
        "shield_over_solver": shield_us / per_step_us["solver"] if per_step_us["solver"]
        else None,
        "steps": steps, "repeats": repeats,
    }


def machine_info() -> dict[str, Any]:
    """CPU model, cores and the versions that decide the numbers."""
    import pymunk
    import qpsolvers

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    from importlib.metadata import version

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "pymunk": pymunk.version, "qpsolvers": qpsolvers.__version__,
            "daqp": version("daqp"), "platform": platform.platform()}


def cases(quick: bool) -> list[tuple[str, int | None]]:
    """(scenario, N) pairs: the paper demo, then random fields at fixed density."""
    return [("paper", None)] + [("random", n) for n in (QUICK_SIZES if quick else FULL_SIZES)]


def _steps_for(n_agents: int | None, quick: bool) -> tuple[int, int, int]:
    """(steps per block, blocks, warm-up) sized so a case takes a few seconds."""
    n = n_agents or 3
    steps = 300 if n <= 10 else (100 if n <= 30 else 30)
    return (steps // 2 if quick else steps), (3 if quick else 5), max(steps // 5, 5)


def to_markdown(rows: list[dict[str, Any]], machine: dict[str, Any]) -> str:
    head = ("| scenario | N | shield | steps/s (median, min-max) | step us | physics | shield | "
            "rows | solver | rounds | obs+reward | solver calls/step | shield/solver |")
    lines = [f"Machine: {machine['cpu']}, {machine['cores']} cores, Python {machine['python']}, "
             f"numpy {machine['numpy']}, pymunk {machine['pymunk']}, daqp {machine['daqp']}.", "",
             "Times are microseconds per env step (means over the timed blocks).", "", head,
             "|" + "---|" * 13]
    for r in rows:
        ratio = "-" if r["shield_over_solver"] is None else f"{r['shield_over_solver']:.1f}"
        lines.append(
            f"| {r['scenario']} | {r['n_agents']} | {r['shield']} | "
            f"{r['steps_per_s_median']:.0f} ({r['steps_per_s_min']:.0f}-"
            f"{r['steps_per_s_max']:.0f}) | {r['step_us']:.0f} | {r['physics_us']:.0f} | "
            f"{r['shield_us']:.0f} | {r['shield_rows_us']:.0f} | {r['shield_solver_us']:.0f} | "
            f"{r['shield_rounds_us']:.0f} | {r['obs_reward_us']:.0f} | "
            f"{r['solver_calls_per_step']:.2f} | {ratio} |")
    return "\n".join(lines) + "\n"


def plot_scaling(rows: list[dict[str, Any]], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise DependencyNotInstalled(
            'the scaling plot needs matplotlib: pip install "ccbf-env[render]"') from exc
    fig, ax = plt.subplots(figsize=(6, 4))
    plotted = False
    for shield in SHIELD_MODES:
        pts = sorted((r["n_agents"], r["step_us"] / 1e3) for r in rows
                     if r["scenario"] == "random" and r["shield"] == shield)
        if pts:
            ax.loglog(*zip(*pts, strict=True), marker="o", label=shield)
            plotted = True
    ax.set_xlabel("robots N (random field, fixed density and sensing radius)")
    ax.set_ylabel("time per env step [ms]")
    ax.grid(True, which="both", alpha=0.3)
    if plotted:
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no random-field cases in this run", ha="center",
                transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_bench(out_dir: str | Path = "bench-out", quick: bool = False,
              shields: tuple[str, ...] = SHIELD_MODES, progress: bool = True) -> list[dict]:
    """Run every case, write bench.json, bench.md and bench_scaling.png; return the rows."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    todo = [(s, n, sh) for s, n in cases(quick) for sh in shields]
    for k, (scenario, n, shield) in enumerate(todo, 1):
        steps, repeats, warmup = _steps_for(n, quick)
        row = run_case(scenario, n, shield, steps, repeats, warmup)
        rows.append(row)
        if progress:
            print(f"ccbf bench [{k}/{len(todo)}] {scenario} N={row['n_agents']} {shield}: "
                  f"{row['steps_per_s_median']:.0f} steps/s", flush=True)
    machine = machine_info()
    (out / "bench.json").write_text(json.dumps({"machine": machine, "cases": rows}, indent=2))
    (out / "bench.md").write_text(to_markdown(rows, machine))
    plot_scaling(rows, out / "bench_scaling.png")
    return rows


def add_bench_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``ccbf bench`` on the CLI's subparsers."""
    parser = subparsers.add_parser("bench", help="measure env and shield speed",
                                   description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 3 and 10 only, shorter blocks")
    parser.add_argument("--out", default="bench-out", help="output folder (default ./bench-out)")
    parser.add_argument("--shield", action="append", choices=SHIELD_MODES, dest="shields",
                        help="shield mode to measure (repeatable; default: all)")
    parser.set_defaults(handler=bench_command)
    return parser


def bench_command(args: argparse.Namespace) -> int:
    rows = run_bench(args.out, quick=args.quick, shields=tuple(args.shields or SHIELD_MODES))
    print(f"wrote {len(rows)} cases to {args.out}/bench.json, bench.md, bench_scaling.png")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ccbf_env.bench")
    sub = parser.add_subparsers()
    add_bench_parser(sub)
    args = parser.parse_args(["bench", *(sys.argv[1:] if argv is None else argv)])
    return int(args.handler(args))


if __name__ == "__main__":
    raise SystemExit(main())
