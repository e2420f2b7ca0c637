"""benchmarks/model_flops.py end to end on a tiny budget (it is how the cpu preset was sized)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_model_flops_benchmark_runs():
    cmd = [sys.executable, str(ROOT / "benchmarks" / "model_flops.py"), "--batch", "2", "--steps", "1"]
    cmd += ["--set", "encoder.depth=1", "--set", "predictor.depth=1", "--device", "cpu"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert "depth=1" in res.stdout and "GFLOP" in res.stdout
    assert "fp32: step median" in res.stdout and "bf16: step median" in res.stdout
