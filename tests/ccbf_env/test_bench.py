"""ccbf bench: a tiny run writes the schema; no timing is asserted (timings are not tests)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from ccbf_app.cli import main
from ccbf_env import batch, bench, shield
from ccbf_env.cbf import constraints
from ccbf_env.env import FormationEnv
from ccbf_env.sim import WorldBatch


def test_run_case_reports_the_split_of_a_step(monkeypatch):
    # A fake clock that only the parts of a step advance, each by its own amount [s]: the
    # reported split must put every amount where it belongs.
    clock = [0.0]
    costs = {"physics": 2.0, "rows": 1.0, "solve": 0.25, "observations": 5.0}

    def advancing(fn, part):
        def advance(*args, **kwargs):
            clock[0] += costs[part]
            return fn(*args, **kwargs)
        return advance

    fake_time = SimpleNamespace(perf_counter=lambda: clock[0])
    for module in (bench, batch, shield):
        monkeypatch.setattr(module, "time", fake_time)
    monkeypatch.setattr(WorldBatch, "step", advancing(WorldBatch.step, "physics"))
    monkeypatch.setattr(constraints.ConstraintBuilder, "build_batch",
                        advancing(constraints.ConstraintBuilder.build_batch, "rows"))
    monkeypatch.setattr(shield.ShieldBatch, "_solve",
                        advancing(shield.ShieldBatch._solve, "solve"))
    monkeypatch.setattr(FormationEnv, "_observations",
                        advancing(FormationEnv._observations, "observations"))
    row = bench.run_case("tow_help", None, "collaborative", steps=5, repeats=2, warmup=3)
    expected = {"physics_us": 2e6, "shield_rows_us": 1e6, "shield_solve_us": 0.25e6,
                "shield_us": 1.25e6, "shield_other_us": 0.0, "obs_reward_us": 5e6,
                "step_us": 2e6 + 1.25e6 + 5e6}
    assert row["shield"] == "collaborative"
    assert {k: row[k] for k in expected} == pytest.approx(expected)
    assert row["steps_per_s_min"] <= 1e6 / row["step_us"] <= row["steps_per_s_max"]


def test_bench_command_writes_json_markdown_and_plot(tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "cases", lambda quick: [("paper", None)])
    monkeypatch.setattr(bench, "_steps_for", lambda n, quick: (4, 2, 1))
    assert main(["bench", "--quick", "--out", str(tmp_path), "--shield", "none",
                 "--shield", "independent"]) == 0
    data = json.loads((tmp_path / "bench.json").read_text())
    assert {"cpu", "cores", "numpy", "daqp"} <= set(data["machine"])
    assert [c["shield"] for c in data["cases"]] == ["none", "independent"]
    assert "| paper | 3 | independent |" in (tmp_path / "bench.md").read_text()
    assert (tmp_path / "bench_scaling.png").read_bytes()[:4] == b"\x89PNG"


def test_default_cases_measure_the_distributed_shield_on_small_formations_only():
    default = bench.bench_cases(quick=False)
    sizes = {n for _, n, shield in default if shield == "distributed"}
    assert sizes and max(n or 3 for n in sizes) <= bench.DISTRIBUTED_MAX_N
    assert ("random", 100, "centralized") in default
    named = bench.bench_cases(quick=False, shields=("distributed",))
    assert ("random", 100, "distributed") in named
