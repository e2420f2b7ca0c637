"""benchmarks/sigreg.py end to end on a tiny budget (``--quick``), in a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_benchmark_quick_runs_and_reports_ratios(tmp_path):
    out = tmp_path / "sigreg.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sigreg.py"), "--quick", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert "ours_raw / ref_raw" in proc.stdout and "TC overhead" in proc.stdout
    result = json.loads(out.read_text())
    assert set(result["median_s"]) == {"ref_raw", "ours_raw", "ref_tc", "ours_tc", "lewm_raw", "lewm_tc"}
    assert all(v > 0 for v in result["median_s"].values())
    # the benchmark compares the same formula: same directions give the same value and gradient
    assert result["check"]["rel_value"] < 1e-5 and result["check"]["rel_grad"] < 1e-4


def test_benchmark_help():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sigreg.py"), "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0 and "--quick" in proc.stdout
