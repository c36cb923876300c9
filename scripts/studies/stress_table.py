"""The stress-scenario table of docs/shield.md: every shield on S-TOW-HELP, S-TOW-LIMIT, S-GATE.

One episode per (scenario, shield) through the PettingZoo env (Pymunk, the paper's constant
leader pull, reset seed 0, each scenario's 800 steps), printed as the Markdown table of
docs/shield.md. "unconverged" counts the steps whose negotiation ended with a deficit, at a
fixed point or at the round cap.

    python scripts/studies/stress_table.py
"""

from __future__ import annotations

import argparse
import warnings

from ccbf_env import formation_v0
from ccbf_env.errors import ShieldWarning
from ccbf_env.metrics import episode_metrics
from ccbf_env.runner import run_episode
from policies import ConstantLeaderPolicy

SCENARIOS = ("tow_help", "tow_limit", "gate")
SHIELDS = (  # (label, mode, shield_config preset)
    ("independent", "independent", None),
    ("collaborative", "collaborative", None),
    ("collaborative, negotiation_plus", "collaborative", "negotiation_plus"),
    ("collaborative, paper_literal (1/tau)", "collaborative", "paper_literal"),
    ("centralized", "centralized", None),
)


QUICK_HELP = "a few seconds' run of every part, for the tests (not the documented numbers)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help=QUICK_HELP)
    args = parser.parse_args()
    scenarios, kwargs = (SCENARIOS[:1], {"max_cycles": 20}) if args.quick else (SCENARIOS, {})
    warnings.simplefilter("ignore", ShieldWarning)
    print("| scenario | shield | min margin [m] | violation steps | contacts | fallback steps | "
          "unconverged steps | requests | compromises | certified |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scenario in scenarios:
        for label, mode, preset in SHIELDS:
            env = formation_v0.parallel_env(scenario=scenario, shield=mode, shield_config=preset,
                                            **kwargs)
            m = episode_metrics(run_episode(env, ConstantLeaderPolicy(env.unwrapped.scenario),
                                            seed=0))
            unconverged = m["capped_steps"] + m["stalled_steps"]
            print(f"| {scenario} | {label} | {m['min_distance_margin']:.3f} | "
                  f"{m['violation_steps']} | {m['contacts']} | {m['fallback_steps']} | "
                  f"{unconverged} | {m['requests']} | {m['compromises']} | "
                  f"{100 * m['certified_fraction']:.1f}% |")


if __name__ == "__main__":
    main()
