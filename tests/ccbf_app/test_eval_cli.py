"""``ccbf eval``'s command line: suites, the written results, one-line errors."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from ccbf_app import cli
from ccbf_app.evaluate import add_arguments, jobs_from_args
from ccbf_env import ConfigError, ShieldConfig
from evaluation.evaluate import env_kwargs, validate
from evaluation.suites import SUITES


def test_every_suite_expands_and_validates() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    for name in ("quick", "main", "tau-sweep"):
        jobs, meta = jobs_from_args(parser.parse_args(["--suite", name]))
        assert meta["seeds"] == SUITES[name].seeds and len(jobs) % meta["seeds"] == 0
        validate(jobs)
    full, _ = jobs_from_args(parser.parse_args(["--suite", "full", "--seeds", "1"]))
    labels = {(j.scenario.label, j.shield.label) for j in full}
    assert ("gate", "centralized:neighbor_accel_scaling=paper_inverse_tau") in labels
    assert {j.scenario.name for j in full} >= {"paper", "random", "corridor", "dense_field",
                                              "crossing", "tow_help", "tow_limit", "gate"}
    assert {j.scenario.label.split(":")[1] for j in full if j.scenario.name == "random"} == {
        "N=3", "N=5", "N=10", "N=20"}


def test_cli_eval_writes_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    assert cli.main(["eval", "--scenarios", "crossing:max_cycles=20", "--shields",
                     "none,independent", "--seeds", "1", "--out", str(out), "--no-plots",
                     "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| `independent` | 1 | 1 |" in printed and "2 episodes" in printed
    meta = json.loads((out / "results.json").read_text())["meta"]
    assert meta["command"].startswith("ccbf eval --scenarios crossing:max_cycles=20")
    assert meta["command"].endswith("--out eval")  # not the machine's absolute path
    assert not list(out.glob("*.png")) and meta["batched"]
    rows = json.loads((out / "results.json").read_text())["episodes"]
    assert cli.main(["eval", "--scenarios", "crossing:max_cycles=20", "--shields",
                     "none,independent", "--seeds", "1", "--out", str(out), "--no-plots",
                     "--no-progress", "--no-batch"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["meta"]["command"].endswith("--out eval --no-batch")
    assert not results["meta"]["batched"]
    assert [r["steps"] for r in results["episodes"]] == [r["steps"] for r in rows]


@pytest.mark.parametrize(("argv", "message"), [
    (["eval", "--suite", "quick", "--shields", "none"], "--suite sets"),
    (["eval", "--scenarios", "paper:steps"], "KEY=VALUE"),
    (["eval", "--policies", "magic", "--seeds", "1"], "unknown policy"),
    (["eval", "--workers", "0", "--seeds", "1", "--scenarios", "paper:max_cycles=2"],
     "--workers"),
])
def test_cli_eval_errors_are_one_line(argv: list[str], message: str, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*argv, "--out", str(tmp_path), "--no-plots", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_eval_runs_every_shield_under_a_preset():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    argv = ["--scenarios", "gate", "--policies", "constant_leader", "--seeds", "1", "--shields",
            "none,centralized,collaborative:config=paper_literal", "--shield-config", "input_aware"]
    jobs, meta = jobs_from_args(parser.parse_args(argv))
    assert [j.shield.label for j in jobs] == [
        "none", "centralized:config=input_aware", "collaborative:config=paper_literal"]
    assert "--shield-config input_aware" in meta["command"]
    config = env_kwargs(jobs[1].scenario, jobs[1].shield, 0)["shield_config"]
    assert config == ShieldConfig.input_aware()
    with pytest.raises(ConfigError, match="--shield-config must be one of"):
        jobs_from_args(parser.parse_args([*argv[:-1], "nonsense"]))
