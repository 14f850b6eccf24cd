"""The benchmarks run in quick mode (tiny sizes, one repetition) so they cannot rot. No timing is
asserted: only that each prints its table of ratios."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("script", "row"), [("bench_prepare.py", "| label instructions |"), ("bench_stage1.py", "| debug |")]
)
def test_benchmark_quick_mode(tmp_path, script, row):
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    done = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / script), "--quick"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(text for text in done.stdout.splitlines() if text.startswith(row))
    ratio = float(line.split("|")[-3].strip().rstrip("x"))
    assert ratio > 0
