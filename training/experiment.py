"""The documented experiments: the shield's effect on PPO, and the correction feedback's.

``python -m training.experiment shield [--out DIR] [--seed S] [--timesteps N]`` trains one run per
shield (collaborative, none) with the settings of ``training/hyperparams/shield_experiment.toml``
(``ccbf train --config`` reads the same file), then evaluates every final policy under both
shields on the same seeded starts (deterministic actions), and writes to DIR (default
``runs/shield-experiment``):

- ``collaborative/`` and ``none/``: the two ``ccbf train`` outputs;
- ``experiment.json``: training metrics and the cross evaluation;
- ``summary.md``: the tables of ``docs/training.md``;
- ``shield_vs_none.png``: both learning curves.

On a 2-core CPU it takes about 2 minutes (32 batched env copies; 7-15 minutes with the 4
copies of the runs documented before the batched core).

``python -m training.experiment feedback [--out DIR] [--seeds S ...] [--timesteps N]`` trains
with the collaborative shield with and without the correction feedback (observation and
penalty) for each seed and writes ``feedback.json``, ``summary.md`` and ``feedback.png`` (default
DIR ``runs/feedback-study``).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from training.config import TrainConfig, resolve_train_config
from training.outputs import plot_learning_curves
from training.safety import summarize
from training.train import evaluate_model, load_model, train

EXPERIMENT_CONFIG = Path(__file__).parent / "hyperparams" / "shield_experiment.toml"
SHIELDS = ("collaborative", "none")
FINAL_EVAL_SEED = 20_000  # starts of the final evaluation, distinct from training and eval
COLORS = {"collaborative": "tab:blue", "none": "tab:red"}


def run_experiment(out: str | Path, seed: int = 0, timesteps: int | None = None,
                   eval_episodes: int = 20, reuse: bool = False) -> dict[str, Any]:
    """Train with and without the shield, cross-evaluate, write the outputs; their content.

    Parameters
    ----------
    out : output folder.
    seed : the seed of both runs.
    timesteps : agent-steps per run (None: the config file's).
    eval_episodes : episodes of each final evaluation.
    reuse : keep the runs already trained in ``out`` (their ``config.json``, ``model.zip`` and
        ``train_metrics.json``) and only evaluate and report again.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    configs: dict[str, TrainConfig] = {}
    runs: dict[str, dict[str, Any]] = {}
    curves: dict[str, dict[str, Any]] = {}
    for shield in SHIELDS:
        if reuse:
            config = resolve_train_config(out / shield / "config.json")
            metrics = json.loads((out / shield / "train_metrics.json").read_text())
        else:
            config = resolve_train_config(EXPERIMENT_CONFIG, shield=shield, seed=seed,
                                    timesteps=timesteps, progress_bar=False)
            metrics = train(config, out / shield)
        configs[shield] = config
        runs[shield] = {key: metrics[key] for key in (
            "timesteps", "env_steps", "episodes", "contacts_during_training",
            "mean_return_last", "finish_rate_last", "wall_s", "agent_steps_per_s",
            "env_steps_per_s", "training_safety")}
        episodes = json.loads((out / shield / "episodes.json").read_text())
        curves[shield] = {"episodes": episodes, "eval": metrics["eval"]}
    evaluations: dict[str, dict[str, Any]] = {}
    for trained in SHIELDS:
        for deployed in SHIELDS:
            config = replace(configs[trained], shield=deployed)
            model = load_model(out / trained / "model.zip")
            evaluations[f"trained_{trained}__eval_{deployed}"] = evaluate_model(
                config, model, eval_episodes, seed=FINAL_EVAL_SEED + seed)
    field = configs["none"].scenario_kwargs
    plot_learning_curves(curves, out / "shield_vs_none.png", colors=COLORS,
                         title=f"PPO, {configs['none'].scenario} field ({field.get('n_agents')} "
                               f"robots, {field.get('n_obstacles')} obstacles), seed {seed}: "
                               f"collaborative shield vs none")
    result = {"seed": seed, "config_file": EXPERIMENT_CONFIG.name, "runs": runs,
              "final_evaluation": evaluations, "eval_episodes": eval_episodes,
              "wall_s": time.perf_counter() - start}
    (out / "experiment.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "summary.md").write_text(summary_markdown(result))
    return result


def summary_markdown(result: dict[str, Any]) -> str:
    """The experiment's two tables (training, final evaluation) as Markdown."""
    lines = ["| training shield | agent-steps | episodes | contacts in training | "
             "min margin [m] | finished (last 20) | return (last 20) | wall [s] | "
             "agent-steps/s |", "|---|---|---|---|---|---|---|---|---|"]
    for shield, run in result["runs"].items():
        margin = run["training_safety"]["min_margin"]
        lines.append(
            f"| {shield} | {run['timesteps']} | {run['episodes']} | "
            f"{run['contacts_during_training']} | {_fmt(margin, 4)} | "
            f"{_fmt(run['finish_rate_last'], 2)} | {_fmt(run['mean_return_last'], 1)} | "
            f"{run['wall_s']:.0f} | {run['agent_steps_per_s']:.0f} |")
    lines += ["", f"Final evaluation, {result['eval_episodes']} episodes per row, deterministic "
              "actions, the same seeded starts:", "",
              "| trained with | evaluated with | safe | finished | success | contacts | "
              "min margin [m] | return | all certified | intervention |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in result["final_evaluation"].items():
        trained, deployed = key.removeprefix("trained_").split("__eval_")
        lines.append(
            f"| {trained} | {deployed} | {s['safe_rate']:.2f} | {s['finish_rate']:.2f} | "
            f"{s['success_rate']:.2f} | "
            f"{s['contacts']} | {_fmt(s['min_margin'], 4)} | {s['mean_return']:.1f} | "
            f"{s['all_certified_rate']:.2f} | {s['intervention_rate']:.2f} |")
    return "\n".join(lines) + "\n"


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def run_feedback_study(out: str | Path, seeds: Sequence[int] = (0, 1),
                       timesteps: int = 120_000, eval_episodes: int = 20,
                       reuse: bool = False) -> dict[str, Any]:
    """Collaborative-shield runs with and without the correction feedback, per seed.

    Each run uses the shield experiment's settings; its final policy is evaluated with the
    shield on the final-evaluation starts. Writes ``feedback.json``, ``summary.md`` and
    ``feedback.png`` to ``out``; returns the content of ``feedback.json``. ``reuse`` keeps the
    runs already trained in ``out`` and only evaluates and reports again.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    curves: dict[str, dict[str, Any]] = {}
    for seed in seeds:
        for feedback in (True, False):
            label = f"feedback {'on' if feedback else 'off'}, seed {seed}"
            run_dir = out / f"{'on' if feedback else 'off'}-seed{seed}"
            if reuse:
                config = resolve_train_config(run_dir / "config.json")
                metrics = json.loads((run_dir / "train_metrics.json").read_text())
            else:
                config = resolve_train_config(EXPERIMENT_CONFIG, shield="collaborative", seed=seed,
                                        timesteps=timesteps, correction_feedback=feedback,
                                        checkpoint_freq=0, progress_bar=False)
                metrics = train(config, run_dir)
            episodes = json.loads((run_dir / "episodes.json").read_text())
            curves[label] = {"episodes": episodes, "eval": metrics["eval"]}
            final = evaluate_model(config, load_model(run_dir / "model.zip"), eval_episodes,
                                   seed=FINAL_EVAL_SEED + seed)
            last = summarize(episodes[-20:])
            rows.append({"seed": seed, "correction_feedback": feedback,
                         "train_last20": last, "final_evaluation": final,
                         "contacts_during_training": metrics["contacts_during_training"],
                         "wall_s": metrics["wall_s"]})
    plot_learning_curves(curves, out / "feedback.png",
                         title="PPO with the collaborative shield: correction feedback on/off")
    result = {"timesteps": timesteps, "eval_episodes": eval_episodes, "runs": rows,
              "wall_s": time.perf_counter() - start}
    (out / "feedback.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "summary.md").write_text(feedback_markdown(result))
    return result


def feedback_markdown(result: dict[str, Any]) -> str:
    """The feedback study's table as Markdown."""
    lines = ["| seed | feedback | training (last 20): intervention, mean correction, finished | "
             "final eval: intervention, mean correction, finished, return | "
             "contacts (training + final eval) |",
             "|---|---|---|---|---|"]
    for row in result["runs"]:
        t, f = row["train_last20"], row["final_evaluation"]
        lines.append(
            f"| {row['seed']} | {'on' if row['correction_feedback'] else 'off'} | "
            f"{_fmt(t.get('intervention_rate'), 2)}, {_fmt(t.get('mean_correction'), 3)}, "
            f"{_fmt(t.get('finish_rate'), 2)} | {f['intervention_rate']:.2f}, "
            f"{f['mean_correction']:.3f}, {f['finish_rate']:.2f}, {f['mean_return']:.1f} | "
            f"{row['contacts_during_training']} + {f['contacts']} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of ``python -m training.experiment``."""
    parser = argparse.ArgumentParser(prog="python -m training.experiment",
                                     description=__doc__.splitlines()[0])
    studies = parser.add_subparsers(dest="study", required=True)
    shield = studies.add_parser("shield", help="PPO with the collaborative shield vs none")
    shield.add_argument("--out", type=Path, default=Path("runs/shield-experiment"))
    shield.add_argument("--seed", type=int, default=0)
    shield.add_argument("--timesteps", type=int, default=None,
                        help="agent-steps per run (default: the config file's)")
    shield.add_argument("--eval-episodes", type=int, default=20)
    shield.add_argument("--reuse", action="store_true",
                        help="evaluate and report the runs already in --out, no training")
    feedback = studies.add_parser("feedback", help="correction feedback on vs off")
    feedback.add_argument("--out", type=Path, default=Path("runs/feedback-study"))
    feedback.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    feedback.add_argument("--timesteps", type=int, default=120_000)
    feedback.add_argument("--eval-episodes", type=int, default=20)
    feedback.add_argument("--reuse", action="store_true",
                          help="evaluate and report the runs already in --out, no training")
    args = parser.parse_args(argv)
    if args.study == "shield":
        result = run_experiment(args.out, seed=args.seed, timesteps=args.timesteps,
                                eval_episodes=args.eval_episodes, reuse=args.reuse)
        print(summary_markdown(result))
    else:
        result = run_feedback_study(args.out, seeds=args.seeds, timesteps=args.timesteps,
                                    eval_episodes=args.eval_episodes, reuse=args.reuse)
        print(feedback_markdown(result))
    print(f"wrote {args.out} in {result['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
