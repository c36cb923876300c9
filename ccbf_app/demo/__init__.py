"""Paper reproduction: ``ccbf demo`` runs the paper's 3-agent demo under every shield.

The runs (:mod:`ccbf_app.demo.runs`) are

===============================  =========================================================
``none``                         no shield: the nominal commands are applied
``independent``                  per-robot CBF-QP, no communication
``centralized``                  one QP over all robots
``collaborative``                the paper's collaborative shield, project defaults
``collaborative_paper_literal``  the collaborative shield with ``shield_config="paper_literal"``
                                 (literal capability LP and 1/tau scaling: sends requests)
``collaborative_input_aware``    the collaborative shield with ``shield_config="input_aware"``
                                 (braking rows and the least-violation fallback)
``distributed``                  the centralized optimum reached with neighbour messages
===============================  =========================================================

and :func:`run_demo` writes to its output folder

- ``trajectories.png``, ``control.png``, ``barriers.png`` (:mod:`ccbf_app.demo.figures`): the
  paper's Figure 1 (collaborative run large, one panel per other run), its Figure 2 (the applied
  additive command per robot, which is what the paper plots as u_i^s, and the safety
  correction) and the minimum robot-obstacle and robot-robot distance over time;
- ``demo.gif`` (:mod:`ccbf_app.demo.gif`): the rendered collaborative run, above the
  unfiltered one when both ran;
- ``metrics.json``: ``{"scenario": "paper", "meta": {...}, "parameters": {...},
  "runs": {RUN: {...}}}``: ``meta`` the command, versions, the git commit when known and the
  machine (:func:`ccbf_env.provenance.run_metadata`, as ``ccbf eval``'s ``results.json``),
  ``parameters`` every field of the scenario and of each run's shield, ``runs`` the metrics of
  each run (see :func:`ccbf_app.demo.runs.run_metrics`);
- ``summary.md`` (:mod:`ccbf_app.demo.summary`, prose in ``summary_template.md``): the table of
  runs, the parameters and how the run differs from the paper.

The numbers are deterministic (the same command gives the same numbers), except the timings
``shield_ms_per_step_median`` and ``wall_s`` (and ``meta``, which describes the machine).
matplotlib, pygame and pillow (a dependency of imageio) come with the ``render`` extra:
``pip install -e ".[render]"`` in a clone.
"""

from __future__ import annotations

import argparse
import json
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from ccbf_app.cli import integer
from ccbf_app.demo.figures import plot_barriers, plot_control, plot_trajectories
from ccbf_app.demo.gif import write_gif
from ccbf_app.demo.runs import (
    COMPARISON_RUN,
    DEMO_RUNS,
    DEMO_STEPS,
    MAIN_RUN,
    SCENARIO,
    RunRecord,
    run_metrics,
    run_one,
)
from ccbf_app.demo.summary import metrics_table, write_summary
from ccbf_env.errors import ConfigError, ShieldWarning
from ccbf_env.plotting import require_matplotlib
from ccbf_env.progress import Progress
from ccbf_env.provenance import display_path, run_metadata, scenario_parameters, shield_parameters
from ccbf_env.scenarios import make_scenario
from ccbf_env.shield import SafetyShield

DEMO_OUT = "ccbf-demo"  # the default output folder


def run_demo(out_dir: str | Path = DEMO_OUT, shields: Sequence[str] = tuple(DEMO_RUNS),
             gif: bool = True, max_cycles: int | None = None, progress: bool = True,
             command: str | None = None) -> dict[str, Any]:
    """Run the paper demo under each shield and write the figures, GIF, metrics and summary.

    Parameters
    ----------
    out_dir : output folder, created if needed; existing files of the same names are replaced.
    shields : run names (keys of :data:`DEMO_RUNS`), in any order; duplicates are ignored.
    gif : render the main run (and the unfiltered one below it, if present) into ``demo.gif``.
    max_cycles : steps per run; None: the paper's 1,300 (13 s,
        :data:`~ccbf_app.demo.runs.DEMO_STEPS`).
    progress : show a progress bar on stderr.
    command : the command line recorded in ``summary.md`` (default: the equivalent CLI call).

    Returns
    -------
    The content of ``metrics.json``: ``{"scenario": "paper", "meta": {...}, "parameters":
    {...}, "runs": {RUN: {...}}}`` (module docstring).

    Raises
    ------
    ConfigError
        If a run name is unknown, none is given, or ``max_cycles`` is not a positive integer.
    DependencyNotInstalled
        If matplotlib (or, with ``gif``, pygame or pillow) is missing.
    """
    names = [name for name in DEMO_RUNS if name in set(shields)]
    unknown = sorted(set(shields) - set(DEMO_RUNS))
    if unknown or not names:
        raise ConfigError(f"demo runs must be among {list(DEMO_RUNS)}, got {list(shields)}")
    if max_cycles is not None and (not isinstance(max_cycles, int) or max_cycles < 1):
        raise ConfigError(f"max_cycles must be an integer >= 1 or None, got {max_cycles!r}")
    require_matplotlib("the demo's figures")  # fail before the runs, not after
    scenario = make_scenario(SCENARIO, max_cycles=DEMO_STEPS if max_cycles is None
                             else max_cycles)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if command is None:
        command = " ".join(_cli_arguments(out, names, gif, max_cycles))

    records: dict[str, RunRecord] = {}
    with Progress(scenario.max_cycles * len(names), "ccbf demo", "step", progress) as bar, \
            warnings.catch_warnings():
        # Uncertified steps (the paper-literal preset hits the round cap) are reported in
        # metrics.json and summary.md; no mid-run warning.
        warnings.simplefilter("ignore", ShieldWarning)
        for name in names:
            bar.label(name)
            render = gif and name in (MAIN_RUN, COMPARISON_RUN, names[0])
            records[name] = run_one(name, max_cycles, render=render, on_step=bar.update)

    metrics = {"scenario": SCENARIO, "meta": {"command": command, **run_metadata()},
               "parameters": {"scenario": scenario_parameters(scenario), "shields": {
                   name: shield_parameters(SafetyShield(scenario, *DEMO_RUNS[name]))
                   for name in names}},
               "runs": {name: run_metrics(records[name], scenario) for name in names}}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    plot_trajectories(records, scenario, out / "trajectories.png")
    main = MAIN_RUN if MAIN_RUN in records else names[0]
    plot_control(records[main], scenario, out / "control.png")
    plot_barriers(records, scenario, out / "barriers.png")
    if gif:
        shown = [main] + [COMPARISON_RUN] * (COMPARISON_RUN in records and COMPARISON_RUN != main)
        write_gif({name: records[name].frames for name in shown}, scenario, out / "demo.gif")
    write_summary(metrics["runs"], records, scenario, out / "summary.md", command)
    return metrics


def _cli_arguments(out: Path, names: Iterable[str], gif: bool,
                   max_cycles: int | None) -> list[str]:
    """The ``ccbf demo`` command line equivalent to a :func:`run_demo` call (``--out`` as
    :func:`ccbf_env.provenance.display_path` writes it: no absolute path of the machine)."""
    names = list(names)
    argv = ["ccbf", "demo"]
    if str(out) != DEMO_OUT:
        argv += ["--out", display_path(out)]
    if names != list(DEMO_RUNS):
        argv += ["--shield", *names]
    if not gif:
        argv.append("--no-gif")
    if max_cycles is not None:
        argv += ["--steps", str(max_cycles)]
    return argv


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``ccbf demo`` (run them with :func:`command`)."""
    parser.description = ("Run the paper's 3-agent demo (13 s, Pymunk physics) with each "
                          "shield and write trajectories.png, control.png, barriers.png, "
                          "demo.gif, metrics.json and summary.md.")
    parser.add_argument("--out", default=DEMO_OUT, metavar="DIR",
                        help=f"output folder (default: ./{DEMO_OUT})")
    parser.add_argument("--shield", nargs="+", choices=list(DEMO_RUNS), default=list(DEMO_RUNS),
                        metavar="MODE", help="runs to make, among " + ", ".join(DEMO_RUNS)
                        + " (default: all)")
    parser.add_argument("--no-gif", action="store_true", help="skip rendering demo.gif")
    parser.add_argument("--steps", type=integer(1), default=None, metavar="N",
                        help=f"steps per run (default: the paper's {DEMO_STEPS})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def command(args: argparse.Namespace) -> int:
    """Run ``ccbf demo`` from parsed arguments; print where the files went; return 0."""
    metrics = run_demo(out_dir=args.out, shields=args.shield, gif=not args.no_gif,
                       max_cycles=args.steps, progress=not args.no_progress)
    out = Path(args.out)
    print(metrics_table(metrics["runs"]))
    print(f"\nwrote {out / 'summary.md'}, metrics.json, trajectories.png, control.png, "
          f"barriers.png{', demo.gif' if not args.no_gif else ''} in {out}")
    return 0
