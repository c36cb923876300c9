"""ccbf bench: a tiny run writes the schema; no timing is asserted (timings are not tests)."""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import gymnasium
import numpy as np
import pytest

from ccbf_app import bench as bench_cmd
from ccbf_app.cli import main
from ccbf_env import batch, bench, shield
from ccbf_env.cbf import constraints
from ccbf_env.env import FormationEnv
from ccbf_env.scenarios import make_scenario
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


def test_bench_command_writes_json_markdown_and_plot(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench_cmd, "cases", lambda quick: [("paper", None)])
    monkeypatch.setattr(bench_cmd, "_steps_for", lambda n, quick: (4, 2, 1))
    monkeypatch.setattr(bench_cmd, "batch_cases", lambda shields=None, sizes=None: [])
    assert main(["bench", "--quick", "--out", str(tmp_path), "--shield", "none",
                 "--shield", "independent"]) == 0
    data = json.loads((tmp_path / "bench.json").read_text())
    assert {"cpu", "cores", "numpy", "daqp"} <= set(data["machine"])
    assert [c["shield"] for c in data["cases"]] == ["none", "independent"]
    assert "| paper | 3 | independent |" in (tmp_path / "bench.md").read_text()
    assert (tmp_path / "bench_scaling.png").read_bytes()[:4] == b"\x89PNG"
    assert f"to {tmp_path}/bench.json, bench.md, bench_scaling.png" in capsys.readouterr().out


def test_default_cases_cap_the_costly_modes_and_reach_1000_robots():
    default = bench_cmd.bench_cases(quick=False)
    for mode, cap in bench_cmd.MAX_N.items():
        sizes = {n for _, n, shield in default if shield == mode}
        assert sizes and max(n or 3 for n in sizes) == cap
    assert ("random", 100, "centralized") in default
    assert ("random", 1000, "collaborative") in default and ("random", 1000, "none") in default
    named = bench_cmd.bench_cases(quick=False, shields=("distributed",))
    assert ("random", 100, "distributed") in named


def _tiny(monkeypatch, peers=(), batch=False):
    """A run of one paper case per shield named, short blocks, the given peer cases."""
    monkeypatch.setattr(bench_cmd, "cases", lambda quick: [("paper", None)])
    monkeypatch.setattr(bench_cmd, "_steps_for", lambda n, quick: (4, 2, 1))
    monkeypatch.setattr(bench_cmd, "_batch_steps_for", lambda k, quick: (3, 2, 1))
    monkeypatch.setattr(bench_cmd, "PEER_CASES", tuple(peers))
    if not batch:
        monkeypatch.setattr(bench_cmd, "batch_cases", lambda shields=None, sizes=None: [])


ROW_KEYS = {"env", "scenario", "n_agents", "shield", "batch", "steps_per_s_median",
            "steps_per_s_min", "steps_per_s_max", "env_steps_per_s", "agent_steps_per_s",
            "step_us", *bench.SPLIT, "steps", "repeats"}


def test_every_row_has_the_same_columns_and_agent_steps(tmp_path, monkeypatch):
    _tiny(monkeypatch)
    rows = bench_cmd.run_bench(tmp_path, quick=True, shields=("none",), progress=False)
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["cases"] == rows and data["batch_speedups"] == []
    (row,) = rows
    assert ROW_KEYS <= set(row)
    assert (row["env"], row["batch"], row["n_agents"]) == ("ccbf", 1, 3)
    assert row["agent_steps_per_s"] == pytest.approx(3 * row["steps_per_s_median"])


def _hide_peers(monkeypatch, *packages):
    for name in packages:
        monkeypatch.setitem(sys.modules, name, None)  # import fails as if not installed


def test_peers_without_mpe2_and_vmas_name_the_extra_and_exit_2(tmp_path, monkeypatch, capsys):
    _tiny(monkeypatch, peers=bench_cmd.PEER_CASES)
    _hide_peers(monkeypatch, "mpe2", "vmas")
    assert main(["bench", "--peers", "--quick", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert 'pip install -e ".[peers]"' in err and "mpe2" in err and "vmas" in err
    assert not (tmp_path / "out").exists()  # nothing ran


def test_peers_run_what_is_installed_and_say_what_was_skipped(tmp_path, monkeypatch, capsys):
    pytest.importorskip("mpe2")
    _tiny(monkeypatch, peers=[bench_cmd.PeerCase("mpe2", "simple_spread_v4"),
                              bench_cmd.PeerCase("vmas", "navigation")])
    _hide_peers(monkeypatch, "vmas")
    assert main(["bench", "--peers", "--quick", "--out", str(tmp_path), "--shield", "none"]) == 0
    out = capsys.readouterr().out
    assert "vmas is not installed, skipping VMAS (navigation)" in out
    cases = json.loads((tmp_path / "bench.json").read_text())["cases"]
    assert [(c["env"], c["scenario"]) for c in cases] == [("ccbf", "paper"),
                                                         ("mpe2", "simple_spread_v4")]


@pytest.mark.parametrize("case", bench_cmd.PEER_CASES[:3]
                         + (bench_cmd.PeerCase("vmas", "navigation", 4),),
                         ids=lambda c: f"{c.package}-{c.scenario}-{c.batch}")
def test_a_peer_case_fills_the_shared_columns_and_leaves_the_split_blank(case):
    pytest.importorskip(case.package)
    row = bench_cmd.run_peer_case(case, steps=3, repeats=2, warmup=1)
    assert ROW_KEYS <= set(row)
    assert (row["env"], row["n_agents"], row["batch"], row["shield"]) == (
        case.package, bench_cmd.PEER_N, case.batch, None)
    assert all(row[key] is None for key in bench.SPLIT)
    assert row.get("torch_threads") == (bench_cmd.VMAS_TORCH_THREADS if case.package == "vmas"
                                        else None)
    assert row["agent_steps_per_s"] == pytest.approx(
        row["steps_per_s_median"] * bench_cmd.PEER_N * case.batch)


def test_peer_rows_share_the_table_and_the_plot(tmp_path, monkeypatch):
    pytest.importorskip("vmas")
    _tiny(monkeypatch, peers=[bench_cmd.PeerCase("vmas", "navigation"),
                              bench_cmd.PeerCase("vmas", "navigation", 4)])
    bench_cmd.run_bench(tmp_path, quick=True, shields=("none",), progress=False, peers=True)
    data = json.loads((tmp_path / "bench.json").read_text())
    assert {"vmas", "torch"} <= set(data["machine"])
    (speedup,) = data["batch_speedups"]
    assert (speedup["env"], speedup["batch"]) == ("vmas", 4)
    table = (tmp_path / "bench.md").read_text()
    assert "| vmas | navigation | 3 | - | 4 |" in table
    assert (tmp_path / "bench_scaling.png").read_bytes()[:4] == b"\x89PNG"


def test_batched_cases_are_rows_with_their_batch_size(tmp_path, monkeypatch):
    _tiny(monkeypatch, batch=True)
    assert bench_cmd.batch_cases() == [("paper", sh, k) for sh in ("none", "collaborative")
                                   for k in (1, 64)]
    assert main(["bench", "--quick", "--out", str(tmp_path), "--shield", "collaborative",
                 "--batch", "1", "--batch", "3"]) == 0
    rows = json.loads((tmp_path / "bench.json").read_text())["cases"]
    assert [(r["env"], r["batch"]) for r in rows] == [("ccbf", 1), ("ccbf-vec", 1),
                                                      ("ccbf-vec", 3)]
    assert ROW_KEYS <= set(rows[2]) and all(rows[2][key] is None for key in bench.SPLIT)
    assert rows[2]["agent_steps_per_s"] == pytest.approx(9 * rows[2]["steps_per_s_median"])
    (speedup,) = json.loads((tmp_path / "bench.json").read_text())["batch_speedups"]
    assert (speedup["env"], speedup["shield"], speedup["batch"]) == ("ccbf-vec", "collaborative",
                                                                     3)
    assert speedup["speedup_over_pettingzoo"] == pytest.approx(
        rows[2]["env_steps_per_s"] / rows[0]["env_steps_per_s"])
    assert "| ccbf-vec | paper | 3 | collaborative | 3 |" in (tmp_path / "bench.md").read_text()


def test_a_batched_case_pulls_every_leader(monkeypatch):
    # The action run_batched_case steps: the leader's nominal pull in each formation, 0 else.
    seen = []
    real_make_vec = gymnasium.make_vec

    def recording_make_vec(*args, **kwargs):
        envs = real_make_vec(*args, **kwargs)
        step = envs.step
        envs.step = lambda action: (seen.append(np.array(action)), step(action))[1]
        return envs

    monkeypatch.setattr(gymnasium, "make_vec", recording_make_vec)
    bench.run_batched_case("paper", "none", 2, steps=1, repeats=1, warmup=0)
    scen = make_scenario("paper")
    expected = np.zeros((2, 2 * scen.n_agents), np.float32)
    expected[:, :2] = scen.leader_command / scen.u_max
    np.testing.assert_array_equal(seen[0], expected)


def test_only_the_bench_imports_the_peers_and_only_inside_functions():
    """The library never imports MPE2, VMAS or torch; the ``ccbf bench`` command only inside
    the functions of its ``--peers`` cases."""
    peers = {"mpe2", "vmas", "torch"}
    found: dict[str, list[bool]] = {}  # module -> whether each peer import is at module level
    packages = (Path(bench.__file__).parent, Path(bench_cmd.__file__).parent)
    for path in sorted(p for package in packages for p in package.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            if any(name.split(".")[0] in peers for name in names):
                found.setdefault(f"{path.parent.name}/{path.name}", []).append(
                    node in tree.body)
    assert set(found) == {"ccbf_app/bench.py"} and not any(found["ccbf_app/bench.py"])


def test_scaling_ratios_compare_the_largest_field_with_n_100():
    rows = [{"env": "ccbf", "scenario": "random", "shield": "none", "n_agents": n,
             "step_us": us} for n, us in ((10, 50.0), (100, 200.0), (1000, 1000.0))]
    rows.append({"env": "ccbf", "scenario": "paper", "shield": "none", "n_agents": 3,
                 "step_us": 1.0})
    assert bench_cmd.scaling_ratios(rows) == [
        {"shield": "none", "n_small": 100, "n_large": 1000, "ratio": 5.0}]
    assert bench_cmd.scaling_ratios(rows[:1]) == []
