"""How do safety and certification degrade when negotiation messages are lost?

Runs the collaborative shield (or ``--shield distributed``) with seeded message loss (and
optionally delay) on scenarios where robots negotiate (S-TOW-HELP, S-TOW-LIMIT, the paper field
with the paper-literal preset, a dense random field) and prints one markdown row per (scenario,
loss rate): contacts, smallest
distance margin, violation steps, certified fraction, fallback and round-cap steps, requests and
the share of messages lost. A lost request or adjustment makes the requester treat that
neighbour as non-compliant (see ``ccbf_env.cbf.negotiation.negotiate``).

    python scripts/studies/message_loss_study.py --out docs/message_loss.md
    python scripts/studies/message_loss_study.py --shield distributed \
        --scenarios tow_help,tow_limit --loss 0,0.2,0.5
"""

from __future__ import annotations

import argparse
import warnings

from ccbf_env import ShieldConfig, ShieldWarning, formation_v0
from ccbf_env.metrics import episode_metrics
from ccbf_env.runner import run_episode
from policies import ConstantLeaderPolicy

SCENARIOS = {
    "tow_help": ({}, None),
    "tow_limit": ({}, None),
    "paper (paper-literal preset)": ({"scenario": "paper"}, "paper_literal"),
    "dense_field N=5": ({"scenario": "dense_field", "n_agents": 5, "max_cycles": 1500}, None),
}
LOSS_RATES = (0.0, 0.1, 0.3, 0.5, 0.8)


def study(loss_rates: tuple[float, ...], delay: int, seeds: int, shield: str = "collaborative",
          scenarios: tuple[str, ...] = tuple(SCENARIOS),
          max_cycles: int | None = None) -> list[dict]:
    rows = []
    for label in scenarios:
        kwargs, preset = SCENARIOS[label]
        kwargs = {"scenario": label, **kwargs}
        if max_cycles is not None:
            kwargs["max_cycles"] = max_cycles
        for loss in loss_rates:
            base = ShieldConfig.paper_literal() if preset else ShieldConfig()
            metrics, lost, sent = [], 0, 0
            for seed in range(seeds):
                cfg = base.replace(message_loss=loss, message_delay=delay)
                env = formation_v0.parallel_env(shield=shield, shield_config=cfg,
                                                **kwargs)
                record = run_episode(env, ConstantLeaderPolicy(env.unwrapped.scenario), seed)
                metrics.append(episode_metrics(record))
                lost += int(record.messages_lost.sum())
                sent += int(record.messages_sent.sum())
            rows.append({
                "scenario": label, "loss": loss, "seeds": seeds,
                "contacts": sum(m["contacts"] for m in metrics),
                "min_margin": min(m["min_distance_margin"] for m in metrics),
                "violation_steps": sum(m["violation_steps"] for m in metrics),
                "certified": sum(m["certified_fraction"] for m in metrics) / seeds,
                "fallback_steps": sum(m["fallback_steps"] for m in metrics),
                "unconverged_steps": sum(m["capped_steps"] + m["stalled_steps"]
                                         for m in metrics),
                "requests": sum(m["requests"] for m in metrics),
                "lost_share": lost / sent if sent else 0.0,
            })
    return rows


def to_markdown(rows: list[dict], delay: int) -> str:
    lines = [f"Message delay: {delay} round(s). Sums over seeds except where noted.", "",
             "| scenario | loss rate | contacts | min margin [m] | violation steps | certified "
             "(mean) | fallback steps | unconverged steps | requests | messages lost |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['loss']:.1f} | {r['contacts']} | {r['min_margin']:.3f} | "
            f"{r['violation_steps']} | {100 * r['certified']:.1f}% | {r['fallback_steps']} | "
            f"{r['unconverged_steps']} | {r['requests']} | {100 * r['lost_share']:.0f}% |")
    return "\n".join(lines)


QUICK_HELP = "a few seconds' run of every part, for the tests (not the documented numbers)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--delay", type=int, default=0, help="message delay in rounds")
    ap.add_argument("--shield", default="collaborative", choices=("collaborative", "distributed"))
    ap.add_argument("--scenarios", default=",".join(SCENARIOS),
                    help=f"comma-separated, among {', '.join(SCENARIOS)}")
    ap.add_argument("--loss", default=",".join(map(str, LOSS_RATES)), help="loss rates")
    ap.add_argument("--out", default=None)
    ap.add_argument("--quick", action="store_true",
                    help=QUICK_HELP)
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.scenarios, args.loss = 1, next(iter(SCENARIOS)), "0.5"
    warnings.simplefilter("ignore", ShieldWarning)  # uncertified steps are what is measured
    rates = tuple(float(x) for x in args.loss.split(","))
    rows = study(rates, args.delay, args.seeds, args.shield, tuple(args.scenarios.split(",")),
                 20 if args.quick else None)
    table = to_markdown(rows, args.delay)
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
