"""The speed benchmarks of issue 12 run end to end on a tiny budget (numbers are not asserted)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> str:
    res = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


@pytest.mark.slow
def test_train_step_fast_vs_eager_quick():
    out = _run("train_step.py", "--quick", "--only-fast", "--threads", "1")
    for name in ("WM cpu", "BC cpu"):
        assert f"{name}" in out
    assert out.count("fast/eager") == 2 and out.count("seed-to-seed |diff|") == 2 and "first step" in out


@pytest.mark.slow
def test_shared_cores_quick():
    out = _run("shared_cores.py", "--quick", "--threads", "1")
    assert out.count("slowdown") == 2 and "beside a busy neighbour" in out
