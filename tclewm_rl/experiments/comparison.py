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
random) with the 95 % CI and p of one seed-level t test, or with one training seed a rollouts-only
bootstrap CI and Fisher's exact p (:mod:`tclewm_rl.analysis.stats`, ``results.json["statistics"]``);
the representation summary, figure links, compute per stage).

A run that outlives its machine: ``archive`` copies the records and result files of every finished
stage that nothing unfinished reads (no datasets or checkpoints) into a folder to commit, and
``restore`` writes them into a new ``out``, where the same command runs only what is left
(:mod:`~tclewm_rl.experiments.archive`).

Settings (``setting``, the paper's three task aggregations): ``suite`` (the default, above: one
world model and one BC head per suite), ``single-task`` (per task of every suite its own collection,
world models, BC heads, evaluations and analyses, each on that task's demonstrations only, BC
:data:`SINGLE_TASK_BC_STEPS` steps unless ``bc_steps`` is given; the tables have a column per task
and every (task, training seed) is an independent unit of the statistics) and ``all-suites`` (the
suites' collections joined by a ``union`` stage, one world model per method and seed on it, then per
suite the BC heads on its own demonstrations, with the union's task ids and action statistics, its
evaluations and analyses). Stages are content-addressed whatever the setting: a stage two settings
compute alike (a suite restricted to one task and that task's single-task run train the same world
models) is one stage, and the suite setting's keys are those it had before settings existed.

Presets: ``cpu`` and ``paper`` (:data:`~tclewm_rl.experiments.presets.COMPARE_PRESETS`), and
``decisive``, whose demonstrations per task and WM / BC steps come from the ``budget.json`` of the
pilot (:mod:`tclewm_rl.experiments.pilot`, ``--budget``) rather than from this file.

Where the parts live: the stage cache and its locks in :mod:`~tclewm_rl.experiments.stage_cache`,
the scheduler of the stages and the ``--plan`` table in :mod:`~tclewm_rl.experiments.scheduler`, the
stages themselves in :mod:`~tclewm_rl.experiments.stages`, the rows (methods and baselines) in
:mod:`~tclewm_rl.experiments.arms`, the presets and the pilot's budget file in
:mod:`~tclewm_rl.experiments.presets`, the numbers and tables in
:mod:`~tclewm_rl.experiments.results` and the report stage in :mod:`~tclewm_rl.experiments.report`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal

from tclewm_rl.config import config_field as _f
from tclewm_rl.experiments.arms import (
    BASELINES,
    PAPER_SIGREG_WEIGHT,
    PAPER_WINDOW,
    Baseline,
    Variant,
    make_baselines,
    make_variants,
)
from tclewm_rl.experiments.latentplan import LATENTPLAN, baselines_stage, latentplan_stage
from tclewm_rl.experiments.presets import (
    BUDGET_KEYS,
    COMPARE_PRESETS,
    DECISIVE_BUDGET,
    MODEL_PRESETS,
    budget_precision,
    parse_budget_file,
)
from tclewm_rl.experiments.report import report_stage
from tclewm_rl.experiments.scheduler import Job, plan_markdown, run_jobs
from tclewm_rl.experiments.stage_cache import RestoredInputError, StageCache
from tclewm_rl.experiments.stages import (
    analyze_stage,
    bc_stage,
    collect_stage,
    eval_stage,
    native_bf16,
    stage_precision,
    union_stage,
    wm_stage,
)
from tclewm_rl.safe_io import read_json

log = logging.getLogger(__name__)

__all__ = [
    "COMPARE_PRESETS",
    "SETTINGS",
    "STAGES",
    "CompareConfig",
    "Group",
    "StageCache",
    "Baseline",
    "Variant",
    "make_baselines",
    "make_groups",
    "make_variants",
    "run_comparison",
]

STAGES: tuple[str, ...] = ("collect", "wm", "bc", "eval", "analyze", "report")
SETTINGS: tuple[str, ...] = ("suite", "single-task", "all-suites")  # the paper's task aggregations
SINGLE_TASK_BC_STEPS = 4000  # the paper's BC steps per task in the single-task setting
UNION_LABEL = "all-suites"  # the run label of the union's world models


@dataclass(frozen=True)
class Group:
    """What one collection of demonstrations serves: a suite (settings ``suite`` and ``all-suites``) or
    one task of a suite (``single-task``), named as the results tables name it (``goal``,
    ``long/<task>``), with the tasks it trains on and is evaluated on (None: every task of the suite)."""

    name: str
    suite: str
    tasks: tuple[str, ...] | None


def make_groups(cfg: CompareConfig) -> list[Group]:
    """The groups of ``cfg``'s setting, in ``--suite`` order (each suite's tasks in ``--tasks`` or task-id
    order).

    Examples:
        >>> cfg = CompareConfig(suite=["smoke"], tasks=["open_drawer", "close_drawer"], setting="single-task")
        >>> [g.name for g in make_groups(cfg)]
        ['smoke/open_drawer', 'smoke/close_drawer']
    """
    from tclewm_rl.envs import list_tasks

    out = []
    for suite in cfg.suite:
        tasks = cfg.suite_tasks(suite)
        if cfg.setting != "single-task":
            out.append(Group(suite, suite, None if tasks is None else tuple(tasks)))
            continue
        for task in tasks if tasks is not None else list_tasks(suite):
            out.append(Group(f"{suite}/{task}", suite, (task,)))
    return out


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
    tasks: list[str] | None = _f(
        None,
        "restrict the suites to these tasks: a bare name restricts every suite, SUITE/TASK only that "
        "suite (default: all tasks)",
    )
    setting: Literal["suite", "single-task", "all-suites"] = _f(
        "suite",
        "task aggregation, the paper's three settings: suite (one world model and one BC head per suite, "
        "on its tasks' demonstrations), single-task (one world model and one BC head per task, on that "
        f"task's demonstrations only; BC {SINGLE_TASK_BC_STEPS} steps unless --bc-steps) or all-suites (one "
        "world model on the union of every --suite's demonstrations, then one BC head per suite on its "
        "frozen encoder, with the union's task ids and action statistics)",
    )
    seeds: int = _f(3, "training seeds 0..N-1 of the world models and BC heads")
    preset: Literal["cpu", "paper", "decisive"] = _f(
        "decisive",
        "decisive (default: cpu model sizes at the budget the pilot chose, --budget), cpu (a small "
        "budget: 10 demos per task, 3,000 BC steps) or paper (the paper's protocol)",
    )
    budget: str | None = _f(
        None,
        "budget.json of examples/pilot_budget.py: demos per task, WM and BC steps, precision (preset "
        "decisive; default: the budget the project's pilot chose, "
        "tclewm_rl/experiments/decisive_budget.json)",
    )
    out: str = _f("runs/compare", "output directory: stages/, results.md, results.json")
    window: list[int] = _f(None, "TC centering windows W (one TC run per W; default: 4)")
    sigreg_weight: list[float] = _f(None, "SIGReg weights lambda (Raw and TC per lambda; default: 0.09)")
    num_frames: int | None = _f(
        None, "T, frames per world-model training clip of every arm (default: max(4, largest --window))"
    )
    demos_per_task: int | None = _f(None, "expert demonstrations per task (cpu 10, paper 50)")
    collect_workers: int = _f(1, "env workers of the demonstration collection")
    collect_action_noise: float = _f(
        0.0,
        "a noisy expert (DART-style): std of the Gaussian noise on the executed expert actions, which the "
        'expert corrects (0: clean demonstrations; docs/planning.md "Noisy experts")',
    )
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
    planning_ks: list[int] = _f(
        None,
        "goal offsets k (control steps) of the planning stages (latentplan; docs/planning.md): per group, "
        "method arm and training seed, latent CEM-MPC with that world model on the goal protocol's pairs, "
        "and per group the baselines on the same pairs; the report adds their success per arm and k with "
        "the BC comparison's statistics (default: none, no planning stage). E.g. --planning-ks 20 40",
    )
    planning_pairs_per_task: int = _f(
        20, "start/goal pairs per task and k of the planning stages: fixed evaluation init states 0..N-1"
    )
    planning_baselines: list[str] = _f(
        None,
        "baselines of the planning stages on the same pairs, any of noop random replay; none for no "
        "baseline stage (default: noop random replay)",
    )
    planning_iterations: int = _f(30, "CEM iterations per planning call of the planning stages (LeWM: 30)")
    planning_candidates: int = _f(300, "CEM candidates of the planning stages (LeWM: 300)")
    planning_top_k: int = _f(30, "CEM elites of the planning stages (LeWM: 30)")
    planning_only: bool = _f(
        False,
        "run the collection, the world models, the planning stages and the report only: no BC, "
        "evaluation or analysis (needs --planning-ks; --stage still stops earlier)",
    )
    stage: Literal["collect", "wm", "bc", "eval", "analyze", "report", "all"] = _f(
        "all",
        "run the stages up to and including this one (the planning stages, after wm, run with bc and "
        "every later stage, or with --planning-only)",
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
    ray: str | None = _f(
        None,
        "run every stage as a Ray task (experiments.ray_runner; needs the ray extra): '' or 'local' for a "
        "local Ray, else the address of a cluster's head (HOST:PORT), whose nodes all mount --out at the "
        "same path (docs/cluster.md). Not part of the stage keys: the same stages, files and report",
    )
    archive: str | None = _f(
        None,
        "write the records and result files (per-rollout records, analysis reports; no datasets or "
        "checkpoints) of every finished stage that nothing unfinished reads into this folder, small "
        "enough to commit, and exit without running anything (experiments.archive); adds to an earlier "
        "archive of the same comparison",
    )
    restore: str | None = _f(
        None,
        "before running, restore the stages of an --archive folder into --out (a lost machine's "
        "finished stages): the command then runs only what is left, and reports on everything",
    )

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
            bad = [t for t in self.tasks if "/" in t and t.split("/", 1)[0] not in self.suite]
            if bad:
                raise ValueError(
                    f"tasks={bad} name suites that are not compared ({self.suite}); write SUITE/TASK with "
                    "one of the --suite, or a bare task name for every suite"
                )
            from tclewm_rl.envs import list_tasks

            # refused here, before --plan lists or a run creates any stage: SUITE/TASK not a task of
            # SUITE, or a bare name that is a task of none of the suites
            known = {suite: list_tasks(suite) for suite in self.suite}
            unknown = [t for t in self.tasks if (t.split("/", 1)[1] not in known[t.split("/", 1)[0]]
                       if "/" in t else not any(t in ts for ts in known.values()))]  # fmt: skip
            if unknown:
                raise ValueError(
                    f"tasks={unknown} are not tasks of the suites compared; their tasks: {known}"
                )
        if self.setting not in SETTINGS:
            raise ValueError(f"setting={self.setting!r} must be one of {list(SETTINGS)}")
        if self.setting == "all-suites" and len(self.suite) < 2:
            raise ValueError(
                f"setting='all-suites' trains one world model on the union of several suites, got suite="
                f"{self.suite}; name at least two --suite (one suite alone is --setting suite)"
            )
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
        if self.archive and self.restore:
            raise ValueError("archive and restore are two commands: --archive writes one, --restore reads it")
        for name in ("archive", "restore"):
            where = getattr(self, name)
            if where and Path(where).resolve().is_relative_to(Path(self.out).resolve() / "stages"):
                raise ValueError(
                    f"{name}={where!r} lies inside --out's stages/ ({self.out}/stages); give a folder "
                    "outside it, e.g. results/<experiment>/stages"
                )
        if self.stage not in (*STAGES, "all"):
            raise ValueError(f"stage={self.stage!r} must be one of {[*STAGES, 'all']}")
        for name in ("seeds", "collect_workers", "eval_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if not 0.0 <= self.collect_action_noise <= 1.0:
            raise ValueError(
                f"collect_action_noise={self.collect_action_noise} must be in [0, 1] (the std of the noise "
                "on actions in [-1, 1]; the scripted experts tolerate about 0.05)"
            )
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
        self._check_planning()
        if self.ray is not None and not self.plan and not self.archive:
            from tclewm_rl.experiments.ray_runner import require_ray

            require_ray()  # before anything runs: the error says how to install it

    def _check_planning(self) -> None:
        """The planning options (``planning_*``): off unless ``planning_ks`` names an offset."""
        from tclewm_rl.experiments.latentplan import PLANNING_BASELINES

        self.planning_ks = [int(k) for k in (self.planning_ks or [])]
        if any(k < 1 for k in self.planning_ks) or len(set(self.planning_ks)) != len(self.planning_ks):
            raise ValueError(f"planning_ks={self.planning_ks} must be distinct positive control-step offsets")
        pb = list(PLANNING_BASELINES if self.planning_baselines is None else self.planning_baselines)
        self.planning_baselines = [] if pb == ["none"] else pb
        bad = [b for b in self.planning_baselines if b not in PLANNING_BASELINES]
        if bad or len(set(self.planning_baselines)) != len(self.planning_baselines):
            raise ValueError(
                f"planning_baselines={self.planning_baselines}: choose distinct entries of "
                f"{list(PLANNING_BASELINES)}, or 'none'"
            )
        if not 1 <= self.planning_pairs_per_task <= 50:
            raise ValueError(
                f"planning_pairs_per_task={self.planning_pairs_per_task} must be in 1..50 (the fixed "
                "evaluation init states)"
            )
        for name in ("planning_iterations", "planning_candidates"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if not 2 <= self.planning_top_k <= self.planning_candidates:
            raise ValueError(
                f"planning_top_k={self.planning_top_k} must be in [2, planning_candidates="
                f"{self.planning_candidates}] (the CEM std needs 2 elites)"
            )
        if self.planning_only and not self.planning_ks:
            raise ValueError(
                "planning_only runs the planning stages without BC, but planning_ks is empty; pass "
                "--planning-ks (e.g. --planning-ks 20 40)"
            )

    def runs(self, stage: str) -> bool:
        """Whether this command runs ``stage`` (a name of :data:`STAGES`, or ``"latentplan"``, which
        comes after ``wm``): up to ``--stage``, without BC, evaluation and analysis under
        ``--planning-only``, and the planning stages only with ``--planning-ks``."""
        if stage == "latentplan":
            return bool(self.planning_ks) and (self.planning_only or self.last_stage >= STAGES.index("bc"))
        if self.planning_only and stage in ("bc", "eval", "analyze"):
            return False
        return self.last_stage >= STAGES.index(stage)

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
        if name == "bc_steps" and self.setting == "single-task":
            return SINGLE_TASK_BC_STEPS  # the paper's, whatever the suite budget says
        if self.budget and name in BUDGET_KEYS:
            return self._budget_snapshot()[0][name]
        if self.budget and name == "precision":
            p = self._budget_snapshot()[1]
            if p == "bf16" and not native_bf16(self.device):
                return "fp32"  # emulated bf16 would be ~12x slower; run_comparison warns
            if p is not None:
                return p
        return COMPARE_PRESETS[self.preset].get(name)

    def _budget_snapshot(self) -> tuple[dict[str, int], str | None, dict]:
        """(budget, precision, the whole record) of ``self.budget``, read once per path: every stage key
        and report line of a run comes from the same reading, even if the file is rewritten meanwhile."""
        snap = self.__dict__.get("_budget_read")  # not a dataclass field: to_dict() and keys ignore it
        if snap is None or snap[0] != self.budget:
            snap = (self.budget, *parse_budget_file(self.budget))  # one reading of the file
            self.__dict__["_budget_read"] = snap
        return snap[1], snap[2], snap[3]

    @property
    def budget_record(self) -> dict | None:
        """The pilot's budget file as read when this config was made (None without ``--budget``)."""
        return self._budget_snapshot()[2] if self.budget else None

    def suite_tasks(self, suite: str) -> list[str] | None:
        """The tasks of ``suite`` that ``tasks`` selects (bare names and ``suite/TASK`` entries, in the
        given order), or None for every task."""
        if self.tasks is None:
            return None
        mine = [t for t in self.tasks if "/" not in t or t.startswith(f"{suite}/")]
        picked = [t.split("/", 1)[1] if "/" in t else t for t in mine]
        if not picked:
            raise ValueError(
                f"tasks={self.tasks} select no task of suite {suite!r}; add {suite}/TASK or a bare task name"
            )
        return picked

    @property
    def model_preset(self) -> str:
        """The model-size / trainer preset (cpu or paper) of the WM and BC stages."""
        return MODEL_PRESETS[self.preset]

    @property
    def last_stage(self) -> int:
        return len(STAGES) - 1 if self.stage == "all" else STAGES.index(self.stage)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _baseline_bc(cache, cfg, s, data, group, lab, seed, union=None) -> None:
    s["bc"][(lab, seed)] = bc_stage(
        cache, cfg, data, None, seed, f"{group}/{lab}/seed{seed}", encoder=lab, union=union
    )


def _method_wm(cache, cfg, s, data, v, seed, label) -> None:
    s["wm"][(v.label, seed)] = wm_stage(cache, cfg, data, v, seed, label=label)


def _method_bc(cache, cfg, s, data, group, lab, seed, union=None) -> None:
    wm = s["wm"][(lab, seed)]
    s["bc"][(lab, seed)] = bc_stage(cache, cfg, data, wm, seed, f"{group}/{lab}/seed{seed}", union=union)


def _eval_job(cache, cfg, s, suite, tasks, group, lab, seed) -> None:
    bc = s["bc"][(lab, seed)]
    s["eval"][(lab, seed)] = eval_stage(cache, cfg, suite, tasks, bc, f"{group}/{lab}/seed{seed}")


def _latentplan_job(cache, cfg, s, data, group, lab, seed) -> None:
    wm = s["wm"][(lab, seed)]
    rec = latentplan_stage(cache, cfg, data, wm, f"{group}/{lab}/seed{seed}")
    s.setdefault("latentplan", {})[(lab, seed)] = rec


def _planning_baselines_job(cache, cfg, s, data, group) -> None:
    s["latentplan_baselines"] = baselines_stage(cache, cfg, data, f"{group}/baselines")


def _analyze_job(cache, cfg, s, data, variants, group, seed) -> None:
    wms = {v.label: s["wm"][(v.label, seed)] for v in variants}
    s["analyze"][seed] = analyze_stage(
        cache, cfg, data, wms, f"{group}/seed{seed}", random_seed=seed if "random" in cfg.baselines else None
    )


def _canonical_order(per_suite: dict, cfg: CompareConfig, variants, baselines) -> dict:
    """The per-group records in the order ``--order forward`` makes them (tables and reports follow
    insertion order), whatever order the stages ran in."""
    wm_keys = [(v.label, seed) for seed in range(cfg.seeds) for v in variants]
    bc_keys = wm_keys + [(b.label, seed) for seed in range(cfg.seeds) for b in baselines]
    out = {}
    for g in make_groups(cfg):
        if g.name not in per_suite:
            continue
        s = per_suite[g.name]
        out[g.name] = {
            "collect": s["collect"],
            "wm": {k: s["wm"][k] for k in wm_keys if k in s["wm"]},
            "bc": {k: s["bc"][k] for k in bc_keys if k in s["bc"]},
            "eval": {k: s["eval"][k] for k in bc_keys if k in s["eval"]},
            "analyze": {k: s["analyze"][k] for k in range(cfg.seeds) if k in s["analyze"]},
            **({"union": s["union"]} if s.get("union") else {}),
        }
        if s.get("latentplan") or s.get("latentplan_baselines"):  # --planning-ks: the planning stages
            plans = s.get("latentplan", {})
            out[g.name]["latentplan"] = {k: plans[k] for k in wm_keys if k in plans}
            if s.get("latentplan_baselines"):
                out[g.name]["latentplan_baselines"] = s["latentplan_baselines"]
    return out


def _records(per_suite: dict) -> list[dict]:
    """Every stage record of ``per_suite`` once (the all-suites world models are every suite's)."""
    out: dict[str, dict] = {}
    for s in per_suite.values():
        recs = [s["collect"], *([s["union"]] if s.get("union") else [])]
        recs += [r for k in ("wm", "bc", "eval", "analyze") for r in s[k].values()]
        recs += list(s.get("latentplan", {}).values())
        recs += [s["latentplan_baselines"]] if s.get("latentplan_baselines") else []
        for r in recs:
            out.setdefault(f"{r['stage']}-{r['key']}", r)
    return list(out.values())


def _warn_about_precision(cfg: CompareConfig) -> None:
    """Say when the comparison's precision is not the pilot's, or when bf16 would be emulated."""
    pilot = budget_precision(cfg.budget) if cfg.budget else None
    if cfg.precision is None and pilot == "bf16" and not native_bf16(cfg.device):
        log.warning(
            "the pilot in %s trained in bf16, but this machine has no native bf16 (AMX / AVX512-BF16 or "
            "a bf16 GPU), so this comparison trains in fp32 and differs in precision from the pilot that "
            "chose its budget; --precision bf16 forces emulated bf16 (about 12x slower)",
            cfg.budget,
        )
    elif stage_precision(cfg, "wm") == "bf16" and not native_bf16(cfg.device):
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

    from tclewm_rl.experiments.archive import archive_stages, closed_stages, reopen, restore_stages

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.restore:
        got = restore_stages(cfg.restore, cfg.out)
        log.info(
            "restored %d stage(s) from %s into %s (%d were there already)",
            len(got["restored"]), cfg.restore, cfg.out, len(got["present"]),
        )  # fmt: skip
    if cfg.archive:  # a plan (nothing runs), then the closed stages into the archive
        cache = StageCache(cfg.out, device=cfg.device, plan=True)
        out = _run_recipe(cfg, cache)
        names = closed_stages(cache.graph)
        got = archive_stages(cfg.out, names, cfg.archive, config=cfg.to_dict())
        log.info(
            "archived %d stage(s) into %s (%d already there); %d of the command's %d stages are not closed",
            len(got["archived"]), cfg.archive, len(got["present"]), len(cache.graph) - len(names),
            len(cache.graph),
        )  # fmt: skip
        return {**out, "archive": got, "closed": names}
    runner = contextlib.nullcontext(None)  # every stage in this process, one at a time
    if cfg.ray is not None and not cfg.plan:  # every stage a Ray task (a plan runs nothing)
        from tclewm_rl.experiments.ray_runner import ray_stage_runner

        # the records' and stages' paths as every node sees them (a task's working directory is not
        # this command's)
        cfg = dataclasses.replace(cfg, out=os.path.abspath(cfg.out))
        runner = ray_stage_runner(cfg.ray, cfg)
    with runner as run_stage:
        # A stage that must run may read a restored stage's files, which an archive does not keep: move
        # that stage aside and compute it anew (each pass reopens at least one, so this ends).
        while True:
            cache = StageCache(cfg.out, device=cfg.device, plan=cfg.plan, runner=run_stage)
            try:
                return _run_recipe(cfg, cache)
            except RestoredInputError as e:
                for d in e.dirs:
                    log.warning(
                        "stage %s reads %s, restored from an archive without its files: recomputing it (the "
                        "restored copy is kept in %s)", e.stage, d.name, reopen(d),
                    )  # fmt: skip


def _group_jobs(
    cache, cfg, g, s, data, *, rev, ordered, method_jobs, base_jobs, by_label, variants, union, shared
) -> list[Job]:
    """The stages of group ``g`` as jobs in this process's order of preference, the first its
    collection (``data``, when the all-suites setting has collected it already); every other job
    waits on it and reads it from ``s["collect"]`` when it runs. Job ids carry the group's name."""
    last = cfg.last_stage
    G = g.name

    def collect() -> None:
        s["collect"] = data or collect_stage(cache, cfg, g.suite, tasks=g.tasks, label=G)

    def later(fn, *args):  # fn(cache, cfg, s, <the group's collection>, *args), once it is collected
        return lambda: fn(cache, cfg, s, s["collect"], *args)

    def tasks_of_collection(lab, sd):
        return lambda: _eval_job(cache, cfg, s, g.suite, s["collect"]["config"]["tasks"], G, lab, sd)

    c = (G, "collect")
    jobs = [Job(c, (), collect)]
    bc_jobs = [
        Job((G, "bc", lab, sd), (c,), later(_baseline_bc, G, lab, sd, union))
        for lab, sd in ordered(base_jobs)
    ] if cfg.runs("bc") else []  # fmt: skip
    jobs += bc_jobs if rev else []  # first: the other process starts with the world models
    wm_jobs = []
    if last >= STAGES.index("wm") and shared is None:
        wm_jobs = [
            Job((G, "wm", lab, sd), (c,), later(_method_wm, by_label[lab], sd, f"{G}/{lab}/seed{sd}"))
            for lab, sd in ordered(method_jobs)
        ]  # fmt: skip
        jobs += wm_jobs
    if cfg.runs("bc"):
        jobs += [
            Job((G, "bc", lab, sd), (c, (G, "wm", lab, sd)), later(_method_bc, G, lab, sd, union))
            for lab, sd in ordered(method_jobs)
        ]
        jobs += [] if rev else bc_jobs
    if cfg.runs("eval"):
        jobs += [
            Job((G, "eval", lab, sd), (c, (G, "bc", lab, sd)), tasks_of_collection(lab, sd))
            for lab, sd in ordered([*method_jobs, *base_jobs])
        ]
    if cfg.runs("analyze"):
        jobs += [
            Job((G, "analyze", sd), (c, *((G, "wm", v.label, sd) for v in variants)),
                later(_analyze_job, variants, G, sd))
            for sd in ordered(range(cfg.seeds))
        ]  # fmt: skip
    if cfg.runs(LATENTPLAN):  # --planning-ks: MPC per world model, the baselines once per group
        plan_jobs = [
            Job((G, LATENTPLAN, lab, sd), (c, (G, "wm", lab, sd)), later(_latentplan_job, G, lab, sd))
            for lab, sd in method_jobs
        ]
        if cfg.planning_baselines:
            plan_jobs.append(Job((G, LATENTPLAN, "baselines"), (c,), later(_planning_baselines_job, G)))
        plan_jobs = ordered(plan_jobs)
        if wm_jobs:  # each world model's planning stage right after it (run_jobs takes the first ready
            # job from the top): a world model is planned with before the next one trains, so a run
            # cut off loses at most the world models it had not planned with yet, not all of them
            after = {j.deps[1]: j for j in plan_jobs if len(j.deps) > 1}  # keyed by its world model
            jobs = [x for j in jobs for x in ((j, after[j.id]) if j.id in after else (j,))]
            plan_jobs = [j for j in plan_jobs if j not in after.values()]  # the baselines
        jobs += plan_jobs
    return jobs


def _run_recipe(cfg: CompareConfig, cache: StageCache) -> dict[str, Any]:
    """The comparison's stages on ``cache`` (:func:`run_comparison`'s body)."""
    variants = make_variants(cfg)
    baselines = make_baselines(cfg)
    if cfg.budget and not cfg.budget_record.get("significant"):
        log.warning(
            "budget %s: the pilot found no budget where a trained encoder beats a random one", cfg.budget
        )
    _warn_about_precision(cfg)
    last = cfg.last_stage
    log.info(
        "comparison: %s; variants %s; seeds %d; stages up to %s",
        cfg.suite,
        [v.label for v in variants],
        cfg.seeds,
        STAGES[last],
    )
    t0 = time.perf_counter()
    per_suite: dict[str, dict] = {}  # per group (a suite, or a task in the single-task setting)
    rev = cfg.order == "reverse"

    def ordered(items):
        """Forward's order, or its reverse: every kind of stage is walked over one canonical list,
        so the two processes meet once per kind instead of queueing behind each other."""
        items = list(items)
        return items[::-1] if rev else items

    method_jobs = [(v.label, seed) for seed in range(cfg.seeds) for v in variants]
    by_label = {v.label: v for v in variants}
    base_jobs = [(b.label, sd) for sd in range(cfg.seeds) for b in baselines]
    groups = make_groups(cfg)
    datas: dict[str, dict] = {}
    union, shared = None, None
    if cfg.setting == "all-suites":
        # every suite's demonstrations, then one dataset of them all and the world models on it: one
        # graph, so that under --ray the collections run at once and each world model once the union is
        shared = {"wm": {}}

        def collect(g: Group) -> None:
            datas[g.name] = collect_stage(cache, cfg, g.suite, tasks=g.tasks)

        def make_union() -> None:
            shared["union"] = union_stage(cache, cfg, {g.suite: datas[g.name] for g in groups})

        def union_wm(lab, sd) -> None:
            _method_wm(
                cache, cfg, shared, shared["union"], by_label[lab], sd, f"{UNION_LABEL}/{lab}/seed{sd}"
            )

        first = [Job(("collect", g.name), (), partial(collect, g)) for g in ordered(groups)]
        first.append(Job(("union",), tuple(j.id for j in first), make_union))
        if last >= STAGES.index("wm"):
            first += [
                Job(("wm", lab, sd), (("union",),), partial(union_wm, lab, sd))
                for lab, sd in ordered(method_jobs)
            ]
        run_jobs(cache, first)
        union = shared.pop("union")
    # One list of every group's stages, group after group in this process's order of preference,
    # each group's collection a job its stages wait on: a process that finds every ready stage of a
    # group held by the other one goes on with the next group (its collection, its world models)
    # instead of waiting for the group's last stage (run_jobs takes the first ready job each time).
    jobs: list[Job] = []
    for g in ordered(groups):
        s = per_suite[g.name] = {"collect": None, "wm": {}, "bc": {}, "eval": {}, "analyze": {}}
        if shared is not None:
            s["wm"] = shared["wm"]  # the world models of the union, shared by every suite
            s["union"] = union
        jobs += _group_jobs(
            cache, cfg, g, s, datas.get(g.name), rev=rev, ordered=ordered, method_jobs=method_jobs,
            base_jobs=base_jobs, by_label=by_label, variants=variants, union=union, shared=shared,
        )  # fmt: skip
    run_jobs(cache, jobs)
    per_suite = _canonical_order(per_suite, cfg, variants, baselines)  # as --order forward builds it
    report = None
    if last >= STAGES.index("report"):
        report = report_stage(cache, cfg, [*variants, *baselines], per_suite)
    if cache.plan:
        return {
            "stages": cache.events, "results": None, "plan": plan_markdown(cache.events),
            "records": _records(per_suite),  # with each stage's config and input keys
        }  # fmt: skip
    results = None
    if report is not None:  # this command's report (its keyed copy: another command may publish next)
        results = read_json(Path(report["dir"]) / "results.json", shape=dict, what="the report")
    counts = {
        st: sum(e["status"] != "cached" for e in cache.events if e["stage"] == st)
        for st in (*STAGES, LATENTPLAN)
    }
    log.info("comparison done in %.1f s; stages computed this run: %s", time.perf_counter() - t0, counts)
    return {"stages": cache.events, "results": results, "wall_s": round(time.perf_counter() - t0, 2)}
