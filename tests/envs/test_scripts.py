import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("script", ["examples/render_contact_sheet.py", "benchmarks/env_throughput.py"])
def test_help(script):
    out = subprocess.run(
        [sys.executable, ROOT / script, "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0 and "--out" in out.stdout


def test_contact_sheet_end_to_end(tmp_path):
    cmd = [sys.executable, ROOT / "examples/render_contact_sheet.py", "--out", tmp_path, "--suites", "smoke",
           "--size", "64", "--cols", "2", "--max-tasks", "2"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    import imageio.v2 as imageio

    sheet = imageio.imread(tmp_path / "contact_sheet.png")
    assert sheet.shape[1] == 2 * (2 * 64 + 4) and sheet.std() > 10  # 2 tiles of 2 views, 4 px gutters
    caption = sheet[:30, : 2 * 64]
    assert (caption < 100).any(axis=-1).mean() > 0.01  # the task's name and the views' names, in dark text


def test_benchmark_end_to_end(tmp_path):
    cmd = [sys.executable, ROOT / "benchmarks/env_throughput.py", "--out", tmp_path, "--suite", "smoke",
           "--task", "pick_place_bowl", "--steps", "10", "--sizes", "64", "--no-parallel",
           "--repeats", "1"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads((tmp_path / "env_throughput.json").read_text())
    assert res["sizes"]["64"]["torchrl"] > 0 and res["sizes"]["64"]["ratio"]["median"] > 0
    assert len(res["sizes"]["64"]["rounds"]) == 1


def test_benchmark_parallel_end_to_end(tmp_path):
    """Every 2-worker variant runs and every ratio is formed within each of the interleaved rounds."""
    cmd = [sys.executable, ROOT / "benchmarks/env_throughput.py", "--out", tmp_path, "--suite", "smoke",
           "--task", "pick_place_bowl", "--steps", "3", "--sizes", "64", "--repeats", "2"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    par = json.loads((tmp_path / "env_throughput.json").read_text())["parallel"]
    assert len(par["rounds"]) == 2
    for name in ("workers_2_torchrl_default", "workers_2_yielding", "workers_2_independent_processes"):
        assert all(r[name] > 0 for r in par["rounds"])
        s = par[f"speedup_{name}"]
        assert s["min"] <= s["median"] <= s["max"]
    assert par["scaling_yielding_2_vs_1_worker"]["median"] > 0


@pytest.mark.parametrize("flag", [["--steps", "0"], ["--repeats", "0"]])
def test_benchmark_bad_counts(tmp_path, flag):
    cmd = [sys.executable, ROOT / "benchmarks/env_throughput.py", "--out", tmp_path, *flag]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "must both be >= 1" in out.stderr
