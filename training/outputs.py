"""What a training run writes, the same for both backends (:mod:`training.train` with SB3,
:mod:`training.rllib_train` with RLlib): ``train_metrics.json``, ``episodes.json`` and
``learning_curve.png``."""

from __future__ import annotations

import json
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_env import __version__
from ccbf_env.plotting import new_figure
from training.config import TrainConfig
from training.safety import EpisodeStats

LAST_EPISODES = 20  # training episodes averaged into mean_return_last
CURVE_WINDOW = 10  # episodes in the moving averages of learning_curve.png


def finish_rate_last(episodes: Sequence[Mapping[str, Any]]) -> float | None:
    """Share of the last ``LAST_EPISODES`` training episodes that reached the goal (None
    before the first ended): ``train_metrics.json``'s ``finish_rate_last``."""
    last = episodes[-LAST_EPISODES:]
    return float(np.mean([e["finished"] for e in last])) if last else None


def episodes_progress(episodes: Sequence[Mapping[str, Any]]) -> str:
    """The progress bar's words for the training episodes ended so far: "12 episodes, 75% of
    the last 12 finished" (:func:`finish_rate_last`; "no episode ended yet" before the
    first)."""
    share = finish_rate_last(episodes)
    if share is None:
        return "no episode ended yet"
    return (f"{len(episodes)} episode{'s' * (len(episodes) > 1)}, {share:.0%} of the last "
            f"{min(len(episodes), LAST_EPISODES)} finished")


def write_outputs(out: Path, config: TrainConfig, *, timesteps: int, totals: EpisodeStats,
                  episodes: Sequence[dict[str, Any]], history: Sequence[dict[str, Any]],
                  wall_s: float, slots: int, library: Mapping[str, str],
                  extra: Mapping[str, Any] | None = None, algorithm: str = "PPO",
                  ) -> dict[str, Any]:
    """Write ``train_metrics.json``, ``episodes.json`` and ``learning_curve.png``; return the
    content of ``train_metrics.json``.

    Parameters
    ----------
    out : the run's output folder.
    config : the resolved configuration.
    timesteps : agent-steps trained.
    totals : the safety totals of every training step.
    episodes : the finished training episodes (records with ``timesteps``).
    history : the evaluations, the final one last.
    wall_s : wall time of the training loop [s].
    slots : agent slots sampled in parallel.
    library : the backend's library and version, e.g. ``{"stable_baselines3": "2.4.0"}``.
    extra : backend-specific entries appended to the metrics.
    algorithm : the name in the figure's title.
    """
    import torch

    last = episodes[-LAST_EPISODES:]
    metrics: dict[str, Any] = {
        "timesteps": timesteps,
        "env_steps": totals.steps,
        "episodes": len(episodes),
        "contacts_during_training": totals.contacts,
        "mean_return_last": float(np.mean([e["return"] for e in last])) if last else None,
        "finish_rate_last": finish_rate_last(episodes),
        "wall_s": wall_s,
        "agent_steps_per_s": timesteps / wall_s,
        "env_steps_per_s": totals.steps / wall_s,
        "slots": slots,
        "training_safety": totals.as_dict(),
        "eval": list(history),
        "final_eval": history[-1],
        "versions": {"ccbf_env": __version__, **library, "torch": torch.__version__,
                     "python": platform.python_version()},
        "torch_threads": torch.get_num_threads(),
        **(extra or {}),
    }
    (out / "train_metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "episodes.json").write_text(json.dumps(list(episodes)) + "\n")
    title = (f"{algorithm}, {config.scenario}, shield {config.shield}"
             f"{'' if config.correction_feedback else ', no correction feedback'}")
    plot_learning_curves({config.shield: {"episodes": episodes, "eval": history}},
                         out / "learning_curve.png", title=title)
    return metrics


def episode_curve(episodes: Sequence[Mapping[str, Any]], key: str,
                  window: int | None = CURVE_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """One point per agent-step at which training episodes ended (the env copies often end
    theirs at the same step): ``(steps, values)``.

    A value is the mean of ``key`` over the episodes ended up to that step, the last ``window``
    of them or more, in whole steps (all those ending together count; before ``window`` have
    ended there is no point); ``window=None`` gives the running total instead.
    """
    steps = np.array([e["timesteps"] for e in episodes], dtype=np.int64)
    order = np.argsort(steps, kind="stable")
    ends, first = np.unique(steps[order], return_index=True)
    last = np.append(first[1:], steps.size)[:ends.size]  # past each step's last episode
    total = np.append(0.0, np.cumsum([float(episodes[i][key]) for i in order]))
    if window is None:
        return ends, total[last]
    need = min(window, steps.size)
    keep = last >= need
    start = first[np.searchsorted(first, last[keep] - need, side="right") - 1]
    return ends[keep], (total[last[keep]] - total[start]) / (last[keep] - start)


def plot_learning_curves(runs: Mapping[str, Mapping[str, Any]], path: str | Path,
                         title: str = "", colors: Mapping[str, str] | None = None) -> Any:
    """Four panels against agent-steps: return, finish rate, cumulative contacts, shield
    interventions; return the figure.

    The training curves have one point per agent-step at which episodes ended
    (:func:`episode_curve`), not one per episode; the return panel also shows each episode's
    return as a dot.

    Parameters
    ----------
    runs : label -> ``{"episodes": training episode records, "eval": evaluation history}``.
    path : the PNG to write.
    title : figure title.
    colors : label -> matplotlib colour (default: the colour cycle).
    """
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    fig = new_figure(figsize=(16, 3.8), layout="constrained")
    axes = fig.subplots(1, 4)
    for k, (label, run) in enumerate(runs.items()):
        color = (colors or {}).get(label, f"C{k}")
        episodes = run["episodes"]
        if episodes:
            axes[0].scatter([e["timesteps"] for e in episodes], [e["return"] for e in episodes],
                            s=6, color=color, alpha=0.25, linewidths=0, zorder=1,
                            label=f"{label}: training episodes")
            for ax, key, name in ((axes[0], "return",
                                   f"{label}: training, mean of the last {CURVE_WINDOW}+"),
                                  (axes[1], "finished", f"{label}: training"),
                                  (axes[3], "intervention_rate", label)):
                steps, values = episode_curve(episodes, key)
                ax.plot(steps, values, marker="o" if steps.size <= 50 else None, ms=3,
                        color=color, label=name)
            steps, contacts = episode_curve(episodes, "contacts", window=None)
            axes[2].step(np.append(0, steps), np.append(0, contacts), where="post",
                         color=color, label=label)
        history = run["eval"]
        if history:
            evaluated = [h["timesteps"] for h in history]
            axes[0].plot(evaluated, [h["mean_return"] for h in history], "o--", color=color,
                         label=f"{label}: evaluation")
            axes[1].plot(evaluated, [h["finish_rate"] for h in history], "o--", color=color,
                         label=f"{label}: evaluation")
    axes[0].set(xlabel="agent-steps trained", ylabel="episode return (summed reward)",
                title="return")
    axes[1].set(xlabel="agent-steps trained", ylabel="share of episodes at the goal",
                title="finish rate", ylim=(-0.03, 1.03))
    axes[2].set(xlabel="agent-steps trained", ylabel="contacts (events)",
                title="cumulative contacts in training")
    axes[3].set(xlabel="agent-steps trained", ylabel="fraction of control periods",
                title="shield interventions in training")
    top = max(1.0, axes[2].get_ylim()[1])
    axes[2].set_ylim(-0.03 * top, top)  # a run without contacts: its line above the frame
    axes[2].yaxis.set_major_locator(MaxNLocator(integer=True))
    trained = max([1, *(e["timesteps"] for run in runs.values() for e in run["episodes"]),
                   *(h["timesteps"] for run in runs.values() for h in run["eval"])])
    if not any(run["episodes"] for run in runs.values()):
        for ax in axes:  # say why a panel is empty instead of leaving a blank plot
            ax.text(0.5, 0.5, f"no training episode ended\nin {trained:,} agent-steps:\ntrain "
                    "longer or shorten the\nepisodes (--max-cycles)", transform=ax.transAxes,
                    ha="center", va="center", fontsize=9, color="0.4")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xlim(0, 1.03 * trained)  # the whole run, so the ticks span it
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
    for ax in axes[:3]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    return fig
