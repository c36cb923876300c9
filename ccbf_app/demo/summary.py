"""``summary.md`` of the demo: the table of runs, the parameters and how the runs differ from
the paper and the authors' code. The prose is in ``summary_template.md`` (package data); this
module computes the values it needs."""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from ccbf_app.demo.runs import SCENARIO, RunRecord
from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.metrics import SAFETY_TOLERANCE
from ccbf_env.scenarios import Scenario

_TABLE_COLUMNS = (
    ("run", "{}"), ("min obstacle dist [m]", "{:.4f}"), ("min robot dist [m]", "{:.3f}"),
    ("contacts", "{}"), ("violation steps", "{}"), ("certified", "{:.1%}"),
    ("rounds max / mean", "{}"), ("requests", "{}"), ("compromises", "{}"),
    ("fallbacks", "{}"), ("leader final (x, y) [m]", "{}"), ("shield ms/step", "{:.3f}"),
)
_SECTION = re.compile(r"^<!-- section: (\w+) -->\n", re.MULTILINE)


def template_sections() -> dict[str, Template]:
    """The sections of ``summary_template.md`` by name (the text between two markers)."""
    text = resources.files("ccbf_app.demo").joinpath("summary_template.md").read_text(
        encoding="utf-8")
    parts = _SECTION.split(text)[1:]  # [name, body, name, body, ...] after the header comment
    return {name: Template(body.rstrip("\n")) for name, body in zip(parts[::2], parts[1::2],
                                                                      strict=True)}


def metrics_table(runs: dict[str, dict[str, Any]]) -> str:
    """A Markdown table of the runs (the columns of :data:`_TABLE_COLUMNS`)."""
    lines = ["| " + " | ".join(name for name, _ in _TABLE_COLUMNS) + " |",
             "|" + "---|" * len(_TABLE_COLUMNS)]
    for name, m in runs.items():
        leader = m["final_positions"][0]
        values = (f"`{name}`", m["min_obstacle_distance"], m["min_agent_distance"],
                  m["contacts"], m["violation_steps"], m["certified_fraction"],
                  f"{m['rounds_max']} / {m['rounds_mean']:.3f}", m["requests"],
                  m["compromises"], m["fallbacks"], f"({leader[0]:.2f}, {leader[1]:.2f})",
                  m["shield_ms_per_step_median"])
        lines.append("| " + " | ".join(fmt.format(v) for (_, fmt), v
                                        in zip(_TABLE_COLUMNS, values, strict=True)) + " |")
    return "\n".join(lines)


def _same_trajectory(records: dict[str, RunRecord], a: str, b: str) -> bool | None:
    if a not in records or b not in records:
        return None
    return bool(np.array_equal(records[a].episode.positions, records[b].episode.positions))


def differences_from_paper(metrics: dict[str, dict[str, Any]],
                           records: dict[str, RunRecord], scenario: Scenario,
                           safety_margin: float) -> str:
    """Markdown bullets: how this run differs from the paper and the authors' code."""
    sections = template_sections()
    lines = []
    shielded = [m for name, m in metrics.items() if name != "none"] or list(metrics.values())
    collaborative = metrics.get("collaborative")
    if collaborative is not None:
        same = _same_trajectory(records, "collaborative", "independent")
        same_text = {True: "so its trajectory is identical to the independent shield's",
                     False: "yet its trajectory differs from the independent shield's",
                     None: "(the independent run was not part of this demo)"}[same]
        lines.append(sections["no_requests"].substitute(
            requests=collaborative["requests"], steps=collaborative["steps"],
            same_text=same_text))
    literal = metrics.get("collaborative_paper_literal")
    if literal is not None:
        lines.append(sections["literal"].substitute(
            requests=literal["requests"], request_steps=literal["request_steps"],
            compromises=literal["compromises"], unconverged=literal["unconverged_steps"],
            stalled=literal["stalled_steps"], capped=literal["capped_steps"],
            max_rounds=ShieldConfig().max_rounds, certified=f"{literal['certified_fraction']:.1%}",
            closest=f"{literal['min_obstacle_distance']:.4f}", contacts=literal["contacts"]))
    if metrics:
        lines.append(sections["swap"].substitute(described=", ".join(
            f"{name}: {'yes' if m['followers_swapped'] else 'no'}"
            for name, m in metrics.items())))
    lines.append(sections["fixed"].substitute(
        u_max=f"{scenario.u_max:g}", tau=f"{scenario.tau:g}", safety_margin=f"{safety_margin:g}",
        r=f"{scenario.obstacles[:, 2].max():g}", substeps=scenario.physics_substeps,
        dt=f"{scenario.dt:g}", robot_radius=f"{scenario.robot_radius:g}",
        body_gap=f"{scenario.robot_radius + scenario.contact_clearance:g}",
        closest_pair=f"{min(m['min_agent_distance'] for m in shielded):.2f}",
        agent_safety_distance=f"{scenario.agent_safety_distance:g}",
        steps=max(m["steps"] for m in metrics.values())))
    return "\n".join(lines)


def parameters(scenario: Scenario) -> str:
    """Markdown bullets: the scenario's and the shield presets' parameters."""
    default = ShieldConfig()
    literal = ShieldConfig.paper_literal()
    return template_sections()["parameters"].substitute(
        scenario=SCENARIO, n_agents=scenario.n_agents,
        starts=", ".join(f"({x:g}, {y:g})" for x, y in scenario.initial_positions),
        n_obstacles=scenario.n_obstacles,
        obstacle_xs=sorted({float(x) for x in scenario.obstacles[:, 0]}),
        obstacle_ys=sorted({round(float(y), 2) for y in scenario.obstacles[:, 1]}),
        r=f"{scenario.obstacles[:, 2].max():g}", mass=f"{scenario.mass[0]:g}",
        stiffness=f"{scenario.stiffness.max():g}", rest_length=f"{scenario.rest_lengths.max():g}",
        damping=f"{scenario.damping.max():g}", lead_x=f"{scenario.leader_command[0]:g}",
        lead_y=f"{scenario.leader_command[1]:g}", u_max=f"{scenario.u_max:g}",
        alpha0=f"{scenario.alpha0:g}", tau=f"{scenario.tau:g}", dt=f"{scenario.dt:g}",
        substeps=scenario.physics_substeps, robot_radius=f"{scenario.robot_radius:g}",
        capability_lp=default.capability_lp, scaling=default.neighbor_accel_scaling,
        box=default.box, inter_agent_rows=default.inter_agent_rows,
        braking_rows=default.braking_rows, pair_braking_rows=default.pair_braking_rows,
        final_fallback=default.final_fallback,
        own_rows=default.own_rows_in_base_set, safety_margin=f"{default.safety_margin:g}",
        max_rounds=default.max_rounds, solver=default.solver,
        literal_lp=literal.capability_lp, literal_scaling=literal.neighbor_accel_scaling,
        literal_box=literal.box, literal_fallback=literal.final_fallback)


def write_summary(metrics: dict[str, dict[str, Any]], records: dict[str, RunRecord],
                  scenario: Scenario, path: Path, command: str) -> None:
    """``summary.md``: table of runs, parameters, differences from the paper and code."""
    text = template_sections()["document"].substitute(
        command=command, tolerance=f"{SAFETY_TOLERANCE:g}", table=metrics_table(metrics),
        parameters=parameters(scenario),
        differences=differences_from_paper(metrics, records, scenario,
                                           ShieldConfig().safety_margin))
    path.write_text(text + "\n", encoding="utf-8")
