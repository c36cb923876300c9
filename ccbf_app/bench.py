"""``ccbf bench``: the command line of :mod:`ccbf_env.bench` (env steps per second, the split
of a step and the solver share, per shield and N); see that module for the cases."""

from __future__ import annotations

import argparse

from ccbf_app.cli import integer
from ccbf_env import bench
from ccbf_env.shield import SHIELD_MODES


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
                        f"{bench.MAX_N['distributed']} and the centralized one up to N = "
                        f"{bench.MAX_N['centralized']})")
    parser.add_argument("--peers", action="store_true",
                        help="also run MPE2 simple_spread_v4 and simple_formation_v2 and VMAS "
                             f"navigation (1 and {bench.PEER_BATCH} envs, CPU), N = "
                             f"{bench.PEER_N}, in the same table (the peers extra)")
    parser.add_argument("--batch", action="append", type=integer(1), dest="batch_sizes",
                        metavar="K",
                        help="batch size of the batched cases (repeatable; default "
                             f"{', '.join(map(str, bench.BATCH_SIZES))})")


def command(args: argparse.Namespace) -> int:
    """Run ``ccbf bench`` from parsed arguments; return 0."""
    shields = tuple(args.shields) if args.shields else None
    batch_sizes = tuple(args.batch_sizes) if getattr(args, "batch_sizes", None) else None
    rows = bench.run_bench(args.out, quick=args.quick, shields=shields,
                           peers=getattr(args, "peers", False), batch_sizes=batch_sizes)
    print(f"wrote {len(rows)} cases to {args.out}/bench.json, bench.md, bench_scaling.png")
    return 0
