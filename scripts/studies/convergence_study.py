"""How often does the collaborative algorithm converge? (docs/math.md §8.4)

Samples random states of 3-6 robots among obstacles (``ccbf_env.random_states.scattered_state``),
keeps those that *need help* (some robot sends a request in round 1) and where the centralized
problem with the coupled second-order rows is feasible, and reports for each shield
configuration how the negotiation ends (converged, stalled at a fixed point, or at the round
cap) and in how many rounds. Writes a markdown table to stdout (and ``--out``).

    python scripts/studies/convergence_study.py --states 500
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from ccbf_env import SafetyShield, ShieldConfig, ShieldWarning
from ccbf_env.cbf.constraints import build_local_problems
from ccbf_env.cbf.negotiation import negotiate
from ccbf_env.random_states import scattered_state

CONFIGS = {
    "default (kinematic tau=0.01, own rows in base set)": ShieldConfig(),
    "kinematic tau=0.01, own rows not in base set": ShieldConfig(own_rows_in_base_set=False),
    "paper 1/tau, own rows in base set": ShieldConfig(neighbor_accel_scaling="paper_inverse_tau"),
    "paper 1/tau, own rows not in base set": ShieldConfig(
        neighbor_accel_scaling="paper_inverse_tau", own_rows_in_base_set=False),
    "default, per-row deficit split": ShieldConfig(deficit_split="per_row"),
    "default, responders protect their own capability": ShieldConfig(protect_own_capability=True),
    "negotiation_plus (per-row split + protected capability)": ShieldConfig.negotiation_plus(),
    "paper 1/tau, own rows not in base set, negotiation_plus": ShieldConfig.negotiation_plus(
        neighbor_accel_scaling="paper_inverse_tau", own_rows_in_base_set=False),
    "paper 1/tau, own rows not in base set, per-row split": ShieldConfig(
        neighbor_accel_scaling="paper_inverse_tau", own_rows_in_base_set=False,
        deficit_split="per_row"),
}


# A configuration whose states never need a negotiation ends after this many samples per state.
SAMPLES_PER_STATE = 200


def study(n_states: int, seed: int, max_rounds: int, speed: float = 3.0,
          max_stiffness: float = 30.0, only: str | None = None) -> list[dict]:
    rows = []
    for label, base in CONFIGS.items():
        if only is not None and not any(part in label for part in only.split(",")):
            continue
        cfg = base.replace(max_rounds=max_rounds)
        rng = np.random.default_rng(seed)
        rounds, converged, stalled, kept, sampled = [], 0, 0, 0, 0
        t0 = time.perf_counter()
        while kept < n_states and sampled < SAMPLES_PER_STATE * n_states:
            sampled += 1
            scen, u_nom = scattered_state(rng, speed=speed, max_stiffness=max_stiffness)
            P, V = scen.initial_positions, scen.initial_velocities
            res = negotiate(build_local_problems(P, V, u_nom, scen, cfg), cfg)
            if res.rounds == 0:  # nobody needed help
                continue
            if not SafetyShield(scen, "centralized", cfg).filter(P, V, u_nom).certified:
                continue
            kept += 1
            converged += res.converged
            stalled += res.termination == "stalled"
            if res.converged:
                rounds.append(res.rounds)
        rows.append(dict(config=label, states=kept, sampled=sampled, converged=converged,
                         stalled=stalled,
                         rate=converged / kept if kept else float("nan"),
                         median_rounds=float(np.median(rounds)) if rounds else float("nan"),
                         max_rounds=max(rounds) if rounds else 0,
                         wall_s=time.perf_counter() - t0))
    return rows


def to_markdown(rows: list[dict], max_rounds: int) -> str:
    lines = [f"| configuration | states | converged within {max_rounds} rounds | stalled "
             f"(fixed point with a deficit) | hit the cap | median rounds (converged) | "
             "max rounds (converged) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        capped = r["states"] - r["converged"] - r["stalled"]
        lines.append(f"| {r['config']} | {r['states']} (of {r['sampled']} sampled) | "
                     f"{r['converged']} ({100 * r['rate']:.1f}%) | {r['stalled']} | {capped} | "
                     f"{r['median_rounds']:.0f} | {r['max_rounds']} |")
    return "\n".join(lines)


QUICK_HELP = "a few seconds' run of every part, for the tests (not the documented numbers)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-rounds", type=int, default=12)
    ap.add_argument("--speed", type=float, default=3.0, help="velocity std per axis [m/s]")
    ap.add_argument("--max-stiffness", type=float, default=30.0, help="k ~ U(1, this) [N/m]")
    ap.add_argument("--only", default=None,
                    help="comma-separated: run the configurations whose label has one of these")
    ap.add_argument("--out", default=None, help="also write the table to this file")
    ap.add_argument("--quick", action="store_true",
                    help=QUICK_HELP)
    args = ap.parse_args()
    if args.quick:
        args.states = 3
    warnings.simplefilter("ignore", ShieldWarning)  # uncertified centralized solves are sampled
    table = to_markdown(study(args.states, args.seed, args.max_rounds, args.speed,
                              args.max_stiffness, args.only), args.max_rounds)
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
