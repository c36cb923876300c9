"""Aggregates, tables and plots of ``ccbf eval`` results (rows of
:func:`evaluation.evaluate.run_job`).

Rates are as GCBF+ reports them: the *safe rate* is the share of episodes without any contact
and without any distance below its safety distance minus 1e-3 m, the *finish rate* the share
that reached the goal, the *success rate* the share that reached the goal without any contact.
Episodes of a scenario without a goal (``gate``) have no finish or success (None): the two
rates count the episodes that had a goal, and are None (``-`` in the tables, "no goal" in the
plots) when none had one.
Every other column is the mean over the group's episodes (seeds) with the sample standard
deviation as the spread; ``min margin`` also gives the worst episode.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ccbf_env.errors import DependencyNotInstalled
from ccbf_env.metrics import FALLBACK_KINDS
from ccbf_env.modes import MODES
from ccbf_env.plotting import new_figure, require_matplotlib

RATES = {"safe_rate": "safe", "finish_rate": "finished", "success_rate": "success"}
NUMERIC = ("contacts", "cost", "min_distance_margin", "formation_error", "intervention",
           "certified_fraction", "rounds_mean", "ms_per_step", "steps", "violation_steps",
           "fallback_steps", "fallback_share", *(f"fallback_{kind}" for kind in FALLBACK_KINDS),
           "requests", "compromises", "capped_steps", "stalled_steps")
GROUP_KEYS = ("scenario", "shield", "policy")
SHIELD_COLOURS = {"none": "0.45", "independent": "tab:orange", "centralized": "tab:green",
                  "collaborative": "tab:red", "distributed": "tab:blue"}
# collaborative hollow and large: the others show through it
SHIELD_MARKERS = {"none": ("o", 60), "independent": ("s", 70), "centralized": ("^", 70),
                  "collaborative": ("D", 150), "distributed": ("v", 70)}
# A mode registered outside the bundled five (ccbf_env.modes.register_mode).
OTHER_COLOUR, OTHER_MARKER = "tab:purple", ("P", 70)

# columns of the per-scenario tables: (header, key of the group, format)
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("contacts", "contacts", ".1f"), ("cost", "cost", ".1f"),
    ("min margin [m] (worst)", "min_distance_margin", ".3f"),
    ("formation err [m]", "formation_error", ".2f"), ("intervention [N]", "intervention", ".2f"),
    ("certified", "certified_fraction", ".2f"), ("rounds", "rounds_mean", ".2f"),
    ("shield ms/step", "ms_per_step", ".2f"), ("steps", "steps", ".0f"),
    ("violation steps", "violation_steps", ".1f"), ("fallback steps", "fallback_steps", ".1f"),
    ("requests", "requests", ".0f"), ("compromises", "compromises", ".0f"),
    ("capped steps", "capped_steps", ".1f"), ("stalled steps", "stalled_steps", ".1f"),
)


def _rate_of(members: Sequence[dict[str, Any]], flag: str) -> tuple[int | None, float | None]:
    """(count, share) of ``members`` whose ``flag`` is true, over those where it is defined
    (``finished`` and ``success`` are None without a goal); (None, None) if it is nowhere."""
    defined = [bool(m[flag]) for m in members if m[flag] is not None]
    if not defined:
        return None, None
    return sum(defined), sum(defined) / len(defined)


def _stats(values: Iterable[Any]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (0 for one value) of the non-None values."""
    data = np.array([v for v in values if v is not None], dtype=np.float64)
    if data.size == 0:
        return None, None
    return float(data.mean()), float(data.std(ddof=1)) if data.size > 1 else 0.0


def aggregate(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per (scenario, shield, policy), in order of first appearance.

    Each has the three labels, ``episodes``, the rates of :data:`RATES` (with ``safe``,
    ``finished`` and ``success`` counts; None without a goal), ``<key>_mean`` and ``<key>_std``
    for every key of
    :data:`NUMERIC`, and ``min_distance_margin_min`` (the worst episode).
    """
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in GROUP_KEYS), []).append(row)
    result = []
    for key, members in groups.items():
        entry: dict[str, Any] = dict(zip(GROUP_KEYS, key, strict=True))
        entry["episodes"] = len(members)
        for rate, flag in RATES.items():
            entry[flag], entry[rate] = _rate_of(members, flag)
        for name in NUMERIC:
            entry[f"{name}_mean"], entry[f"{name}_std"] = _stats(m[name] for m in members)
        margins = [m["min_distance_margin"] for m in members]
        finite = [m for m in margins if m is not None]
        entry["min_distance_margin_min"] = min(finite) if finite else None
        result.append(entry)
    return result


def shield_summary(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per shield label, pooled over every scenario, policy and seed it ran: ``episodes``,
    ``groups`` (scenario x policy combinations), the rates, and the means of intervention,
    violation steps, fallback steps, requests and shield ms/step, and the pooled share of
    robot-steps in a fallback stage (``fallback_share``)."""
    pooled: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        pooled.setdefault(row["shield"], []).append(row)
    result = []
    for shield, members in pooled.items():
        entry: dict[str, Any] = {
            "shield": shield, "episodes": len(members),
            "groups": len({(m["scenario"], m["policy"]) for m in members})}
        for rate, flag in RATES.items():
            entry[rate] = _rate_of(members, flag)[1]
        for name in ("intervention", "violation_steps", "fallback_steps", "requests",
                     "ms_per_step"):
            entry[f"{name}_mean"] = _stats(m[name] for m in members)[0]
        robot_steps = [m["steps"] * m["n_agents"] for m in members]
        entry["fallback_share"] = (sum(m["fallback_share"] * w for m, w in
                                       zip(members, robot_steps, strict=True))
                                   / max(sum(robot_steps), 1))
        result.append(entry)
    return result


# -- tables --------------------------------------------------------------------------------------

def _rate(entry: dict[str, Any], rate: str) -> str:
    """A group's rate with its count (a group's episodes share one scenario: all of them have
    a goal, or none)."""
    if entry[rate] is None:
        return "- (no goal)"
    return f"{100 * entry[rate]:.0f}% ({entry[RATES[rate]]}/{entry['episodes']})"


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f}%"


def _plus_minus(mean: float | None, std: float | None, fmt: str) -> str:
    if mean is None:
        return "-"
    if not std:
        return format(mean, fmt)
    return f"{format(mean, fmt)} ± {format(std, fmt)}"


def shield_table(summary: Sequence[dict[str, Any]]) -> str:
    """The per-shield summary as a markdown table."""
    lines = ["| shield | episodes | groups | safe rate | finish rate | success rate | "
             "intervention [N] | violation steps | fallback steps | fallback robot-steps | "
             "requests | shield ms/step |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in summary:
        lines.append(
            f"| `{e['shield']}` | {e['episodes']} | {e['groups']} | {_percent(e['safe_rate'])} | "
            f"{_percent(e['finish_rate'])} | {_percent(e['success_rate'])} | "
            f"{e['intervention_mean']:.2f} | {e['violation_steps_mean']:.1f} | "
            f"{e['fallback_steps_mean']:.1f} | {100 * e['fallback_share']:.2f}% | "
            f"{e['requests_mean']:.0f} | "
            f"{e['ms_per_step_mean']:.2f} |")
    return "\n".join(lines)


def group_table(groups: Sequence[dict[str, Any]]) -> str:
    """Groups of one scenario as a markdown table (rows: shield x policy)."""
    header = ["shield", "policy", "n", "safe", "finish", "success", *(c[0] for c in _COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for g in groups:
        cells = [f"`{g['shield']}`", f"`{g['policy']}`", str(g["episodes"]),
                 *(_rate(g, rate) for rate in RATES)]
        for _, key, fmt in _COLUMNS:
            cell = _plus_minus(g[f"{key}_mean"], g[f"{key}_std"], fmt)
            if key == "min_distance_margin" and g["min_distance_margin_min"] is not None:
                cell += f" ({g['min_distance_margin_min']:{fmt}})"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _commit(git: dict[str, Any] | None) -> str:
    """`` (commit abc1234)`` for results.md, ``+ local changes`` if the checkout was dirty."""
    if not git:
        return ""
    return f" (commit {git['commit'][:7]}{' + local changes' if git['dirty'] else ''})"


def write_markdown(results: dict[str, Any], path: Path) -> None:
    """``results.md``: the run's metadata, the per-shield summary and one table per scenario."""
    meta = results["meta"]
    machine = meta["machine"]
    intro = [
        "# ccbf eval results",
        f"Command: `{meta.get('command', 'evaluation.evaluate.evaluate(...)')}`  \n"
        f"ccbf-env {meta['version']}{_commit(meta.get('git'))}; {meta['episodes']} episodes "
        f"in {meta['wall_s']:.0f} s "
        f"wall time with {meta['workers']} worker(s)"
        f"{', the seeds of each combination batched' if meta.get('batched') else ''} on "
        f"{machine['cpus']} CPUs ({machine['platform']}, Python {machine['python']}).",
    ]
    if meta.get("suite_description"):
        intro.append(f"Suite `{meta['suite']}`: {meta['suite_description']}")
    intro.append(
        "Rates as GCBF+ reports them: *safe* = no contact and no distance below its safety "
        "distance minus 1e-3 m; *finish* = the formation's centroid reached the goal; "
        "*success* = finished without any contact. Other columns: mean ± sample standard "
        "deviation over the seeds; `cost` the safe-RL cost of the episode (robot-steps with a "
        "contact begun or a distance below a safety distance, as Safety-Gymnasium counts "
        "them); `min margin` is the smallest distance minus safety distance "
        "(robot-obstacle and robot-robot), with the worst seed in brackets; `intervention` the "
        "mean norm of the shield's correction; `certified` the share of robot-steps whose "
        "certificate holds; `rounds` the mean negotiation rounds per step; `shield ms/step` "
        "the shield's wall time per step (machine-dependent, the only numbers that change "
        "between runs); `violation steps` steps with a distance below the safety distance "
        "minus 1e-3 m; `fallback steps` steps with a robot in a fallback stage, `fallback "
        "robot-steps` the share of robot-steps in one (each stage counted in results.json's "
        "`fallback_<stage>`); `capped "
        "steps` steps where the negotiation hit the round cap, `stalled steps` those where it "
        f"stopped at a fixed point with a deficit left. Seeds jitter the start by "
        f"±{meta['default_init_noise_m']:g} m (scenarios with a fixed layout) or pick the "
        "generated field (`random`, `dense_field`).")
    parts = ["\n\n".join(intro), "## Per shield, pooled over scenarios, policies and seeds",
             shield_table(results["shields"])]
    by_scenario: dict[str, list[dict[str, Any]]] = {}
    for g in results["groups"]:
        by_scenario.setdefault(g["scenario"], []).append(g)
    for scenario, groups in by_scenario.items():
        parts += [f"## `{scenario}`", group_table(groups)]
    path.write_text("\n\n".join(parts) + "\n", encoding="utf-8")


# -- plots ---------------------------------------------------------------------------------------

def check_plotting() -> None:
    """Raise :class:`DependencyNotInstalled` if matplotlib is missing (before a run)."""
    try:
        require_matplotlib("the plots")
    except DependencyNotInstalled as exc:
        raise DependencyNotInstalled(f"{exc} (or pass --no-plots)") from exc


def plot_safety_vs_intervention(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Per episode: min distance margin against mean correction, one colour per shield mode
    (bare mode labels only); beside it the pooled safe rate against the pooled intervention."""
    fig = new_figure(figsize=(11, 4.2))
    left, right = fig.subplots(1, 2)
    for mode in MODES:
        members = [r for r in rows if r["shield"] == mode and r["min_distance_margin"] is not None]
        if not members:
            continue
        colour = SHIELD_COLOURS.get(mode, OTHER_COLOUR)
        marker, size = SHIELD_MARKERS.get(mode, OTHER_MARKER)
        hollow = {"facecolors": "none", "edgecolors": colour} if mode == "collaborative" \
            else {"color": colour}
        # clip_on=False: a point on the axis limits is drawn whole, not cut in half
        left.scatter([r["intervention"] for r in members],
                     [r["min_distance_margin"] for r in members], s=size / 4, alpha=0.7,
                     marker=marker, label=mode, clip_on=False, **hollow)
        rate = np.mean([r["safe"] for r in members])
        mean = np.mean([r["intervention"] for r in members])
        right.scatter([mean], [100 * rate], s=size, marker=marker, linewidths=1.5,
                      label=f"{mode}: {100 * rate:.0f}% safe, {mean:.2f} N ({len(members)} ep.)",
                      clip_on=False, **hollow)
    left.axhline(-1e-3, color="k", lw=0.8, ls="--")
    left.set_yscale("symlog", linthresh=0.05)  # linear within +-5 cm, where safety is decided
    left.margins(x=0.05, y=0.1)  # room for the markers at the extremes
    left.set_xlabel("intervention: mean |correction| per robot-step [N]")
    left.set_ylabel("min distance - safety distance [m]")
    left.set_title("per episode (dashed: -1e-3 m; linear within ±0.05 m)", fontsize=10)
    left.legend(fontsize=8)
    right.set_xlabel("mean intervention [N]")
    right.set_ylabel("safe rate [%]")
    right.set_ylim(-8, 108)
    right.margins(x=0.12)
    right.set_title("pooled per shield", fontsize=10)
    right.legend(fontsize=8, loc="lower right")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    fig.suptitle("Safety vs intervention")
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def plot_rates(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Safe, finish and success rate (one panel each) per scenario, one bar per bare shield
    mode, pooled over the scenario's policies and seeds; "no goal" where a scenario has none.
    The legend sits above the panels, clear of the bars."""
    mine = [r for r in rows if r["shield"] in MODES]
    scenarios = list(dict.fromkeys(r["scenario"] for r in mine))
    modes = [m for m in MODES if any(r["shield"] == m for r in mine)]
    fig = new_figure(figsize=(max(8.0, 1.1 * len(scenarios) + 2), 8.8))
    axes = fig.subplots(len(RATES), 1, sharex=True)
    x = np.arange(len(scenarios))
    width = 0.8 / max(len(modes), 1)
    for ax, (rate, flag) in zip(axes, RATES.items(), strict=True):
        for k, mode in enumerate(modes):
            shares = [_rate_of([r for r in mine if r["scenario"] == s and r["shield"] == mode],
                               flag)[1] for s in scenarios]
            ax.bar(x + (k - (len(modes) - 1) / 2) * width,
                   [np.nan if v is None else 100 * v for v in shares], width,
                   color=SHIELD_COLOURS.get(mode, OTHER_COLOUR), label=mode)
        for k, scenario in enumerate(scenarios):
            if _rate_of([r for r in mine if r["scenario"] == scenario], flag)[1] is None:
                ax.text(k, 50, "no goal", ha="center", va="center", fontsize=8, color="0.35")
        ax.set_ylabel(f"{rate.replace('_rate', '')} rate [%]")
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(x, scenarios, rotation=30, ha="right", fontsize=8)
    fig.suptitle("Rates per scenario and shield (pooled over the scenario's policies and seeds)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=len(modes), fontsize=8,
               bbox_to_anchor=(0.5, 0.963), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=72)


def plot_scale(rows: Sequence[dict[str, Any]], path: Path) -> bool:
    """Safe and finish rate against the robot count N, one line per bare shield mode and
    scenario family (``random``, ``dense_field``, ...), pooled over policies and seeds, for the
    families run at two or more N. Returns False (and writes nothing) when there are none."""
    mine = [r for r in rows if r["shield"] in MODES]

    def family(row: dict[str, Any]) -> str:
        return row["scenario"].partition(":")[0]

    families = [f for f in dict.fromkeys(map(family, mine))
                if len({r["n_agents"] for r in mine if family(r) == f}) > 1]
    if not families:
        return False
    modes = [m for m in MODES if any(r["shield"] == m for r in mine)]
    fig = new_figure(figsize=(9.0, 6.4))
    axes = fig.subplots(2, 1, sharex=True)
    styles = ("o-", "s--", "^:", "d-.")
    for ax, flag in zip(axes, ("safe", "finished"), strict=True):
        for mode in modes:
            for f, style in zip(families, styles, strict=False):
                members = [r for r in mine if family(r) == f and r["shield"] == mode]
                points = sorted({r["n_agents"] for r in members})
                shares = [_rate_of([r for r in members if r["n_agents"] == n], flag)[1]
                          for n in points]
                ax.plot(points, [np.nan if v is None else 100 * v for v in shares], style,
                        color=SHIELD_COLOURS.get(mode, OTHER_COLOUR), label=f"{mode}, {f}")
        ax.set_ylabel(f"{'safe' if flag == 'safe' else 'finish'} rate [%]")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[-1].set_xscale("log")
    points = sorted({r["n_agents"] for r in mine if family(r) in families})
    axes[-1].set_xticks(points, [str(n) for n in points])
    axes[-1].minorticks_off()
    axes[-1].set_xlabel("robots N")
    fig.suptitle("Safe and finish rates against the number of robots (pooled over policies "
                 "and seeds)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 4), fontsize=7,
               bbox_to_anchor=(0.5, 0.955), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.93 - 0.03 * ((len(handles) - 1) // 4)))
    fig.savefig(path, dpi=72)
    return True


def plot_tau_sweep(rows: Sequence[dict[str, Any]], path: Path) -> bool:
    """Worst margin and mean fallback steps against tau, per scenario and mode, for shield
    labels that set ``tau`` or ``neighbor_accel_scaling``; the paper's 1/tau at the right.
    Returns False (and writes nothing) when no such label ran."""
    sweep = [r for r in rows if "tau" in r["shield"].partition(":")[2]]
    if not sweep:
        return False
    scenarios = list(dict.fromkeys(r["scenario"] for r in sweep))
    fig = new_figure(figsize=(3.6 * len(scenarios), 5.6))
    axes = fig.subplots(2, len(scenarios), squeeze=False)
    taus = sorted({r["tau"] for r in sweep if r["neighbor_accel_scaling"] == "kinematic_tau"})
    inverse_x = 2.0 * max(taus) if taus else 1.0  # where the 1/tau points are drawn

    def x_of(row: dict[str, Any]) -> float:
        return row["tau"] if row["neighbor_accel_scaling"] == "kinematic_tau" else inverse_x

    for col, scenario in enumerate(scenarios):
        for mode in ("collaborative", "centralized"):
            members = [r for r in sweep if r["scenario"] == scenario and r["shield_mode"] == mode]
            points = sorted({x_of(r) for r in members})
            worst = [min(r["min_distance_margin"] for r in members if x_of(r) == x)
                     for x in points]
            fallbacks = [np.mean([r["fallback_steps"] for r in members if x_of(r) == x])
                         for x in points]
            colour = SHIELD_COLOURS[mode]
            for row, values in ((0, worst), (1, fallbacks)):
                ax = axes[row, col]
                pairs = [(x, v) for x, v in zip(points, values, strict=True) if x != inverse_x]
                if pairs:
                    ax.plot(*zip(*pairs, strict=True), "o-", color=colour, label=mode)
                ax.plot([x for x in points if x == inverse_x],
                        [v for x, v in zip(points, values, strict=True) if x == inverse_x],
                        "s", color=colour, mfc="white", ms=8)
        for row in range(2):
            ax = axes[row, col]
            ax.set_xscale("log")
            ticks = [*taus, inverse_x]
            ax.set_xticks(ticks, [f"{t:g}" for t in taus] + ["1/τ"], fontsize=7)
            ax.minorticks_off()
            ax.grid(alpha=0.3)
        axes[0, col].axhline(-1e-3, color="k", lw=0.8, ls="--")
        axes[0, col].set_title(scenario, fontsize=10)
        axes[1, col].set_xlabel("look-ahead tau [s] (square: paper's 1/tau)")
    axes[0, 0].set_ylabel("worst min margin [m]")
    axes[1, 0].set_ylabel("fallback steps (mean)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Neighbour look-ahead tau: safety of the collaborative and centralized shields")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return True


def write_plots(rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """Write ``safety_vs_intervention.png``, ``rates.png`` and, if the run swept tau,
    ``tau_sweep.png``, if it ran a scenario family at several robot counts, ``scale.png``;
    returns the paths written."""
    written = [out / "safety_vs_intervention.png", out / "rates.png"]
    plot_safety_vs_intervention(rows, written[0])
    plot_rates(rows, written[1])
    for name, plot in (("tau_sweep.png", plot_tau_sweep), ("scale.png", plot_scale)):
        if plot(rows, out / name):
            written.append(out / name)
    return written
