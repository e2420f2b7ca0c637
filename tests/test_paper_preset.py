"""The ``paper`` preset end to end on the CPU, at 224 px, on a tiny budget: collect, world model
(ViT-Tiny + 6-block predictor, a few steps), BC (the paper DiT head) on its frozen encoder, one
closed-loop evaluation rollout, and the representation analyses. Each step is the example script
a user runs (docs/paper-scale.md); slow (22 min on 2 shared cores, 2026-12-19).

    python -m pytest tests/test_paper_preset.py -m slow
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["pick_place_bowl", "open_drawer"]


def _run(script: str, *args) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    res = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *map(str, args)],
        capture_output=True, text=True, timeout=1800, env=env,
    )  # fmt: skip
    assert res.returncode == 0, f"{script} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


@pytest.mark.slow
def test_paper_preset_end_to_end_at_224_px(tmp_path):
    data, wm, bc, ev, an = (tmp_path / n for n in ("data", "wm", "bc", "eval", "analysis"))
    _run("collect_demos.py", "--suite", "smoke", "--tasks", *TASKS, "--demos-per-task", 3,
         "--image-size", 224, "--val-fraction", 0.34, "--out", data, "--no-progress",
         "--threads", 2)  # fmt: skip
    _run("train_wm.py", "--preset", "paper", "--data", data, "--out", wm, "--steps", 3, "--batch-size", 4,
         "--num-directions", 64, "--precision", "fp32", "--val-every", 3, "--val-batches", 1, "--no-progress",
         "--threads", 2)  # fmt: skip
    summary = json.loads((wm / "summary.json").read_text())
    assert (summary["steps"], summary["preset"], summary["precision"]) == (3, "paper", "fp32")
    assert all(math.isfinite(v) for v in summary["final_train"].values()), summary["final_train"]
    _run("train_bc.py", "--preset", "paper", "--wm-checkpoint", wm, "--data", data, "--out", bc,
         "--steps", 3, "--batch-size", 8, "--precision", "fp32", "--eval-rollouts", 0, "--no-progress",
         "--threads", 2)  # fmt: skip
    summary = json.loads((bc / "summary.json").read_text())
    assert (summary["steps"], summary["preset"], summary["encoder"]) == (3, "paper", "wm")
    _run("evaluate.py", "--policy", bc, "--suite", "smoke", "--tasks", TASKS[0], "--rollouts-per-task", 1,
         "--eval-seeds", 1, "--max-steps", 40, "--image-size", 224, "--out", ev, "--no-progress",
         "--threads", 2)  # fmt: skip
    res = json.loads((ev / "results.json").read_text())
    assert res["overall"]["rollouts"] == 1 and len(res["rollouts"]) == 1
    assert res["rollouts"][0]["steps"] <= 40
    _run("analyze.py", "--checkpoint", wm, "--data", data, "--out", an, "--ep-num-proj", 64,
         "--attention-episodes", 1, "--pca-max-tasks", 2, "--no-object-poses", "--no-progress",
         "--threads", 2)  # fmt: skip
    report = json.loads((an / "report.json").read_text())
    assert report, "empty analysis report"
