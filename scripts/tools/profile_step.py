"""Where the time of an env step goes: cProfile of N steps, the top functions by own time.

    python scripts/tools/profile_step.py --scenario paper --shield collaborative --steps 1300
    python scripts/tools/profile_step.py --scenario random --n-agents 30 --steps 300
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import warnings

import numpy as np

from ccbf_env import ShieldWarning, formation_v0


def profile(scenario: str, shield: str, steps: int, n_agents: int | None, top: int) -> str:
    kwargs = {} if n_agents is None else {"n_agents": n_agents, "seed": 0}
    env = formation_v0.parallel_env(scenario=scenario, shield=shield, max_cycles=10**9,
                                    goal=None, **kwargs)
    env.reset(seed=0)
    scen = env.unwrapped.scenario
    actions = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    actions["agent_0"] = (scen.leader_command / scen.u_max).astype(np.float32)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        env.step(actions)
    prof.disable()
    out = io.StringIO()
    stats = pstats.Stats(prof, stream=out).strip_dirs().sort_stats("tottime")
    stats.print_stats(top)
    lines = [line for line in out.getvalue().splitlines() if line.strip()]
    start = next(i for i, line in enumerate(lines) if "ncalls" in line)
    return "\n".join([lines[0].strip()] + lines[start:])


QUICK_HELP = "a few seconds' run of every part, for the tests (not the documented numbers)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--shield", default="collaborative")
    ap.add_argument("--steps", type=int, default=1300)
    ap.add_argument("--n-agents", type=int, default=None)
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--quick", action="store_true",
                    help=QUICK_HELP)
    args = ap.parse_args()
    if args.quick:
        args.steps = 20
    warnings.simplefilter("ignore", ShieldWarning)
    print(profile(args.scenario, args.shield, args.steps, args.n_agents, args.top))


if __name__ == "__main__":
    main()
