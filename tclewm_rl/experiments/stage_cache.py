"""The content-addressed stage cache of the experiments: one directory per stage instance, its lock.

Every stage instance lives in ``out/stages/<stage>-<key>/`` where ``key`` is the first 16 hex digits
of the SHA-256 of ``{stage, version, config, inputs}``: its own result-affecting settings (never
paths, progress bars, threads or devices) and the keys of the stages it reads. ``done.json`` is
written atomically (temporary file + ``os.replace``) as the very last act of a stage, with the
config, the input keys, the outputs and the compute seconds; a directory without it is an
unfinished stage, which is resumed through the stage's own mechanism (the collector's manifest, the
trainers' ``resume=True`` checkpoints). A changed option changes only the keys of the stages that
read it (and of everything downstream), so only those rerun. Each run appends what it did (``ran``
/ ``resumed`` / ``cached``) to ``out/stages.jsonl``.

One process runs a stage at a time: an exclusive ``flock`` on ``<stage dir>/.lock``
(:class:`StageLock`) is held while it runs; another process waits for it, or with
``StageCache(wait=False)`` gets :class:`StageBusy` and goes on with another stage
(:mod:`tclewm_rl.experiments.scheduler`).

Where a stage's work runs is the cache's ``runner``: None computes it in this process
(:func:`compute_stage`); :class:`tclewm_rl.experiments.ray_runner.RayStageRunner` computes it in a
Ray task on some node of a cluster, which calls the same :func:`compute_stage` there. Either way the
lock is held by the process that asked for the stage, and ``done.json`` is written last by the
process that computed it.

A cached record is checked before it is used (:func:`read_record`): the paths of its outputs must lie
under ``out``, so a ``done.json`` edited or copied from elsewhere cannot point the comparison at a
dataset or checkpoint outside it.

A stage restored from an archive (:mod:`tclewm_rl.experiments.archive`) has its record and small
result files but not its datasets or checkpoints, and a ``restored.json`` beside them: a stage that
would read such an input's files raises :class:`RestoredInputError` instead of failing on a missing
file, and the comparison recomputes that input (:func:`tclewm_rl.experiments.archive.reopen`).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from tclewm_rl.config import machine_info
from tclewm_rl.errors import UnreadableFileError
from tclewm_rl.safe_io import Each, inside, read_json, sha256_file

log = logging.getLogger(__name__)

__all__ = [
    "DONE_NAME",
    "EVENTS_NAME",
    "LOCK_NAME",
    "RECORD_ONLY_READERS",
    "RESTORED_NAME",
    "RestoredInputError",
    "STAGE_VERSION",
    "StageBusy",
    "StageCache",
    "StageLock",
    "compute_stage",
    "stage_key",
    "is_restored",
    "read_attempts",
    "read_record",
    "stage_machines",
    "write_json_atomic",
]

STAGE_VERSION = 1  # bump when a stage's computation changes meaning (invalidates every cached stage)
LOCK_NAME = ".lock"
DONE_NAME = "done.json"
EVENTS_NAME = "stages.jsonl"
ATTEMPTS_NAME = ".attempts.json"  # seconds of every attempt at a stage, kept up while it runs
HEARTBEAT_S = 30.0
RESTORED_NAME = "restored.json"  # marks a stage directory restored from an archive (records, no checkpoints)
RECORD_ONLY_READERS = frozenset({"report"})  # stages that read their inputs' records, never their files


def stage_key(stage: str, config: Mapping[str, Any], inputs: Mapping[str, str]) -> str:
    """First 16 hex digits of the SHA-256 of the stage's canonical JSON description.

    Examples:
        >>> a = stage_key("wm", {"steps": 10}, {"data": "0123"})
        >>> a == stage_key("wm", {"steps": 10}, {"data": "0123"})
        True
        >>> a == stage_key("wm", {"steps": 11}, {"data": "0123"})
        False
    """
    blob = json.dumps(
        {"stage": stage, "version": STAGE_VERSION, "config": config, "inputs": dict(inputs)},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1, default=str, allow_nan=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _record_paths(value: Any, where: str):
    """``(field, string)`` for every string of a record's ``outputs`` that could name a path outside
    its stage directory: an absolute path, or one with a ``..`` component."""
    if isinstance(value, str):
        if os.path.isabs(value) or ".." in Path(value).parts:
            yield where, value
    elif isinstance(value, Mapping):
        for k, v in value.items():
            yield from _record_paths(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _record_paths(v, f"{where}[{i}]")


def read_record(done: Path, root: Path) -> dict:
    """A stage's ``done.json``, checked before anything of it is used.

    A record is JSON (it runs no code), but the comparison follows the paths in its ``outputs``
    (``outputs.data`` is the dataset every later stage opens, ``outputs.checkpoint`` a model): each
    path is relative to the stage directory, and one that leads out of ``root`` (the comparison's
    ``--out``), such as an absolute ``outputs.data`` naming another folder, is refused.

    Raises:
        UnsafeFileError: an output path leads out of ``root``.
        UnreadableFileError: the file is not a JSON record.
    """
    hint = f"delete its stage directory {str(done.parent)!r} to recompute the stage"
    if not done.is_file():
        raise UnreadableFileError(f"stage record {str(done)!r} is missing or not a file; {hint}")
    # bounded JSON of a record's shape: an object whose 'outputs', if any, is an object
    rec = read_json(done, shape={"outputs?": dict}, what="stage record", hint=hint)
    for field, path in _record_paths(rec.get("outputs", {}), "outputs"):
        inside(
            root, path, what=f"stage record {str(done)!r}: {field}", base=done.parent, absolute_ok=True,
            hint="a stage's outputs lie in its own directory, under --out (the record was edited or copied "
            f"from another comparison); delete {str(done.parent)!r} to recompute the stage",
        )  # fmt: skip
    return rec


def is_restored(d: Path) -> bool:
    """Whether stage directory ``d`` holds a stage restored from an archive (its record, not its
    files): a ``restored.json`` beside the very ``done.json`` it was written for. A restore killed
    between the two leaves the marker without a record: the stage is unfinished, and once it is
    computed here its record is not the marker's, so it is read as the local stage it is."""
    marker, done = d / RESTORED_NAME, d / DONE_NAME
    if not (marker.is_file() and done.is_file()):
        return False
    try:
        want = read_json(marker, shape={"done_sha256?": str}, what="restore marker").get("done_sha256")
    except UnreadableFileError:
        return True  # a damaged marker: say so (the reader recomputes) rather than read missing files
    return want is None or sha256_file(done) == want  # None: a marker written before it named its record


class StageBusy(RuntimeError):
    """A stage another process is running, raised instead of waiting (``StageCache(wait=False)``)."""


class RestoredInputError(RuntimeError):
    """A stage would read the files of inputs restored from an archive, which has only their records.

    ``dirs`` are those inputs' stage directories: recompute them (the comparison does, through
    :func:`tclewm_rl.experiments.archive.reopen`) and run the stage again.
    """

    def __init__(self, stage: str, dirs: list[Path]):
        self.stage, self.dirs = stage, list(dirs)
        names = ", ".join(repr(d.name) for d in self.dirs)
        super().__init__(
            f"stage {stage} reads the datasets or checkpoints of {names}, which were restored from an "
            "archive (stage records and result files, no checkpoints); compare.py recomputes them by "
            "itself. Elsewhere, move each of those directories out of stages/ (nothing is lost: the "
            "archive holds their records) and run again to recompute them"
        )


class StageLock:
    """An exclusive ``fcntl.flock`` on a file, held while a stage runs (a no-op where flock is missing)."""

    def __init__(self, path: Path, what: str, *, wait: bool = True):
        self.path, self.what, self.fd, self.wait = path, what, None, wait

    def __enter__(self):
        try:
            import fcntl
        except ImportError:  # not POSIX: no cross-process exclusion
            return self
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not self.wait:
                os.close(self.fd)
                self.fd = None
                raise StageBusy(self.what) from None
            log.info("stage %s is running in another process; waiting for it", self.what)
            fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # releases the lock
            self.fd = None

    @staticmethod
    def held_elsewhere(path: Path) -> bool:
        """Whether another open file description (another process) holds the lock at ``path``."""
        try:
            import fcntl
        except ImportError:
            return False
        if not path.exists():
            return False
        fd = os.open(path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            os.close(fd)  # releases the lock if it was taken
        return False


def _attempt_left_files(d: Path) -> bool:
    """Whether an unfinished attempt left files in stage directory ``d`` (beyond its config and lock)."""
    return any(
        p.name not in ("config.json", LOCK_NAME) and not p.name.startswith(ATTEMPTS_NAME) for p in d.iterdir()
    )


def read_attempts(d: Path) -> dict[str, float]:
    """The attempts at the stage in directory ``d`` so far: ``{name: seconds}`` in the order they
    began, a name being ``<UTC start>/<where>/<pid>/<index>`` (``where``: the Ray node under
    ``--ray``, else the host). Empty when none began."""
    try:
        return {str(k): float(v) for k, v in read_json(d / ATTEMPTS_NAME, shape=Each((int, float))).items()}
    except (FileNotFoundError, ValueError):  # none yet, or a damaged clock file
        return {}


class _AttemptClock:
    """The seconds of this attempt at a stage, written to ``d/.attempts.json`` when it begins, every
    ``HEARTBEAT_S`` and at the end, beside those of earlier attempts, so that a stage resumed after a
    stop reports the time of all its attempts (a stopped one to within a heartbeat), not only of the
    last, and a stage running elsewhere (another node) shows where it began."""

    def __init__(self, d: Path, where: str = ""):
        import socket
        import threading

        self.path = d / ATTEMPTS_NAME
        self.earlier = read_attempts(d)  # a damaged clock file: this attempt's seconds only
        start = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self.name = f"{start}/{where or socket.gethostname()}/{os.getpid()}/{len(self.earlier)}"
        self.t0 = time.perf_counter()
        self._write()  # at once: who runs the stage is known before its first heartbeat
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="stage-attempt-clock", daemon=True)
        self._thread.start()

    def seconds(self) -> float:
        return time.perf_counter() - self.t0

    def _write(self) -> dict[str, float]:
        attempts = {**self.earlier, self.name: round(self.seconds(), 2)}
        write_json_atomic(self.path, attempts)
        return attempts

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            self._write()

    def stop(self) -> dict[str, float]:
        """Stop the clock; every attempt's seconds, this one's last."""
        self._stop.set()
        self._thread.join()
        return self._write()


def _unfinished_status(d: Path) -> str:
    """``"running"`` (another process holds the stage's lock), ``"partial"`` (an attempt left files)
    or ``"to do"``, for a stage directory without its ``done.json``."""
    if not d.is_dir():
        return "to do"
    if StageLock.held_elsewhere(d / LOCK_NAME):
        return "running"
    return "partial" if _attempt_left_files(d) else "to do"


class StageCache:
    """Content-addressed stage directories ``root/stages/<stage>-<key>/`` with a ``done.json`` marker.

    Examples:
        >>> import tempfile
        >>> cache = StageCache(tempfile.mkdtemp())
        >>> rec = cache.run("demo", {"n": 2}, {}, lambda d, resumed: {"value": 2 * 21})
        >>> rec["status"], rec["outputs"]["value"]
        ('ran', 42)
        >>> cache.run("demo", {"n": 2}, {}, lambda d, resumed: 1 / 0)["status"]  # not recomputed
        'cached'
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        device: str = "cpu",
        plan: bool = False,
        wait: bool = True,
        runner: Callable[..., tuple[dict, bool]] | None = None,
    ):
        self.root = Path(root)
        self.device = device
        self.plan = plan  # only list the stages: an unfinished one is not run (see ``run``)
        self.wait = wait  # False: a stage another process runs raises StageBusy instead of waiting
        # where a stage's work runs: None in this process (compute_stage), else runner(cache, stage, key,
        # config, in_keys, work, d, label) -> (record, resumed), e.g. a Ray task (experiments.ray_runner)
        self.runner = runner
        self.stages = self.root / "stages"
        self.events: list[dict] = []
        # every stage this cache was asked for, by directory name: its kind, key, label, input keys
        # and status (the graph an archive closes over, tclewm_rl.experiments.archive)
        self.graph: dict[str, dict] = {}

    def __getstate__(self) -> dict:
        # what a stage's work takes along to the process that computes it (a Ray task, pickled with
        # it): the directories, not this process's runner, its lock-holding threads or its events
        return {**self.__dict__, "runner": None, "events": [], "graph": {}}

    def path(self, stage: str, key: str) -> Path:
        return self.stages / f"{stage}-{key}"

    def run(
        self,
        stage: str,
        config: Mapping[str, Any],
        inputs: Mapping[str, Mapping[str, Any] | str],
        work: Callable[[Path, bool], dict],
        *,
        label: str = "",
    ) -> dict[str, Any]:
        """Return the stage's record, computing it with ``work(dir, resumed)`` unless ``done.json`` exists.

        ``inputs`` maps names to upstream records (or their keys); ``work`` returns the outputs
        (JSON-serialisable; paths relative to the stage directory). ``resumed`` is True when an
        unfinished attempt left files in the directory.
        """
        in_keys = {k: (v if isinstance(v, str) else v["key"]) for k, v in inputs.items()}
        key = stage_key(stage, config, in_keys)
        d = self.path(stage, key)
        done = d / DONE_NAME
        rec = self._cached(done, key, d, label, warn=False)  # warned (once) under the lock below
        if rec is not None:
            return rec
        if self.plan:  # a placeholder record: its outputs (paths) are unknown until the stage runs
            outputs: dict = collections.defaultdict(str)
            rec = {"stage": stage, "key": key, "config": dict(config), "inputs": in_keys, "outputs": outputs}
            return self._event({**rec, "dir": str(d), "status": _unfinished_status(d)}, label)
        d.mkdir(parents=True, exist_ok=True)
        # One process per stage: a second process on the same --out (e.g. compare.py --order
        # reverse) waits here, then finds the stage done, or with wait=False raises StageBusy and
        # goes on with another stage (run_jobs). The OS drops the lock when a process dies.
        with StageLock(d / LOCK_NAME, f"{stage}-{key} ({label or '-'})", wait=self.wait):
            rec = self._cached(done, key, d, label)
            if rec is not None:
                return rec
            self._check_restored_inputs(f"{stage}-{key} ({label or '-'})", stage, inputs)
            return self._run_locked(stage, key, config, in_keys, work, d, done, label)

    def _check_restored_inputs(self, what: str, stage: str, inputs: Mapping[str, Any]) -> None:
        """Raise :class:`RestoredInputError` if ``stage`` would read the files of a restored input."""
        if stage in RECORD_ONLY_READERS:
            return
        restored = []
        for v in inputs.values():
            if isinstance(v, Mapping) and v.get("dir"):
                d = Path(v["dir"])
            else:
                k = v if isinstance(v, str) else v["key"]
                d = next(iter(self.stages.glob(f"*-{k}")), None) if self.stages.is_dir() else None
            if d is not None and is_restored(d):
                restored.append(d)
        if restored:
            raise RestoredInputError(what, restored)

    def _cached(self, done: Path, key: str, d: Path, label: str, *, warn: bool = True) -> dict | None:
        if not done.exists():
            return None
        rec = read_record(done, self.root)
        if rec.get("key") == key:
            return self._event({**rec, "dir": str(d), "status": "cached"}, label)
        if warn:
            log.warning("%s holds a marker of another key (%s); recomputing", done, rec.get("key"))
        return None

    def _run_locked(self, stage, key, config, in_keys, work, d: Path, done: Path, label: str) -> dict:
        if self.runner is None:
            rec, resumed = compute_stage(self.root, self.device, stage, key, config, in_keys, work, d, label)
        else:  # elsewhere (a Ray task), by the same compute_stage; this process keeps the lock meanwhile
            rec, resumed = self.runner(self, stage, key, config, in_keys, work, d, label)
        return self._event({**rec, "dir": str(d), "status": "resumed" if resumed else "ran"}, label)

    def _event(self, rec: dict, label: str) -> dict:
        ev = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "stage": rec["stage"],
            "key": rec["key"],
            "label": label,
            "status": rec["status"],
            "seconds": rec.get("seconds"),
        }
        if self.plan:  # what --plan estimates an unfinished stage's time from (experiments.scheduler)
            ev["config"] = rec.get("config")
        self.events.append(ev)
        self.graph[f"{rec['stage']}-{rec['key']}"] = {
            "stage": rec["stage"],
            "key": rec["key"],
            "label": label,
            "inputs": dict(rec.get("inputs") or {}),
            "status": rec["status"],
        }
        if self.plan:  # a plan writes nothing
            return rec
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / EVENTS_NAME, "a") as f:
            f.write(json.dumps(ev) + "\n")
        if rec["status"] == "cached":
            log.info("stage %s-%s (%s): cached", rec["stage"], rec["key"], label or "-")
        return rec


def compute_stage(
    root: Path,
    device: str,
    stage: str,
    key: str,
    config,
    in_keys,
    work,
    d: Path,
    label: str,
    *,
    where: str = "",
) -> tuple[dict, bool]:
    """Compute one stage in directory ``d`` (its lock held by whoever asked for it): ``work(d,
    resumed)``, then ``done.json`` as the very last act. Returns ``(record, resumed)``.

    Run again after an attempt that died (a Ray task retried on another node), it never trusts what
    that attempt left: a ``done.json`` of this key means the attempt finished and only its answer was
    lost, so its record is returned; anything else is an unfinished stage, resumed by the stage's own
    mechanism (``resumed`` True) or started over. ``where`` names the machine in the attempt's name.
    """
    done = d / DONE_NAME
    if done.exists():  # a finished attempt whose answer was lost (its node died after the marker)
        rec = read_record(done, Path(root))
        if rec.get("key") == key:
            return rec, False
    resumed = _attempt_left_files(d)
    write_json_atomic(d / "config.json", {"stage": stage, "key": key, "config": config, "inputs": in_keys})
    log.info("stage %s-%s (%s): %s", stage, key, label or "-", "resuming" if resumed else "running")
    clock = _AttemptClock(d, where)
    try:
        outputs = work(d, resumed)
    finally:
        attempts = clock.stop()
    rec = {
        "stage": stage,
        "key": key,
        "label": label,
        "config": dict(config),
        "inputs": in_keys,
        "outputs": outputs,
        # every attempt's wall time (a stopped one's to within HEARTBEAT_S), and their sum
        "seconds": round(sum(attempts.values()), 2),
        "attempt_seconds": list(attempts.values()),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_info(device),  # what "seconds" was measured on (the node that computed it)
    }
    write_json_atomic(done, rec)  # last act of the stage: its presence means "finished"
    return rec, resumed


def stage_machines(records) -> dict[str, int]:
    """How many of the stage ``records`` ran on each machine (``describe_machine`` lines; stages
    recorded before machines were stored count as ``"unrecorded"``)."""
    from tclewm_rl.config import describe_machine

    out: dict[str, int] = {}
    for r in records:
        m = r.get("machine")
        name = describe_machine(m) if m else "unrecorded"
        out[name] = out.get(name, 0) + 1
    return out
