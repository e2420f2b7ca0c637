"""A benchmark of the user's own runs through the CLI end to end: collection → world model → BC →
closed-loop evaluation, each as its own subprocess, named ``--suite package.module:attribute``.

The benchmark (``tests/envs/pointmass_bench.py``) has 2-D actions, no gripper, one camera, one proprio
key, 10 Hz and frame skip 2: whatever stage still assumed our suites' 7-D actions, two cameras or five
proprio keys fails here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SUITE = "tests.envs.pointmass_bench:PointMassBenchmark"


def _run(script: str, *args, expect_ok: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.setdefault("MUJOCO_GL", "egl")
    res = subprocess.run(
        [sys.executable, str(REPO / "examples" / script), *map(str, args)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    if expect_ok:
        assert res.returncode == 0, f"{script} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("pointmass")
    data, wm, bc, ev = root / "data", root / "wm", root / "bc", root / "eval"
    _run("collect_demos.py", "--suite", SUITE, "--demos-per-task", 3, "--out", data, "--no-progress")
    _run("train_wm.py", "--data", data, "--out", wm, "--steps", 2, "--batch-size", 4, "--frame-skip", 2,
         "--val-every", 0, "--val-batches", 1, "--device", "cpu", "--no-progress")  # fmt: skip
    _run("train_bc.py", "--wm-checkpoint", wm, "--out", bc, "--steps", 2, "--batch-size", 8, "--val-every", 0,
         "--val-batches", 1, "--eval-rollouts", 0, "--cache-dir", root / "cache", "--device", "cpu",
         "--no-progress")  # fmt: skip
    _run("evaluate.py", "--policy", bc, "--suite", SUITE, "--rollouts-per-task", 2, "--eval-seeds", 1,
         "--videos", 1, "--out", ev, "--no-progress")  # fmt: skip
    return {"root": root, "data": data, "wm": wm, "bc": bc, "eval": ev}


def test_collection_records_the_benchmarks_layout(pipeline):
    m = json.loads((pipeline["data"] / "manifest.json").read_text())
    assert m["suite"] == SUITE and m["tasks"] == ["reach_near", "reach_far"]
    assert m["env_config"]["cameras"] == ["top"] and m["env_config"]["control_hz"] == 10.0
    assert m["schema"]["action"]["shape"] == [2]
    assert "proprio/position" in m["schema"] and "pixels/top" in m["schema"]
    assert not any(k.startswith("pixels/agentview") or k == "proprio/ee_pos" for k in m["schema"])
    assert m["episodes"]["count"] == 6 and m["status"] == "complete"


def test_world_model_records_action_size_and_frame_skip(pipeline):
    state = torch.load(pipeline["wm"] / "checkpoint.pt", map_location="cpu", weights_only=False)
    pred, enc = state["model_config"]["predictor"], state["model_config"]["encoder"]
    assert (pred["raw_action_dim"], pred["action_dim"]) == (2, 4)  # A = 2, k·A = 4: k = 2, not 4 // 7 = 0
    assert list(enc["views"]) == ["top"]
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.planning.protocol import model_views

    _, meta = load_world_model(pipeline["wm"])
    assert model_views(meta) == (64, ("top",), 2)


def test_bc_policy_emits_the_benchmarks_actions(pipeline):
    from tclewm_rl.checkpoints import load_bc_policy

    _, meta = load_bc_policy(pipeline["bc"])
    assert meta["env"]["action_dim"] == 2 and meta["env"]["cameras"] == ["top"]
    assert meta["env"]["suite"] == SUITE


def test_evaluation_ran_every_rollout(pipeline):
    res = json.loads((pipeline["eval"] / "results.json").read_text())
    assert sorted(res["tasks"]) == ["reach_far", "reach_near"]
    assert res["overall"]["rollouts"] == 4  # 2 tasks x 2 fixed init states x 1 eval seed
    assert {(r["task"], r["init_state"]) for r in res["rollouts"]} == {
        (t, i) for t in ("reach_near", "reach_far") for i in (0, 1)
    }
    videos = sorted(p.name for p in (pipeline["eval"] / "videos").iterdir())
    assert len(videos) == 2 and all(v.endswith(".mp4") for v in videos)  # one per task, one camera


def test_the_scripted_expert_solves_it_through_evaluate(pipeline):
    out = pipeline["root"] / "eval_expert"
    _run("evaluate.py", "--policy", "expert", "--suite", SUITE, "--rollouts-per-task", 4, "--eval-seeds", 1,
         "--videos", 0, "--out", out, "--no-progress")  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["overall"]["rollouts"] == 8 and res["overall"]["successes"] == 8


@pytest.mark.parametrize(
    "script, args",
    [
        ("collect_demos.py", ["--tasks", "reach_nowhere", "--out", "{root}/bad"]),
        ("evaluate.py", ["--policy", "expert", "--tasks", "reach_nowhere", "--out", "{root}/bad"]),
    ],
)
def test_unknown_tasks_are_refused_with_the_valid_ones(pipeline, script, args):
    args = [a.format(root=pipeline["root"]) for a in args]
    res = _run(script, "--suite", SUITE, *args, expect_ok=False)
    assert res.returncode == 1
    assert (
        "error: unknown tasks ['reach_nowhere']" in res.stderr and "['reach_near', 'reach_far']" in res.stderr
    )
    assert not (pipeline["root"] / "bad").exists()


def test_more_rollouts_than_init_states_is_refused(pipeline):
    res = _run("evaluate.py", "--policy", "expert", "--suite", SUITE, "--rollouts-per-task", 5,
               "--out", pipeline["root"] / "bad", expect_ok=False)  # fmt: skip
    assert res.returncode == 1 and "each task has 4 fixed evaluation init states" in res.stderr
