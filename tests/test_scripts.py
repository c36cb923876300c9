"""Every script in scripts/ runs: each one's ``--quick`` form, as a subprocess from the
repository root (the studies produce the docs' tables, the tools check the code; a script no
test runs breaks unseen)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
# script -> text its quick run must print
EXPECTED = {
    "studies/bad_input_table.py": "65 in all",
    "studies/convergence_study.py": "| negotiation_plus (per-row split + protected capability) |",
    "studies/distributed_study.py": "## Cost against formation size",
    "studies/lp_solver_check.py": "| paper_literal | scattered_state, 3 random |",
    "studies/message_loss_study.py": "| tow_help | 0.5 |",
    "studies/scaling_study.py": "| none | 20 |",
    "studies/stress_table.py": "| tow_help | centralized |",
    "tools/mutation_check.py": "| batched LPs back to daqp with a zero Hessian | "
                               "ccbf_env/cbf/qp.py | fails |",
    "tools/profile_step.py": "function calls",
    "tools/refresh_readme_demo.py": "README.md can be refreshed from docs/figures",
    "tools/same_results.py": "22 of 22 cases the same, bit for bit",
}
NEEDS_RAY = {"studies/train_throughput.py"}


def test_every_script_has_a_quick_run_here() -> None:
    found = {str(p.relative_to(SCRIPTS)) for p in SCRIPTS.rglob("*.py")}
    assert found == set(EXPECTED) | NEEDS_RAY
    for name in found:
        assert "--quick" in (SCRIPTS / name).read_text(), name


def _run(name: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(SCRIPTS / name), "--quick", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_quick_run(name: str) -> None:
    assert EXPECTED[name] in _run(name)


@pytest.mark.ray
def test_train_throughput_quick_run(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    pytest.importorskip("stable_baselines3")
    _run("studies/train_throughput.py", "--out", str(tmp_path))
    assert (tmp_path / "train_throughput.json").is_file()
    assert "agent-steps" in (tmp_path / "train_throughput.md").read_text()
