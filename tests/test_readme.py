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
