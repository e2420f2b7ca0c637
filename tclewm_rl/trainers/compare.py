"""Raw LeWM vs TC-LeWM end to end, as a resumable pipeline of content-addressed stages.

``run_comparison(cfg)`` is the whole recipe (``examples/compare.py`` is a thin CLI over it). Per
suite:

1. ``collect``: expert demonstrations (:func:`~tclewm_rl.collectors.collect_demonstrations`);
2. ``wm``: one world model per (variant, training seed) on that same dataset; the variants differ
   only in the SIGReg target (``raw``: z, ``tc``: r = z − z̄_W) and in the ablated knob
   (``window`` for TC, ``sigreg_weight`` for both), everything else (data, clip length T, steps,
   batch, λ, architecture, seed) is shared: a window ablation trains every arm, Raw included, on
   clips of T = max(4, max W) frames (``num_frames``), so that only W changes;
3. ``bc``: the flow-matching BC head on each frozen encoder, and per training seed the baselines
   (``baselines``): BC on an untrained frozen encoder of the same architecture (``random``,
   seeded with the training seed) and on proprio + privileged state (``oracle``);
4. ``eval``: closed-loop evaluation of each policy from the fixed init states;
5. ``analyze``: the representation report with every variant of one training seed side by side
   (its object-pose section also probes that seed's random encoder);

and finally ``report``: ``out/results.md`` and ``out/results.json`` (success as mean ± std over
training seeds per suite and on average, with the rollouts per arm; Δ(TC − Raw) and Δ(trained −
random) with a stratified-bootstrap 95 % CI and Fisher's exact p (:mod:`tclewm_rl.analysis.stats`,
``results.json["statistics"]``); the representation summary, figure links, compute per stage).

Presets: ``cpu`` and ``paper`` (:data:`COMPARE_PRESETS`), and ``decisive``, whose demonstrations
per task and WM / BC steps come from the ``budget.json`` of the pilot (:mod:`tclewm_rl.trainers.pilot`,
``--budget``) rather than from this file.

Stage cache. Every stage instance lives in ``out/stages/<stage>-<key>/`` where ``key`` is the
first 16 hex digits of the SHA-256 of ``{stage, version, config, inputs}``: its own
result-affecting settings (never paths, progress bars, threads or devices) and the keys of the
stages it reads. ``done.json`` is written atomically (temporary file + ``os.replace``) as the very
last act of a stage, with the config, the input keys, the outputs and the compute seconds; a
directory without it is an unfinished stage, which is resumed through the stage's own mechanism
(the collector's manifest, the trainers' ``resume=True`` checkpoints). A changed option changes
only the keys of the stages that read it (and of everything downstream), so only those rerun.
Each run appends what it did (``ran`` / ``resumed`` / ``cached``) to ``out/stages.jsonl``.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import logging
import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal

from tclewm_rl.config import machine_info
from tclewm_rl.trainers.common import config_field as _f

log = logging.getLogger(__name__)

__all__ = [
    "COMPARE_PRESETS",
    "STAGES",
    "CompareConfig",
    "StageCache",
    "Baseline",
    "Variant",
    "make_baselines",
    "make_variants",
    "run_comparison",
]

STAGES: tuple[str, ...] = ("collect", "wm", "bc", "eval", "analyze", "report")
# 3: per-stage wall times, concrete precision; 4: per-task success; 5: every arm's success with a CI
RESULTS_FORMAT = "tclewm-rl/compare/5"
RESULTS_FIGURE = "results.png"  # beside results.md / results.json (analysis.plots.plot_comparison)
STAGE_VERSION = 1  # bump when a stage's computation changes meaning (invalidates every cached stage)
LOCK_NAME = ".lock"
DONE_NAME = "done.json"
EVENTS_NAME = "stages.jsonl"
ATTEMPTS_NAME = ".attempts.json"  # seconds of every attempt at a stage, kept up while it runs
HEARTBEAT_S = 30.0
PAPER_SIGREG_WEIGHT = 0.09
PAPER_WINDOW = 4
BASELINES: tuple[str, ...] = ("random", "oracle")

# Defaults per preset for what CompareConfig leaves unset (None). ``paper``: the paper's protocol
# (50 demos per task, 50 init states x 3 evaluation seeds; WM/BC steps from their own presets).
# ``cpu``: small enough that one suite x 3 seeds runs stage by stage on a 2-core CPU (about 2.5 h
# here), so BC gets 3,000 steps instead of the standalone BC cpu preset's 20,000 (6 x 20 min more).
# ``decisive``: the comparison of issue 14, on the cpu model sizes. Its demonstrations per task and
# WM / BC steps are not set here: they are read from the budget.json that the pilot
# (examples/pilot_budget.py, :mod:`tclewm_rl.trainers.pilot`) writes after choosing the smallest
# budget at which a trained encoder beats a random one (see README). 20 init states per task give
# 200 rollouts per policy per 10-task suite, 600 per method per suite over 3 seeds.
COMPARE_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": dict(demos_per_task=10, rollouts_per_task=10, eval_seeds=1, bc_steps=3000, precision="auto"),
    "paper": dict(demos_per_task=50, rollouts_per_task=50, eval_seeds=3, bc_steps=None, precision="auto"),
    # decisive: precision too comes from the budget file (the concrete precision the pilot trained
    # in), so the comparison trains as the pilot that chose its budget did; --precision overrides.
    "decisive": dict(rollouts_per_task=20, eval_seeds=1),
}
MODEL_PRESETS = {"cpu": "cpu", "paper": "paper", "decisive": "cpu"}  # model sizes per compare preset
BUDGET_KEYS: tuple[str, ...] = ("demos_per_task", "wm_steps", "bc_steps")  # what the pilot chooses
BUDGET_FORMAT = "tclewm-rl/pilot-budget/1"
# The budget.json of the project's own pilot (README, "Choosing the budget"), shipped with the
# package: the decisive preset's default when no --budget is given.
DECISIVE_BUDGET = Path(__file__).with_name("decisive_budget.json")

# Rows of the representation summary (keys of analyze_checkpoints' report.json "scalars").
REPRESENTATION_KEYS: tuple[str, ...] = (
    "variance/consecutive/var_mean",
    "variance/consecutive/var_residual",
    "variance/consecutive/residual_share",
    "attribution/task",
    "attribution/progress",
    "attribution/trajectory",
    "attribution/unexplained",
    "ep/batch_size",  # N of the EP below (the training batch size)
    "ep/loss_1e2",
    "object_pose/z",
    "object_pose/tokens",
    *(
        f"decodability/{t}/{o}"
        for t in ("gripper", "ee", "joints")
        for o in ("state", "velocity", "acceleration")
    ),
)


@dataclass
class CompareConfig:
    """Configuration of :func:`run_comparison` (every field is a ``--flag`` of ``examples/compare.py``).

    Options left at ``None`` take the preset's value (:data:`COMPARE_PRESETS`, and the WM / BC
    trainers' own presets for steps and batch sizes).

    Examples:
        >>> cfg = CompareConfig(suite=["goal"], seeds=3, out="runs/cmp")
        >>> cfg.resolved("demos_per_task"), cfg.resolved("rollouts_per_task"), cfg.resolved("wm_steps")
        (50, 20, 5000)
        >>> [v.label for v in make_variants(CompareConfig(suite=["goal"], window=[2, 4]))]
        ['raw', 'tc_w2', 'tc_w4']
        >>> CompareConfig(suite=["goal"], window=[1])
        Traceback (most recent call last):
        ...
        ValueError: window=[1]: every TC window must be >= 2 (W = 1 makes the residual identically zero)
    """

    suite: list[str] = _f(None, "suites to compare (repeat --suite or give several)")
    tasks: list[str] | None = _f(None, "restrict every suite to these tasks (default: all tasks)")
    seeds: int = _f(3, "training seeds 0..N-1 of the world models and BC heads")
    preset: Literal["cpu", "paper", "decisive"] = _f(
        "decisive",
        "decisive (default: cpu model sizes at the budget the pilot chose, --budget), cpu (a small "
        "budget: 10 demos per task, 3,000 BC steps) or paper (the paper's protocol)",
    )
    budget: str | None = _f(
        None,
        "budget.json of examples/pilot_budget.py: demos per task, WM and BC steps, precision (preset "
        "decisive; default: the budget the project's pilot chose, tclewm_rl/trainers/decisive_budget.json)",
    )
    out: str = _f("runs/compare", "output directory: stages/, results.md, results.json")
    window: list[int] = _f(None, "TC centering windows W (one TC run per W; default: 4)")
    sigreg_weight: list[float] = _f(None, "SIGReg weights lambda (Raw and TC per lambda; default: 0.09)")
    num_frames: int | None = _f(
        None, "T, frames per world-model training clip of every arm (default: max(4, largest --window))"
    )
    demos_per_task: int | None = _f(None, "expert demonstrations per task (cpu 10, paper 50)")
    collect_workers: int = _f(1, "env workers of the demonstration collection")
    data_seed: int = _f(0, "seed of the demonstration collection (shared by every run)")
    wm_steps: int | None = _f(None, "world-model optimizer steps (default: the WM preset's)")
    wm_batch_size: int | None = _f(None, "world-model batch size (default: the WM preset's)")
    num_directions: int | None = _f(None, "SIGReg random directions J (default: the WM preset's)")
    bc_steps: int | None = _f(None, "BC optimizer steps (cpu 3000; paper: the BC preset's 40000)")
    bc_batch_size: int | None = _f(None, "BC batch size (default: the BC preset's)")
    rollouts_per_task: int | None = _f(None, "evaluation init states per task (cpu 10, paper 50)")
    eval_seeds: int | None = _f(None, "evaluation repetitions with fresh policy noise (cpu 1, paper 3)")
    eval_max_steps: int = _f(0, "evaluation episode horizon (0: each task's own)")
    eval_workers: int = _f(1, "env workers per task of the evaluation")
    videos: int = _f(1, "rollout videos per task and policy")
    baselines: list[str] = _f(
        None,
        "BC baselines evaluated beside the methods, one per training seed: random (untrained frozen "
        "encoder of the same architecture), oracle (proprio + privileged state); none for neither "
        "(default: random oracle)",
    )
    n_boot: int = _f(10_000, "bootstrap resamples of the confidence intervals in the results")
    analysis_max_frames: int | None = _f(None, "frames analysed per report (default: the whole dataset)")
    attention_episodes: int = _f(3, "episodes shown in the attention-rollout figures")
    stage: Literal["collect", "wm", "bc", "eval", "analyze", "report", "all"] = _f(
        "all", "run the stages up to and including this one"
    )
    precision: Literal["auto", "fp32", "bf16"] | None = _f(
        None,
        "training precision of the WM and BC stages (cpu/paper: auto = bf16 where this machine does it "
        "natively; decisive: the precision the pilot trained in, from --budget). The concrete precision "
        "is part of each stage's key",
    )
    device: str = _f("auto", "auto, cpu or cuda[:N] (not part of the stage keys)")
    plan: bool = _f(
        False,
        "list every stage this command would run, with its key and status (done, running in another "
        "process, partial, to do), and exit without running or writing anything",
    )
    order: Literal["forward", "reverse"] = _f(
        "forward",
        "order of the independent stages. A second process with --order reverse on the same --out "
        "shares the work: each stage is locked while it runs, and the other process finds it done",
    )
    threads: int = _f(0, "torch intra-op threads (0: torch's default)")
    progress: bool = _f(True, "show progress bars")

    def __post_init__(self):
        self.suite = [self.suite] if isinstance(self.suite, str) else list(self.suite or [])
        if not self.suite:
            raise ValueError("suite=[] selects nothing; pass at least one --suite (e.g. --suite goal)")
        if len(set(self.suite)) != len(self.suite):
            raise ValueError(f"suite={self.suite} lists a suite twice")
        if self.tasks is not None:
            self.tasks = list(self.tasks)
            if not self.tasks:
                raise ValueError("tasks=[] selects nothing; omit --tasks to use every task")
        self.window = list(self.window or [PAPER_WINDOW])
        self.baselines = list(BASELINES if self.baselines is None else self.baselines)
        if self.baselines == ["none"]:
            self.baselines = []
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad or len(set(self.baselines)) != len(self.baselines):
            raise ValueError(
                f"baselines={self.baselines}: choose distinct entries of {list(BASELINES)}, or 'none'"
            )
        if self.n_boot < 100:
            raise ValueError(f"n_boot={self.n_boot} is too few for a 95 % percentile interval; use >= 100")
        self.sigreg_weight = [float(x) for x in (self.sigreg_weight or [PAPER_SIGREG_WEIGHT])]
        if any(w < 2 for w in self.window):
            raise ValueError(
                f"window={self.window}: every TC window must be >= 2 "
                "(W = 1 makes the residual identically zero)"
            )
        if len(set(self.window)) != len(self.window) or len(set(self.sigreg_weight)) != len(
            self.sigreg_weight
        ):
            raise ValueError(f"window={self.window} / sigreg_weight={self.sigreg_weight} repeat a value")
        if any(not x >= 0 for x in self.sigreg_weight):
            raise ValueError(f"sigreg_weight={self.sigreg_weight} must all be >= 0")
        if self.preset not in COMPARE_PRESETS:
            raise ValueError(f"preset={self.preset!r} must be one of {sorted(COMPARE_PRESETS)}")
        if self.preset == "decisive" and not self.budget:
            if not DECISIVE_BUDGET.is_file():
                raise ValueError(
                    "preset='decisive' takes its demonstrations per task and WM / BC steps from the pilot: "
                    "pass --budget DIR/budget.json as written by examples/pilot_budget.py (see README)"
                )
            self.budget = str(DECISIVE_BUDGET)  # the budget the project's pilot chose (README)
        if self.budget:
            self._budget_snapshot()  # fail early on a missing or malformed file
        if self.stage not in (*STAGES, "all"):
            raise ValueError(f"stage={self.stage!r} must be one of {[*STAGES, 'all']}")
        for name in ("seeds", "collect_workers", "eval_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        for name in (
            "demos_per_task",
            "wm_steps",
            "wm_batch_size",
            "num_directions",
            "bc_steps",
            "bc_batch_size",
            "rollouts_per_task",
            "eval_seeds",
        ):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name}={v} must be >= 1 (or unset for the preset's value)")
        for name in ("eval_max_steps", "videos", "attention_episodes", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        t = self.clip_frames
        if self.num_frames is not None and self.num_frames < max(self.window):
            raise ValueError(
                f"num_frames={self.num_frames} is shorter than the largest window {max(self.window)}: every "
                "arm trains on the same clips, so T must be >= every W; raise --num-frames or omit it"
            )
        bad = [w for w in self.window if t % w]
        if bad:
            raise ValueError(
                f"window={self.window}: W = {bad} do not divide the clip length T = {t} (TC centres on "
                "non-overlapping blocks of W frames within the clip); pass --num-frames a common multiple "
                f"of the windows (e.g. {math.lcm(*self.window)}) or windows that divide T"
            )

    @property
    def clip_frames(self) -> int:
        """T, the clip length of every arm's world-model training: ``num_frames`` or max(4, max W).

        One T for all arms (Raw included) keeps the prediction pairs, SIGReg time steps and time
        span equal across a window ablation, so that only W differs (issue 11).
        """
        return self.num_frames if self.num_frames is not None else max(PAPER_WINDOW, *self.window)

    def resolved(self, name: str):
        """The value of ``name``; when unset, the pilot's budget file's (``--budget``), else the preset's
        (None: the WM / BC trainers' own preset decides)."""
        v = getattr(self, name)
        if v is not None:
            return v
        if self.budget and name in BUDGET_KEYS:
            return self._budget_snapshot()[0][name]
        if self.budget and name == "precision":
            p = self._budget_snapshot()[1]
            if p == "bf16" and not _native_bf16(self.device):
                return "fp32"  # emulated bf16 would be ~12x slower; run_comparison warns
            if p is not None:
                return p
        return COMPARE_PRESETS[self.preset].get(name)

    def _budget_snapshot(self) -> tuple[dict[str, int], str | None, dict]:
        """(budget, precision, the whole record) of ``self.budget``, read once per path: every stage key
        and report line of a run comes from the same reading, even if the file is rewritten meanwhile."""
        snap = self.__dict__.get("_budget_read")  # not a dataclass field: to_dict() and keys ignore it
        if snap is None or snap[0] != self.budget:
            rec = _budget_file(self.budget)  # one reading of the file
            snap = (self.budget, _budget_of(rec, self.budget), _precision_of(rec, self.budget), rec)
            self.__dict__["_budget_read"] = snap
        return snap[1], snap[2], snap[3]

    @property
    def budget_record(self) -> dict | None:
        """The pilot's budget file as read when this config was made (None without ``--budget``)."""
        return self._budget_snapshot()[2] if self.budget else None

    @property
    def model_preset(self) -> str:
        """The model-size / trainer preset (cpu or paper) of the WM and BC stages."""
        return MODEL_PRESETS[self.preset]

    @property
    def last_stage(self) -> int:
        return len(STAGES) - 1 if self.stage == "all" else STAGES.index(self.stage)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _budget_file(path: str | os.PathLike) -> dict:
    """The parsed record of a pilot's ``budget.json``, with its format checked."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"budget file {str(p)!r} does not exist; run the pilot first (examples/pilot_budget.py "
            "--out DIR writes DIR/budget.json) and pass that file"
        )
    try:
        rec = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"budget file {p} is not JSON ({e}); pass the budget.json the pilot wrote") from e
    if not isinstance(rec, dict) or rec.get("format") != BUDGET_FORMAT:
        raise ValueError(f"{p} is not a pilot budget file (expected format {BUDGET_FORMAT!r})")
    return rec


def _budget_of(rec: dict, path) -> dict[str, int]:
    bad = {k: rec.get(k) for k in BUDGET_KEYS if not (isinstance(rec.get(k), int) and rec[k] >= 1)}
    if bad:
        raise ValueError(f"budget file {path}: {bad} must be integers >= 1 (keys {list(BUDGET_KEYS)})")
    return {k: int(rec[k]) for k in BUDGET_KEYS}


def _precision_of(rec: dict, path) -> str | None:
    prec = rec.get("precision")
    p = prec.get("wm") if isinstance(prec, dict) else prec
    if p is None:
        return None
    if p not in ("fp32", "bf16"):
        raise ValueError(f"budget file {path}: precision {prec!r} must be 'fp32' or 'bf16' (or absent)")
    return p


def read_budget(path: str | os.PathLike) -> dict[str, int]:
    """The budget (``demos_per_task``, ``wm_steps``, ``bc_steps``) of a pilot's ``budget.json``."""
    return _budget_of(_budget_file(path), path)


def budget_precision(path: str | os.PathLike) -> str | None:
    """The world model's concrete training precision in the pilot that wrote ``path`` (``"fp32"`` or
    ``"bf16"``), or None for a budget file that does not record it."""
    rec = _budget_file(path)
    _budget_of(rec, path)  # the same checks and errors
    return _precision_of(rec, path)


@dataclass(frozen=True)
class Variant:
    """One world-model training recipe of the comparison (a row of the results table)."""

    label: str
    method: Literal["raw", "tc"]
    window: int
    sigreg_weight: float

    @property
    def display(self) -> str:
        name = {"raw": "Raw LeWM", "tc": "TC-LeWM"}[self.method]
        bits = ([f"W={self.window}"] if "_w" in self.label else []) + (
            [f"λ={self.sigreg_weight:g}"] if "_l" in self.label else []
        )
        return f"{name} ({', '.join(bits)})" if bits else name


def make_variants(cfg: CompareConfig) -> list[Variant]:
    """Raw for every λ, TC for every (W, λ); labels name only the knobs that are ablated.

    Raw ignores the window, so its runs carry the default W and are shared across window ablations.
    """
    many_w, many_l = len(cfg.window) > 1, len(cfg.sigreg_weight) > 1
    out = []
    for lam in cfg.sigreg_weight:
        sl = f"_l{lam:g}" if many_l else ""
        out.append(Variant(f"raw{sl}", "raw", PAPER_WINDOW, lam))
        for w in cfg.window:
            out.append(Variant(f"tc{f'_w{w}' if many_w else ''}{sl}", "tc", w, lam))
    return out


@dataclass(frozen=True)
class Baseline:
    """A BC baseline row: ``random`` (an untrained frozen encoder of the methods' architecture, seeded
    with the training seed: the lower bound) or ``oracle`` (proprio + privileged state: the upper
    bound). Same data, BC budget, seeds and evaluation protocol as the methods."""

    label: Literal["random", "oracle"]

    @property
    def method(self) -> str:
        return self.label

    @property
    def display(self) -> str:
        return {"random": "Random encoder (untrained)", "oracle": "Oracle state"}[self.label]


def make_baselines(cfg: CompareConfig) -> list[Baseline]:
    """The baselines of ``cfg.baselines``, in that order."""
    return [Baseline(b) for b in cfg.baselines]


# ----------------------------------------------------------------------------------------------
# The stage cache
# ----------------------------------------------------------------------------------------------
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


def _write_json_atomic(path: Path, obj: Any) -> None:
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


class StageBusy(RuntimeError):
    """A stage another process is running, raised instead of waiting (``StageCache(wait=False)``)."""


class _StageLock:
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


class _AttemptClock:
    """The seconds of this attempt at a stage, written to ``d/.attempts.json`` every ``HEARTBEAT_S``
    (and at the end) beside those of earlier attempts, so that a stage resumed after a stop reports
    the time of all its attempts (a stopped one to within a heartbeat), not only of the last."""

    def __init__(self, d: Path):
        import threading

        self.path = d / ATTEMPTS_NAME
        try:
            self.earlier = {k: float(v) for k, v in json.loads(self.path.read_text()).items()}
        except (FileNotFoundError, ValueError, AttributeError):
            self.earlier = {}
        self.name = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()) + f"/{os.getpid()}/{len(self.earlier)}"
        self.t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="stage-attempt-clock", daemon=True)
        self._thread.start()

    def seconds(self) -> float:
        return time.perf_counter() - self.t0

    def _write(self) -> dict[str, float]:
        attempts = {**self.earlier, self.name: round(self.seconds(), 2)}
        _write_json_atomic(self.path, attempts)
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
    if _StageLock.held_elsewhere(d / LOCK_NAME):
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
        self, root: str | os.PathLike, *, device: str = "cpu", plan: bool = False, wait: bool = True
    ):
        self.root = Path(root)
        self.device = device
        self.plan = plan  # only list the stages: an unfinished one is not run (see ``run``)
        self.wait = wait  # False: a stage another process runs raises StageBusy instead of waiting
        self.stages = self.root / "stages"
        self.events: list[dict] = []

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
        # goes on with another stage (_run_jobs). The OS drops the lock when a process dies.
        with _StageLock(d / LOCK_NAME, f"{stage}-{key} ({label or '-'})", wait=self.wait):
            rec = self._cached(done, key, d, label)
            if rec is not None:
                return rec
            return self._run_locked(stage, key, config, in_keys, work, d, done, label)

    def _cached(self, done: Path, key: str, d: Path, label: str, *, warn: bool = True) -> dict | None:
        if not done.exists():
            return None
        rec = json.loads(done.read_text())
        if rec.get("key") == key:
            return self._event({**rec, "dir": str(d), "status": "cached"}, label)
        if warn:
            log.warning("%s holds a marker of another key (%s); recomputing", done, rec.get("key"))
        return None

    def _run_locked(self, stage, key, config, in_keys, work, d: Path, done: Path, label: str) -> dict:
        resumed = _attempt_left_files(d)
        _write_json_atomic(
            d / "config.json", {"stage": stage, "key": key, "config": config, "inputs": in_keys}
        )
        log.info("stage %s-%s (%s): %s", stage, key, label or "-", "resuming" if resumed else "running")
        clock = _AttemptClock(d)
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
            "machine": machine_info(self.device),  # what "seconds" was measured on
        }
        _write_json_atomic(done, rec)  # last act of the stage: its presence means "finished"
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
        self.events.append(ev)
        if self.plan:  # a plan writes nothing
            return rec
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / EVENTS_NAME, "a") as f:
            f.write(json.dumps(ev) + "\n")
        if rec["status"] == "cached":
            log.info("stage %s-%s (%s): cached", rec["stage"], rec["key"], label or "-")
        return rec


# ----------------------------------------------------------------------------------------------
# Stage configs (result-affecting settings only) and their work
# ----------------------------------------------------------------------------------------------
def _image_size(preset: str) -> int:
    from tclewm_rl.modules.presets import get_preset

    return int(get_preset(preset).encoder.image_size)


def _collect_stage(cache: StageCache, cfg: CompareConfig, suite: str) -> dict:
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations
    from tclewm_rl.envs import list_tasks

    tasks = list(cfg.tasks) if cfg.tasks is not None else list_tasks(suite)
    if not tasks:
        raise ValueError(f"suite {suite!r} has no tasks (yet); choose another --suite")
    conf = {
        "suite": suite,
        "tasks": tasks,
        "demos_per_task": cfg.resolved("demos_per_task"),
        "image_size": _image_size(cfg.model_preset),
        "seed": cfg.data_seed,
        "workers": cfg.collect_workers,  # env seeds derive from the worker index: part of the data
    }

    def work(d: Path, resumed: bool) -> dict:
        ds = collect_demonstrations(
            CollectConfig(
                suite=suite,
                out=str(d / "data"),
                demos_per_task=conf["demos_per_task"],
                tasks=tasks,
                workers=cfg.collect_workers,
                image_size=conf["image_size"],
                seed=cfg.data_seed,
                progress=cfg.progress,
            )
        )
        rec = ds.manifest.get("collection") or {}
        return {
            "data": "data",
            "episodes": int(ds.num_episodes),
            "frames": int(ds.num_frames),
            "status": ds.manifest.get("status"),
            "expert_success_rate": rec.get("expert_success_rate"),
        }

    _warn_about_other_collections(cache, conf)
    return cache.run("collect", conf, {}, work, label=suite)


def _warn_about_other_collections(cache: StageCache, conf: dict) -> None:
    """Before a new collection of a suite: name the fields in which other collections of that suite
    in this ``--out`` differ (e.g. a second process given another ``--collect-workers``)."""
    key = stage_key("collect", conf, {})
    if (cache.path("collect", key) / DONE_NAME).exists() or not cache.stages.is_dir():
        return
    for p in sorted(cache.stages.glob("collect-*/config.json")):
        try:
            other = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        oc = other.get("config") or {}
        if other.get("key") == key or oc.get("suite") != conf["suite"]:
            continue
        diff = {k: (oc.get(k), conf.get(k)) for k in conf.keys() | oc.keys() if oc.get(k) != conf.get(k)}
        flags = {"workers": "--collect-workers", "seed": "--data-seed", "demos_per_task": "--demos-per-task"}
        log.warning(
            "collecting %s anew, although %s holds a collection of it that differs in %s "
            "(theirs, this run's); pass the same %s to reuse it",
            conf["suite"], p.parent, diff, ", ".join(flags.get(k, k) for k in diff),
        )  # fmt: skip


def _wm_config(cfg: CompareConfig, v: Variant, seed: int):
    from tclewm_rl.trainers.world_model import TrainWMConfig

    over = {
        k: cfg.resolved(f)
        for k, f in (
            ("steps", "wm_steps"),
            ("batch_size", "wm_batch_size"),
            ("num_directions", "num_directions"),
        )
        if cfg.resolved(f)
    }
    return TrainWMConfig.from_preset(
        cfg.model_preset,
        method=v.method,
        window=v.window,
        sigreg_weight=v.sigreg_weight,
        seed=seed,
        # Every arm trains on clips of the same T >= every W (Raw included), so an ablation changes
        # W alone; the predictor's context stays the preset's h = 3 (the trainer slides it).
        num_frames=cfg.clip_frames,
        collect_if_missing=False,
        precision=_stage_precision(cfg, "wm"),
        **over,
    )


def _stage_precision(cfg: CompareConfig, kind: Literal["wm", "bc"], *, fast: bool = True) -> str:
    """The concrete precision of a WM or BC stage on this machine: ``"auto"`` resolved by the
    trainer's own rule. It is part of the stage's key, so a stage trained in bf16 (an AMX CPU) is
    never reused for, resumed as, or mixed with an fp32 one."""
    from tclewm_rl.trainers.bc import resolve_bc_precision
    from tclewm_rl.trainers.common import resolve_device, resolve_precision

    p, device = cfg.resolved("precision") or "auto", resolve_device(cfg.device)
    return resolve_bc_precision(p, device, fast=fast) if kind == "bc" else resolve_precision(p, device)


# Fields of the trainers' configs that never change a result (paths, I/O, resume mechanics).
_WM_NON_KEY = {
    "data",
    "out",
    "collect_if_missing",
    "suite",
    "demos_per_task",
    "collect_workers",
    "image_size",
    "device",
    "logger",
    "log_every",
    "resume",
    "overwrite",
    "stop_after",
    "progress",
    "threads",
}
_BC_NON_KEY = {
    "wm_checkpoint",
    # where the random encoder's architecture comes from (a WM checkpoint of the preset, or the
    # preset itself); the stage's "preset" key field already fixes the architecture
    "random_architecture",
    "data",
    "out",
    "cache_dir",
    "device",
    "logger",
    "log_every",
    "resume",
    "overwrite",
    "stop_after",
    "eval_rollouts",
    "eval_max_tasks",
    "eval_workers",
    "progress",
    "threads",
}
_EVAL_NON_KEY = {
    "policy",
    "reuse",  # where the first eval seeds' rollouts come from; they are the same either way
    "suite",
    "encoder_checkpoint",
    "device",
    "out",
    "overwrite",
    "progress",
    "threads",
    "workers",
    "backend",
    "video_scale",
}


def _wm_stage(cache: StageCache, cfg: CompareConfig, data: dict, v: Variant, seed: int) -> dict:
    from tclewm_rl.trainers.world_model import CHECKPOINT_NAME, train_world_model

    base = _wm_config(cfg, v, seed)
    conf = {k: val for k, val in base.to_dict().items() if k not in _WM_NON_KEY}
    if v.method == "raw":
        conf.pop("window")  # Raw never reads W: its runs are shared by every window ablation

    def work(d: Path, resumed: bool) -> dict:
        ckpt = d / CHECKPOINT_NAME
        run = dataclasses.replace(
            base,
            data=_data_dir(cache, data),
            out=str(d),
            resume=ckpt.exists(),
            device=cfg.device,
            threads=cfg.threads,
            progress=cfg.progress,
        )
        summary = train_world_model(run)
        return {
            "checkpoint": CHECKPOINT_NAME,
            "steps": summary["steps"],
            "final_val": summary["final_val"],
            "final_train": summary["final_train"],
            "precision": summary["precision"],
        }

    return cache.run(
        "wm", conf, {"data": data}, work, label=f"{data['config']['suite']}/{v.label}/seed{seed}"
    )


def _data_dir(cache: StageCache, data: dict) -> str:
    return str((cache.path("collect", data["key"]) / data["outputs"]["data"]).absolute())


def _bc_stage(
    cache: StageCache,
    cfg: CompareConfig,
    data: dict,
    wm: dict | None,
    seed: int,
    label: str,
    *,
    encoder: Literal["wm", "random", "oracle"] = "wm",
) -> dict:
    """BC on the frozen encoder of ``wm`` (``encoder="wm"``), on an untrained encoder of ``wm``'s
    architecture seeded with ``seed`` (``"random"``: ``wm`` only supplies the architecture, which
    the preset fixes, so it is not an input of the stage), or on oracle state (``wm`` unused)."""
    from tclewm_rl.trainers.bc import CHECKPOINT_NAME, TrainBCConfig, train_bc

    over = {k: v for k, v in (("steps", cfg.resolved("bc_steps")), ("batch_size", cfg.bc_batch_size)) if v}
    if encoder == "wm" and not wm:
        raise ValueError("a BC stage on a trained encoder needs its world-model stage")
    wm_ckpt = str((cache.path("wm", wm["key"]) / wm["outputs"]["checkpoint"]).absolute()) if wm else ""
    # a random encoder without a WM stage takes the preset's architecture (the same weights: the
    # architecture and the seed fix them)
    arch = cfg.model_preset if encoder == "random" and not wm else ""
    base = TrainBCConfig.from_preset(
        cfg.model_preset, wm_checkpoint=wm_ckpt if encoder != "oracle" else "", encoder=encoder,
        random_architecture=arch,
        data=_data_dir(cache, data), seed=seed, eval_rollouts=0, precision=_stage_precision(cfg, "bc"),
        **over,
    )  # fmt: skip
    conf = {k: val for k, val in base.to_dict().items() if k not in _BC_NON_KEY}
    inputs = {"data": data, "wm": wm} if encoder == "wm" else {"data": data}

    def work(d: Path, resumed: bool) -> dict:
        ckpt = d / CHECKPOINT_NAME
        run = dataclasses.replace(
            base,
            data=_data_dir(cache, data),
            out=str(d),
            cache_dir=str(cache.root.absolute() / "token_cache"),
            resume=ckpt.exists(),
            device=cfg.device,
            threads=cfg.threads,
            progress=cfg.progress,
        )
        summary = train_bc(run)
        return {"checkpoint": CHECKPOINT_NAME, "steps": summary["steps"], "final_val": summary["final_val"]}

    return cache.run("bc", conf, inputs, work, label=label)


def _fewer_eval_seeds(cache: StageCache, conf: dict, bc: dict) -> str:
    """The results of the finished evaluation of the same policy and settings with the most eval seeds
    below ``conf``'s, or "" if there is none: raising ``--eval-seeds`` on a finished comparison then
    runs only the new eval seeds' rollouts (the first ones are the same rollouts, replayed from it)."""
    for k in range(int(conf["eval_seeds"]) - 1, 0, -1):
        d = cache.path("eval", stage_key("eval", {**conf, "eval_seeds": k}, {"bc": bc["key"]}))
        if (d / DONE_NAME).is_file() and (d / "results.json").is_file():
            return str(d / "results.json")
    return ""


def _eval_stage(
    cache: StageCache, cfg: CompareConfig, suite: str, tasks: list[str], bc: dict, label: str
) -> dict:
    from tclewm_rl.collectors.evaluate import EvalConfig, evaluate

    policy = str((cache.path("bc", bc["key"]) / bc["outputs"]["checkpoint"]).absolute())
    base = EvalConfig(
        policy=policy,
        suite=suite,
        tasks=tasks,
        rollouts_per_task=cfg.resolved("rollouts_per_task"),
        eval_seeds=cfg.resolved("eval_seeds"),
        videos=cfg.videos,
        max_steps=cfg.eval_max_steps,
        seed=0,
        workers=cfg.eval_workers,
    )
    conf = {k: val for k, val in base.to_dict().items() if k not in _EVAL_NON_KEY}

    def work(d: Path, resumed: bool) -> dict:
        # evaluation writes results.json only at its end: an unfinished one simply starts over
        dev = "cpu" if cfg.device == "auto" else cfg.device
        run = dataclasses.replace(
            base,
            out=str(d),
            overwrite=True,
            device=dev,
            threads=cfg.threads or base.threads,
            progress=cfg.progress,
            reuse=_fewer_eval_seeds(cache, conf, bc),
        )  # --threads 0 keeps the evaluation's own default (1)
        res = evaluate(run)
        o = res["overall"]
        return {
            "results": "results.json",
            "success_mean": o["success_mean"],
            "success_std_eval_seeds": o["success_std"],
            "rollouts": o["rollouts"],
            "grasp_rate": o["grasp_rate"],
            "place_given_grasp": o["place_given_grasp"],
            "tasks": {t: r["success_mean"] for t, r in res["tasks"].items()},
            "videos": res["videos"],
        }

    return cache.run("eval", conf, {"bc": bc}, work, label=label)


def _analyze_stage(
    cache: StageCache,
    cfg: CompareConfig,
    data: dict,
    wms: dict[str, dict],
    label: str,
    *,
    random_seed: int | None = None,
) -> dict:
    """The representation report of one seed's world models; with ``random_seed``, its object-pose
    section also probes the random baseline's encoder (untrained, seeded like its BC stage)."""
    from tclewm_rl.analysis.report import REPORT_JSON, REPORT_MD, ReportConfig, analyze_checkpoints

    rcfg = ReportConfig(
        max_frames=cfg.analysis_max_frames,
        attention_episodes=cfg.attention_episodes,
        random_encoder_seed=random_seed,
    )
    conf = {
        k: v for k, v in rcfg.to_dict().items() if k not in ("device", "progress", "threads", "batch_size")
    }
    conf["labels"] = list(wms)

    def work(d: Path, resumed: bool) -> dict:
        ckpts = [
            str((cache.path("wm", r["key"]) / r["outputs"]["checkpoint"]).absolute()) for r in wms.values()
        ]
        dev = "cpu" if cfg.device == "auto" else cfg.device
        rep = analyze_checkpoints(
            ckpts,
            _data_dir(cache, data),
            d,
            labels=list(wms),
            config=dataclasses.replace(rcfg, device=dev, progress=cfg.progress, threads=cfg.threads),
        )
        return {
            "report_md": REPORT_MD,
            "report_json": REPORT_JSON,
            "scalars": rep["scalars"],
            "metrics": rep["metrics"],
            "figures": rep["figures"],
            "object_poses": {f: {lab: r["pearson"] for lab, r in op[f].items()} for f in ("z", "tokens")}
            if (op := rep.get("object_poses"))
            else None,
        }

    inputs = {"data": data, **{f"wm/{k}": r for k, r in wms.items()}}
    return cache.run("analyze", conf, inputs, work, label=label)


# ----------------------------------------------------------------------------------------------
# Aggregation and the report
# ----------------------------------------------------------------------------------------------
def _mean_std(xs: Sequence[float]) -> dict:
    xs = [float(x) for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return {"mean": None, "std": None, "n": 0, "per_seed": []}
    # sample standard deviation over training seeds (n - 1); 0 for a single seed
    return {
        "mean": statistics.fmean(xs),
        "std": statistics.stdev(xs) if len(xs) > 1 else 0.0,
        "n": len(xs),
        "per_seed": xs,
    }


def _pct(ms: dict | None) -> str:
    if not ms or ms.get("mean") is None:
        return "–"
    return f"{100 * ms['mean']:.1f} ± {100 * ms['std']:.1f}"


def _num(ms: dict | None) -> str:
    if not ms or ms.get("mean") is None:
        return "–"
    return f"{ms['mean']:.3f} ± {ms['std']:.3f}"


def _budget_lines(cfg: CompareConfig) -> list[str]:
    b = cfg.budget_record
    verdict = (
        f"the trained ({b.get('method')}) encoder beat a random one there, p = {b.get('p', float('nan')):.3g}"
        if b.get("significant")
        else f"no budget of the pilot had the trained encoder beat a random one at p < 0.05 ({b.get('rule')})"
    )
    return [
        f"Budget ({b['demos_per_task']} demos per task, {b['wm_steps']} WM steps, {b['bc_steps']} BC steps) "
        f"chosen by the pilot `{b.get('pilot')}`: {verdict}.",
        "",
    ]


def _delta_cell(e: dict | None) -> str:
    if not e:
        return "–"
    lo, hi = e["ci"]
    cell = f"{100 * e['delta']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}], p = {e['p']:.3g}"
    if e.get("welch"):
        wlo, whi = e["welch"]["ci"]
        cell += f"; t over seeds [{100 * wlo:+.1f}, {100 * whi:+.1f}]"
    return cell


def _partner(v: Variant, variants: Sequence[Variant]) -> Variant | None:
    """The Raw run a TC run is compared with: Raw at the same λ."""
    for r in variants:
        if r.method == "raw" and r.sigreg_weight == v.sigreg_weight:
            return r
    return None


def _eval_counts(rec: dict, tasks: Sequence[str]) -> tuple[list[int], list[int]]:
    """Per-task (successes, rollouts) of an evaluation stage, read from its ``results.json``."""
    res = json.loads((Path(rec["dir"]) / rec["outputs"]["results"]).read_text())
    return (
        [int(res["tasks"][t]["successes"]) for t in tasks],
        [int(res["tasks"][t]["rollouts"]) for t in tasks],
    )


def _statistics(cfg: CompareConfig, arms: Sequence, per_suite: dict) -> dict:
    """Per-arm success with rollouts, and Δ with a stratified-bootstrap 95 % CI and Fisher's p for
    every TC arm vs its Raw partner and every trained arm vs the random encoder
    (:mod:`tclewm_rl.analysis.stats`). Arms without every (suite, seed) evaluation are left out."""
    from tclewm_rl.analysis.stats import Arm, arm_summary, compare_arms

    suites = list(per_suite)
    counts: dict[str, Arm] = {}
    for a in arms:
        succ, roll = [], []
        for suite in suites:
            s = per_suite[suite]
            recs = [s["eval"].get((a.label, seed)) for seed in range(cfg.seeds)]
            if any(r is None for r in recs):
                break
            tasks = s["collect"]["config"]["tasks"]
            c = [_eval_counts(r, tasks) for r in recs]
            succ.append([x[0] for x in c])
            roll.append([x[1] for x in c])
        else:
            counts[a.label] = Arm.from_counts(succ, roll)
    out_arms = {}
    for j, (lab, arm) in enumerate(counts.items()):
        # per arm a fixed bootstrap stream, apart from the comparisons' (seeds 0, 1, ...)
        summ = arm_summary(arm, n_boot=cfg.n_boot, seed=_ARM_BOOT_SEED + j)
        out_arms[lab] = {**dict(zip(suites, summ["suites"])), "avg": summ["avg"]}
    pairs = []
    for a in arms:
        if a.method == "tc" and (p := _partner(a, [x for x in arms if isinstance(x, Variant)])) is not None:
            pairs.append((a.label, p.label))
    if "random" in counts:
        pairs += [(a.label, "random") for a in arms if isinstance(a, Variant)]
    comparisons = []
    for i, (a, b) in enumerate(pairs):
        if a not in counts or b not in counts:
            continue
        # a fixed, distinct bootstrap stream per comparison: the results are reproducible
        d = compare_arms(counts[a], counts[b], n_boot=cfg.n_boot, seed=i)
        comparisons.append(
            {"a": a, "b": b, **{su: e for su, e in zip(suites, d["suites"])}, "avg": d["avg"],
             **{k: d[k] for k in ("n_boot", "confidence", "seed", "method")}}
        )  # fmt: skip
    return {"arms": out_arms, "comparisons": comparisons}


_ARM_BOOT_SEED = 1000


def _eval_outputs(s: dict, label: str, seed: int) -> dict:
    """The outputs of one suite's evaluation of arm ``label`` at training seed ``seed`` ({} if none)."""
    return s["eval"].get((label, seed), {}).get("outputs", {})


def _aggregate(cfg: CompareConfig, variants: list, per_suite: dict) -> dict:
    """``variants``: every row of the table, methods (:class:`Variant`) and baselines (:class:`Baseline`)."""
    success: dict[str, dict] = {}
    for v in variants:
        row = {}
        for suite, s in per_suite.items():
            vals = [_eval_outputs(s, v.label, seed).get("success_mean") for seed in range(cfg.seeds)]
            if any(x is not None for x in vals):
                row[suite] = _mean_std(vals)
        suites_done = [su for su in per_suite if su in row and row[su]["n"] == cfg.seeds]
        if len(suites_done) == len(per_suite) and suites_done:
            # Avg.: per training seed the mean over suites, then mean ± std over seeds
            per_seed = [
                statistics.fmean(row[su]["per_seed"][i] for su in suites_done) for i in range(cfg.seeds)
            ]
            row["avg"] = _mean_std(per_seed)
        success[v.label] = row
    # stage-wise (paper): grasp rate and placement success given a grasp, per suite
    stagewise: dict[str, dict] = {}
    for v in variants:
        stagewise[v.label] = {
            suite: {
                k: _mean_std([_eval_outputs(s, v.label, i).get(k) for i in range(cfg.seeds)])
                for k in ("grasp_rate", "place_given_grasp")
            }
            for suite, s in per_suite.items()
            if s["eval"]
        }
    # per task: each arm's success, mean ± std over training seeds (where an arm wins or loses)
    per_task: dict[str, dict] = {}
    for suite, s in per_suite.items():
        tasks = [t for r in s["eval"].values() for t in r.get("outputs", {}).get("tasks", {})]
        per_task[suite] = {
            t: {
                v.label: _mean_std(
                    [_eval_outputs(s, v.label, i).get("tasks", {}).get(t) for i in range(cfg.seeds)]
                )
                for v in variants
            }
            for t in dict.fromkeys(tasks)
        }
    delta: dict[str, dict] = {}
    methods = [v for v in variants if isinstance(v, Variant)]
    for v in methods:
        p = _partner(v, methods)
        if v.method != "tc" or p is None:
            continue
        d = {"vs": p.label}
        for col in [*per_suite, "avg"]:
            a, b = success[p.label].get(col), success[v.label].get(col)
            if a and b and a["mean"] is not None and b["mean"] is not None:
                d[col] = b["mean"] - a["mean"]
        delta[v.label] = d
    representation: dict[str, dict] = {}
    names: dict[str, str] = {}
    for suite, s in per_suite.items():
        reps = [r for r in s["analyze"].values()]
        if not reps:
            continue
        for r in reps:
            names.update({m["key"]: m["name"] for m in r["outputs"]["metrics"]})
        rep_suite = {}
        for v in methods:
            rep_suite[v.label] = {
                k: _mean_std([r["outputs"]["scalars"].get(v.label, {}).get(k) for r in reps])
                for k in REPRESENTATION_KEYS
            }
        ops = [r["outputs"].get("object_poses") for r in reps]
        if any(ops) and any("random" in (o or {}).get("z", {}) for o in ops):
            rep_suite["random"] = {  # the random encoder appears in the object-pose rows only
                f"object_pose/{f}": _mean_std([(o or {}).get(f, {}).get("random") for o in ops])
                for f in ("z", "tokens")
            }
        representation[suite] = rep_suite
    return {
        "success": success,
        "delta": delta,
        "statistics": _statistics(cfg, variants, per_suite),
        "stagewise": stagewise,
        "per_task": per_task,
        "representation": representation,
        "metric_names": names,
    }


def _markdown(cfg: CompareConfig, variants: list, agg: dict, per_suite: dict, timings: dict) -> str:
    suites = list(per_suite)
    methods = [v for v in variants if isinstance(v, Variant)]
    display = {v.label: v.display for v in variants}
    st = agg["statistics"]
    lines = [
        "# Raw LeWM vs TC-LeWM",
        "",
        f"Preset `{cfg.preset}`; suites {', '.join(suites)}; {cfg.seeds} training seed(s); "
        f"{cfg.resolved('demos_per_task')} demonstrations per task; evaluation: "
        f"{cfg.resolved('rollouts_per_task')} init states × {cfg.resolved('eval_seeds')} seed(s) per task.",
        "",
        *(_budget_lines(cfg) if cfg.budget else []),
        f"![success per arm and every difference with its intervals]({RESULTS_FIGURE})",
        "",
        "## Success rate (%) — mean ± std over training seeds",
        "",
        "| Method | " + " | ".join(suites) + " | Avg. | rollouts per suite |",
        "| --- | " + " | ".join("---" for _ in suites) + " | --- | --- |",
    ]
    for v in variants:
        row = agg["success"].get(v.label, {})
        arm = st["arms"].get(v.label, {})
        n = ", ".join(str(arm[s]["rollouts"]) for s in suites if s in arm) or "–"
        lines.append(
            f"| {v.display} | "
            + " | ".join(_pct(row.get(s)) for s in suites)
            + f" | {_pct(row.get('avg'))} | {n} |"
        )
    for v in methods:
        d = agg["delta"].get(v.label)
        if d:
            vs = next(x for x in methods if x.label == d["vs"])
            cells = [f"{100 * d[c]:+.1f}" if c in d else "–" for c in [*suites, "avg"]]
            lines.append(f"| Δ ({v.display} − {vs.display}) | " + " | ".join(cells) + " | |")
    lines += ["", "Std is the sample standard deviation over training seeds (0 with one seed).", ""]
    if any("ci" in (st["arms"].get(v.label, {}).get(s) or {}) for v in variants for s in suites):
        lines += [
            "Success rate (%) — 95 % CI (the stratified bootstrap of the differences below), "
            "successes / rollouts",
            "",
            "| Method | " + " | ".join(suites) + " | Avg. |",
            "| --- | " + " | ".join("---" for _ in suites) + " | --- |",
        ]
        for v in variants:
            arm = st["arms"].get(v.label, {})
            cells = [
                f"[{100 * e['ci'][0]:.1f}, {100 * e['ci'][1]:.1f}] ({e['successes']}/{e['rollouts']})"
                if (e := arm.get(col)) and "ci" in e else "–"
                for col in [*suites, "avg"]
            ]  # fmt: skip
            lines.append(f"| {v.display} | " + " | ".join(cells) + " |")
        lines.append("")
    if st["comparisons"]:
        c0 = st["comparisons"][0]
        lines += [
            "## Differences (percentage points): Δ [95 % CI], p",
            "",
            f"CI: stratified bootstrap ({c0['n_boot']} resamples; training seeds resampled within each arm, "
            "rollouts within each (task, seed)), percentile interval. p: two-sided Fisher exact test on "
            "the pooled success counts (rollouts as independent draws). t over seeds: Welch's t interval "
            "from the per-seed successes (the seeds as units; conservative with 3 seeds). Avg.: mean of "
            "the per-suite Δ.",
            "",
            "| Comparison | " + " | ".join(suites) + " | Avg. |",
            "| --- | " + " | ".join("---" for _ in suites) + " | --- |",
        ]
        for c in st["comparisons"]:
            cells = [_delta_cell(c.get(col)) for col in [*suites, "avg"]]
            lines.append(f"| {display[c['a']]} − {display[c['b']]} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["Stage-wise (%): grasp rate / placement success given a grasp", ""]
    lines += [
        "| Method | " + " | ".join(suites) + " |",
        "| --- | " + " | ".join("---" for _ in suites) + " |",
    ]
    for v in variants:
        sw = agg["stagewise"].get(v.label, {})
        cells = [
            f"{_pct(sw.get(s, {}).get('grasp_rate'))} / {_pct(sw.get(s, {}).get('place_given_grasp'))}"
            for s in suites
        ]
        lines.append(f"| {v.display} | " + " | ".join(cells) + " |")
    for suite in suites:
        pt = agg["per_task"].get(suite)
        if not pt:
            continue
        lines += ["", f"Success per task (%) — {suite}, mean ± std over training seeds", ""]
        lines += [
            "| Task | " + " | ".join(v.display for v in variants) + " |",
            "| --- | " + " | ".join("---" for _ in variants) + " |",
        ]
        for task, row in pt.items():
            lines.append(f"| {task} | " + " | ".join(_pct(row.get(v.label)) for v in variants) + " |")
    names = agg["metric_names"]
    for suite in suites:
        rep = agg["representation"].get(suite)
        if not rep:
            continue
        lines += ["", f"## Representation summary — {suite} (mean ± std over training seeds)", ""]
        cols = [(v.label, v.display) for v in methods]
        cols += [("random", display.get("random", "Random encoder (untrained)"))] if "random" in rep else []
        lines += [
            "| Metric | " + " | ".join(d for _, d in cols) + " |",
            "| --- | " + " | ".join("---" for _ in cols) + " |",
        ]
        for k in REPRESENTATION_KEYS:
            cells = [_num(rep[lab].get(k)) for lab, _ in cols]
            if all(c == "–" for c in cells):
                continue
            lines.append(f"| {names.get(k, k)} (`{k}`) | " + " | ".join(cells) + " |")
        lines += ["", "Figures (per training seed):", ""]
        for seed, r in sorted(per_suite[suite]["analyze"].items()):
            base = os.path.relpath(r["dir"], cfg.out)
            figs = r["outputs"]["figures"]
            links = [
                f"[report]({base}/{r['outputs']['report_md']})",
                f"[summary]({base}/{figs['summary']})",
                f"[latent norms]({base}/{figs['norm_histograms']})",
            ]
            links += [f"[PCA {lab}]({base}/{p})" for lab, p in figs.get("task_pca", {}).items()]
            links += [f"[attention {i}]({base}/{p})" for i, p in enumerate(figs.get("attention", []))]
            lines.append(f"- seed {seed}: " + ", ".join(links))
    lines += ["", "## Compute (seconds, as recorded when each stage ran)", ""]
    lines += ["| Stage | runs | seconds |", "| --- | --- | --- |"]
    for st, t in timings.items():
        lines.append(f"| {st} | {t['runs']} | {t['seconds']:.1f} |")
    return "\n".join(lines) + "\n"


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


def _stage_times_md(stage_times: list[dict]) -> str:
    lines = [
        "",
        "Wall time of every stage:",
        "",
        "| stage | run | min | finished (UTC) |",
        "| --- | --- | --- | --- |",
    ]
    for t in stage_times:
        sec = t.get("seconds")
        minutes = "–" if sec is None else f"{sec / 60:.1f}"
        lines.append(f"| {t['stage']} | {t['label']} | {minutes} | {t.get('finished') or '–'} |")
    return "\n".join(lines) + "\n"


def _machines_md(machines: dict[str, int]) -> str:
    lines = ["", "Machines the stages ran on (stage count): "]
    lines += [f"- {name}: {n}" for name, n in machines.items()]
    if len(machines) > 1:
        lines.append("- the seconds above add up stages from different machines; compare them per machine")
    return "\n".join(lines) + "\n"


def _results_figure(results: dict, root: Path) -> Path:
    """``root/results.png``: success per arm and every difference with its intervals."""
    from tclewm_rl.analysis.plots import plot_comparison

    return plot_comparison(results, root / RESULTS_FIGURE)


def _report_stage(cache: StageCache, cfg: CompareConfig, variants, per_suite: dict) -> dict:
    upstream = {}
    for suite, s in per_suite.items():
        upstream[f"{suite}/collect"] = s["collect"]
        for stage in ("wm", "bc", "eval"):
            for (lab, seed), r in s[stage].items():
                upstream[f"{suite}/{stage}/{lab}/{seed}"] = r
        for seed, r in s["analyze"].items():
            upstream[f"{suite}/analyze/{seed}"] = r
    conf = {
        "format": RESULTS_FORMAT,
        "variants": [dataclasses.asdict(v) for v in variants],
        "seeds": cfg.seeds,
        "n_boot": cfg.n_boot,
    }
    root = Path(cfg.out)

    def work(d: Path, resumed: bool) -> dict:
        agg = _aggregate(cfg, variants, per_suite)
        timings: dict[str, dict] = {}
        for r in upstream.values():
            t = timings.setdefault(r["stage"], {"runs": 0, "seconds": 0.0})
            t["runs"] += 1
            t["seconds"] += float(r.get("seconds") or 0.0)
        machines = stage_machines(upstream.values())
        from tclewm_rl.config import describe_machine

        stage_times = [
            {
                "stage": r["stage"],
                "label": r.get("label") or name,
                "seconds": r.get("seconds"),
                "finished": r.get("finished"),
                "machine": describe_machine(r["machine"]) if r.get("machine") else None,
            }
            for name, r in upstream.items()
        ]
        results = {
            "format": RESULTS_FORMAT,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "config": cfg.to_dict(),
            "resolved": {
                **{k: cfg.resolved(k) for k in (*COMPARE_PRESETS[cfg.preset], *BUDGET_KEYS)},
                "precision": {"wm": _stage_precision(cfg, "wm"), "bc": _stage_precision(cfg, "bc")},
            },
            # the pilot's record of how the budget was chosen (None without --budget)
            "budget": cfg.budget_record,
            "variants": [
                {**dataclasses.asdict(v), "method": v.method, "display": v.display} for v in variants
            ],
            "suites": list(per_suite),
            **agg,
            "runs": {
                suite: {
                    stage: {
                        f"{lab}/seed{seed}": os.path.relpath(r["dir"], root)
                        for (lab, seed), r in s[stage].items()
                    }
                    for stage in ("wm", "bc", "eval")
                }
                | {
                    "collect": os.path.relpath(s["collect"]["dir"], root),
                    "analyze": {
                        f"seed{seed}": os.path.relpath(r["dir"], root) for seed, r in s["analyze"].items()
                    },
                }
                for suite, s in per_suite.items()
            },
            "compute_seconds": timings,
            "stage_seconds": stage_times,  # the wall time of every stage, as recorded when it ran
            "machines": machines,
        }
        _write_json_atomic(root / "results.json", results)
        _results_figure(results, root)
        md = _markdown(cfg, variants, agg, per_suite, timings) + _stage_times_md(stage_times)
        md += _machines_md(machines)
        tmp = root / "results.md.tmp"
        tmp.write_text(md)
        os.replace(tmp, root / "results.md")
        return {"results_json": str(root / "results.json"), "results_md": str(root / "results.md")}

    rec = cache.run("report", conf, upstream, work, label="report")
    if rec["status"] == "cached" and not (
        (root / "results.json").exists() and (root / "results.md").exists()
    ):
        work(Path(rec["dir"]), False)  # the marker survived but the tables were deleted: rewrite them
    elif rec["status"] == "cached" and not (root / RESULTS_FIGURE).exists():
        # results of an older version, or a deleted figure: draw it from the results file
        _results_figure(json.loads((root / "results.json").read_text()), root)
    return rec


# ----------------------------------------------------------------------------------------------
# The recipe
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Job:
    """One stage of the recipe: its id, the ids it reads, and how to run it (which files its record)."""

    id: tuple
    deps: tuple
    run: Callable[[], None]


def _baseline_bc(cache, cfg, s, data, suite, lab, seed) -> None:
    s["bc"][(lab, seed)] = _bc_stage(cache, cfg, data, None, seed, f"{suite}/{lab}/seed{seed}", encoder=lab)


def _method_wm(cache, cfg, s, data, v, seed) -> None:
    s["wm"][(v.label, seed)] = _wm_stage(cache, cfg, data, v, seed)


def _method_bc(cache, cfg, s, data, suite, lab, seed) -> None:
    wm = s["wm"][(lab, seed)]
    s["bc"][(lab, seed)] = _bc_stage(cache, cfg, data, wm, seed, f"{suite}/{lab}/seed{seed}")


def _eval_job(cache, cfg, s, suite, tasks, lab, seed) -> None:
    bc = s["bc"][(lab, seed)]
    s["eval"][(lab, seed)] = _eval_stage(cache, cfg, suite, tasks, bc, f"{suite}/{lab}/seed{seed}")


def _analyze_job(cache, cfg, s, data, variants, suite, seed) -> None:
    wms = {v.label: s["wm"][(v.label, seed)] for v in variants}
    s["analyze"][seed] = _analyze_stage(
        cache, cfg, data, wms, f"{suite}/seed{seed}", random_seed=seed if "random" in cfg.baselines else None
    )


BUSY_POLL_S = 20.0  # how often a process with nothing else to do looks again at the stages others hold


def _run_jobs(cache: StageCache, jobs: Sequence[_Job]) -> None:
    """Run ``jobs`` in their order, each once its inputs are done. A stage another process holds is
    passed over for the next one that is ready (another kind of stage included, e.g. an evaluation
    while the other process trains the last BC), and taken up again when it is done there: the
    processes sharing a comparison wait only when nothing else is left to do."""
    pending, done = list(jobs), set()
    known = {j.id for j in jobs}
    busy_logged: set = set()
    previous, cache.wait = cache.wait, False
    try:
        while pending:
            ready = [j for j in pending if all(d in done or d not in known for d in j.deps)]
            if not ready:
                raise RuntimeError(f"stages {[j.id for j in pending]} wait on inputs no job makes")
            for j in ready:
                try:
                    j.run()
                except StageBusy as e:
                    if j.id not in busy_logged:
                        log.info("stage %s is running in another process; going on with the next one", e)
                        busy_logged.add(j.id)
                    continue
                pending.remove(j)
                done.add(j.id)
                break  # from the top: an earlier job of this order may have become ready
            else:
                time.sleep(BUSY_POLL_S)  # everything ready is held elsewhere: look again
    finally:
        cache.wait = previous


def _canonical_order(per_suite: dict, cfg: CompareConfig, variants, baselines) -> dict:
    """The per-suite records in the order ``--order forward`` makes them (tables and reports follow
    insertion order), whatever order the stages ran in."""
    wm_keys = [(v.label, seed) for seed in range(cfg.seeds) for v in variants]
    bc_keys = wm_keys + [(b.label, seed) for seed in range(cfg.seeds) for b in baselines]
    out = {}
    for suite in cfg.suite:
        if suite not in per_suite:
            continue
        s = per_suite[suite]
        out[suite] = {
            "collect": s["collect"],
            "wm": {k: s["wm"][k] for k in wm_keys if k in s["wm"]},
            "bc": {k: s["bc"][k] for k in bc_keys if k in s["bc"]},
            "eval": {k: s["eval"][k] for k in bc_keys if k in s["eval"]},
            "analyze": {k: s["analyze"][k] for k in range(cfg.seeds) if k in s["analyze"]},
        }
    return out


def plan_markdown(events: list[dict]) -> str:
    """The table of ``run_comparison(plan=True)``'s stages: status, stage, run, key, minutes if done."""
    lines = ["| status | stage | run | key | min |", "| --- | --- | --- | --- | --- |"]
    for e in events:
        status = "done" if e["status"] == "cached" else e["status"]
        minutes = f"{e['seconds'] / 60:.1f}" if e["status"] == "cached" and e.get("seconds") else ""
        lines.append(f"| {status} | {e['stage']} | {e['label'] or '-'} | {e['key']} | {minutes} |")
    counts = collections.Counter("done" if e["status"] == "cached" else e["status"] for e in events)
    lines += ["", ", ".join(f"{n} {st}" for st, n in counts.items())]
    left = _time_left(events)
    if left is not None:
        lines += ["", left]
    return "\n".join(lines) + "\n"


def _time_left(events: list[dict]) -> str | None:
    """A rough estimate of the stage time the unfinished stages need: per stage kind, the median
    seconds of its finished stages (as recorded where they ran) times the number left."""
    done: dict[str, list[float]] = collections.defaultdict(list)
    for e in events:
        if e["status"] == "cached" and e.get("seconds"):
            done[e["stage"]].append(float(e["seconds"]))
    left = [e["stage"] for e in events if e["status"] != "cached"]
    if not left:
        return None
    known = [k for k in left if k in done]
    unknown = collections.Counter(k for k in left if k not in done)
    parts = []
    if known:
        sec = sum(statistics.median(done[k]) for k in known)
        parts.append(
            f"about {sec / 3600:.1f} h of stage time for {len(known)} stage(s) (each kind's median over its "
            "finished stages; running and partial stages counted whole; divide by the processes that "
            "share it)"
        )
    if unknown:
        kinds = ", ".join(f"{n} {k}" for k, n in unknown.items())
        parts.append(f"no estimate yet for {kinds} (none of their kind finished)")
    return "Left: " + "; ".join(parts) + "."


def _native_bf16(device: str) -> bool:
    """Whether ``device`` does bf16 natively (CUDA with bf16, a CPU with AMX / AVX512-BF16)."""
    from tclewm_rl.trainers.common import resolve_device, resolve_precision

    return resolve_precision("auto", resolve_device(device)) == "bf16"


def _warn_about_precision(cfg: CompareConfig) -> None:
    """Say when the comparison's precision is not the pilot's, or when bf16 would be emulated."""
    pilot = budget_precision(cfg.budget) if cfg.budget else None
    if cfg.precision is None and pilot == "bf16" and not _native_bf16(cfg.device):
        log.warning(
            "the pilot in %s trained in bf16, but this machine has no native bf16 (AMX / AVX512-BF16 or "
            "a bf16 GPU), so this comparison trains in fp32 and differs in precision from the pilot that "
            "chose its budget; --precision bf16 forces emulated bf16 (about 12x slower)",
            cfg.budget,
        )
    elif _stage_precision(cfg, "wm") == "bf16" and not _native_bf16(cfg.device):
        log.warning(
            "training in bf16, but this machine has no native bf16 (AMX / AVX512-BF16 on a CPU), so "
            "bf16 is emulated and about 12x slower than fp32; --precision fp32 trains in fp32"
        )


def run_comparison(cfg: CompareConfig) -> dict[str, Any]:
    """Run (or resume) the comparison up to ``cfg.stage``; returns ``{"stages": [...], "results": ...}``.

    ``stages`` lists every stage instance this call touched with its status (``ran`` / ``resumed``
    / ``cached``); ``results`` is the ``results.json`` content once the report stage has run.
    """
    import torch

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cache = StageCache(cfg.out, device=cfg.device, plan=cfg.plan)
    variants = make_variants(cfg)
    baselines = make_baselines(cfg)
    if cfg.budget and not cfg.budget_record.get("significant"):
        log.warning(
            "budget %s: the pilot found no budget where a trained encoder beats a random one", cfg.budget
        )
    _warn_about_precision(cfg)
    last = min(cfg.last_stage, STAGES.index("analyze")) if cfg.plan else cfg.last_stage
    log.info(
        "comparison: %s; variants %s; seeds %d; stages up to %s",
        cfg.suite,
        [v.label for v in variants],
        cfg.seeds,
        STAGES[last],
    )
    t0 = time.perf_counter()
    per_suite: dict[str, dict] = {}
    rev = cfg.order == "reverse"
    for suite in cfg.suite[::-1] if rev else cfg.suite:
        s = per_suite[suite] = {"collect": None, "wm": {}, "bc": {}, "eval": {}, "analyze": {}}
        s["collect"] = data = _collect_stage(cache, cfg, suite)
        tasks = data["config"]["tasks"]

        def ordered(items):
            """Forward's order, or its reverse: every kind of stage is walked over one canonical list,
            so the two processes meet once per kind instead of queueing behind each other."""
            items = list(items)
            return items[::-1] if rev else items

        method_jobs = [(v.label, seed) for seed in range(cfg.seeds) for v in variants]
        by_label = {v.label: v for v in variants}
        base_jobs = [(b.label, sd) for sd in range(cfg.seeds) for b in baselines]
        jobs: list[_Job] = []  # in this process's order of preference
        bc_jobs = [
            _Job(("bc", lab, sd), (), partial(_baseline_bc, cache, cfg, s, data, suite, lab, sd))
            for lab, sd in ordered(base_jobs)
        ] if last >= STAGES.index("bc") else []  # fmt: skip
        jobs += bc_jobs if rev else []  # first: the other process starts with the world models
        if last >= STAGES.index("wm"):
            jobs += [
                _Job(("wm", lab, sd), (), partial(_method_wm, cache, cfg, s, data, by_label[lab], sd))
                for lab, sd in ordered(method_jobs)
            ]
        if last >= STAGES.index("bc"):
            jobs += [
                _Job(
                    ("bc", lab, sd),
                    (("wm", lab, sd),),
                    partial(_method_bc, cache, cfg, s, data, suite, lab, sd),
                )
                for lab, sd in ordered(method_jobs)
            ]
            jobs += [] if rev else bc_jobs
        if last >= STAGES.index("eval"):
            jobs += [
                _Job(
                    ("eval", lab, sd),
                    (("bc", lab, sd),),
                    partial(_eval_job, cache, cfg, s, suite, tasks, lab, sd),
                )
                for lab, sd in ordered([*method_jobs, *base_jobs])
            ]
        if last >= STAGES.index("analyze"):
            jobs += [
                _Job(("analyze", sd), tuple(("wm", v.label, sd) for v in variants),
                     partial(_analyze_job, cache, cfg, s, data, variants, suite, sd))
                for sd in ordered(range(cfg.seeds))
            ]  # fmt: skip
        _run_jobs(cache, jobs)
    per_suite = _canonical_order(per_suite, cfg, variants, baselines)  # as --order forward builds it
    if cfg.plan:
        return {"stages": cache.events, "results": None, "plan": plan_markdown(cache.events)}
    results = None
    if last >= STAGES.index("report"):
        _report_stage(cache, cfg, [*variants, *baselines], per_suite)
        results = json.loads((Path(cfg.out) / "results.json").read_text())
    counts = {st: sum(e["status"] != "cached" for e in cache.events if e["stage"] == st) for st in STAGES}
    log.info("comparison done in %.1f s; stages computed this run: %s", time.perf_counter() - t0, counts)
    return {"stages": cache.events, "results": results, "wall_s": round(time.perf_counter() - t0, 2)}
