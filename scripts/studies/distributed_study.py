"""The distributed shield against the other modes: convergence, stress rollouts, cost.

Three tables, printed as Markdown (``--out`` also writes them to a file):

1. open loop: on random needs-help states (``ccbf_env.random_states.scattered_state``, kept where
   the centralized QP is feasible and changes a command), from a cold start with the cap at 200:
   the ADMM rounds until the shield reports convergence, and how close its command then is to
   the centralized one;
2. closed loop: every shield mode on the stress scenarios and the paper field with the paper's
   constant-leader policy: smallest distance margin, violation and fallback steps, certified
   fraction, rounds and messages per step, shield ms per step;
3. cost against formation size: random fields of N = 3, 10 and 20 robots with the consensus
   policy, centralized against distributed (ms per step, rounds, messages, safety).

    python scripts/studies/distributed_study.py --states 300 --out docs/bench/distributed.md
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from ccbf_env import SHIELD_MODES, SafetyShield, ShieldConfig, ShieldWarning, formation_v0
from ccbf_env.metrics import episode_metrics
from ccbf_env.random_states import scattered_state
from ccbf_env.runner import run_episode
from policies import ConstantLeaderPolicy, make_policy

STRESS = ("tow_help", "tow_limit", "gate", "paper")
SIZES = (3, 10, 20)


def open_loop(states: int, seed: int) -> str:
    rng = np.random.default_rng(seed)
    config = ShieldConfig(admm_max_rounds=200)
    rounds, errors, converged = [], [], []
    while len(rounds) < states:
        scen, u_nom = scattered_state(rng)
        args = (scen.initial_positions, scen.initial_velocities, u_nom)
        central = SafetyShield(scen, "centralized").filter(*args)
        if not central.certified or not np.abs(central.corrections).max() > 0:
            continue
        out = SafetyShield(scen, "distributed", config).filter(*args)
        rounds.append(out.certificates[0].iterations)
        converged.append(out.certificates[0].converged)
        errors.append(np.abs(out.u_applied - central.u_applied).max())
    r, e = np.array(rounds), np.array(errors)
    return ("| states | rounds to convergence, median | p90 | max | not converged by 200 | "
            "within 1e-3 N of centralized | max error [N] |\n|---|---|---|---|---|---|---|\n"
            f"| {states} | {np.median(r):.0f} | {np.percentile(r, 90):.0f} | {r.max()} | "
            f"{states - sum(converged)} | {100 * np.mean(e < 1e-3):.1f}% | {e.max():.1e} |\n")


def episode(shield: str, policy: str, **env_kwargs) -> dict:
    env = formation_v0.parallel_env(shield=shield, **env_kwargs)
    scen = env.unwrapped.scenario
    pol = ConstantLeaderPolicy(scen) if policy == "constant_leader" else make_policy(policy, scen)
    record = run_episode(env, pol, seed=0)
    m = episode_metrics(record)
    m["messages_per_step"] = float(np.mean(record.messages_sent)) if record.steps else 0.0
    return m


def row(label: str, shield: str, m: dict) -> str:
    return (f"| {label} | {shield} | {m['min_distance_margin']:.3f} | {m['violation_steps']} | "
            f"{m['fallback_steps']} | {m['certified_fraction']:.3f} | {m['rounds_mean']:.1f} | "
            f"{m['messages_per_step']:.0f} | {m['ms_per_step']:.2f} |\n")


HEADER = ("| scenario | shield | min margin [m] | violation steps | fallback steps | certified | "
          "rounds/step | messages/step | shield ms/step |\n|---|---|---|---|---|---|---|---|---|\n")


def closed_loop(max_cycles: int | None = None) -> str:
    out = HEADER
    for scenario in STRESS:
        for shield in SHIELD_MODES:
            kwargs = {"max_cycles": 1300} if scenario == "paper" else {}
            if max_cycles is not None:
                kwargs["max_cycles"] = max_cycles
            out += row(scenario, shield, episode(shield, "constant_leader", scenario=scenario,
                                                 **kwargs))
    return out


def sizes(steps: int, sizes: tuple[int, ...] = SIZES) -> str:
    out = HEADER
    for n in sizes:
        for shield in ("centralized", "collaborative", "distributed"):
            m = episode(shield, "consensus", scenario="random", n_agents=n, damping=0.2,
                        max_cycles=steps)
            out += row(f"random N={n}, {steps} steps", shield, m)
    return out


QUICK_HELP = "a few seconds' run of every part, for the tests (not the documented numbers)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=300, help="open-loop states")
    parser.add_argument("--steps", type=int, default=300, help="steps of the size runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the tables to this file")
    parser.add_argument("--quick", action="store_true",
                        help=QUICK_HELP)
    args = parser.parse_args()
    if args.quick:
        args.states, args.steps = 2, 5
    warnings.simplefilter("ignore", ShieldWarning)
    start = time.perf_counter()
    text = ("## Open loop: rounds to the centralized command (cold start)\n\n"
            + open_loop(args.states, args.seed)
            + "\n## Closed loop: every mode, constant-leader policy\n\n"
            + closed_loop(5 if args.quick else None)
            + "\n## Cost against formation size (consensus policy)\n\n"
            + sizes(args.steps, SIZES[:1] if args.quick else SIZES)
            + f"\n(wall time of the study: {time.perf_counter() - start:.0f} s)\n")
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
