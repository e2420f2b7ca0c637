"""Δ of two whole-task runs: the per-task rates, the rollouts-only interval and test of
compare_arms, and refusals of runs that are not the same protocol."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tclewm_rl.analysis.stats import fisher_exact_p
from tclewm_rl.planning.task_protocol import compare_task_runs

ROOT = Path(__file__).resolve().parents[2]
CONFIG = {"suite": "spatial", "ks": [20], "horizon": 0, "execute_blocks": 0, "iterations": 30,
          "candidates": 300, "top_k": 30, "seed": 0, "max_steps": 0}  # fmt: skip


def _run(successes: dict[str, list[bool]], **config) -> dict:
    rollouts = [
        {"task": t, "init_state": i, "success": ok}
        for t, oks in successes.items()
        for i, ok in enumerate(oks)
    ]
    return {"protocol": "task", "config": {**CONFIG, **config}, "rollouts": rollouts}


def test_delta_per_task_and_overall_with_the_rollouts_only_test(tmp_path):
    a = _run({"t0": [True] * 8 + [False] * 2, "t1": [True] * 3 + [False] * 7})
    b = _run({"t0": [True] * 5 + [False] * 5, "t1": [False] * 10})
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "results.json").write_text(json.dumps(a))
    res = compare_task_runs(tmp_path / "a", b, labels=("tc", "raw"))
    assert res["tasks"] == {"t0": {"tc": 0.8, "raw": 0.5}, "t1": {"tc": 0.3, "raw": 0.0}}
    assert res["success"] == {"tc": 0.55, "raw": 0.25}
    d = res["delta"]
    assert d["method"] == "rollouts only" and np.isclose(d["delta"], 0.30)
    assert d["successes"] == [11, 5] and d["rollouts"] == [20, 20]
    assert np.isclose(d["p"], fisher_exact_p(11, 20, 5, 20))
    lo, hi = d["ci"]
    assert lo < 0.30 < hi and hi - lo < 0.7
    assert "rollouts only" in res["markdown"] and "| t1 | 30 % | 0 % | +30 |" in res["markdown"]
    (tmp_path / "b.json").write_text(json.dumps(b))
    script = [sys.executable, str(ROOT / "scripts" / "task_protocol_delta.py"), str(tmp_path / "a"),
              str(tmp_path / "b.json"), "--labels", "tc", "raw"]  # fmt: skip
    ok = subprocess.run(script, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and res["markdown"] in ok.stdout, ok.stderr[-2000:]


def test_runs_of_other_settings_or_init_states_are_refused(tmp_path):
    a = _run({"t0": [True, False]})
    with pytest.raises(ValueError, match="settings \\['candidates'\\]"):
        compare_task_runs(a, _run({"t0": [True, False]}, candidates=64))
    with pytest.raises(ValueError, match="init states"):
        compare_task_runs(a, _run({"t0": [True, False, True]}))
    with pytest.raises(ValueError, match="--protocol task"):
        compare_task_runs(a, {**a, "protocol": None})
    script = [
        sys.executable,
        str(ROOT / "scripts" / "task_protocol_delta.py"),
        str(tmp_path / "none"),
        str(tmp_path),
    ]
    bad = subprocess.run(script, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and bad.stderr.startswith("error:") and "Traceback" not in bad.stderr
