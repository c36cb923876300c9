"""Env steps per second against the number of robots N on the random field.

Every case is ``parallel_env(scenario="random", n_agents=N, seed=0, shield=..., goal=None)``
stepped with the scenario's leader pull (agent_0 at ``leader_command``, the rest at 0), as
``ccbf bench`` steps it: warm-up steps, then ``--blocks`` timed blocks of about
``--seconds`` each; the median and the range over blocks are reported, with the split of a
step from the env's own ``step_timings`` (physics, shield) and, timed apart after the blocks,
one observation pass and one infos pass (the per-agent dictionaries). The last lines give
t(N_max) / t(N_min) per shield from the same run.

    python scripts/studies/scaling_study.py                      # N = 100, 300, 1000
    python scripts/studies/scaling_study.py --sizes 100 1000 --shields collaborative --blocks 7

The numbers depend on the machine and on what else runs on it: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from ccbf_env.certificates import Certificate, CertificateArrays
from ccbf_env.formation_v0 import parallel_env


def _median_time(fn: Any, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(n_agents: int, shield: str, blocks: int, seconds: float,
            warmup: int) -> dict[str, Any]:
    """One case: steps/s per block and the mean split of a step [ms]."""
    build_start = time.perf_counter()
    env = parallel_env(scenario="random", n_agents=n_agents, seed=0, shield=shield, goal=None,
                       max_cycles=10**9)
    env.reset(seed=0)
    setup_s = time.perf_counter() - build_start
    base = env.unwrapped
    scen = base.scenario
    actions = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    actions["agent_0"] = (scen.leader_command / scen.u_max).astype(np.float32)
    start = time.perf_counter()
    for _ in range(warmup):
        env.step(actions)
    per_step = (time.perf_counter() - start) / max(warmup, 1)
    steps = max(3, round(seconds / max(per_step, 1e-6)))
    rates, physics, shield_s = [], 0.0, 0.0
    for _ in range(blocks):
        start = time.perf_counter()
        for _ in range(steps):
            env.step(actions)
            physics += base.step_timings["physics"]
            shield_s += base.step_timings["shield_total"]
        rates.append(steps / (time.perf_counter() - start))
    n_steps = steps * blocks
    # Timed apart: one observation pass and one infos pass, as a step makes them.
    obs_ms = infos_ms = float("nan")
    if hasattr(base, "_observations"):
        obs_ms = 1e3 * _median_time(base._observations)
    if hasattr(base, "_infos"):
        certs = CertificateArrays.from_certificates([Certificate(mode=shield)] * scen.n_agents)
        infos_ms = 1e3 * _median_time(lambda: base._infos(certs))
    median = statistics.median(rates)
    return {"n": n_agents, "shield": shield, "steps_per_s": median, "min": min(rates),
            "max": max(rates), "step_ms": 1e3 / median, "physics_ms": 1e3 * physics / n_steps,
            "shield_ms": 1e3 * shield_s / n_steps, "obs_ms": obs_ms, "infos_ms": infos_ms,
            "steps": steps, "setup_s": setup_s}


def to_markdown(rows: list[dict[str, Any]]) -> str:
    """The table, then t(N_max) / t(N_min) per shield."""
    lines = ["| shield | N | steps/s median (min-max) | ms/step | physics | shield | "
             "observations | infos | setup s |", "|" + "---|" * 9]
    for r in rows:
        lines.append(
            f"| {r['shield']} | {r['n']} | {r['steps_per_s']:.1f} ({r['min']:.1f}-"
            f"{r['max']:.1f}) | {r['step_ms']:.2f} | {r['physics_ms']:.2f} | "
            f"{r['shield_ms']:.2f} | {r['obs_ms']:.2f} | {r['infos_ms']:.2f} | "
            f"{r['setup_s']:.2f} |")
    lines.append("")
    for shield in dict.fromkeys(r["shield"] for r in rows):
        mine = sorted((r["n"], r["step_ms"]) for r in rows if r["shield"] == shield)
        if len(mine) > 1:
            (n0, t0), (n1, t1) = mine[0], mine[-1]
            lines.append(f"- {shield}: t(N={n1}) / t(N={n0}) = {t1 / t0:.1f} "
                         f"(N ratio {n1 / n0:.0f})")
    return "\n".join(lines)


QUICK_HELP = "a few seconds' run of every part, for the tests (not the documented numbers)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--shields", nargs="+", default=["collaborative", "none"])
    parser.add_argument("--blocks", type=int, default=5, help="timed blocks per case")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of a block [s]")
    parser.add_argument("--warmup", type=int, default=5, help="steps before the blocks")
    parser.add_argument("--quick", action="store_true",
                        help=QUICK_HELP)
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.blocks, args.seconds, args.warmup = [20], 1, 0.05, 1
    rows = []
    for shield in args.shields:
        for n in args.sizes:
            rows.append(measure(n, shield, args.blocks, args.seconds, args.warmup))
            print(f"{shield} N={n}: {rows[-1]['steps_per_s']:.1f} steps/s", flush=True)
    print()
    print(to_markdown(rows))


if __name__ == "__main__":
    main()
