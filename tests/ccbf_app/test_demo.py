"""``ccbf demo``: files, metrics schema, determinism and the paper demo's safety claim."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_app.cli import main
from ccbf_app.demo import run_demo
from ccbf_app.demo.figures import barriers_figure, closest_approach, contact_points
from ccbf_app.demo.gif import GIF_LEGEND_HEIGHT, SCALE_BAR, legend_strip
from ccbf_app.demo.runs import DEMO_RUNS, run_metrics, run_one
from ccbf_app.demo.summary import metrics_table
from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.errors import ConfigError, DependencyNotInstalled
from ccbf_env.metrics import SAFETY_TOLERANCE
from ccbf_env.progress import Progress
from ccbf_env.render import ARROW_LENGTH, NOMINAL_ARROW, view_bounds
from ccbf_env.scenarios import make_scenario

pytest.importorskip("matplotlib")
pytest.importorskip("PIL")
pytest.importorskip("pygame")

SHORT_STEPS = 150
FILES = ("trajectories.png", "control.png", "barriers.png", "demo.gif", "metrics.json",
         "summary.md")
RUN_KEYS: dict[str, type | tuple[type, ...]] = {
    "min_obstacle_distance": float, "min_agent_distance": float, "contacts": int,
    "steps": int, "certified_fraction": float, "rounds_max": int, "rounds_mean": float,
    "requests": int, "compromises": int, "fallbacks": int, "final_positions": list,
    "shield_ms_per_step_median": float, "wall_s": float, "min_obstacle_clearance": float,
    "violation_steps": int, "followers_swapped": bool, "shield": str,
    "shield_config": (str, type(None)), "unconverged_steps": int, "stalled_steps": int,
    "capped_steps": int,
}
TIMINGS = ("shield_ms_per_step_median", "wall_s")


@pytest.fixture(scope="module")
def short_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """Every run for SHORT_STEPS steps, with the GIF."""
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo(out, max_cycles=SHORT_STEPS, progress=False)


def test_short_demo_writes_every_file(short_demo: tuple[Path, dict[str, Any]]) -> None:
    out, _ = short_demo
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "demo.gif").read_bytes()[:6] == b"GIF89a"


def test_metrics_schema(short_demo: tuple[Path, dict[str, Any]]) -> None:
    out, returned = short_demo
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == returned
    assert set(metrics) == {"scenario", "meta", "parameters", "runs"}
    assert metrics["scenario"] == "paper"
    meta = metrics["meta"]
    assert meta["command"] == f"ccbf demo --out {out.name} --steps {SHORT_STEPS}"  # no /tmp/..
    assert meta["version"] and meta["versions"]["numpy"] == np.__version__
    assert meta["git"] is None or len(meta["git"]["commit"]) == 40
    scenario = metrics["parameters"]["scenario"]
    assert scenario["max_cycles"] == SHORT_STEPS and scenario["leader_command"] == [14.0, 1.0]
    assert len(scenario["obstacles"]) == 24 and scenario["goal"] == [20.0, 1.0]
    shields = metrics["parameters"]["shields"]
    assert list(shields) == list(DEMO_RUNS) and shields["none"]["mode"] == "none"
    assert shields["collaborative_paper_literal"]["config"]["capability_lp"] == \
        ShieldConfig.paper_literal().capability_lp
    assert shields["collaborative"]["config"]["safety_margin"] == ShieldConfig().safety_margin
    assert list(metrics["runs"]) == list(DEMO_RUNS)
    for name, run in metrics["runs"].items():
        for key, kind in RUN_KEYS.items():
            assert isinstance(run[key], kind), (name, key, run[key])
            assert not (kind is int and isinstance(run[key], bool)), (name, key)
        assert run["steps"] == SHORT_STEPS
        assert np.asarray(run["final_positions"]).shape == (3, 2)
        assert 0.0 <= run["certified_fraction"] <= 1.0
    assert metrics["runs"]["none"]["certified_fraction"] == 0.0
    assert metrics["runs"]["collaborative"]["shield_config"] is None
    assert metrics["runs"]["collaborative_paper_literal"]["shield_config"] == "paper_literal"


def test_summary_is_self_contained(short_demo: tuple[Path, dict[str, Any]]) -> None:
    text = (short_demo[0] / "summary.md").read_text()
    for name in DEMO_RUNS:
        assert f"`{name}`" in text
    assert "## Parameters" in text and "(14, 1) N" in text
    assert "safety_margin = 0.005 m" in text
    assert "--steps 150" in text


def test_demo_is_deterministic_apart_from_timings(
        short_demo: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    again = run_demo(tmp_path, shields=["collaborative_paper_literal", "none"], gif=False,
                     max_cycles=SHORT_STEPS, progress=False)
    for name, run in again["runs"].items():
        first = short_demo[1]["runs"][name]
        assert {k: v for k, v in run.items() if k not in TIMINGS} == \
            {k: v for k, v in first.items() if k not in TIMINGS}


def test_subset_and_no_gif(tmp_path: Path) -> None:
    metrics = run_demo(tmp_path, shields=["centralized"], gif=False, max_cycles=20,
                       progress=False)
    assert list(metrics["runs"]) == ["centralized"]
    assert not (tmp_path / "demo.gif").exists()
    assert (tmp_path / "trajectories.png").is_file()


def test_cli_demo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    code = main(["demo", "--out", str(out), "--shield", "collaborative", "none", "--no-gif",
                 "--steps", "30", "--no-progress"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics["runs"]) == ["none", "collaborative"]
    assert metrics["runs"]["collaborative"]["steps"] == 30
    assert "| `collaborative` |" in capsys.readouterr().out
    assert "`ccbf demo --out " in (out / "summary.md").read_text()


@pytest.mark.parametrize("argv", [["--shield", "cooperative"], ["--steps", "0"],
                                  ["--steps", "-1"], ["--steps", "many"]])
def test_cli_demo_usage_errors_are_one_line_naming_the_flag(
        argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", *argv, "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"ccbf demo: error: argument {argv[0]}: ")
    assert "max_cycles" not in err  # the flag's name, not the library's
    assert not (tmp_path / "metrics.json").exists()


def test_bad_arguments_raise_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="demo runs"):
        run_demo(tmp_path, shields=["collaborative", "cooperative"], progress=False)
    with pytest.raises(ConfigError, match="demo runs"):
        run_demo(tmp_path, shields=[], progress=False)
    with pytest.raises(ConfigError, match="max_cycles"):
        run_demo(tmp_path, max_cycles=0, progress=False)


def test_missing_matplotlib_names_the_render_extra(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(DependencyNotInstalled, match=r'pip install -e "\.\[render\]"'):
        run_demo(tmp_path, max_cycles=5, progress=False)
    assert not (tmp_path / "metrics.json").exists()


def test_progress_without_tqdm_prints_percentages(monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "tqdm", None)
    bar = Progress(total=20, desc="ccbf demo", enabled=True)
    bar.label("collaborative")
    for _ in range(20):
        bar.update()
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "ccbf demo:   5% (collaborative)"
    assert lines[-1] == "ccbf demo: 100% (collaborative)"
    assert len(lines) == 11


@pytest.fixture(scope="module")
def full_runs() -> dict[str, Any]:
    """Every demo run for the full 1,300 steps (no rendering): records and metrics."""
    scenario = make_scenario("paper")
    records = {name: run_one(name) for name in DEMO_RUNS}
    return {"records": records,
            "metrics": {name: run_metrics(r, scenario) for name, r in records.items()}}


def test_paper_demo_safety_claims(full_runs: dict[str, Any]) -> None:
    """The issue's acceptance on the real 1,300-step runs (docs/math.md §8.1, §8.2).

    Collaborative and centralized keep every robot >= r - 1e-3 from every obstacle with zero
    contacts; with the recommended LP no request is sent, so collaborative == independent;
    the paper-literal preset does exchange requests and stays safe too.
    """
    records, metrics = full_runs["records"], full_runs["metrics"]
    for name in ("collaborative", "centralized", "collaborative_paper_literal"):
        m = metrics[name]
        assert m["steps"] == 1300, name
        assert m["min_obstacle_distance"] >= 1.0 - SAFETY_TOLERANCE, (name, m)
        assert m["violation_steps"] == 0 and m["contacts"] == 0, (name, m)
    assert metrics["collaborative"]["requests"] == 0
    assert metrics["collaborative"]["certified_fraction"] == 1.0
    np.testing.assert_array_equal(records["collaborative"].episode.positions,
                                  records["independent"].episode.positions)
    assert metrics["collaborative_paper_literal"]["requests"] > 0
    assert metrics["none"]["contacts"] > 0


def _table_rows(markdown: str) -> list[list[str]]:
    """The body rows of the first Markdown table starting with ``| run |``, as cells."""
    lines = markdown.splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("| run |"))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_readme_table_is_current(full_runs: dict[str, Any]) -> None:
    """The README's Paper reproduction table is what the code produces (timings aside)."""
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    expected = _table_rows(metrics_table(full_runs["metrics"]))
    found = _table_rows(readme)
    assert [row[:-1] for row in found] == [row[:-1] for row in expected], (
        "README.md's Paper reproduction table is stale: run `ccbf demo --out docs/figures` and "
        "copy docs/figures/summary.md's table (and the numbers quoted below it) into README.md")


def test_contacts_are_located_on_the_obstacles() -> None:
    """The crosses of trajectories.png: one per contact, on the rim of an obstacle body."""
    scenario = make_scenario("paper")
    record = run_one("none", 420)  # the unfiltered run's first contacts: steps 208 and 396
    points = contact_points(record, scenario)
    assert record.contacts >= 2 and len(points) >= record.contacts
    to_centres = np.linalg.norm(points[:, None] - scenario.obstacles[None, :, :2], axis=-1)
    np.testing.assert_allclose(to_centres.min(axis=1), scenario.obstacle_body_radii[0],
                               atol=0.03)  # Pymunk lets bodies overlap by up to ~2 cm
    assert len(contact_points(run_one("collaborative", 420), scenario)) == 0
    t, i, o, distance = closest_approach(record, scenario)
    assert distance == pytest.approx(run_metrics(record, scenario)["min_obstacle_distance"])
    assert np.linalg.norm(record.episode.positions[t, i] - scenario.obstacles[o, :2]) == \
        pytest.approx(distance)


def test_gif_legend_strip_is_at_the_frames_scale() -> None:
    scenario = make_scenario("paper")
    strip = legend_strip(800, scenario)
    assert strip.shape == (GIF_LEGEND_HEIGHT, 800, 3)
    ink = np.flatnonzero((strip < 200).any(axis=2).any(axis=0))
    x_min, x_max, _, _ = view_bounds(scenario)
    bar = SCALE_BAR * 800 / (x_max - x_min)
    assert ink.max() > 800 - 8 - bar  # the scale bar reaches the right-hand side
    nominal = np.all(strip == NOMINAL_ARROW, axis=2).any(axis=0)
    assert np.flatnonzero(nominal).size > 0.9 * ARROW_LENGTH * 800 / (x_max - x_min) - 10


def test_the_barriers_legend_lies_below_the_panels() -> None:
    """One legend for the figure, outside every panel: it covers no curve (it covered the
    top panel's curves after t = 12 s)."""
    records = {name: run_one(name, max_cycles=40) for name in ("none", "collaborative")}
    fig = barriers_figure(records, make_scenario("paper"))
    fig.draw_without_rendering()
    assert len(fig.legends) == 1 and all(ax.get_legend() is None for ax in fig.axes)
    legend = fig.legends[0].get_window_extent()
    assert not any(legend.overlaps(ax.get_window_extent()) for ax in fig.axes)
    labels = [text.get_text() for text in fig.legends[0].get_texts()]
    assert labels[0].startswith("none") and labels[1].startswith("collaborative")
    assert "robot safety distance 1 m" in labels
