"""Stage archives: a comparison's finished stages as records and result files, without checkpoints.

A long comparison outlives machines: its stage cache (``--out/stages/``) holds datasets and
checkpoints that stay on the machine, and a machine that is lost takes every finished stage with it.
An archive keeps what a later run needs from the stages that are *closed* — finished, and read by
nothing unfinished but the report — in a folder small enough to commit:

- every closed stage's ``done.json`` and ``config.json``, and the small result files at its top
  level (JSON, Markdown, CSV, text: an evaluation's per-rollout ``results.json``, an analysis's
  ``report.json``, a trainer's ``summary.json``), never a dataset, checkpoint, training log, video
  or figure (its sub-folders stay behind);
- ``archive.json``: the format, the comparison's config, every stage with its files' sizes and
  SHA-256.

Restoring it into a new ``--out`` (:func:`restore_stages`, ``compare.py --restore DIR``) writes those
directories back with a ``restored.json`` marker, so that the same command finds them done and runs
only what is left; its report covers every stage, restored or not. A stage the command would run
that reads a restored stage's files (a changed option, say) raises
:class:`~tclewm_rl.experiments.stage_cache.RestoredInputError`, and the comparison moves that
restored directory aside (:func:`reopen`: nothing is deleted) and recomputes it.

Reading an archive runs no code: its records are JSON, checked as every cached record is
(:func:`~tclewm_rl.experiments.stage_cache.read_record`: output paths stay in their stage
directory), its file names are checked against the manifest, and only regular files with the
suffixes above are copied.

    python examples/compare.py ... --out ~/runs/long --archive results/long/stages   # the closed stages
    python examples/compare.py ... --out ~/runs/long2 --restore results/long/stages  # on another machine
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import logging
import os
import re
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tclewm_rl.errors import TclewmError, UnreadableFileError, UnsafeFileError
from tclewm_rl.experiments.stage_cache import (
    DONE_NAME,
    LOCK_NAME,
    RECORD_ONLY_READERS,
    RESTORED_NAME,
    StageLock,
    is_restored,
    read_record,
    write_json_atomic,
)
from tclewm_rl.safe_io import check_inside, copy_inside, inside, open_inside, read_json

log = logging.getLogger(__name__)

__all__ = [
    "ARCHIVE_FORMAT",
    "ARCHIVE_NAME",
    "KEPT_SUFFIXES",
    "RestoreBusyError",
    "MAX_FILE_BYTES",
    "archive_stages",
    "closed_stages",
    "reopen",
    "restore_stages",
]

ARCHIVE_FORMAT = "tclewm-rl/stage-archive/1"
ARCHIVE_NAME = "archive.json"
KEPT_SUFFIXES = (".json", ".jsonl", ".md", ".csv", ".txt")
MAX_FILE_BYTES = 8 * 2**20  # a larger "result file" is not one: it stays behind (and is listed)
RESTORE_LOCK_NAME = ".restore.lock"
ASIDE_NAME = "restored-aside"  # where reopen() moves a restored stage directory, under --out
_STAGE_DIR = re.compile(r"^[a-z][a-z0-9_]*-[0-9a-f]{16}$")
_ARCHIVE_HINT = (
    "an archive's files lie inside it (it was edited or crafted): archive the comparison again with "
    "compare.py ... --archive DIR"
)
_OUT_HINT = "a stage directory under --out is the comparison's own folder, not a link to another"


class RestoreBusyError(TclewmError, RuntimeError):
    """A restore into an ``--out`` where another process is running one of the stages to restore."""


def closed_stages(graph: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The stage directories of ``graph`` (a :class:`StageCache`'s ``graph`` after a plan) that are done
    and whose every reader, the report excepted, is done too: a run that finds them done never opens
    their datasets or checkpoints.

    Examples:
        >>> g = {"collect-a": {"stage": "collect", "key": "a", "inputs": {}, "status": "cached"},
        ...      "wm-b": {"stage": "wm", "key": "b", "inputs": {"data": "a"}, "status": "cached"},
        ...      "bc-c": {"stage": "bc", "key": "c", "inputs": {"wm": "b"}, "status": "to do"},
        ...      "report-d": {"stage": "report", "key": "d", "inputs": {"x": "a"}, "status": "to do"}}
        >>> closed_stages(g)  # the BC that reads the world model is not done: the world model stays open
        ['collect-a']
        >>> g["bc-c"]["status"] = "cached"
        >>> closed_stages(g)
        ['bc-c', 'collect-a', 'wm-b']
    """
    name_of = {g["key"]: name for name, g in graph.items()}
    readers: dict[str, list[str]] = collections.defaultdict(list)
    for name, g in graph.items():
        for k in g.get("inputs", {}).values():
            if k in name_of:
                readers[name_of[k]].append(name)
    done = {n for n, g in graph.items() if g["status"] in ("cached", "ran", "resumed")}
    return sorted(
        n for n in done if all(r in done for r in readers[n] if graph[r]["stage"] not in RECORD_ONLY_READERS)
    )


def _kept_files(d: Path) -> tuple[list[Path], list[str]]:
    """The files of stage directory ``d`` an archive keeps (relative paths), and those it leaves:
    its own top-level result files; its sub-folders (a dataset, training logs, videos, figures) stay."""
    kept, left = [], []
    for p in sorted(d.iterdir()):
        if p.is_dir() and not p.is_symlink():
            left.append(f"{p.name}/")
            continue
        if p.is_symlink() or not p.is_file():
            continue
        rel = p.relative_to(d)
        if rel.name == LOCK_NAME or rel.name.endswith(".tmp"):
            continue
        if rel.suffix not in KEPT_SUFFIXES and not rel.name.startswith(".attempts"):
            left.append(str(rel))
        elif p.stat().st_size > MAX_FILE_BYTES:
            left.append(f"{rel} ({p.stat().st_size} bytes)")
        else:
            kept.append(rel)
    return kept, left


def _copy_checked(src_dir: Path, rel: str, dst_dir: Path, sha256: str | None = None) -> str:
    """Copy ``src_dir/rel`` to ``dst_dir/rel`` (both kept inside their folders, links followed, checked
    again as the file is opened) and return the SHA-256 of what was copied; with ``sha256`` a copy
    that does not match it (the file changed since its check) is not put in place."""
    check_inside(dst_dir, dst_dir / rel, what=f"copy of {rel!r} into {str(dst_dir)!r}", hint=_OUT_HINT)
    return copy_inside(
        src_dir,
        src_dir / rel,
        dst_dir / rel,
        what=f"{str(src_dir)!r}: file",
        sha256=sha256,
        hint=_ARCHIVE_HINT,
    )


def _read_manifest(root: Path) -> dict:
    path = root / ARCHIVE_NAME
    if not path.is_file():
        raise UnreadableFileError(
            f"{str(root)!r} is not a stage archive: it has no {ARCHIVE_NAME} (write one with compare.py "
            "... --archive DIR)"
        )
    man = read_json(path, shape=dict, what="stage archive")
    if man.get("format") != ARCHIVE_FORMAT or not isinstance(man.get("stages"), dict):
        raise UnreadableFileError(
            f"{str(path)!r} is not a stage archive of format {ARCHIVE_FORMAT!r} (got format "
            f"{man.get('format')!r})"
        )
    return man


def archive_stages(
    out: str | os.PathLike, names: list[str], dest: str | os.PathLike, *, config: Mapping | None = None
) -> dict[str, Any]:
    """Copy the records and small result files of ``out``'s stage directories ``names`` into ``dest``.

    ``dest`` may hold an earlier archive of the same comparison: stages already in it are kept as
    they are (the same key is the same computation), new ones are added and ``archive.json`` is
    rewritten last. Returns ``{"archived": [...], "present": [...], "left": {stage: [files]}}``.
    """
    out, dest = Path(out), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    # one writer at a time: two processes archiving into one folder would each rewrite archive.json
    # from the manifest they read, and the later one would drop the other's stages
    with folder_lock(dest, f"archive into {dest}"):
        return _archive_locked(out, names, dest, config)


@contextlib.contextmanager
def folder_lock(d: Path, what: str):
    """An exclusive ``flock`` on folder ``d`` itself (no lock file: an archive folder is committed as
    it is), held for the block; another holder is waited for (a no-op where flock is missing)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no cross-process exclusion
        yield
        return
    fd = os.open(d, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s: another process is writing there; waiting for it", what)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _archive_locked(out: Path, names: list[str], dest: Path, config: Mapping | None) -> dict[str, Any]:
    stages_dir = out / "stages"
    man = _read_manifest(dest) if (dest / ARCHIVE_NAME).exists() else {"format": ARCHIVE_FORMAT, "stages": {}}
    archived, present, repaired, left = [], [], [], {}
    for name in names:
        src = stages_dir / name
        if not _STAGE_DIR.match(name) or not (src / DONE_NAME).is_file():
            raise ValueError(f"{str(src)!r} is not a finished stage directory (no {DONE_NAME})")
        check_inside(out, src, what=f"stage {name} of {str(out)!r}", hint=_OUT_HINT)
        damaged = False
        if name in man["stages"] and (dest / "stages" / name / DONE_NAME).is_file():
            try:  # the archived copy is checked, not taken on trust: a damaged one is replaced
                _check_archived_stage(dest, name, man["stages"][name])
                present.append(name)
                continue
            except (UnreadableFileError, UnsafeFileError) as err:
                log.warning(
                    "the archived copy of %s is damaged (%s); copying it again from %s", name, err, src
                )
                damaged = True
        read_record(src / DONE_NAME, out)  # a record this library wrote (paths inside --out)
        kept, left_here = _kept_files(src)
        files = {}
        # done.json last: it marks the copy whole
        for rel in [*(str(r) for r in kept if r.name != DONE_NAME), DONE_NAME]:
            digest = _copy_checked(src, rel, dest / "stages" / name)  # the digest of what was copied
            files[rel] = {"bytes": (dest / "stages" / name / rel).stat().st_size, "sha256": digest}
        man["stages"][name] = {"files": files, "left": left_here}
        (repaired if damaged else archived).append(name)
        if left_here:
            left[name] = left_here
    man.update(
        updated=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        source=str(out),
        **({"config": dict(config)} if config is not None else {}),
    )
    write_json_atomic(dest / ARCHIVE_NAME, man)
    return {"archived": archived, "present": present, "repaired": repaired, "left": left,
            "archive": str(dest / ARCHIVE_NAME)}  # fmt: skip


def _check_archived_stage(root: Path, name: str, entry: Any) -> dict[str, dict]:
    """The files of archived stage ``name``, checked: a stage directory name, plain files with the
    kept suffixes inside it, sizes and digests as the manifest says, and a record of that stage."""
    where = f"stage archive {str(root)!r}: stage {name!r}"
    files = entry.get("files") if isinstance(entry, Mapping) else None
    if not (_STAGE_DIR.match(name) and isinstance(files, Mapping)):
        raise UnsafeFileError(f"{where} is not a stage entry ('<stage>-<16 hex digits>' with its files)")
    files = dict(files)
    if DONE_NAME not in files:
        raise UnreadableFileError(f"{where} has no {DONE_NAME}")
    d = root / "stages" / name
    check_inside(root, d, what=where, hint=_ARCHIVE_HINT)  # the stage directory itself may not link out
    for rel, meta in files.items():
        parts = Path(rel).parts
        if not isinstance(rel, str) or Path(rel).is_absolute() or ".." in parts or not parts:
            raise UnsafeFileError(f"{where}: file {rel!r} leads out of its stage directory")
        if Path(rel).suffix not in KEPT_SUFFIXES and not Path(rel).name.startswith(".attempts"):
            raise UnsafeFileError(f"{where}: file {rel!r} is not a result file ({', '.join(KEPT_SUFFIXES)})")
        p = inside(d, rel, what=f"{where}: file", hint=_ARCHIVE_HINT)  # no link out at any component
        if p.is_symlink() or not p.is_file():
            raise UnreadableFileError(f"{where}: {rel!r} is missing or not a regular file")
        size = p.stat().st_size
        if not isinstance(meta, Mapping) or size != meta.get("bytes") or size > MAX_FILE_BYTES:
            raise UnreadableFileError(f"{where}: {rel!r} is not the size its manifest gives (a damaged copy)")
        data = open_inside(d, p, what=f"{where}: file", hint=_ARCHIVE_HINT, max_bytes=MAX_FILE_BYTES)
        if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
            raise UnreadableFileError(f"{where}: {rel!r} does not match its SHA-256 in the manifest")
    rec = read_record(d / DONE_NAME, root)
    if f"{rec.get('stage')}-{rec.get('key')}" != name:
        raise UnreadableFileError(
            f"{where}: its {DONE_NAME} is the record of {rec.get('stage')}-{rec.get('key')}, not of {name}"
        )
    return files


def restore_stages(src: str | os.PathLike, out: str | os.PathLike) -> dict[str, Any]:
    """Write the stages of archive ``src`` into ``out/stages/``, each with a ``restored.json`` marker.

    Every archived stage is checked before anything is written (a damaged or crafted archive writes
    nothing); a stage ``out`` already has finished is left as it is. Returns ``{"restored": [...],
    "present": [...]}``.

    Raises:
        UnreadableFileError / UnsafeFileError: ``src`` is not an intact stage archive.
        RestoreBusyError: another process is running one of the stages to restore.
    """
    src, out = Path(src), Path(out)
    man = _read_manifest(src)
    checked = {name: _check_archived_stage(src, name, entry) for name, entry in man["stages"].items()}
    out.mkdir(parents=True, exist_ok=True)
    # one restore at a time per --out: a second process started with the same --restore waits, then
    # finds every stage there
    with StageLock(out / RESTORE_LOCK_NAME, f"restore into {out}"):
        return _restore_checked(src, out, checked)


def _restore_checked(src: Path, out: Path, checked: dict[str, dict]) -> dict[str, Any]:
    restored, present = [], []
    for name, files in checked.items():
        d = out / "stages" / name
        if (d / DONE_NAME).is_file():
            present.append(name)
            continue
        if StageLock.held_elsewhere(d / LOCK_NAME):
            raise RestoreBusyError(
                f"stage {name} is running in another process on {str(out)!r}; restore before starting the "
                "comparison's processes (or let it finish)"
            )
        check_inside(out, d, what=f"restore into {str(out)!r}: stage {name}", hint=_OUT_HINT)
        for rel in [r for r in files if r != DONE_NAME]:
            _copy_checked(src / "stages" / name, rel, d, files[rel]["sha256"])
        # the marker names the record it belongs to: killed before that record is written, the stage
        # is unfinished, and a record computed here later is not taken for a restored one
        # (stage_cache.is_restored)
        write_json_atomic(
            d / RESTORED_NAME,
            {"from": str(src), "restored": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
             "done_sha256": files[DONE_NAME]["sha256"]},
        )  # fmt: skip
        _copy_checked(src / "stages" / name, DONE_NAME, d, files[DONE_NAME]["sha256"])  # last: done
        restored.append(name)
    return {"restored": restored, "present": present}


def reopen(d: str | os.PathLike) -> Path:
    """Move restored stage directory ``d`` aside (to ``--out/restored-aside/``), so that the stage is
    computed anew in its place; nothing is deleted. Returns where it went."""
    d = Path(d)
    if not is_restored(d):
        raise ValueError(f"{str(d)!r} was not restored from an archive (no {RESTORED_NAME}); not moving it")
    aside = d.parent.parent / ASIDE_NAME / f"{d.name}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    aside.parent.mkdir(parents=True, exist_ok=True)
    os.replace(d, aside)
    return aside
