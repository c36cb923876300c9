"""The training comparison of docs/training.md: learned and hand-written policies, trained and
deployed with and without the shield, on seen and unseen fields.

    python -m training.compare --out runs/compare          # about 35 minutes on 2 cores
    python -m training.compare --quick --out /tmp/compare  # the pipeline in seconds

It trains on the default task (:data:`training.config.TRAIN_SCENARIO` with
:data:`training.config.TRAIN_SCENARIO_KWARGS`) every learned row that ``--out`` lacks a
saved model for (``model.zip``, or ``policy.pt`` for BenchMARL):

====================  =======================================================================
``ppo``               SB3 PPO through the default (collaborative) shield, ``ccbf train``'s
                      defaults
``ppo_unshielded``    the same PPO without any shield (contacts cost ``contact_penalty``)
``ppo_lagrangian``    PPO-Lagrangian without any shield (:mod:`training.lagrangian`)
``mappo``             BenchMARL's MAPPO through the default shield (the ``benchmarl`` extra;
                      skipped, and said so, without it)
``mappo_unshielded``  the same MAPPO without any shield (likewise)
``ippo``              BenchMARL's IPPO through the default shield (likewise)
====================  =======================================================================

Then it deploys each, and the hand-written ``goal_seeking`` and ``consensus`` policies, with
``shield="none"`` and the default collaborative shield, through ``ccbf eval``'s runner
(:func:`evaluation.evaluate.evaluate`, in ``OUT/eval``): on the *seen* field (the training
field, starts jittered by the training's ``init_noise``, seeds 0 .. K-1) and on K *unseen*
fields (field seeds 1 .. K). ``OUT/comparison.md`` holds the table; the rates are ``ccbf
eval``'s (safe, finish, success), contacts and cost are per episode.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from ccbf_env.errors import ConfigError
from evaluation.evaluate import Job, evaluate, parse_spec
from evaluation.report import RATES
from training.config import TRAIN_SCENARIO, TRAIN_SCENARIO_KWARGS, TrainConfig

#: The learned rows: name -> configuration over TrainConfig's defaults.
LEARNED: dict[str, dict[str, Any]] = {
    "ppo": {},
    "ppo_unshielded": {"shield": "none"},
    "ppo_lagrangian": {"algo": "ppo_lagrangian", "shield": "none"},
    "mappo": {"backend": "benchmarl", "algo": "mappo"},
    "mappo_unshielded": {"backend": "benchmarl", "algo": "mappo", "shield": "none"},
    "ippo": {"backend": "benchmarl", "algo": "ippo"},
}
#: What each backend saves, and the ``ccbf eval`` policy that loads it.
SAVED = {"sb3": ("model.zip", "sb3"), "benchmarl": ("policy.pt", "torchrl")}
HAND_WRITTEN = ("goal_seeking", "consensus")
DEPLOYED = ("none", "collaborative")
#: ``--quick``: the pipeline, not the outcome (short episodes, one rollout each, one seed).
QUICK = {"timesteps": 3000, "eval_freq": 0, "eval_episodes": 1, "checkpoint_freq": 0}
QUICK_CYCLES = 40


def task_spec(field_seed: int | None, max_cycles: int | None = None,
              init_noise: float | None = None) -> str:
    """The default task as a ``ccbf eval`` scenario spec: on field ``field_seed`` (None: the
    job's seed picks the field), with ``max_cycles`` and a start jitter ``init_noise``."""
    kwargs = dict(TRAIN_SCENARIO_KWARGS)
    kwargs["N"] = kwargs.pop("n_agents")
    kwargs.pop("seed")
    if field_seed is not None:
        kwargs["seed"] = field_seed
    if max_cycles is not None:
        kwargs["max_cycles"] = max_cycles
    if init_noise is not None:
        kwargs["init_noise"] = init_noise
    return ":".join([TRAIN_SCENARIO, *(f"{key}={value}" for key, value in kwargs.items())])


def train_missing(out: Path, quick: bool, progress: bool) -> dict[str, str]:
    """Train each learned row without a saved model in ``out/<name>``; their ``ccbf eval``
    policy specs (the BenchMARL rows only where BenchMARL is installed)."""
    from training.train import train

    specs = {}
    for name, settings in LEARNED.items():
        config = TrainConfig(**settings, progress_bar=progress)
        saved, loader = SAVED[config.backend]
        model = out / name / saved
        if not model.is_file():
            if config.backend == "benchmarl":
                try:
                    from training.benchmarl_train import train_benchmarl as run
                except ImportError:
                    print(f"skipping {name}: it needs the benchmarl extra")
                    continue
            else:
                run = train
            if quick:
                config = replace(config, max_cycles=QUICK_CYCLES, **QUICK)
            print(f"training {name} ({config.algo}, shield {config.shield}) in {model.parent}")
            run(config, model.parent)
        specs[name] = f"{loader}:path={model}"
    return specs


def comparison_jobs(models: dict[str, str], seeds: int, quick: bool) -> list[Job]:
    """Every policy x deployed shield on the seen field (seeds 0 .. K-1) and on K unseen fields
    (field seeds 1 .. K)."""
    cycles = QUICK_CYCLES if quick else None
    noise = TrainConfig().init_noise
    seen = parse_spec(task_spec(TRAIN_SCENARIO_KWARGS["seed"], cycles, noise))
    unseen = parse_spec(task_spec(None, cycles))
    policies = [parse_spec(spec) for spec in models.values()]
    policies += [parse_spec(name) for name in HAND_WRITTEN]
    jobs: list[Job] = []
    for scenario, first in ((seen, 0), (unseen, 1)):
        for shield in DEPLOYED:
            for policy in policies:
                for seed in range(first, first + seeds):
                    jobs.append(Job(len(jobs), scenario, parse_spec(shield), policy, seed))
    return jobs


def comparison_table(groups: Sequence[dict[str, Any]], models: dict[str, str]) -> str:
    """The Markdown table of ``ccbf eval``'s groups (:func:`evaluation.report.aggregate`): one
    line per (policy, deployed shield), the seen and the unseen field's columns."""
    names = {spec: name for name, spec in models.items()}
    trained = {name: TrainConfig(**settings).shield for name, settings in LEARNED.items()}
    by_key = {(g["policy"], g["shield"], g["scenario"]): g for g in groups}
    fields = sorted({g["scenario"] for g in groups}, key=lambda s: ":seed=" not in s)
    header = ["policy", "trained with", "deployed with"]
    for where in ("seen", "unseen"):
        header += [f"{where} {word}" for word in ("safe", "finish", "success", "contacts",
                                                  "cost")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for policy in dict.fromkeys(g["policy"] for g in groups):
        name = names.get(policy, policy)
        for shield in DEPLOYED:
            cells = [f"`{name}`", f"`{trained[name]}`" if name in trained else "-", f"`{shield}`"]
            for scenario in fields:
                group = by_key[policy, shield, scenario]
                cells += [f"{100 * group[rate]:.0f}%" for rate in RATES]
                cells += [f"{group['contacts_mean']:.1f}", f"{group['cost_mean']:.1f}"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Train what is missing, evaluate, write ``OUT/comparison.md``; print the table."""
    parser = argparse.ArgumentParser(prog="python -m training.compare",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/compare"),
                        help="output folder; models found there are reused (default: "
                             "runs/compare)")
    parser.add_argument("--seeds", type=int, default=20,
                        help="starts on the seen field and unseen fields each (default: 20)")
    parser.add_argument("--workers", type=int, default=2,
                        help="evaluation worker processes (default: 2)")
    parser.add_argument("--quick", action="store_true",
                        help="the pipeline in seconds: tiny trainings, 40-step episodes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        if args.seeds < 1 or args.workers < 1:
            raise ConfigError("--seeds and --workers must be integers >= 1")
        models = train_missing(args.out, args.quick, not args.no_progress)
        jobs = comparison_jobs(models, args.seeds, args.quick)
        results = evaluate(jobs, args.out / "eval", workers=args.workers,
                           progress=not args.no_progress, plots=False,
                           meta={"command": "python -m training.compare "
                                            + " ".join(argv if argv is not None
                                                       else sys.argv[1:])})
    except ConfigError as exc:
        parser.error(str(exc))
    table = comparison_table(results["groups"], models)
    (args.out / "comparison.md").write_text(table + "\n")
    print(table)
    print(f"\n{len(jobs)} episodes; wrote comparison.md and eval/ in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
