"""Stage archives (``compare.py --archive`` / ``--restore``): a comparison resumed on a new machine from
the committed records of its closed stages, and archives that are damaged or crafted refused."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_comparison import SINGLE_TASK as CFG

from tclewm_rl.errors import UnreadableFileError, UnsafeFileError
from tclewm_rl.experiments.archive import (
    ARCHIVE_NAME,
    archive_stages,
    closed_stages,
    restore_stages,
)
from tclewm_rl.experiments.comparison import CompareConfig, run_comparison
from tclewm_rl.experiments.stage_cache import DONE_NAME, RESTORED_NAME, RestoredInputError, StageCache

ROOT = Path(__file__).resolve().parents[2]


def _statuses(res: dict) -> dict[tuple[str, str], str]:
    return {(e["stage"], e["label"]): e["status"] for e in res["stages"]}


def _compare(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "compare.py"), *argv],
        capture_output=True, text=True, timeout=600, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def test_a_comparison_resumes_on_a_new_machine_from_its_archive(tmp_path, cli_args):  # ~70 s, EPYC
    """The single-task setting on two tasks, then the machine "lost" with one evaluation unfinished:
    the archive keeps only closed stages and no checkpoint; restored into a new --out, the same
    command recomputes the unfinished unit (the world model it needs, which the archive holds only
    as a record, included) and reports on every unit, the restored ones as they were."""
    first = tmp_path / "machine1"
    full = run_comparison(CompareConfig(out=str(first), device="cpu", **CFG))["results"]
    ran = _statuses(run_comparison(CompareConfig(out=str(first), device="cpu", plan=True, **CFG)))
    assert set(ran.values()) == {"cached"}
    # the machine is lost while open_drawer's TC policy is evaluated: its evaluation never finished
    unfinished = "smoke/open_drawer/tc/seed0"
    ev = next(p for p in (first / "stages").glob("eval-*") if json.loads((p / DONE_NAME).read_text())[
        "label"] == unfinished)  # fmt: skip
    shutil.rmtree(ev)
    for p in (first / "stages").glob("report-*"):
        shutil.rmtree(p)

    arch = tmp_path / "results" / "stages"
    proc = _compare([*cli_args(CFG, first), "--archive", str(arch)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "archived" in proc.stderr + proc.stdout and "--restore" in proc.stderr + proc.stdout
    man = json.loads((arch / ARCHIVE_NAME).read_text())
    archived = {}
    for n in man["stages"]:
        rec = json.loads((arch / "stages" / n / DONE_NAME).read_text())
        archived[(rec["stage"], rec["label"])] = n
    # closed: all but the unfinished evaluation's BC head (its reader is not done), and no report
    assert ("wm", unfinished) in archived  # the world model: its BC head and analysis are done
    assert ("bc", unfinished) not in archived and ("eval", unfinished) not in archived
    assert sum(k[0] == "bc" for k in archived) == 3 and sum(k[0] == "eval" for k in archived) == 3
    assert not any(k[0] == "report" for k in archived)
    files = [p for p in arch.rglob("*") if p.is_file()]
    assert files and all(p.suffix in (".json", ".jsonl", ".md", ".csv", ".txt") for p in files), files
    assert sum(p.stat().st_size for p in files) < 2_000_000  # records, not checkpoints
    for n, entry in man["stages"].items():
        assert DONE_NAME in entry["files"]
        if n.startswith("wm-"):
            assert entry["left"], "a world model's checkpoint stays behind, and is listed"

    # machine 2: nothing but the archive
    second = tmp_path / "machine2"
    res = run_comparison(CompareConfig(out=str(second), device="cpu", restore=str(arch), **CFG))
    st = _statuses(res)
    recomputed = {k for k, v in st.items() if v in ("ran", "resumed")}
    # the BC head again, which needs its world model's checkpoint, which needs the task's dataset
    reopened = {("wm", unfinished), ("collect", "smoke/open_drawer")}
    assert recomputed == {*reopened, ("bc", unfinished), ("eval", unfinished), ("report", "report")}, st
    aside = sorted(p.name.split(".")[0] for p in (second / "restored-aside").iterdir())
    assert aside == sorted(archived[k] for k in reopened)  # moved aside, not deleted
    assert all(
        (second / "stages" / n / RESTORED_NAME).is_file() for k, n in archived.items() if k not in reopened
    )
    got = res["results"]
    assert got["units"] == full["units"]  # the restored units as they were, the recomputed one alike
    assert got["statistics"]["comparisons"] == full["statistics"]["comparisons"]
    # and the same command again computes nothing
    again = _statuses(run_comparison(CompareConfig(out=str(second), device="cpu", **CFG)))
    assert set(again.values()) == {"cached"}


def _demo_archive(tmp_path) -> Path:
    """An archive of two tiny generic stages (no envs): a 'data' stage and a reader of it."""
    root = tmp_path / "out"
    cache = StageCache(root)
    a = cache.run(
        "demo", {"n": 1}, {}, lambda d, r: (d / "big.pt").write_bytes(b"x" * 10) and {"f": "big.pt"}
    )
    (Path(a["dir"]) / "summary.json").write_text('{"value": 1}')
    cache.run("use", {}, {"demo": a}, lambda d, r: {"value": 2})
    arch = tmp_path / "arch"
    got = archive_stages(root, closed_stages(cache.graph), arch)
    assert sorted(got["archived"]) == sorted(cache.graph) and got["left"] == {a["stage"] + "-" + a["key"]:
                                                                             ["big.pt"]}  # fmt: skip
    return arch


def test_a_restored_stage_s_files_are_not_read_without_saying_so(tmp_path):
    arch = _demo_archive(tmp_path)
    new = tmp_path / "new"
    assert len(restore_stages(arch, new)["restored"]) == 2
    assert restore_stages(arch, new)["present"] and not restore_stages(arch, new)["restored"]
    cache = StageCache(new)
    a = cache.run("demo", {"n": 1}, {}, lambda d, r: 1 / 0)
    assert a["status"] == "cached" and not (Path(a["dir"]) / "big.pt").exists()
    assert (Path(a["dir"]) / "summary.json").read_text() == '{"value": 1}'
    with pytest.raises(RestoredInputError, match="restored from an archive"):
        cache.run("other", {}, {"demo": a}, lambda d, r: {})  # would open big.pt
    assert cache.run("report", {}, {"demo": a}, lambda d, r: {"ok": 1})["status"] == "ran"  # records only


@pytest.mark.parametrize(
    "damage, error, match",
    [
        ("escape", UnsafeFileError, "leads out of its stage directory"),
        ("checkpoint", UnsafeFileError, "not a result file"),
        ("digest", UnreadableFileError, "SHA-256"),
        ("absolute-output", UnsafeFileError, "lies outside|leads out|outside"),
        ("name", UnsafeFileError, "not a stage entry"),
        ("format", UnreadableFileError, "not a stage archive"),
    ],
)
def test_a_damaged_or_crafted_archive_writes_nothing(tmp_path, damage, error, match):
    arch = _demo_archive(tmp_path)
    man = json.loads((arch / ARCHIVE_NAME).read_text())
    name = next(n for n in man["stages"] if n.startswith("demo-"))
    entry = man["stages"][name]
    if damage == "escape":
        entry["files"]["../../evil.json"] = entry["files"]["summary.json"]
    elif damage == "checkpoint":
        (arch / "stages" / name / "model.pt").write_bytes(b"\x80\x02")
        entry["files"]["model.pt"] = {"bytes": 2, "sha256": "0"}
    elif damage == "digest":
        (arch / "stages" / name / "summary.json").write_text('{"value": 9}')
    elif damage == "absolute-output":
        done = arch / "stages" / name / DONE_NAME
        rec = json.loads(done.read_text())
        rec["outputs"]["f"] = "/etc/passwd"
        done.write_text(json.dumps(rec))
        import hashlib

        entry["files"][DONE_NAME] = {"bytes": done.stat().st_size, "sha256": hashlib.sha256(
            done.read_bytes()).hexdigest()}  # fmt: skip
    elif damage == "name":
        man["stages"]["../../x-0123456789abcdef"] = man["stages"].pop(name)
    elif damage == "format":
        man["format"] = "something/else"
    (arch / ARCHIVE_NAME).write_text(json.dumps(man))
    new = tmp_path / "new"
    with pytest.raises(error, match=match):
        restore_stages(arch, new)
    assert not new.exists()  # checked before anything is written


def test_archive_options_are_checked(tmp_path):
    with pytest.raises(ValueError, match="two commands"):
        CompareConfig(suite=["smoke"], out=str(tmp_path), archive="a", restore="b")
    with pytest.raises(ValueError, match="inside --out's stages"):
        CompareConfig(suite=["smoke"], out=str(tmp_path), archive=str(tmp_path / "stages" / "x"))
    with pytest.raises(UnreadableFileError, match="not a stage archive"):
        restore_stages(tmp_path / "nothing", tmp_path / "new")


def test_a_second_restore_into_the_same_out_waits_for_the_first(tmp_path):
    """Both processes of a comparison may start with the same --restore: one restores, the other
    waits on the lock and then finds every stage there."""
    import fcntl
    import threading

    from tclewm_rl.experiments.archive import RESTORE_LOCK_NAME

    arch = _demo_archive(tmp_path)
    new = tmp_path / "new"
    new.mkdir()
    fd = os.open(new / RESTORE_LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)  # the first process is restoring
    got = {}
    t = threading.Thread(target=lambda: got.update(restore_stages(arch, new)))
    t.start()
    t.join(1.0)
    assert t.is_alive() and not (new / "stages").exists()  # it waits, and writes nothing meanwhile
    os.close(fd)
    t.join(30)
    assert len(got["restored"]) == 2 and not got["present"]
    again = restore_stages(arch, new)
    assert not again["restored"] and sorted(again["present"]) == sorted(got["restored"])
