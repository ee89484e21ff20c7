"""One code style across the tree: ruff's checks as configured in pyproject.toml (pycodestyle, pyflakes,
4-space indentation, 120 columns)."""

from __future__ import annotations

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=ROOT, capture_output=True,
                          text=True)
    assert "No module named ruff" not in proc.stderr, "ruff is part of the test extra: pip install '.[test]'"
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
