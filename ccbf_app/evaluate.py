"""``ccbf eval``: the command line of :mod:`evaluation.evaluate` (every scenario x shield x
policy x seed); see that module for the specifications, the seeds and the backends."""

from __future__ import annotations

import argparse
from collections.abc import Collection, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from ccbf_app.cli import integer
from ccbf_env.cbf.config import PRESETS, SHIELD_MODES
from ccbf_env.errors import ConfigError
from ccbf_env.formation_v0 import parallel_env
from ccbf_env.modes import MODES
from ccbf_env.provenance import display_path
from ccbf_env.scenarios import SCENARIOS
from evaluation.evaluate import (
    EVAL_BACKENDS,
    EVAL_OUT,
    Job,
    Spec,
    env_kwargs,
    evaluate,
    expand,
    parse_list,
    parse_spec,
    with_preset,
)
from evaluation.ray_backend import add_ray_address_argument
from evaluation.report import shield_table
from evaluation.suites import SUITES, Suite
from policies import POLICIES, make_policy

DEFAULTS = {"scenarios": "paper", "shields": ",".join(SHIELD_MODES), "policies": "goal_seeking"}
"""The spec lists of ``--scenarios``, ``--shields`` and ``--policies`` when none is given."""


SPEC_NAMES: dict[str, Collection[str]] = {"scenario": SCENARIOS, "shield": MODES,
                                          "policy": POLICIES}
"""What a spec names -> the names it may take (the live tables: a mode registered later
counts)."""
SPEC_OPTIONS = (("--scenarios", "scenario"), ("--shields", "shield"), ("--policies", "policy"))
"""The spec-list options of ``ccbf eval`` and what their specs name, in block order."""


def check_names(specs: Sequence[Spec], option: str, what: str) -> None:
    """Raise the ConfigError naming ``option`` and the choices for the first spec whose name is
    not a ``what`` (a key of :data:`SPEC_NAMES`): before any job is built, so the message is
    about the option, not about one scenario x shield x policy combination."""
    for spec in specs:
        if spec.name not in SPEC_NAMES[what]:
            names = SPEC_NAMES[what]
            choices = list(names) if what == "shield" else sorted(names)
            raise ConfigError(f"{option}: unknown {what} {spec.name!r}; choose from {choices}")


NO_SHIELD = parse_spec("none")
"""The shield of a scenario spec checked on its own."""


@contextmanager
def _naming(option: str, spec: Spec) -> Iterator[None]:
    """Prefix a ConfigError raised inside with ``option`` and ``spec`` (the user's text)."""
    try:
        yield
    except ConfigError as exc:
        raise ConfigError(f"{option} {spec.label}: {exc}") from exc


def check_params(scenarios: Sequence[Spec], shields: Sequence[Spec],
                 policies: Sequence[Spec]) -> None:
    """Raise the ConfigError naming the option and the spec whose parameters are refused
    (``--scenarios paper:mass=-1: mass must be ...``), before any job is built: each scenario
    built alone, each shield on the first scenario, each policy on every scenario (a policy
    may need a goal). A shield refused only on a later scenario is left to
    :func:`evaluation.evaluate.validate`, which names the combination."""
    built = []
    for spec in scenarios:
        with _naming("--scenarios", spec):
            built.append(parallel_env(**env_kwargs(spec, NO_SHIELD, 0)).scenario)
    for spec in shields:
        with _naming("--shields", spec):
            parallel_env(**env_kwargs(scenarios[0], spec, 0))
    for spec in policies:
        with _naming("--policies", spec):
            for scenario in built:
                make_policy(spec.name, scenario, **dict(spec.params))


def parse_scenario_option(text: str) -> tuple[str, dict[str, Any]]:
    """A ``--scenario`` option of ``ccbf rollout`` or ``ccbf train``: one scenario spec as
    ``ccbf eval`` reads them (``random:N=5``), as (name, overrides).

    Raises
    ------
    ConfigError
        If the spec is malformed or the name unknown.
    """
    spec = parse_spec(text)
    check_names([spec], "--scenario", "scenario")
    return spec.name, dict(spec.params)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ccbf eval`` (run them with :func:`command`)."""
    parser.description = ("Run every scenario x shield x policy x seed and write results.json, "
                          "results.md and plots. Specs are NAME[:KEY=VALUE...], comma-separated "
                          "(e.g. random:N=5, collaborative:tau=0.05, consensus:shape=wedge).")
    parser.add_argument("--suite", choices=sorted(SUITES), default=None, metavar="NAME",
                        help="a predefined set of runs: " + "; ".join(
                            f"{name}: {suite.summary}" for name, suite in SUITES.items())
                        + " (not combined with --scenarios, --shields, --policies)")
    parser.add_argument("--scenarios", default=None, metavar="LIST",
                        help=f"scenario specs (default: {DEFAULTS['scenarios']})")
    parser.add_argument("--shields", default=None, metavar="LIST",
                        help=f"shield specs (default: {DEFAULTS['shields']})")
    parser.add_argument("--policies", default=None, metavar="LIST",
                        help=f"policy specs, among {', '.join(POLICIES)} "
                             f"(default: {DEFAULTS['policies']})")
    parser.add_argument("--seeds", type=integer(1), default=None, metavar="K",
                        help="seeds 0..K-1 per combination (default: 3, or the suite's)")
    parser.add_argument("--out", default=EVAL_OUT, metavar="DIR",
                        help=f"output folder (default: ./{EVAL_OUT})")
    parser.add_argument("--workers", type=integer(1), default=1, metavar="W",
                        help="worker processes of the local backend (default: 1)")
    parser.add_argument("--backend", choices=EVAL_BACKENDS, default="local",
                        help="local: this machine's processes; ray: one Ray task per episode "
                             "(needs the ray extra) (default: local)")
    parser.add_argument("--shield-config", default=None, metavar="PRESET",
                        help=f"start every shield but none from this preset unless its spec "
                             f"names config= (among {', '.join(sorted(PRESETS))})")
    add_ray_address_argument(parser, "--backend ray")
    parser.add_argument("--no-batch", action="store_true",
                        help="one env per episode: do not step the seeds of a combination "
                             "together as one batch (local backend; the rows are the same but "
                             "for the timings)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def jobs_from_args(args: argparse.Namespace) -> tuple[list[Job], dict[str, Any]]:
    """The jobs and the metadata (suite, seeds, command) of parsed ``ccbf eval`` arguments.

    The command names ``--out`` as :func:`ccbf_env.provenance.display_path` writes it (no
    absolute path of the machine).

    Raises
    ------
    ConfigError
        If ``--suite`` is combined with ``--scenarios``, ``--shields`` or ``--policies``, or a
        spec is malformed, names an unknown scenario, shield or policy, or has a refused
        parameter (:func:`check_params`).
    """
    given = [name for name in DEFAULTS if getattr(args, name) is not None]
    suite: Suite | None = None
    if args.suite is not None:
        if given:
            raise ConfigError(f"--suite sets the scenarios, shields and policies; do not also "
                              f"give --{', --'.join(given)}")
        suite = SUITES[args.suite]
        texts = suite.blocks
        seeds = suite.seeds if args.seeds is None else args.seeds
    else:
        texts = ((args.scenarios or DEFAULTS["scenarios"], args.shields or DEFAULTS["shields"],
                  args.policies or DEFAULTS["policies"]),)
        seeds = 3 if args.seeds is None else args.seeds
    blocks = [(parse_list(s, "scenarios"), parse_list(h, "shields"), parse_list(p, "policies"))
              for s, h, p in texts]
    for block in blocks:
        for specs, (option, what) in zip(block, SPEC_OPTIONS, strict=True):
            check_names(specs, option, what)
    if args.shield_config is not None:
        blocks = [(s, [with_preset(h, args.shield_config) for h in shields], p)
                  for s, shields, p in blocks]
    for block in blocks:
        check_params(*block)
    argv = ["ccbf", "eval"]
    if suite is not None:
        argv += ["--suite", args.suite]
    for name in given:
        argv += [f"--{name}", getattr(args, name)]
    if args.shield_config is not None:
        argv += ["--shield-config", args.shield_config]
    argv += ["--seeds", str(seeds), "--workers", str(args.workers), "--out",
             display_path(args.out)]
    if args.backend != "local":
        argv += ["--backend", args.backend]
    if args.ray_address is not None:
        argv += ["--ray-address", args.ray_address]
    if args.no_batch:
        argv += ["--no-batch"]
    meta = {"command": " ".join(argv), "suite": args.suite, "seeds": seeds,
            "suite_description": None if suite is None else suite.description}
    return expand(blocks, seeds), meta


def command(args: argparse.Namespace) -> int:
    """Run ``ccbf eval`` from parsed arguments; print the per-shield summary; return 0."""
    jobs, meta = jobs_from_args(args)
    results = evaluate(jobs, args.out, workers=args.workers, progress=not args.no_progress,
                       plots=not args.no_plots, meta=meta, backend=args.backend,
                       ray_address=args.ray_address, batch=not args.no_batch)
    print(shield_table(results["shields"]))
    print(f"\n{len(jobs)} episodes in {results['meta']['wall_s']:.0f} s; wrote results.json, "
          f"results.md{'' if args.no_plots else ' and plots'} in {args.out}")
    return 0
