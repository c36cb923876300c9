"""Baseline evaluation: spec parsing, a tiny evaluation end to end, aggregates, workers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ccbf_env import ConfigError
from evaluation.evaluate import (
    DEFAULT_INIT_NOISE,
    TIMING_KEYS,
    batches,
    env_kwargs,
    evaluate,
    expand,
    parse_list,
    parse_spec,
    run_jobs,
    validate,
)
from evaluation.report import NUMERIC, aggregate, shield_summary, shield_table

ROW_KEYS = {"scenario", "shield", "policy", "seed", "success", "safe", "finished", "contacts",
            "min_distance_margin", "formation_error", "intervention", "certified_fraction",
            "rounds_mean", "ms_per_step", "steps", "violation_steps", "fallback_steps",
            "requests", "compromises", "capped_steps", "stalled_steps"}
TINY = (parse_list("paper:max_cycles=25,tow_help:max_cycles=25", "scenarios"),
        parse_list("none,collaborative", "shields"),
        parse_list("constant_leader,random", "policies"))


def test_parse_spec_values_and_aliases() -> None:
    spec = parse_spec(" random:N=5:obstacle_density=0.02:name=x:flag=true ")
    assert spec.name == "random"
    assert spec.label == "random:N=5:obstacle_density=0.02:name=x:flag=true"
    assert dict(spec.params) == {"n_agents": 5, "obstacle_density": 0.02, "name": "x",
                                 "flag": True}
    assert isinstance(dict(spec.params)["n_agents"], int)
    assert [s.label for s in parse_list("paper, corridor,", "scenarios")] == ["paper", "corridor"]
    for bad in ("paper:max_cycles", ":x=1", "paper:=3"):
        with pytest.raises(ConfigError):
            parse_spec(bad)
    with pytest.raises(ConfigError, match="--shields: no shields"):
        parse_list(" , ", "shields")


def test_env_kwargs_seeds_tau_and_shield_options() -> None:
    none = parse_spec("none")
    generated = env_kwargs(parse_spec("random:N=4"), none, seed=7)
    assert generated["seed"] == 7 and generated["n_agents"] == 4 and "init_noise" not in generated
    fixed = env_kwargs(parse_spec("paper"), none, seed=7)
    assert fixed["init_noise"] == DEFAULT_INIT_NOISE and "seed" not in fixed
    assert fixed["shield_config"] is None
    swept = env_kwargs(parse_spec("tow_help"), parse_spec("centralized:tau=0.05"), seed=0)
    assert swept["tau"] == 0.05 and swept["shield"] == "centralized"
    inverse = env_kwargs(parse_spec("gate"), parse_spec(
        "collaborative:neighbor_accel_scaling=paper_inverse_tau"), seed=0)
    assert inverse["shield_config"].neighbor_accel_scaling == "paper_inverse_tau"
    literal = env_kwargs(parse_spec("paper"), parse_spec("collaborative:config=paper_literal:"
                                                         "max_rounds=4"), seed=0)
    assert literal["shield_config"].capability_lp == "paper_literal"
    assert literal["shield_config"].max_rounds == 4
    for scenario, shield, match in (("moon", "none", "unknown scenario"),
                                    ("paper", "magic", "unknown shield"),
                                    ("paper", "collaborative:colour=red", "unknown shield opt")):
        with pytest.raises(ConfigError, match=match):
            env_kwargs(parse_spec(scenario), parse_spec(shield), seed=0)


def test_validate_names_the_failing_combination() -> None:
    jobs = expand([(parse_list("paper", "s"), parse_list("none", "s"),
                    parse_list("consensus:shape=star", "p"))], seeds=1)
    with pytest.raises(ConfigError, match="paper / none / consensus:shape=star"):
        validate(jobs)
    with pytest.raises(ConfigError, match="seeds"):
        expand([TINY], seeds=0)


def _tiny_evaluation(tmp_path: Path, workers: int) -> dict[str, Any]:
    return evaluate(expand([TINY], seeds=2), tmp_path, workers=workers, progress=False,
                    plots=workers == 1, meta={"command": "test"})


def test_tiny_evaluation_end_to_end(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    results = _tiny_evaluation(tmp_path, workers=1)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["meta"]["episodes"] == 16 == len(on_disk["episodes"])
    rows = on_disk["episodes"]
    for row in rows:
        assert ROW_KEYS <= set(row)
        assert row["steps"] == 25 and not row["finished"] and not row["success"]
        assert row["safe"] == (row["contacts"] == 0 and row["violation_steps"] == 0)
    assert [(r["scenario"], r["shield"], r["policy"], r["seed"]) for r in rows][:3] == [
        ("paper:max_cycles=25", "none", "constant_leader", 0),
        ("paper:max_cycles=25", "none", "constant_leader", 1),
        ("paper:max_cycles=25", "none", "random", 0)]
    none_rows = [r for r in rows if r["shield"] == "none"]
    assert all(r["certified_fraction"] == 0.0 and r["intervention"] == 0.0 for r in none_rows)
    groups = on_disk["groups"]
    assert len(groups) == 8 and all(g["episodes"] == 2 for g in groups)
    for g in groups:
        members = [r for r in rows if (r["scenario"], r["shield"], r["policy"])
                   == (g["scenario"], g["shield"], g["policy"])]
        assert g["safe_rate"] == np.mean([m["safe"] for m in members])
        assert g["intervention_mean"] == pytest.approx(np.mean([m["intervention"]
                                                                for m in members]))
        assert g["min_distance_margin_min"] == min(m["min_distance_margin"] for m in members)
    assert [s["shield"] for s in on_disk["shields"]] == ["none", "collaborative"]
    assert results["groups"] == groups
    markdown = (tmp_path / "results.md").read_text()
    assert "## `tow_help:max_cycles=25`" in markdown and "| `collaborative` | `random` | 2 |" \
        in markdown and "Command: `test`" in markdown
    pngs = {p.name for p in tmp_path.glob("*.png")}
    assert pngs == {"safety_vs_intervention.png", "rates.png"}


def test_workers_give_the_same_rows(tmp_path: Path) -> None:
    jobs = expand([TINY], seeds=2)
    serial = run_jobs(jobs, workers=1, progress=False)
    parallel = run_jobs(jobs, workers=2, progress=False)
    assert len(parallel) == len(serial)
    for a, b in zip(serial, parallel, strict=True):
        assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {
            k: v for k, v in b.items() if k not in TIMING_KEYS}


def _untimed(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in rows]


def test_batched_rows_equal_one_env_per_episode() -> None:
    """2 scenarios x 2 shields x 3 seeds: the seeds of crossing run as one batch (episodes that
    reach the goal at different steps), the generated field's seeds alone; every row but the
    timings is the one-env-per-episode row, serially and over 2 workers."""
    jobs = expand([(parse_list("crossing,random:N=3:max_cycles=60", "scenarios"),
                    parse_list("independent,collaborative", "shields"),
                    parse_list("goal_seeking", "policies"))], seeds=3)
    pieces = batches(jobs)
    assert sorted(len(p) for p in pieces) == [1] * 6 + [3, 3]
    assert all(len({(j.scenario, j.shield, j.policy) for j in p}) == 1 for p in pieces)
    unbatched = run_jobs(jobs, progress=False, batch=False)
    batched = run_jobs(jobs, progress=False)
    assert [r["seed"] for r in batched] == [j.seed for j in jobs]
    assert _untimed(batched) == _untimed(unbatched)
    crossing = [r for r in batched if r["scenario"] == "crossing"]
    assert all(r["finished"] for r in crossing) and len({r["steps"] for r in crossing}) > 1
    assert set(batched[0]) == set(unbatched[0])
    assert _untimed(run_jobs(jobs, workers=2, progress=False)) == _untimed(unbatched)


def test_batches_cap_and_split_for_the_workers() -> None:
    jobs = expand([(parse_list("paper", "s"), parse_list("none", "s"),
                    parse_list("constant_leader", "p"))], seeds=5)
    assert [[j.seed for j in p] for p in batches(jobs, max_batch=2)] == [[0, 1], [2, 3], [4]]
    assert [[j.seed for j in p] for p in batches(jobs, workers=3)] == [[0, 1], [3, 4], [2]]
    assert len(batches(jobs, workers=8)) == 5


def test_aggregate_rates_and_spread() -> None:
    base = {"scenario": "s", "shield": "none", "policy": "p", "success": False, "finished": True,
            **{k: 0 for k in NUMERIC}}
    rows = [{**base, "safe": True, "min_distance_margin": 0.5, "contacts": 0},
            {**base, "safe": False, "min_distance_margin": -0.1, "contacts": 2},
            {**base, "safe": True, "min_distance_margin": None, "contacts": 1}]
    (group,) = aggregate(rows)
    assert group["safe_rate"] == pytest.approx(2 / 3) and group["safe"] == 2
    assert group["finish_rate"] == 1.0 and group["success_rate"] == 0.0
    assert group["contacts_mean"] == 1.0 and group["contacts_std"] == pytest.approx(1.0)
    assert group["min_distance_margin_mean"] == pytest.approx(0.2)
    assert group["min_distance_margin_min"] == -0.1


def test_a_scenario_without_a_goal_reports_no_finish_rate(tmp_path: Path) -> None:
    """gate has no goal: its rows have no finish or success, its groups no finish or success
    rate (None, "-" in the tables), and the pooled rates count only the episodes with a goal;
    results.json records the versions, the commit and every parameter."""
    jobs = expand([(parse_list("gate:max_cycles=15,tow_help:max_cycles=15", "scenarios"),
                    parse_list("none,collaborative:tau=0.02", "shields"),
                    parse_list("constant_leader", "policies"))], seeds=1)
    results = evaluate(jobs, tmp_path, progress=False, plots=False, meta={"command": "test"})
    gate_rows = [r for r in results["episodes"] if r["scenario"].startswith("gate")]
    assert gate_rows and all(r["finished"] is None and r["success"] is None for r in gate_rows)
    assert all(r["safe"] in (True, False) for r in gate_rows)
    for group in results["groups"]:
        no_goal = group["scenario"].startswith("gate")
        assert (group["finish_rate"] is None) == no_goal == (group["success_rate"] is None)
        assert group["safe_rate"] is not None
    pooled = {s["shield"]: s for s in results["shields"]}
    assert pooled["none"]["finish_rate"] == 0.0  # tow_help's episode alone: not reached
    markdown = (tmp_path / "results.md").read_text()
    assert "| - (no goal) | - (no goal) |" in markdown
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["versions"]["numpy"] == np.__version__ and "machine" in meta and "git" in meta
    gate = meta["parameters"]["scenarios"]["gate:max_cycles=15"]
    assert gate["goal"] is None and gate["max_cycles"] == 15 and len(gate["obstacles"]) == 2
    shield = meta["parameters"]["shields"]["collaborative:tau=0.02"]
    assert shield["mode"] == "collaborative" and shield["tau"] == 0.02
    assert shield["config"]["safety_margin"] > 0


def test_pooled_rates_without_any_goal_are_none() -> None:
    row = {"scenario": "gate", "shield": "none", "policy": "p", "safe": True, "success": None,
           "finished": None, "min_distance_margin": 0.1, "n_agents": 3,
           **{k: 0 for k in NUMERIC}}
    (group,) = aggregate([row, row])
    assert group["finish_rate"] is None and group["finished"] is None
    (pooled,) = shield_summary([row])
    assert pooled["finish_rate"] is None and pooled["success_rate"] is None
    assert "| 100% | - | - |" in shield_table([pooled])


def test_pooled_fallback_share_weighs_robot_steps() -> None:
    def row(steps: int, n: int, share: float) -> dict[str, Any]:
        return {"scenario": "s", "shield": "centralized", "policy": "p", "safe": True,
                "success": True, "finished": True, **{k: 0 for k in NUMERIC},
                "steps": steps, "n_agents": n, "fallback_share": share}

    (pooled,) = shield_summary([row(100, 3, 0.0), row(100, 1, 0.4)])
    assert pooled["fallback_share"] == pytest.approx(40 / 400)
    assert "| 10.00% |" in shield_table([pooled])


def test_scale_suite_runs_the_distributed_shield_up_to_its_largest_n() -> None:
    from evaluation.suites import SCALE_DISTRIBUTED_MAX_N, SCALE_N, SUITES

    jobs = expand([(parse_list(s, "scenarios"), parse_list(m, "shields"),
                    parse_list(p, "policies")) for s, m, p in SUITES["scale"].blocks], seeds=1)
    n_of = {job.scenario.label: dict(job.scenario.params)["n_agents"] for job in jobs}
    assert sorted(set(n_of.values())) == list(SCALE_N)
    distributed = {n_of[j.scenario.label] for j in jobs if j.shield.label == "distributed"}
    assert max(distributed) == SCALE_DISTRIBUTED_MAX_N
    assert {j.policy.label for j in jobs} == {"consensus", "goal_seeking", "random"}


def test_scale_plot_needs_a_family_at_two_robot_counts(tmp_path: Path) -> None:
    from evaluation.report import plot_scale

    def row(scenario: str, n: int, safe: bool) -> dict[str, Any]:
        return {"scenario": scenario, "shield": "centralized", "n_agents": n, "safe": safe,
                "finished": True}

    assert not plot_scale([row("random:N=3", 3, True)], tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
    rows = [row("random:N=3", 3, True), row("random:N=5", 5, False)]
    assert plot_scale(rows, tmp_path / "scale.png") and (tmp_path / "scale.png").stat().st_size
