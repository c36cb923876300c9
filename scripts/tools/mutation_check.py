"""Do the fast tests catch real bugs? Apply known mutations to a copy and run the suite on each.

Each mutation replaces one piece of source text in a temporary copy of the package and its
tests; the fast suite (the unit tests of the rows, barriers, solvers, negotiation, shield, the
shield's per-robot screen and scenarios; not the golden demo table nor the rollouts) then
runs on the copy, stopping at the first failure. A mutation that the suite passes is a bug
the tests would miss. The unmutated copy must pass first. The first three mutations are the
ones the row builder's tests missed before ``tests/ccbf_env/test_cbf_rows.py`` existed; two
undo the exact-LP fix (one LP at a time, and batched); one loosens the collaborative screen's
witness of the capability LP; the last four break the compiled observations and formation
force (``tests/ccbf_env/test_compiled.py``).

    python scripts/tools/mutation_check.py [--only NAME ...] \
        [--tests tests/ccbf_env/test_cbf_rows.py ...]

Prints one Markdown row per mutation; exits 1 if any mutation survives.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FAST_SUITE = tuple(f"tests/ccbf_env/test_{name}.py" for name in (
    "cbf_rows", "cbf_barriers", "cbf_qp", "cbf_negotiation", "shield", "screen", "scenarios",
    "compiled"))
CONSTRAINTS = "ccbf_env/cbf/constraints.py"
# --quick: one mutation and the one test file that catches it.
QUICK_MUTATION = "batched LPs back to daqp with a zero Hessian"
QUICK_TESTS = ("tests/ccbf_env/test_cbf_qp.py",)
# name -> (file, text, replacement)
MUTATIONS: dict[str, tuple[str, str, str]] = {
    "robot drift zero (a_bar_i = 0 in the rows)": (
        CONSTRAINTS, "v_k, a_bar.take(rows, axis=0),", "v_k, 0.0 * a_bar.take(rows, axis=0),"),
    "spring-velocity term sign flipped": (
        CONSTRAINTS, "S_e, Vf[st.ej] - Vf[st.ei])", "S_e, Vf[st.ei] - Vf[st.ej])"),
    "damping over mass zero": (
        CONSTRAINTS, "self.b_over_m = model.damping * self.inv_m",
        "self.b_over_m = 0.0 * model.damping * self.inv_m"),
    "neighbour drift zero (a_bar_k = 0)": (
        CONSTRAINTS, "a_bar_k = np.where(pairs.talks[:, None], a_bar.take(other, axis=0), 0.0)",
        "a_bar_k = np.zeros_like(a_bar.take(other, axis=0))"),
    "inverse mass 1 in the rows": (
        CONSTRAINTS, "pairs.b_over_m, pairs.inv_m,", "pairs.b_over_m, 1.0 + 0.0 * pairs.inv_m,"),
    "look-ahead scale inverted (1/tau for tau)": (
        CONSTRAINTS, "self.scale = (barrier.tau if", "self.scale = (1.0 / barrier.tau if"),
    "exact coefficient of the sensed neighbour dropped": (
        CONSTRAINTS, "A[robot_rows[hit], pos[hit]] += self._exact[robot_rows[hit]]",
        "A[robot_rows[hit], pos[hit]] += 0.0 * self._exact[robot_rows[hit]]"),
    "safety margin ignored in the rows": (
        CONSTRAINTS, "]) + \\\n            config.safety_margin", "]) + \\\n            0.0"),
    "box centred on the drift under the additive box": (
        CONSTRAINTS, 'centre = u_nominal / m if box == "additive" else a_bar',
        'centre = a_bar if box == "additive" else u_nominal / m'),
    "relative-velocity factor of B halved": (
        "ccbf_env/cbf/barriers.py", "-(2.0 * vx + 4.0 * wx + c * dx)",
        "-(2.0 * vx + 2.0 * wx + c * dx)"),
    "LPs back to daqp with a zero Hessian": (
        "ccbf_env/cbf/qp.py", "res = _solve(None, c, G_lp,",
        "res = _solve(np.zeros((n + 1, n + 1)), c, G_lp,"),
    "batched LPs back to daqp with a zero Hessian": (
        "ccbf_env/cbf/qp.py", "results = _solve_many(None, c, G_lp,",
        "results = _solve_many(np.zeros((n + 1, n + 1)), c, G_lp,"),
    "witness accepted with a negative capability row": (
        "ccbf_env/cbf/screen.py", "rows.capability_at(points) >= 0.0",
        "rows.capability_at(points) >= -1.0"),
    "observation slots tied to the higher index": (
        "ccbf_env/observations.py", "if keys[t] < best_key:", "if keys[t] <= best_key:"),
    "a robot on the sensing radius not sensed": (
        "ccbf_env/observations.py", "key if key <= radius_sq and first + t != r",
        "key if key < radius_sq and first + t != r"),
    "an obstacle on the sensing radius not sensed": (
        "ccbf_env/observations.py", "obstacle_keys[t] = key if key <= radius_sq",
        "obstacle_keys[t] = key if key < radius_sq"),
    "coincident robots pull each other": (
        "ccbf_env/cbf/model.py", "if L > COINCIDENT_EPS else 0.0", "if L > 0.0 else 0.0"),
}


def make_copy(target: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    for folder in ("ccbf_env", "policies", "training", "tests"):
        shutil.copytree(ROOT / folder, target / folder, ignore=ignore)
    shutil.copy2(ROOT / "pyproject.toml", target / "pyproject.toml")


def run_suite(copy: Path, tests: list[str]) -> tuple[bool, str, float]:
    """(passed, first failing test or '', seconds) of the suite run on ``copy``."""
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
        cwd=copy, env={**os.environ, "PYTHONPATH": str(copy)}, capture_output=True, text=True)
    failed = [line.split(" ", 1)[1].split(" - ")[0] for line in done.stdout.splitlines()
              if line.startswith(("FAILED ", "ERROR "))]
    return done.returncode == 0, (failed[0] if failed else ""), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", default=None, help="mutation names (substrings)")
    parser.add_argument("--tests", nargs="*", default=list(FAST_SUITE))
    parser.add_argument("--quick", action="store_true",
                        help=f"only {QUICK_MUTATION!r} against {QUICK_TESTS} (for the tests)")
    args = parser.parse_args()
    if args.quick:
        args.only, args.tests = [QUICK_MUTATION], list(QUICK_TESTS)
    chosen = {name: m for name, m in MUTATIONS.items()
              if args.only is None or any(part in name for part in args.only)}
    with tempfile.TemporaryDirectory(prefix="ccbf-mutation-") as tmp:
        copy = Path(tmp)
        make_copy(copy)
        passed, failing, seconds = run_suite(copy, args.tests)
        if not passed:
            raise SystemExit(f"the unmutated copy fails ({failing}); fix that first")
        print(f"unmutated: the fast suite passes ({seconds:.0f} s)\n")
        print("| mutation | file | fast suite | first failing test |")
        print("|---|---|---|---|")
        survivors = []
        for name, (file, text, replacement) in chosen.items():
            path = copy / file
            original = path.read_text()
            if original.count(text) != 1:
                raise SystemExit(f"mutation {name!r}: its text occurs {original.count(text)} "
                                 f"times in {file}; update {Path(__file__).name}")
            path.write_text(original.replace(text, replacement))
            try:
                passed, failing, _ = run_suite(copy, args.tests)
            finally:
                path.write_text(original)
            print(f"| {name} | {file} | {'PASSES (missed)' if passed else 'fails'} | "
                  f"{failing or '-'} |", flush=True)
            if passed:
                survivors.append(name)
    if survivors:
        print(f"\n{len(survivors)} mutation(s) survived: {survivors}")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
