"""The demo's figures: ``trajectories.png`` (the paper's Figure 1, with the unfiltered run's
contacts marked and a zoom on the closest approaches), ``control.png`` (Figure 2) and
``barriers.png`` (closest distances over time, one line per run)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_app.demo.runs import COMPARISON_RUN, MAIN_RUN, RunRecord, closest_obstacle_distances
from ccbf_env.metrics import SAFETY_TOLERANCE, closest_robot_distances, obstacle_distances
from ccbf_env.plotting import new_figure
from ccbf_env.render import robot_colour
from ccbf_env.scenarios import Scenario

FloatArray = NDArray[np.float64]

TOUCH_TOLERANCE = 1e-3  # m: bodies closer than their radii plus this touch (Pymunk's slop)
ZOOM_STEPS = 80  # control periods either side of a closest approach drawn in the zoom
ZOOM_HALF_WIDTH = 0.25  # m either side of the closest approach in the zoom


def _colour(index: int) -> tuple[float, float, float]:
    """Robot ``index``'s colour (the renderer's), as matplotlib RGB in [0, 1]."""
    red, green, blue = robot_colour(index)
    return red / 255.0, green / 255.0, blue / 255.0


def contact_points(record: RunRecord, scenario: Scenario) -> FloatArray:
    """(K, 2) points [m] where robots touched obstacles: for every step in which a contact
    began, the rim point of each robot that newly touches an obstacle, facing it (the closest
    robot-obstacle pair if no pair is new, e.g. a robot re-pressed against the same obstacle).
    Robot-robot contacts are not located."""
    episode = record.episode
    if not scenario.n_obstacles:
        return np.zeros((0, 2))
    positions = episode.positions
    centres = scenario.obstacles[:, :2]
    gaps = obstacle_distances(positions, scenario.obstacles) - (
        scenario.obstacle_body_radii + scenario.robot_radius)  # (T + 1, N, M)
    points = []
    for k in np.flatnonzero(episode.contacts):
        after, before = gaps[k + 1], gaps[k]
        pairs = np.argwhere((after <= TOUCH_TOLERANCE) & (before > TOUCH_TOLERANCE))
        if not len(pairs):
            pairs = [np.unravel_index(np.argmin(after), after.shape)]
        for i, o in pairs:
            towards = centres[o] - positions[k + 1, i]
            points.append(positions[k + 1, i]
                          + scenario.robot_radius * towards / np.linalg.norm(towards))
    return np.asarray(points).reshape(-1, 2)


def closest_approach(record: RunRecord, scenario: Scenario) -> tuple[int, int, int, float]:
    """(state t, robot i, obstacle o, distance [m]) of the run's closest robot-obstacle
    approach (centre to centre)."""
    distances = obstacle_distances(record.episode.positions, scenario.obstacles)
    t, i, o = np.unravel_index(np.argmin(distances), distances.shape)
    return int(t), int(i), int(o), float(distances[t, i, o])


def _draw_zoom(ax: Any, records: dict[str, RunRecord], shown: list[str],
               scenario: Scenario) -> None:
    """Each shown run's closest approach, in the frame of the obstacle it came closest to,
    turned so that the approach is straight up: one safety circle, every run's dip below or
    above it, the distance written at the bottom of each dip."""
    r_io = float(scenario.obstacles[:, 2].min())
    touch = r_io - scenario.contact_clearance  # robot and obstacle bodies touch
    arc = np.linspace(-ZOOM_HALF_WIDTH, ZOOM_HALF_WIDTH, 200)
    for radius, style, label in (
            (r_io, {"color": "tab:red", "ls": "--", "lw": 1.0}, f"safety distance r = {r_io:g} m"),
            (r_io - SAFETY_TOLERANCE, {"color": "k", "ls": ":", "lw": 0.8},
             f"acceptance r - {SAFETY_TOLERANCE:g} m"),
            (touch, {"color": "0.45", "lw": 1.0}, f"bodies touch ({touch:g} m)")):
        ax.plot(arc, np.sqrt(radius ** 2 - arc ** 2), label=label, **style)
    for name in shown:
        t, i, o, distance = closest_approach(records[name], scenario)
        positions = records[name].episode.positions
        window = positions[max(0, t - ZOOM_STEPS):t + ZOOM_STEPS + 1, i] \
            - scenario.obstacles[o, :2]
        angle = np.pi / 2 - np.arctan2(*(positions[t, i] - scenario.obstacles[o, :2])[::-1])
        turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        path = window @ turn.T
        colour = _RUN_STYLES.get(name, {}).get("color", "k")
        ax.plot(path[:, 0], path[:, 1], color=colour, lw=1.8)
        ax.plot([0.0], [distance], "o", color=colour, ms=5)
        above = distance >= r_io  # the label on the side of the dip away from the circles
        ax.annotate(f"{name} (agent {i}): {distance:.3f} m", (0.0, distance),
                    xytext=(-7, 4) if above else (7, -3), textcoords="offset points",
                    fontsize=8, color=colour, va="bottom" if above else "top",
                    ha="right" if above else "left")
    ax.set_xlim(-ZOOM_HALF_WIDTH, ZOOM_HALF_WIDTH)
    ax.set_ylim(r_io - 0.075, r_io + 0.025)  # room for the legend below the circles
    ax.set_xlabel("along the obstacle [m]", fontsize=8)
    ax.set_ylabel("distance to its centre [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right", framealpha=0.9)
    ax.set_title("zoom: each run's closest approach to an obstacle, turned to the top",
                 fontsize=10)


def _draw_field(ax: Any, record: RunRecord, scenario: Scenario, title: str,
                markersize: float) -> None:
    """Obstacles with their safety circles, and each robot's path with start and end markers."""
    from matplotlib.patches import Circle

    for (x, y, r_io), body in zip(scenario.obstacles, scenario.obstacle_body_radii, strict=True):
        ax.add_patch(Circle((x, y), body, color="0.45", zorder=1))
        ax.add_patch(Circle((x, y), r_io, fill=False, color="tab:red", lw=0.8, ls="--",
                            zorder=1))
    for i in range(scenario.n_agents):
        path = record.episode.positions[:, i]
        label = "agent 0 (leader)" if i == 0 else f"agent {i}"
        ax.plot(path[:, 0], path[:, 1], color=_colour(i), lw=1.5, label=label, zorder=3)
        ax.plot(*path[0], "o", mfc="white", mec=_colour(i), ms=markersize, mew=1.5, zorder=4)
        ax.plot(*path[-1], "o", color=_colour(i), ms=markersize, zorder=4)
    for k, outline_alpha in ((0, 0.5), (-1, 1.0)):  # formation outline at start and end
        corners = np.vstack([record.episode.positions[k], record.episode.positions[k][:1]])
        ax.plot(corners[:, 0], corners[:, 1], color="0.3", lw=0.7, alpha=outline_alpha, zorder=2)
    touched = contact_points(record, scenario)
    if len(touched):
        ax.plot(touched[:, 0], touched[:, 1], "x", color="k", ms=markersize + 1, mew=1.5,
                zorder=5, label=f"contact ({record.contacts})")
    every = record.episode.positions.reshape(-1, 2)
    x_low, y_low = every.min(axis=0) - (1.0, 2.0)
    x_high, y_high = every.max(axis=0) + (1.0, 2.0)
    ax.set_xlim(x_low, x_high)
    ax.set_ylim(y_low, y_high)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)


def plot_trajectories(records: dict[str, RunRecord], scenario: Scenario, path: Path) -> None:
    """Figure 1: the main run's paths across the top; below, a zoom on the closest approaches
    of the main and the unfiltered run (:func:`_draw_zoom`), then one small panel per other
    run; contacts are marked with crosses."""
    main = MAIN_RUN if MAIN_RUN in records else next(iter(records))
    others = [name for name in records if name != main]
    zoomed = [main] + [COMPARISON_RUN] * (COMPARISON_RUN in others)
    rows = (len(others) + 2) // 2
    fig = new_figure(figsize=(12, 4.2 + 2.6 * rows))
    grid = fig.add_gridspec(1 + rows, 2, height_ratios=[2.0] + [1.0] * rows)
    ax = fig.add_subplot(grid[0, :])
    closest = closest_obstacle_distances(records[main].episode.positions, scenario).min()
    _draw_field(ax, records[main], scenario, f"{main}: closest obstacle {closest:.3f} m, "
                f"{records[main].contacts} contacts (start: hollow, end: filled; dashed: "
                f"safety distance r = {scenario.obstacles[:, 2].max():g} m)", 7)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="lower right", fontsize=8, ncol=3, framealpha=0.9)
    _draw_zoom(fig.add_subplot(grid[1, 0]), records, zoomed, scenario)
    for k, name in enumerate(others, start=1):
        small = fig.add_subplot(grid[1 + k // 2, k % 2])
        closest = closest_obstacle_distances(records[name].episode.positions, scenario).min()
        _draw_field(small, records[name], scenario, f"{name}: closest obstacle {closest:.3f} m, "
                    f"{records[name].contacts} contacts", 4)
        small.set_xlabel("x [m]", fontsize=8)
        small.set_ylabel("y [m]", fontsize=8)
        small.tick_params(labelsize=7)
        if records[name].contacts:
            small.legend(handles=[line for line in small.get_lines()
                                  if line.get_label().startswith("contact")],
                         loc="lower right", fontsize=7, framealpha=0.9)
    fig.suptitle(f"Paper scenario, {records[main].episode.steps} steps of {scenario.dt:g} s, "
                 f"Pymunk physics: trajectories through the obstacle field (Figure 1)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_control(record: RunRecord, scenario: Scenario, path: Path) -> None:
    """Figure 2: the applied additive command (the paper's u_i^s) and the correction, x and y."""
    times = scenario.dt * np.arange(record.episode.steps)
    fig = new_figure(figsize=(12, 6.5))
    axes = fig.subplots(2, 2, sharex=True)
    for column, axis_name in enumerate("xy"):
        for i in range(scenario.n_agents):
            label = "agent 0 (leader)" if i == 0 else f"agent {i}"
            axes[0, column].plot(times, record.episode.u_applied[:, i, column], color=_colour(i),
                                 lw=1.1, label=label)
            axes[1, column].plot(times, record.episode.corrections[:, i, column], color=_colour(i),
                                 lw=1.1, label=label)
        axes[0, column].set_ylabel(f"applied u_{{i,{axis_name}}} [N]")
        axes[1, column].set_ylabel(f"correction c_{{i,{axis_name}}} [N]")
        axes[1, column].set_xlabel("t [s]")
        for row in range(2):
            axes[row, column].axhline(0.0, color="0.6", lw=0.6)
            axes[row, column].grid(alpha=0.3)
        for bound in (-scenario.u_max, scenario.u_max):
            axes[0, column].axhline(bound, color="0.4", lw=0.7, ls=":")
    axes[0, 0].legend(fontsize=8, loc="lower left")
    lead = ", ".join(f"{v:g}" for v in scenario.leader_command)
    fig.suptitle(
        f"{record.name} run (Figure 2). Top: applied additive command u_i = u_i^nom - c_i, "
        f"what the paper plots as u_i^s\n(the leader's constant ({lead}) N included; "
        f"dotted: box |u| <= {scenario.u_max:g} N). Bottom: safety correction c_i alone.",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


_RUN_STYLES: dict[str, dict[str, Any]] = {
    "none": {"color": "0.45", "lw": 1.0},
    "independent": {"color": "tab:orange", "lw": 1.2, "ls": (0, (4, 3)), "zorder": 4},
    "centralized": {"color": "tab:green", "lw": 1.0},
    "collaborative": {"color": "tab:red", "lw": 2.2, "alpha": 0.8},
    "collaborative_paper_literal": {"color": "tab:purple", "lw": 1.0},
    "collaborative_input_aware": {"color": "tab:cyan", "lw": 1.0},
    "distributed": {"color": "tab:blue", "lw": 1.0, "ls": (0, (1, 2))},
}
"""Line styles of the runs in ``barriers.png`` (independent dashed over collaborative)."""


def plot_barriers(records: dict[str, RunRecord], scenario: Scenario, path: Path) -> None:
    """Write :func:`barriers_figure` to ``path``."""
    barriers_figure(records, scenario).savefig(path, dpi=110)


def barriers_figure(records: dict[str, RunRecord], scenario: Scenario) -> Any:
    """Closest robot-obstacle distance (full range and near r) and robot-robot distance over
    time, one line per run; the legend below the panels, where it hides no curve."""
    r_io = float(scenario.obstacles[:, 2].min())
    fig = new_figure(figsize=(11, 10), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    for name, record in records.items():
        times = scenario.dt * np.arange(record.episode.positions.shape[0])
        obstacle = closest_obstacle_distances(record.episode.positions, scenario)
        agent = closest_robot_distances(record.episode.positions)
        twin = next((other for other in records if other != name and np.array_equal(
            records[other].episode.positions, record.episode.positions)), None)
        label = name if twin is None else f"{name} (identical to {twin})"
        style = {**_RUN_STYLES.get(name, {}), "label": label}
        axes[0].plot(times, obstacle, **style)
        axes[1].plot(times, obstacle, **style)
        axes[2].plot(times, agent, **style)
    for ax in axes[:2]:
        ax.axhline(r_io, color="k", lw=1.0, ls="--", label=f"safety distance r = {r_io:g} m")
        ax.axhline(r_io - SAFETY_TOLERANCE, color="k", lw=0.6, ls=":",
                   label=f"acceptance r - {SAFETY_TOLERANCE:g} m")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("min robot-obstacle\ndistance [m]")
    axes[1].set_ylim(r_io - 0.04, r_io + 0.08)
    axes[1].set_ylabel("same, near r [m]")
    robot_line = axes[2].axhline(scenario.agent_safety_distance, color="k", lw=1.0, ls="-.",
                                 label=f"robot safety distance "
                                       f"{scenario.agent_safety_distance:g} m")
    axes[2].set_ylabel("min robot-robot\ndistance [m]")
    axes[2].set_xlabel("t [s]")
    axes[2].grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend([*handles, robot_line], [*labels, robot_line.get_label()], fontsize=8, ncol=4,
               loc="outside lower center")
    fig.suptitle("Centre-to-centre distances over time, one line per run")
    return fig
