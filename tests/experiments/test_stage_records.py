"""Stage records are untrusted input too: a ``done.json`` whose outputs point outside ``--out`` (an
absolute ``outputs.data`` naming a crafted dataset elsewhere) is refused before the comparison follows
it, and a crafted dataset inside ``--out`` is refused when a stage opens it; no payload runs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from crafted import plant_pickled_entry

from tclewm_rl.errors import UnreadableFileError, UnsafeFileError
from tclewm_rl.experiments.comparison import CompareConfig, run_comparison
from tclewm_rl.experiments.stage_cache import DONE_NAME, StageCache

ROOT = Path(__file__).resolve().parents[2]
SUITE, TASK = "smoke", "pick_place_bowl"
TINY = dict(
    suite=[SUITE], tasks=[TASK], seeds=1, demos_per_task=2, wm_steps=2, wm_batch_size=4, num_directions=32,
    bc_steps=2, bc_batch_size=8, rollouts_per_task=1, eval_seeds=1, eval_max_steps=16, videos=0,
    attention_episodes=1, threads=1, progress=False, n_boot=200, preset="cpu",
)  # fmt: skip


def _edit(done: Path, **outputs) -> None:
    rec = json.loads(done.read_text())
    rec["outputs"].update(outputs)
    done.write_text(json.dumps(rec))


def test_a_record_whose_outputs_leave_out_is_refused(tmp_path):
    cache = StageCache(tmp_path / "out")

    def work(d, resumed):
        (d / "data").mkdir()
        return {"data": "data", "figures": ["figs/a.png"], "episodes": 2, "name": "object_pose/tokens"}

    rec = cache.run("collect", {"n": 1}, {}, work)
    done = Path(rec["dir"]) / DONE_NAME
    assert cache.run("collect", {"n": 1}, {}, work)["status"] == "cached"  # plain names and subpaths are fine
    elsewhere = tmp_path / "shared" / "data"
    for field, value in [
        ("data", str(elsewhere)),  # absolute, outside --out
        ("data", "../../../shared/data"),  # relative, climbing out
        ("figures", ["figs/a.png", "../../../../etc/passwd"]),
    ]:
        original = json.loads(done.read_text())
        _edit(done, **{field: value})
        with pytest.raises(UnsafeFileError, match="leads out of") as info:
            cache.run("collect", {"n": 1}, {}, work)
        msg = str(info.value)
        assert str(done) in msg and f"outputs.{field}" in msg and "delete" in msg  # which, why, what to do
        done.write_text(json.dumps(original))
    # an absolute path inside --out (reports written before results lived in their stage) is fine
    _edit(done, data=str((tmp_path / "out" / "stages" / "x").absolute()))
    assert cache.run("collect", {"n": 1}, {}, work)["status"] == "cached"
    done.write_text("{not json")
    with pytest.raises(UnreadableFileError, match="not readable JSON"):
        cache.run("collect", {"n": 1}, {}, work)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A comparison --out whose collect stage really ran (2 demos of one smoke task)."""
    out = tmp_path_factory.mktemp("cmp") / "out"
    run_comparison(CompareConfig(out=str(out), stage="collect", **TINY))
    (collect,) = (out / "stages").glob("collect-*")
    return out, collect


def _copy_out(collected, tmp_path) -> tuple[Path, Path]:
    out, collect = collected
    shutil.copytree(out, tmp_path / "out", symlinks=True)
    return tmp_path / "out", tmp_path / "out" / "stages" / collect.name


def test_run_comparison_refuses_a_collect_record_pointing_at_a_crafted_dataset_outside(collected, tmp_path):
    out, collect = _copy_out(collected, tmp_path)
    shared = tmp_path / "shared"
    shutil.copytree(collect / "data", shared)  # a real dataset someone shares, with a payload planted
    marker = tmp_path / "marker"
    plant_pickled_entry(shared / "storage", marker)
    _edit(collect / DONE_NAME, data=str(shared))
    with pytest.raises(UnsafeFileError, match=r"outputs.data is '.*shared', which leads out of"):
        run_comparison(CompareConfig(out=str(out), stage="wm", **TINY))
    assert not marker.exists()


def _compare(cli_args, out: Path, *extra) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, str(ROOT / "examples" / "compare.py"), *cli_args(TINY, out), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)


@pytest.mark.parametrize("where", ["outside --out (the record)", "inside --out (the dataset)"])
def test_compare_script_refuses_a_crafted_record_or_dataset_end_to_end(collected, tmp_path, cli_args, where):
    out, collect = _copy_out(collected, tmp_path)
    marker = tmp_path / "marker"
    if where.startswith("outside"):
        shared = tmp_path / "shared"
        shutil.copytree(collect / "data", shared)
        plant_pickled_entry(shared / "storage", marker)
        _edit(collect / DONE_NAME, data=str(shared))
        expected = "outputs.data is"
    else:  # the record is right, its dataset was replaced by a crafted one
        plant_pickled_entry(collect / "data" / "storage", marker)
        expected = f"dataset {collect / 'data'} is refused"
    res = _compare(cli_args, out, "--stage", "wm")
    assert res.returncode == 1, res.stderr[-3000:]
    assert "error: " in res.stderr and expected in res.stderr, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    assert not marker.exists(), "the crafted dataset's code ran"
