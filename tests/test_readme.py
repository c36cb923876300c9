"""Every Python block of the README runs as written (from a scratch directory)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pettingzoo
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 5


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs(index, tmp_path):
    if "pettingzoo.make" in BLOCKS[index] and not hasattr(pettingzoo, "make"):
        pytest.skip("pettingzoo.make needs PettingZoo 1.27 (the README says so)")
    result = subprocess.run([sys.executable, "-c", BLOCKS[index]], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"README block {index} failed:\n{result.stderr[-2000:]}"


def test_ci_gives_the_readme_s_times_for_the_suite():
    """.ci/run's comment quotes the README's figures for the default suite (one set of them)."""
    def prose(text: str) -> str:  # line breaks and comment markers as single spaces
        return re.sub(r"\s+(?:#\s*)?", " ", text)

    sentence = re.search(r"The whole suite takes .*?\. ", prose(README.read_text()))[0]
    figures = re.findall(r"\d+(?:\.\d+)? min(?:utes| \d+ s)", sentence)
    ci = prose((README.parent / ".ci" / "run").read_text())
    assert len(figures) >= 2 and [f for f in figures if f not in ci] == []
