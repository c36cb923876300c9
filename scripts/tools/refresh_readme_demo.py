"""Rerun the paper demo into docs/figures and copy its numbers into README.md.

The README's Paper reproduction table and the paper-literal counts quoted under it must be the
demo's own output (``tests/ccbf_app/test_demo.py::test_readme_table_is_current`` checks the table).

    python scripts/tools/refresh_readme_demo.py
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from ccbf_app.demo import run_demo

ROOT = Path(__file__).resolve().parents[2]
FIGURES = ROOT / "docs" / "figures"


def table_lines(text: str) -> tuple[list[str], int, int]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| run |"))
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return lines, start, end


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="no demo run and no write: check that README.md can be refreshed "
                             "from the figures already in docs/figures (for the tests)")
    args = parser.parse_args()
    if not args.quick:
        run_demo(FIGURES, gif=True, progress=False)
    summary = (FIGURES / "summary.md").read_text()
    literal = json.loads((FIGURES / "metrics.json").read_text())["runs"][
        "collaborative_paper_literal"]
    readme_path = ROOT / "README.md"
    lines, start, end = table_lines(readme_path.read_text())
    s_lines, s_start, s_end = table_lines(summary)
    lines[start:end] = s_lines[s_start:s_end]
    readme = "\n".join(lines) + "\n"
    readme, count = re.subn(
        r"(does exchange requests: )\d+( requests in )\d+(\s+steps, )\d+( compromises, )\d+"
        r"( steps that hit)",
        lambda m: (f"{m[1]}{literal['requests']}{m[2]}{literal['request_steps']}{m[3]}"
                   f"{literal['compromises']}{m[4]}{literal['unconverged_steps']}{m[5]}"),
        readme)
    if count != 1:
        raise SystemExit("README.md: the paper-literal sentence was not found; edit it by hand")
    if args.quick:
        print("README.md can be refreshed from docs/figures"
              + ("" if readme == readme_path.read_text() else " (and would change)"))
        return
    readme_path.write_text(readme)
    print("README.md and docs/figures updated from the demo run")


if __name__ == "__main__":
    main()
