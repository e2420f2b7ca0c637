"""Issue 41, cases 5-8: a record is trusted only once checked, and nothing is lost: planning records
of a killed run or of other settings, archives written by two processes or damaged, and a restore
killed between its two markers."""

from __future__ import annotations

import fcntl
import json
import os
import threading
from pathlib import Path

import pytest

from tclewm_rl.cli import run
from tclewm_rl.errors import TclewmError
from tclewm_rl.experiments.archive import ARCHIVE_NAME, archive_stages, closed_stages, restore_stages
from tclewm_rl.experiments.stage_cache import DONE_NAME, RESTORED_NAME, StageCache, StageLock
from tclewm_rl.planning.protocol import RECORDS_NAME, PlanConfig, evaluate_goals, record_settings

ROOT = Path(__file__).resolve().parents[1]
BASE = dict(suite="smoke", tasks=["pick_place_bowl"], ks=[8], pairs_per_task=1, methods=["noop"])


def _plan_main():
    import importlib.util

    spec = importlib.util.spec_from_file_location("plan_example", ROOT / "examples" / "plan.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _plan_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as info:
        run(_plan_main(), argv)
    assert info.value.code == 1
    # from "error: " on its last line (a progress bar may have drawn on stderr before it, unterminated)
    full = capsys.readouterr().err
    assert "Traceback" not in full, full
    last = full.strip().splitlines()[-1] if full.strip() else ""
    assert "error: " in last, full
    err = last[last.index("error: ") :] + "\n"
    assert err.startswith("error: ") and "Traceback" not in err, err
    return err


def _argv(out: Path, *extra: str, seed: int = 0) -> list[str]:
    return ["--suite", "smoke", "--tasks", "pick_place_bowl", "--ks", "8", "--pairs-per-task", "1",
            "--methods", "noop", "--seed", str(seed), "--out", str(out), *extra]  # fmt: skip


def _record(**kw) -> dict:
    rec = {"task": "pick_place_bowl", "init_state": 0, "t0": 3, "k": 8, "replay_length": 40, "method": "noop",
           "success": True, "steps": 8, "solved_at_start": False, "start_ee_dist": 0.1,
           "start_object_dist": 0.1, "start_joint_dist": 0.1, "wall_s": 0.5}  # fmt: skip
    return {**rec, **kw}


def _records_file(out: Path, settings: dict | None, *records: dict, first: str | None = None) -> bytes:
    out.mkdir(parents=True, exist_ok=True)
    lines = [first if first is not None else json.dumps({"settings": settings})]
    lines += [r if isinstance(r, str) else json.dumps(r) for r in records]
    (out / RECORDS_NAME).write_text("".join(x + "\n" for x in lines))
    return (out / RECORDS_NAME).read_bytes()


# ----------------------------------------------------------------------------------------------
# 5. a killed run's records are not silently rewritten
# ----------------------------------------------------------------------------------------------
def test_5_a_killed_runs_records_are_refused_without_resume_or_overwrite(tmp_path, capsys):
    out = tmp_path / "plan"
    before = _records_file(out, record_settings(PlanConfig(**BASE, out=str(out))), _record())
    err = _plan_error(_argv(out), capsys)  # no results.json: the run was killed
    assert "--resume" in err and "--overwrite" in err and RECORDS_NAME in err
    assert (out / RECORDS_NAME).read_bytes() == before  # nothing lost


def test_5_the_task_protocol_refuses_them_too(tmp_path):
    from tclewm_rl.planning.task_protocol import TASK_RECORDS_NAME, run_task_protocol

    out = tmp_path / "task"
    out.mkdir()
    (out / TASK_RECORDS_NAME).write_text('{"settings": {}}\n{"task": "pick_place_bowl", "init_state": 0}\n')
    before = (out / TASK_RECORDS_NAME).read_bytes()
    cfg = PlanConfig(suite="smoke", protocol="task", wm_checkpoint=str(tmp_path / "no-such.pt"), out=str(out))
    with pytest.raises(FileExistsError, match="--resume"):
        run_task_protocol(cfg)
    assert (out / TASK_RECORDS_NAME).read_bytes() == before


# ----------------------------------------------------------------------------------------------
# 6. records whose settings line is damaged are not trusted (nor laundered)
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("first", ["damaged", "missing", "not-settings"])
def test_6_a_records_file_without_a_sound_settings_line_is_not_resumed(tmp_path, capsys, first):
    out = tmp_path / "plan"
    seven = record_settings(PlanConfig(**{**BASE, "seed": 7}, out=str(out)))
    line = {"damaged": json.dumps({"settings": seven})[:-9] + "#" * 9, "missing": json.dumps(_record(t0=5)),
            "not-settings": json.dumps({"settings": [7]})}[first]  # fmt: skip
    before = _records_file(out, None, _record(t0=5), first=line)
    err = _plan_error(_argv(out, "--resume", seed=0), capsys)
    assert "settings" in err and "--overwrite" in err
    assert (out / RECORDS_NAME).read_bytes() == before  # not rewritten with a clean settings line
    assert not (out / "results.json").exists()


def test_6_a_kept_record_must_be_of_the_pair_it_claims(tmp_path, capsys):
    out = tmp_path / "plan"
    settings = record_settings(PlanConfig(**BASE, out=str(out)))
    _records_file(out, settings, _record(t0=999))  # this run's settings, but not this run's pair
    err = _plan_error(_argv(out, "--resume"), capsys)
    assert "t0" in err and "--overwrite" in err
    assert not (out / "results.json").exists()
    lines = (out / RECORDS_NAME).read_text().splitlines()
    assert json.loads(lines[1])["t0"] == 999  # the file's records kept, nothing lost


def test_6_a_sound_file_still_resumes(tmp_path):
    out = tmp_path / "plan"
    full = evaluate_goals(PlanConfig(**BASE, out=str(out)))
    (out / "results.json").unlink()
    again = evaluate_goals(PlanConfig(**BASE, out=str(out), resume=True))
    assert again["by_k"]["8"]["records"] == full["by_k"]["8"]["records"]


# ----------------------------------------------------------------------------------------------
# 7. --archive: the folder locked while it is written; a damaged copy repaired
# ----------------------------------------------------------------------------------------------
def _out_with_stages(tmp_path: Path) -> tuple[Path, StageCache]:
    root = tmp_path / "out"
    cache = StageCache(root)
    a = cache.run("demo", {"n": 1}, {}, lambda d, r: {"value": 1})
    (Path(a["dir"]) / "summary.json").write_text('{"value": 1}')
    cache.run("use", {}, {"demo": a}, lambda d, r: {"value": 2})
    return root, cache


def test_7_archive_waits_for_another_process_archiving_into_the_same_folder(tmp_path):
    root, cache = _out_with_stages(tmp_path)
    arch = tmp_path / "arch"
    arch.mkdir()
    fd = os.open(arch, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # the other process is archiving (the folder itself is the lock)
    got = {}
    t = threading.Thread(target=lambda: got.update(archive_stages(root, closed_stages(cache.graph), arch)))
    t.start()
    t.join(1.0)
    assert t.is_alive() and not (arch / ARCHIVE_NAME).exists()  # it waits, writing nothing meanwhile
    os.close(fd)
    t.join(30)
    assert sorted(got["archived"]) == sorted(cache.graph)
    assert sorted(p.name for p in arch.iterdir()) == [ARCHIVE_NAME, "stages"]  # no lock file left to commit


def test_7_archiving_again_repairs_a_damaged_archived_copy(tmp_path):
    root, cache = _out_with_stages(tmp_path)
    arch = tmp_path / "arch"
    archive_stages(root, closed_stages(cache.graph), arch)
    name = next(n for n in cache.graph if n.startswith("demo-"))
    (arch / "stages" / name / "summary.json").write_text('{"value": 9}')  # damaged in the archive
    got = archive_stages(root, closed_stages(cache.graph), arch)
    assert got["repaired"] == [name] and name not in got["present"]
    assert (arch / "stages" / name / "summary.json").read_text() == '{"value": 1}'
    assert len(restore_stages(arch, tmp_path / "new")["restored"]) == 2  # intact again


# ----------------------------------------------------------------------------------------------
# 8. a restore killed between restored.json and done.json
# ----------------------------------------------------------------------------------------------
def test_8_a_restore_killed_between_its_markers_leaves_a_state_read_correctly(tmp_path):
    root, cache = _out_with_stages(tmp_path)
    arch = tmp_path / "arch"
    archive_stages(root, closed_stages(cache.graph), arch)
    new = tmp_path / "new"
    restore_stages(arch, new)
    name = next(n for n in cache.graph if n.startswith("demo-"))
    (new / "stages" / name / DONE_NAME).unlink()  # killed after restored.json, before done.json
    assert (new / "stages" / name / RESTORED_NAME).is_file()
    again = StageCache(new)
    a = again.run("demo", {"n": 1}, {}, lambda d, r: {"value": 1})  # computed here, this time
    assert a["status"] in ("ran", "resumed")
    # its readers read it as the local stage it now is: no RestoredInputError, nothing moved aside
    assert again.run("other", {}, {"demo": a}, lambda d, r: {"ok": 1})["status"] == "ran"
    assert not (new / "restored-aside").exists()


def test_13_restore_while_a_stage_is_running_is_a_user_error(tmp_path):
    root, cache = _out_with_stages(tmp_path)
    arch = tmp_path / "arch"
    archive_stages(root, closed_stages(cache.graph), arch)
    new = tmp_path / "new"
    name = next(n for n in cache.graph if n.startswith("demo-"))
    (new / "stages" / name).mkdir(parents=True)
    lock = os.open(new / "stages" / name / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(lock, fcntl.LOCK_EX)  # another process runs the stage
    try:
        with pytest.raises(TclewmError, match="running in another process"):
            restore_stages(arch, new)
    finally:
        os.close(lock)
    assert not StageLock.held_elsewhere(new / "stages" / name / ".lock")
