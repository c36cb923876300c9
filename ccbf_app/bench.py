"""``ccbf bench``: env steps per second, the split of a step, and solver share, per shield and N
(the timing of one case is :mod:`ccbf_env.bench`'s; the cases, the peers, the tables and the
plots are here).

Two more kinds of row share our rows' table (``batch`` says how many envs one ``step`` call
advances; agent-steps/s = steps/s x agents x batch):

- batched cases (``env`` ``ccbf-vec``): K formations stepped together through
  ``gymnasium.make_vec`` (:func:`ccbf_env.bench.run_batched_case`; ``--batch K`` picks the K);
- with ``--peers`` (the ``peers`` extra), MPE2's ``simple_spread_v4`` and
  ``simple_formation_v2`` parallel envs and VMAS's ``navigation`` (one env and batched, CPU),
  N = 3, random actions sampled before the timed blocks, VMAS on one torch thread (as every
  other row runs on one). They are imported here only, and only then; their split columns are
  blank.

    ccbf bench --quick --out bench-out
    ccbf bench --peers --quick

(:func:`run_bench` runs the same from Python). Writes ``bench.json`` (one row per case plus
machine information), ``bench.md`` and ``bench_scaling.png`` (time per step vs N, log-log, and
agent-steps/s vs batch size when batched cases ran; needs the ``render`` extra).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_app.cli import integer
from ccbf_env.bench import other_row, run_batched_case, run_case, time_blocks
from ccbf_env.cbf.config import SHIELD_MODES
from ccbf_env.errors import missing_dependency
from ccbf_env.plotting import new_figure

FULL_SIZES = (3, 10, 30, 100, 1000)
QUICK_SIZES = (3, 10)
# Robots up to which a mode's default bench cases run (beyond, one case takes minutes: the
# distributed shield's rounds, the centralized QP's dense (rows, 2N) matrix).
MAX_N = {"distributed": 10, "centralized": 100}

BATCH_SIZES = (1, 64)  # K of the default batched cases
BATCH_SCENARIO = "paper"
BATCH_SHIELDS = ("none", "collaborative")

PEER_N = 3  # robots / agents of every peer case
PEER_BATCH = 256  # VMAS's batched case: envs per step call, CPU
ACTION_POOL = 64  # pre-sampled actions per peer case, cycled through
# torch's CPU threads in the VMAS cases: one, as every other row (our env and MPE2 run on one
# thread); torch's default (one per core) collapses when anything else shares the cores.
VMAS_TORCH_THREADS = 1
PEER_PACKAGES = {"mpe2": "MPE2", "vmas": "VMAS"}


@dataclass(frozen=True)
class PeerCase:
    """One peer row: ``package``'s ``scenario`` with ``batch`` envs per step call."""

    package: str
    scenario: str
    batch: int = 1


PEER_CASES = (PeerCase("mpe2", "simple_spread_v4"), PeerCase("mpe2", "simple_formation_v2"),
              PeerCase("vmas", "navigation"), PeerCase("vmas", "navigation", PEER_BATCH))


def _import_peer(package: str) -> Any | None:
    """``package`` imported, or None when it is not installed."""
    try:
        return importlib.import_module(package)
    except ImportError:
        return None


def _mpe2_stepper(case: PeerCase, seed: int) -> tuple[Callable[[int], Any], int]:
    module = importlib.import_module(f"mpe2.{case.scenario}")
    env = module.parallel_env(N=PEER_N, max_cycles=10**9, continuous_actions=True)
    env.reset(seed=seed)
    spaces = {agent: env.action_space(agent) for agent in env.possible_agents}
    for i, space in enumerate(spaces.values()):
        space.seed(seed + i)
    pool = [{agent: space.sample() for agent, space in spaces.items()}
            for _ in range(ACTION_POOL)]
    return (lambda i: env.step(pool[i % ACTION_POOL])), len(spaces)


def _vmas_stepper(case: PeerCase, seed: int) -> tuple[Callable[[int], Any], int]:
    import torch
    import vmas

    env = vmas.make_env(case.scenario, num_envs=case.batch, device="cpu",
                        continuous_actions=True, seed=seed, n_agents=PEER_N)
    env.reset()
    generator = torch.Generator().manual_seed(seed)

    def sample(space: Any) -> Any:
        low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
        u = torch.rand((case.batch,) + tuple(space.shape), generator=generator)
        return low + (high - low) * u

    pool = [[sample(space) for space in env.action_space] for _ in range(ACTION_POOL)]
    return (lambda i: env.step(pool[i % ACTION_POOL])), env.n_agents


def run_peer_case(case: PeerCase, steps: int, repeats: int, warmup: int,
                  seed: int = 0) -> dict[str, Any]:
    """Measure one peer case (its package must be installed): random actions, no render."""
    if case.package == "mpe2":
        step, n_agents = _mpe2_stepper(case, seed)
        rates, total = time_blocks(step, steps, repeats, warmup)
        extra = {}
    else:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(VMAS_TORCH_THREADS)
        try:
            step, n_agents = _vmas_stepper(case, seed)
            rates, total = time_blocks(step, steps, repeats, warmup)
        finally:
            torch.set_num_threads(threads)
        extra = {"torch_threads": VMAS_TORCH_THREADS}
    return {**other_row(case.package, case.scenario, None, rates, total, steps, repeats,
                         n_agents, case.batch), **extra}


def peer_cases(report: Callable[[str], None] = print) -> list[PeerCase]:
    """The peer cases whose package is installed. None installed: raise
    :class:`ccbf_env.errors.DependencyNotInstalled` naming the ``peers`` extra; some: ``report``
    one line per package skipped."""
    missing = [p for p in PEER_PACKAGES if _import_peer(p) is None]
    if len(missing) == len(PEER_PACKAGES):
        raise missing_dependency("ccbf bench --peers needs MPE2 and VMAS (mpe2, vmas)", "peers")
    for package in missing:
        names = ", ".join(sorted({c.scenario for c in PEER_CASES if c.package == package}))
        report(f"ccbf bench --peers: {package} is not installed, skipping "
               f"{PEER_PACKAGES[package]} ({names}); install the peers extra to run it")
    return [c for c in PEER_CASES if c.package not in missing]


def machine_info() -> dict[str, Any]:
    """CPU model, cores and the versions that decide the numbers (the peers' too, where
    installed)."""
    import pymunk
    import qpsolvers

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "pymunk": pymunk.version,
            "qpsolvers": qpsolvers.__version__, "daqp": version("daqp"),
            "platform": platform.platform()}
    for package in ("gymnasium", "pettingzoo", *PEER_PACKAGES, "torch"):
        try:
            info[package] = version(package)
        except PackageNotFoundError:
            pass
    return info


def cases(quick: bool) -> list[tuple[str, int | None]]:
    """(scenario, N) pairs: the paper demo, then random fields at fixed density."""
    return [("paper", None)] + [("random", n) for n in (QUICK_SIZES if quick else FULL_SIZES)]


def _steps_for(n_agents: int | None, quick: bool) -> tuple[int, int, int]:
    """(steps per block, blocks, warm-up) sized so a case takes a few seconds."""
    n = n_agents or 3
    steps = 300 if n <= 10 else (100 if n <= 30 else (30 if n <= 100 else 10))
    return (steps // 2 if quick else steps), (3 if quick else 5), max(steps // 5, 5)


def _batch_steps_for(k: int, quick: bool) -> tuple[int, int, int]:
    """(steps per block, blocks, warm-up) of a batched case: fewer step calls as K grows."""
    steps, repeats, warmup = _steps_for(3, quick)
    scale = max(1, int(k ** 0.25))
    return max(steps // scale, 10), repeats, max(warmup // scale, 3)


def _fmt(value: float | None, digits: int = 0) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def batch_speedups(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each batched row (batch K > 1) against the same env, scenario and shield at batch 1 of
    the same run: env-steps/s of K envs per call over env-steps/s of one env per call (the
    rate of K single envs stepped in turn)."""
    single = {(r["env"], r["scenario"], r["shield"]): r for r in rows if r["batch"] == 1}
    out = []
    for r in rows:
        ref = single.get((r["env"], r["scenario"], r["shield"]))
        if r["batch"] > 1 and ref is not None:
            # ccbf-vec also against our PettingZoo env of the same scenario and shield
            pz = (single.get(("ccbf", r["scenario"], r["shield"])) if r["env"] == "ccbf-vec"
                  else None)
            out.append({"env": r["env"], "scenario": r["scenario"], "shield": r["shield"],
                        "batch": r["batch"], "env_steps_per_s": r["env_steps_per_s"],
                        "single_env_steps_per_s": ref["env_steps_per_s"],
                        "speedup": r["env_steps_per_s"] / ref["env_steps_per_s"],
                        "speedup_over_pettingzoo": (None if pz is None else
                                                    r["env_steps_per_s"] / pz["env_steps_per_s"])})
    return out


def to_markdown(rows: list[dict[str, Any]], machine: dict[str, Any]) -> str:
    """``bench.md``: the machine and one table row per case (ours, batched and peers')."""
    head = ("| env | scenario | N | shield | batch | steps/s (median, min-max) | agent-steps/s | "
            "step us | physics | shield | rows | solve | other | obs+reward | shield/solve |")
    peers = ", ".join(f"{p} {machine[p]}" for p in (*PEER_PACKAGES, "torch")
                      if p in machine and any(r["env"] in PEER_PACKAGES for r in rows))
    lines = [f"Machine: {machine['cpu']}, {machine['cores']} cores, Python {machine['python']}, "
             f"numpy {machine['numpy']}, pymunk {machine['pymunk']}, daqp {machine['daqp']}"
             + (f"; {peers}" if peers else "") + ".", "",
             "steps/s counts step calls; each advances `batch` envs (agent-steps/s = steps/s x "
             "N x batch). Times are microseconds per step call (means over the timed blocks); "
             "the shield's split (rows, solve, other) is its own ShieldOutput.timings, blank "
             "for batched and peer rows." + (
                 f" VMAS runs on {VMAS_TORCH_THREADS} torch CPU thread(s)."
                 if any(r["env"] == "vmas" for r in rows) else ""), "", head, "|" + "---|" * 15]
    for r in rows:
        ratio = "-" if r["env"] == "ccbf" and r["shield_over_solve"] is None else _fmt(
            r["shield_over_solve"], 1)
        lines.append(
            f"| {r['env']} | {r['scenario']} | {r['n_agents']} | {r['shield'] or '-'} | "
            f"{r['batch']} | {r['steps_per_s_median']:.0f} ({r['steps_per_s_min']:.0f}-"
            f"{r['steps_per_s_max']:.0f}) | {r['agent_steps_per_s']:.0f} | {r['step_us']:.0f} | "
            f"{_fmt(r['physics_us'])} | {_fmt(r['shield_us'])} | {_fmt(r['shield_rows_us'])} | "
            f"{_fmt(r['shield_solve_us'])} | {_fmt(r['shield_other_us'])} | "
            f"{_fmt(r['obs_reward_us'])} | {ratio} |")
    growth = scaling_ratios(rows)
    if growth:
        lines += ["", "Time per step against N on the random field, same run (10x the robots "
                  "is 10x the work at fixed density):", ""]
        lines += [f"- {g['shield']}: t(N={g['n_large']}) / t(N={g['n_small']}) = "
                  f"{g['ratio']:.1f}" for g in growth]
    speedups = batch_speedups(rows)
    if speedups:
        lines += ["", "Batched against one env per step call of the same env (K single envs "
                  "stepped in turn), same run: env-steps/s; ccbf-vec also against the PettingZoo "
                  "env (ccbf rows).", "",
                  "| env | scenario | shield | batch K | K envs per call | 1 env per call | "
                  "ratio | ratio to PettingZoo env |", "|" + "---|" * 8]
        lines += [f"| {s['env']} | {s['scenario']} | {s['shield'] or '-'} | {s['batch']} | "
                  f"{s['env_steps_per_s']:.0f} | {s['single_env_steps_per_s']:.0f} | "
                  f"{s['speedup']:.1f}x | "
                  + ("" if s["speedup_over_pettingzoo"] is None
                     else f"{s['speedup_over_pettingzoo']:.1f}x") + " |" for s in speedups]
    return "\n".join(lines) + "\n"


def scaling_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per shield, the time per step at the largest random-field N over that at N = 100 (the
    smallest N above 10 if 100 did not run); empty without two such sizes."""
    out = []
    for shield in SHIELD_MODES:
        times = {r["n_agents"]: r["step_us"] for r in rows if r["env"] == "ccbf"
                 and r["scenario"] == "random" and r["shield"] == shield}
        small = 100 if 100 in times else min((n for n in times if n > 10), default=None)
        large = max(times, default=None)
        if small is not None and large is not None and large > small:
            out.append({"shield": shield, "n_small": small, "n_large": large,
                        "ratio": times[large] / times[small]})
    return out


def plot_scaling(rows: list[dict[str, Any]], path: Path) -> None:
    """``bench_scaling.png``: time per env step against N on the random fields, log-log; beside
    it, when batched cases ran, agent-steps/s against the batch size."""
    groups: dict[tuple[str, str, str | None], list[tuple[int, float]]] = {}
    for r in rows:
        if r["env"] != "ccbf":
            groups.setdefault((r["env"], r["scenario"], r["shield"]), []).append(
                (r["batch"], r["agent_steps_per_s"]))
    batched = {key: sorted(pts) for key, pts in groups.items() if max(pts)[0] > 1}
    fig = new_figure(figsize=(11, 4) if batched else (6, 4))
    axes = fig.subplots(1, 2 if batched else 1, squeeze=False)[0]
    ax = axes[0]
    plotted = False
    for shield in SHIELD_MODES:
        pts = sorted((r["n_agents"], r["step_us"] / 1e3) for r in rows
                     if r["env"] == "ccbf" and r["scenario"] == "random"
                     and r["shield"] == shield)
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
    if batched:
        ax = axes[1]
        for (env, scenario, shield), pts in batched.items():
            label = f"{env} {scenario}" + (f" {shield}" if shield else "")
            ax.loglog(*zip(*pts, strict=True), marker="o", label=label)
        ax.set_xlabel("batch size (envs per step call)")
        ax.set_ylabel("agent-steps/s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def bench_cases(quick: bool, shields: tuple[str, ...] | None = None,
                ) -> list[tuple[str, int | None, str]]:
    """(scenario, N, shield) of a run. Without ``shields``: every mode, the distributed one up
    to N = 10 and the centralized one up to N = 100 (:data:`MAX_N`; beyond, one of their cases
    takes minutes; name the mode with ``--shield`` to measure it at every N)."""
    chosen = SHIELD_MODES if shields is None else shields
    return [(s, n, sh) for s, n in cases(quick) for sh in chosen
            if shields is not None or (n or 3) <= MAX_N.get(sh, 10**9)]


def batch_cases(shields: tuple[str, ...] | None = None,
                sizes: tuple[int, ...] | None = None) -> list[tuple[str, str, int]]:
    """(scenario, shield, K) of the batched cases: the paper scenario, :data:`BATCH_SHIELDS`
    (or ``shields``) x :data:`BATCH_SIZES` (or ``sizes``)."""
    return [(BATCH_SCENARIO, sh, k) for sh in (shields or BATCH_SHIELDS)
            for k in (sizes or BATCH_SIZES)]


def run_bench(out_dir: str | Path = "bench-out", quick: bool = False,
              shields: tuple[str, ...] | None = None, progress: bool = True,
              peers: bool = False, batch_sizes: tuple[int, ...] | None = None) -> list[dict]:
    """Run the cases of :func:`bench_cases`, the batched cases of :func:`batch_cases` and, with
    ``peers``, the installed :data:`PEER_CASES`; write bench.json, bench.md and
    bench_scaling.png; return the rows."""
    say = print if progress else (lambda _: None)
    todo: list[Callable[[], dict[str, Any]]] = []
    peer_todo = peer_cases(say) if peers else []  # before any timing: fail fast
    for scenario, n, shield in bench_cases(quick, shields):
        todo.append(lambda s=scenario, n=n, sh=shield: run_case(s, n, sh, *_steps_for(n, quick)))
    for scenario, shield, k in batch_cases(shields, batch_sizes):
        todo.append(lambda s=scenario, sh=shield, k=k:
                    run_batched_case(s, sh, k, *_batch_steps_for(k, quick)))
    for case in peer_todo:
        todo.append(lambda c=case: run_peer_case(c, *_steps_for(PEER_N, quick)))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, run in enumerate(todo, 1):
        row = run()
        rows.append(row)
        say(f"ccbf bench [{i}/{len(todo)}] {row['env']} {row['scenario']} N={row['n_agents']} "
            f"{row['shield'] or '-'} batch={row['batch']}: {row['steps_per_s_median']:.0f} "
            f"steps/s, {row['agent_steps_per_s']:.0f} agent-steps/s")
    machine = machine_info()
    (out / "bench.json").write_text(json.dumps(
        {"machine": machine, "cases": rows, "batch_speedups": batch_speedups(rows),
         "scaling_ratios": scaling_ratios(rows)}, indent=2))
    (out / "bench.md").write_text(to_markdown(rows, machine))
    plot_scaling(rows, out / "bench_scaling.png")
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ccbf bench`` (run them with :func:`command`)."""
    parser.description = ("Measure env steps per second, the split of a step and the solver "
                          "share, per shield and N.")
    parser.add_argument("--quick", action="store_true", help="N = 3 and 10 only, shorter blocks")
    parser.add_argument("--out", default="bench-out", metavar="DIR",
                        help="output folder (default ./bench-out)")
    parser.add_argument("--shield", action="append", choices=SHIELD_MODES, dest="shields",
                        metavar="MODE",
                        help="shield mode to measure, among " + ", ".join(SHIELD_MODES)
                        + " (repeatable; default: all, the distributed one up to N = "
                        f"{MAX_N['distributed']} and the centralized one up to N = "
                        f"{MAX_N['centralized']})")
    parser.add_argument("--peers", action="store_true",
                        help="also run MPE2 simple_spread_v4 and simple_formation_v2 and VMAS "
                             f"navigation (1 and {PEER_BATCH} envs, CPU), N = "
                             f"{PEER_N}, in the same table (the peers extra)")
    parser.add_argument("--batch", action="append", type=integer(1), dest="batch_sizes",
                        metavar="K",
                        help="batch size of the batched cases (repeatable; default "
                             f"{', '.join(map(str, BATCH_SIZES))})")


def command(args: argparse.Namespace) -> int:
    """Run ``ccbf bench`` from parsed arguments; return 0."""
    shields = tuple(args.shields) if args.shields else None
    batch_sizes = tuple(args.batch_sizes) if getattr(args, "batch_sizes", None) else None
    rows = run_bench(args.out, quick=args.quick, shields=shields,
                           peers=getattr(args, "peers", False), batch_sizes=batch_sizes)
    print(f"wrote {len(rows)} cases to {args.out}/bench.json, bench.md, bench_scaling.png")
    return 0
