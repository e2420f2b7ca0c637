"""Goal-reaching evaluation of latent MPC and its baselines under the goal protocol
(:mod:`tclewm_rl.planning.goals`); what ``examples/plan.py`` runs.

Outputs (``out/``): ``results.json`` (config, machine, protocol, the counts of pairs, too-short
replays and pairs solved at the start, per offset k and method the success over the remaining
pairs with a Wilson 95 % interval, per-pair records, wall times), ``results.md`` (the same as a
table), ``videos/*.mp4`` (the MPC rollouts of the first pairs: both views, with the goal's
views beside them) and ``records.jsonl`` (each pair's record as soon as it is run: ``resume``
runs only the pairs it lacks; each pair's outcome depends on nothing run before it, its planner
and random baseline being seeded per pair).

The baselines alone (``methods`` without ``mpc``) need no world model: without
``wm_checkpoint`` the env renders ``image_size`` pixels of the default cameras (the pixels only
make the goal images; success is tested on the scene).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import statistics
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from tclewm_rl import keys
from tclewm_rl.analysis.stats import wilson_interval
from tclewm_rl.config import config_field as _f
from tclewm_rl.errors import UnreadableFileError
from tclewm_rl.safe_io import parse_json

log = logging.getLogger(__name__)

__all__ = ["OtherSettingsError", "PlanConfig", "evaluate_goals", "wilson_interval"]

METHODS = ("mpc", "cem1", "noop", "random", "replay")
DEFAULT_METHODS = ("mpc", "noop", "random", "replay")
# the methods that plan with the world model: the CEM of the settings, and the floor that matters, a
# one-iteration CEM (random shooting in the planner's own Gaussian, the elites' mean executed)
PLANNERS = ("mpc", "cem1")
COSTS = ("l2", "whitened")
PROTOCOLS = ("goal", "task", "swm")
# suites evaluated under stable-worldmodel's joint-angle protocol (tclewm_rl.planning.swm_protocol)
SWM_SUITES = ("dmc",)


def default_protocol(suite: str) -> str:
    """The goal protocol a suite is evaluated under by default: ``swm`` for DeepMind Control (its
    published baseline's), ``goal`` for our suites.

    Examples:
        >>> default_protocol("dmc"), default_protocol("spatial")
        ('swm', 'goal')
    """
    return "swm" if suite in SWM_SUITES else "goal"


@dataclass
class PlanConfig:
    """Goal-protocol evaluation (every field is a ``--flag`` of ``examples/plan.py``)."""

    wm_checkpoint: str = _f(
        "", "world-model checkpoint (file or run dir) to plan with (not needed without --methods mpc)"
    )
    protocol: Literal["auto", "goal", "task", "swm"] = _f(
        "auto",
        "goal: start/goal pairs k steps apart (docs/planning.md); task: the whole task, following the "
        "expert's subgoal images every k steps, success by the task's own predicate; swm: "
        "stable-worldmodel's (LeWM's Reacher) protocol, start and goal from held-out data episodes, "
        "success by the joint angles (tclewm_rl.planning.swm_protocol); auto: the suite's own (swm for "
        "dmc, goal otherwise)",
    )
    suite: str = _f("", "suite whose tasks give the pairs")
    tasks: list[str] | None = _f(None, "task names (default: every task of the suite)")
    ks: list[int] | None = _f(
        None, "goal offsets k in control steps (default: 20; 25 for --protocol swm; the budget is 2k)"
    )
    pairs_per_task: int = _f(10, "pairs per task and k: fixed evaluation init states 0..N-1 (at most 50)")
    rollouts_per_task: int = _f(
        10, "--protocol task: rollouts per task, from the fixed evaluation init states 0..N-1 (at most 50)"
    )
    max_steps: int = _f(0, "--protocol task: episode limit in control steps (0: the task's own)")
    workers: int = _f(1, "--protocol task: evaluation collector workers (processes when > 1)")
    methods: list[str] | None = _f(
        None,
        f"what runs on the pairs: any of {list(METHODS)} (default: {list(DEFAULT_METHODS)}; --protocol "
        "task: mpc); cem1 is the CEM of these settings cut to one iteration (random shooting in the "
        "planner's own Gaussian)",
    )
    cost: str = _f(
        "l2",
        "the planning cost: l2 (LeWM's squared L2 between latents) or whitened (the Mahalanobis distance "
        "under the model's own latent covariance over its training frames: tclewm_rl.planning.whitening)",
    )
    whiten_frames: int = _f(4096, "--cost whitened: training frames the latent covariance is taken over")
    horizon: int = _f(
        0, "planning horizon in action blocks (0: k / frame skip, i.e. 5 for k=20, 10 for k=40)"
    )
    execute_blocks: int = _f(0, "blocks executed per plan before replanning (0: the whole plan, as LeWM)")
    iterations: int = _f(30, "CEM iterations")
    candidates: int = _f(300, "CEM candidates")
    top_k: int = _f(30, "CEM elites")
    compile_planner: bool = _f(
        False, "run the predictor's planning path through torch.compile (fused graphs; needs a C++ compiler)"
    )
    planner_workers: int = _f(
        1,
        "Python threads stepping the CEM candidates, one torch thread each (with --compile-planner; "
        "since 2026-12-24 no faster than 2 torch threads on 2 cores: docs/planning.md, Speed)",
    )
    planner_precision: str = _f(
        "fp32",
        "the predictor's precision while planning: fp32, or bf16 (autocast; fast only on CPUs with bf16 "
        "matrix units, such as AMX, or on a GPU; emulated and far slower on AVX2)",
    )
    device: str = _f(
        "auto",
        "where the world model encodes and plans: auto (CUDA when available), cpu or cuda[:N]; the "
        "scenes simulate and render on the CPU either way",
    )
    seed: int = _f(
        0, "seed of the pairs' replays and t0 draws, the planner's and the random baseline's noise"
    )
    videos: int = _f(2, "MPC rollout videos per task and k")
    video_scale: int = _f(3, "upscaling of the video frames")
    threads: int = _f(0, "torch threads (0: the library's thread policy)")
    image_size: int = _f(64, "camera image size without a world model (baselines only; else the model's)")
    out: str = _f("runs/plan", "output directory: results.json, results.md, records.jsonl, videos/")
    overwrite: bool = _f(False, "replace existing results in --out")
    resume: bool = _f(
        False,
        "keep the per-pair records of an unfinished run of the same settings in --out (records.jsonl) "
        "and run only the pairs they lack",
    )
    progress: bool = _f(True, "show a progress bar (pairs done of all k x tasks x pairs)")

    def __post_init__(self):
        if self.methods is None:
            self.methods = ["mpc"] if self.protocol == "task" else list(DEFAULT_METHODS)
        if not self.wm_checkpoint and any(m in PLANNERS for m in self.methods):
            raise ValueError(
                "wm_checkpoint is required to plan (--methods mpc): a world model from examples/train_wm.py"
            )
        if not self.suite:
            raise ValueError("suite is required (e.g. --suite spatial)")
        if self.protocol not in ("auto", *PROTOCOLS):
            raise ValueError(f"protocol={self.protocol!r}: choose one of {['auto', *PROTOCOLS]}")
        if self.protocol == "auto":
            self.protocol = default_protocol(self.suite)
        if self.protocol == "swm" and self.suite not in SWM_SUITES:
            raise ValueError(
                f"protocol='swm' needs a suite whose envs carry the joint angles and restore a recorded "
                f"state ({list(SWM_SUITES)}), not {self.suite!r}; use --protocol goal"
            )
        if self.protocol != "swm" and self.suite in SWM_SUITES:
            raise ValueError(
                f"suite {self.suite!r} has no scene-level goal test or scripted expert: use --protocol swm "
                "(stable-worldmodel's joint-angle goals)"
            )
        if self.protocol == "swm" and self.tasks:  # known before any simulator is built
            from tclewm_rl.envs.benchmark import get_benchmark

            for t in self.tasks:
                get_benchmark(self.suite).task_id(t)  # an unknown task lists the valid ones
        if self.ks is None:
            from tclewm_rl.planning.swm_protocol import GOAL_OFFSET

            self.ks = [GOAL_OFFSET] if self.protocol == "swm" else [20]
        self.ks = [int(k) for k in self.ks]
        self.methods = list(self.methods)
        self.tasks = None if self.tasks is None else list(self.tasks)
        if not self.ks or any(k < 1 for k in self.ks):
            raise ValueError(f"ks={self.ks} must be positive control-step offsets")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"methods={self.methods}: choose among {list(METHODS)}")
        if self.cost not in COSTS:
            raise ValueError(f"cost={self.cost!r}: choose one of {list(COSTS)}")
        if self.whiten_frames < 2:
            raise ValueError(f"whiten_frames={self.whiten_frames} must be >= 2 (a covariance)")
        if not 1 <= self.pairs_per_task <= 50:
            raise ValueError(f"pairs_per_task={self.pairs_per_task} must be in 1..50 (the fixed init states)")
        if self.protocol == "task":
            if self.methods != ["mpc"]:
                raise ValueError(
                    f"methods={self.methods}: the whole-task protocol runs mpc alone; its baseline is the "
                    "BC policy's evaluation on the same init states (examples/evaluate.py, or a comparison's "
                    "eval stage)"
                )
            if len(self.ks) != 1:
                raise ValueError(
                    f"ks={self.ks}: the whole-task protocol takes one subgoal spacing k (e.g. --ks 20)"
                )
            if not 1 <= self.rollouts_per_task <= 50:
                raise ValueError(
                    f"rollouts_per_task={self.rollouts_per_task} must be in 1..50 (the fixed init states)"
                )
        positive = (
            "iterations",
            "candidates",
            "top_k",
            "video_scale",
            "image_size",
            "workers",
            "planner_workers",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        from tclewm_rl.planning.latent_env import PRECISIONS

        if self.planner_precision not in PRECISIONS:
            raise ValueError(
                f"planner_precision={self.planner_precision!r}: choose one of {list(PRECISIONS)}"
            )
        if self.compile_planner and self.planner_precision == "bf16" and self.planner_workers > 1:
            raise ValueError(
                f"--compile-planner with --planner-precision bf16 and --planner-workers "
                f"{self.planner_workers} hangs at its first call (a known deadlock, docs/planning.md "
                "Speed): use --planner-workers 1, which is as fast on the compiled path"
            )
        if self.device != "auto":  # a device that is not one; an absent GPU is refused when the run starts
            try:
                torch.device(self.device)
            except RuntimeError as e:
                raise ValueError(
                    f"device={self.device!r} is not a torch device; use 'auto', 'cpu' or 'cuda[:N]'"
                ) from e
        for name in ("horizon", "execute_blocks", "videos", "threads", "max_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _summary(records: list[dict], methods: list[str], *, gripper_only: bool = False) -> dict[str, dict]:
    """Per method: the success over the pairs not solved at the start, the gripper-only pairs left out
    (``gripper_only=True``: over the gripper-only pairs alone; records without the flag count as not)."""
    out = {}
    for m in methods:
        rs = [r for r in records if r["method"] == m and not r["solved_at_start"]
              and bool(r.get("gripper_only", False)) == gripper_only]  # fmt: skip
        s = sum(r["success"] for r in rs)
        lo, hi = wilson_interval(s, len(rs))
        out[m] = {"pairs": len(rs), "successes": s, "success": s / len(rs) if rs else math.nan,
                  "ci95": [lo, hi]}  # fmt: skip
    return out


def _markdown(results: dict) -> str:
    lines = [f"# Goal protocol: {results['config']['suite']} ({results['config']['wm_checkpoint']})", ""]
    for k, block in results["by_k"].items():
        c, d = block["counts"], block["start_distance_median"]
        plan = f", horizon {block['horizon']} blocks" if block["horizon"] else ""
        lines += [
            f"## k = {k} (budget {2 * int(k)} steps{plan})",
            "",
            f"{c['pairs']} pairs from {c['replays']} expert replays "
            f"({c['too_short']} replays shorter than k); "
            f"{c['solved_at_start']} pairs already solved at the start, left out; "
            f"{c.get('gripper_only', 0)} that differ from their goal only in the gripper command, reported "
            "apart below. Median distance of the "
            f"others' start from the goal: EE {100 * d['ee']:.1f} cm, farthest object "
            f"{100 * d['object']:.1f} cm, joints {100 * d['joint']:.0f} % of range.",
            "",
            "| method | success | 95 % CI (Wilson) | pairs |",
            "| --- | --- | --- | --- |",
        ]
        for m, s in block["summary"].items():
            lo, hi = s["ci95"]
            lines.append(
                f"| {m} | {100 * s['success']:.1f} % | [{100 * lo:.1f}, {100 * hi:.1f}] | {s['pairs']} |"
            )
        grip = block.get("summary_gripper_only") or {}
        if any(s["pairs"] for s in grip.values()):
            lines += ["", "Gripper-only pairs (one gripper step solves them):", "",
                      "| method | successes | pairs |", "| --- | --- | --- |"]  # fmt: skip
            lines += [f"| {m} | {s['successes']} | {s['pairs']} |" for m, s in grip.items()]
        lines.append("")
    return "\n".join(lines)


def evaluate_goals(cfg: PlanConfig) -> dict[str, Any]:
    """Run the goal protocol for ``cfg``; writes ``results.json``, ``results.md``, videos."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.config import resolve_device
    from tclewm_rl.threads import configure_threads

    if cfg.protocol == "swm":
        from tclewm_rl.planning.swm_protocol import evaluate_swm

        return evaluate_swm(cfg)
    configure_threads(cfg.threads)
    device = resolve_device(cfg.device)
    out = Path(cfg.out)
    if (out / "results.json").exists() and not (cfg.overwrite or cfg.resume):
        raise FileExistsError(
            f"{out} already holds results (results.json); pass --overwrite, --resume or another --out"
        )
    refuse_unfinished(out / RECORDS_NAME, cfg)
    tasks = checked_tasks(cfg)
    cost_transform, cost_info = None, {"cost": cfg.cost}
    if cfg.wm_checkpoint:
        wm, meta = load_world_model(cfg.wm_checkpoint, device=device)
        image_size, cameras, frame_skip = model_views(meta)
        cost_transform, cost_info = planning_cost(cfg, wm, meta)
    else:  # the baselines alone: no model, the benchmark's cameras
        from tclewm_rl.envs import suite_spec

        wm, image_size, cameras, frame_skip = None, cfg.image_size, tuple(suite_spec(cfg.suite).cameras), None
    out.mkdir(parents=True, exist_ok=True)
    settings = record_settings(cfg)
    done = read_records(out / RECORDS_NAME, settings) if cfg.resume else {}
    restart_records(out / RECORDS_NAME, settings, done.values())
    with (out / RECORDS_NAME).open("a") as log_file:
        results = _evaluate(cfg, out, tasks, wm, image_size, cameras, frame_skip, done, log_file, device,
                            cost_transform)  # fmt: skip
    return _with_cost_info(out, results, cost_info)


def planning_cost(cfg: PlanConfig, wm, meta: dict) -> tuple[torch.Tensor | None, dict]:
    """The planners' ``cost_transform`` for ``cfg.cost`` (``None`` for l2) and what to record of it."""
    if cfg.cost == "l2" or not any(m in PLANNERS for m in cfg.methods):
        return None, {"cost": cfg.cost}
    from tclewm_rl.planning.whitening import model_whitening

    w = model_whitening(meta, wm, frames=cfg.whiten_frames, seed=cfg.seed)
    info = {"cost": cfg.cost, **{k: v for k, v in w.items() if k != "W"}}
    return w["W"].to(next(wm.parameters()).device), info


def _with_cost_info(out: Path, results: dict, info: dict) -> dict:
    """``results`` with the planning cost's record, written back to ``results.json``."""
    results["planning_cost"] = info
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return results


def make_planners(cfg: PlanConfig, wm, horizon: int, cameras, cost_transform=None) -> dict[str, Any]:
    """The MPC actors of ``cfg.methods``' planners: ``mpc`` (``cfg.iterations``) and ``cem1`` (one
    iteration), the same horizon, candidates, elites and cost."""
    from tclewm_rl.planning.mpc import make_mpc_actor

    return {m: make_mpc_actor(wm, horizon=horizon, execute_blocks=cfg.execute_blocks or None,
                              optim_steps=1 if m == "cem1" else cfg.iterations, num_candidates=cfg.candidates,
                              top_k=cfg.top_k, cameras=cameras, compile=cfg.compile_planner,
                              workers=cfg.planner_workers, precision=cfg.planner_precision,
                              cost_transform=cost_transform)
            for m in PLANNERS if m in cfg.methods}  # fmt: skip


def _evaluate(cfg, out, tasks, wm, image_size, cameras, frame_skip, done, log_file, device,
              cost_transform=None) -> dict[str, Any]:  # fmt: skip
    """:func:`evaluate_goals`' loop over k, tasks, pairs and methods (``done``: the kept records)."""
    from tclewm_rl.collectors.video import write_video
    from tclewm_rl.config import machine_info
    from tclewm_rl.planning.goals import build_goal_pairs, make_baseline, make_goal_env, run_pair
    from tclewm_rl.progress import progress_bar

    t_start = time.perf_counter()
    results: dict[str, Any] = {"config": cfg.to_dict(), "machine": machine_info(device), "by_k": {}}
    videos: list[str] = []
    bar = progress_bar(total=len(cfg.ks) * len(tasks) * cfg.pairs_per_task, desc=f"plan {cfg.suite}",
                       unit="pair", disable=not cfg.progress)  # fmt: skip
    for k in cfg.ks:
        H = cfg.horizon or (max(1, math.ceil(k / frame_skip)) if frame_skip else 0)
        actors = make_planners(cfg, wm, H, cameras, cost_transform)
        actor = next(iter(actors.values()), None)  # any of them encodes the goal (one encoder)
        records: list[dict] = []
        counts = {"pairs": 0, "replays": 0, "too_short": 0, "solved_at_start": 0, "gripper_only": 0}
        t_k = time.perf_counter()
        for task in tasks:
            env = make_goal_env(cfg.suite, task, image_size=image_size, cameras=cameras)
            try:
                pairs, c = build_goal_pairs(cfg.suite, task, k=k, init_states=range(cfg.pairs_per_task),
                                            seed=cfg.seed, cameras=cameras, env=env)  # fmt: skip
                counts["replays"] += c["replays"]
                counts["too_short"] += c["too_short"]
                counts["pairs"] += len(pairs)
                bar.update(cfg.pairs_per_task - len(pairs))  # init states without a pair at this k
                for j, pair in enumerate(pairs):
                    goal_latent = None
                    kept = {m: done.get((k, task, pair.init_state, m)) for m in cfg.methods}
                    for m in cfg.methods:
                        check_claimed_pair(out / RECORDS_NAME, kept[m], pair.record())
                    if actor is not None and any(kept[m] is None for m in actors):
                        goal_latent = actor.encode(*(pair.goal_pixels[v][None] for v in cameras))[0]
                    solved0 = grip0 = None
                    for m in cfg.methods:
                        if kept[m] is not None:  # run before this resumed attempt: the same outcome
                            records.append(kept[m])
                            solved0, grip0 = kept[m]["solved_at_start"], kept[m].get("gripper_only", False)
                            if m == "mpc" and j < cfg.videos and kept[m].get("video"):
                                videos.append(kept[m]["video"])
                            continue
                        noise = cfg.seed * 1_000_003 + pair.init_state
                        if m in actors:
                            torch.manual_seed(noise)  # the planner draws from torch's global stream
                            policy = actors[m]
                        else:
                            policy = make_baseline(m, pair, seed=noise)
                        want_video = m == "mpc" and j < cfg.videos
                        t0 = time.perf_counter()
                        plans0 = actors[m].num_plans if m in actors else 0
                        res = run_pair(env, pair, policy, goal_latent=goal_latent, keep_frames=want_video)
                        rec = {**pair.record(), "method": m, "success": res["success"], "steps": res["steps"],
                               "solved_at_start": res["solved_at_start"],
                               "gripper_only": res["gripper_only"],
                               **{d: round(res[d], 4) for d in ("start_ee_dist", "start_object_dist",
                                                                "start_joint_dist")},
                               "wall_s": round(time.perf_counter() - t0, 3),
                               "plans": actors[m].num_plans - plans0 if m in actors else 0}  # fmt: skip
                        solved0, grip0 = res["solved_at_start"], res["gripper_only"]
                        if want_video:
                            rec["video"] = _video(out, write_video, pair, res, cameras, cfg.video_scale)
                            videos.append(rec["video"])
                        records.append(rec)
                        log_file.write(json.dumps(rec, default=str) + "\n")
                        log_file.flush()
                    counts["solved_at_start"] += int(bool(solved0))
                    counts["gripper_only"] += int(bool(grip0) and not solved0)
                    bar.update(1)
            finally:
                env.close()
            log.info(
                "k=%d %s: %d pairs", k, task, sum(r["task"] == task for r in records) // len(cfg.methods)
            )
        first = [r for r in records if r["method"] == cfg.methods[0] and not r["solved_at_start"]]
        results["by_k"][str(k)] = {
            "start_distance_median": {
                d: statistics.median(r[f"start_{d}_dist"] for r in first) if first else math.nan
                for d in ("ee", "object", "joint")
            },
            "horizon": H,
            "execute_blocks": cfg.execute_blocks or H,
            "counts": counts,
            "summary": _summary(records, cfg.methods),
            "summary_gripper_only": _summary(records, cfg.methods, gripper_only=True),
            "records": records,
            "wall_s": round(time.perf_counter() - t_k, 2),  # this attempt's (resumed pairs cost nothing)
            "planning_calls": sum(r.get("plans", 0) for r in records),
            "pair_seconds": round(sum(r["wall_s"] for r in records), 2),  # every pair, resumed or run
        }
    results["videos"] = videos
    results["wall_s"] = round(time.perf_counter() - t_start, 2)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (out / "results.md").write_text(_markdown(results))
    return results


RECORDS_NAME = "records.jsonl"
_RECORD_SETTINGS = ("suite", "ks", "methods", "horizon", "execute_blocks", "iterations", "candidates",
                    "top_k", "seed", "compile_planner", "planner_workers", "planner_precision",
                    "device", "cost", "whiten_frames")  # fmt: skip
# settings added after records were first written, with the value every record written before had:
# a records file without the field resumes as if it held this value
_SETTING_DEFAULTS = {"planner_precision": "fp32", "device": "cpu", "cost": "l2", "whiten_frames": 4096}


def checked_tasks(cfg: PlanConfig) -> list[str]:
    """``cfg.tasks`` (default: every task of ``cfg.suite``), each checked to be one of the suite's."""
    from tclewm_rl.envs import list_tasks

    suite_tasks = list_tasks(cfg.suite)  # an unknown suite lists the valid ones
    tasks = list(cfg.tasks or suite_tasks)
    unknown = [t for t in tasks if t not in suite_tasks]
    if unknown:
        raise ValueError(f"unknown tasks {unknown} for suite {cfg.suite!r}; available: {suite_tasks}")
    return tasks


def model_views(meta: dict, action_dim: int | None = None) -> tuple[int, tuple[str, ...], int]:
    """A world model's image size, cameras (its encoder's views, in order) and frame skip, from its
    checkpoint metadata (:func:`tclewm_rl.checkpoints.load_world_model`). The raw action's size is its
    action statistics' (the benchmark it was trained on); ``action_dim``, where given, is the size the
    caller's benchmark takes (``BenchmarkSpec.action_dim``), and a model of another size is refused."""
    enc = meta["model_config"]["encoder"]
    block = int(meta["model_config"]["predictor"]["action_dim"])
    stats = meta.get("action_stats") or {}
    own = len(stats["mean"]) if "mean" in stats else keys.ACTION_DIM
    if action_dim is not None and own != action_dim:
        raise ValueError(
            f"the world model was trained on {own}-D actions but this benchmark takes {action_dim}-D: "
            "pass a world model trained on this suite (examples/train_wm.py --suite ...)"
        )
    if block % own:
        raise ValueError(f"the world model's action block ({block} values) is not a multiple of its {own}-D "
                         "action")  # fmt: skip
    frame_skip = block // own
    return int(enc["image_size"]), tuple(enc["views"]), frame_skip


def record_settings(cfg: PlanConfig, fields: tuple[str, ...] = _RECORD_SETTINGS) -> dict[str, Any]:
    """What a record's outcome depends on: the settings ``fields``, and the world model by its bytes
    (a resumed run may find the same checkpoint under another path)."""
    from tclewm_rl.checkpoints import file_digest, resolve_checkpoint

    out = {f: getattr(cfg, f) for f in fields}
    if "device" in out:  # the kind that computed (a GPU's plans differ from the CPU's by rounding)
        from tclewm_rl.config import resolve_device

        out["device"] = resolve_device(cfg.device).type if cfg.wm_checkpoint else "cpu"  # baselines: no model
    out["wm_sha256"] = file_digest(resolve_checkpoint(cfg.wm_checkpoint)) if cfg.wm_checkpoint else None
    out["image_size"] = None if cfg.wm_checkpoint else cfg.image_size
    return json.loads(json.dumps(out))


def _pair_key(rec: dict) -> tuple:
    return int(rec["k"]), rec["task"], int(rec["init_state"]), rec["method"]


class OtherSettingsError(ValueError):
    """A records file holds an unfinished run of other settings (:func:`read_records`): ``path``, and
    ``changed``, each differing setting as ``(stored, this run's)``."""

    def __init__(self, path: Path, changed: dict[str, tuple], hint: str):
        self.path, self.changed = Path(path), dict(changed)
        diff = ", ".join(f"{f}: {a!r} there, {b!r} here" for f, (a, b) in self.changed.items())
        super().__init__(f"{path} holds the records of a run with other settings ({diff}); {hint}")


# what a kept goal-protocol record must hold (and of which type) before it stands in for a pair's run
GOAL_RECORD_SHAPE = {"k": int, "task": str, "init_state": int, "t0": int, "method": str,
                     "success": (bool, int), "solved_at_start": (bool, int), "steps": int,
                     "wall_s": (int, float)}  # fmt: skip
_DISTRUST_HINT = (
    "its records cannot be checked against this run's settings, so none is trusted: pass --overwrite to "
    "start over (or another --out)"
)


def refuse_unfinished(path: Path, cfg: Any) -> None:
    """Refuse to start in a folder holding the records ``path`` of a run that never finished (a killed
    run writes no results.json) unless ``cfg.resume`` (keep them) or ``cfg.overwrite`` (drop them)."""
    if path.exists() and not (cfg.overwrite or cfg.resume):
        raise FileExistsError(
            f"{path.parent} holds the records of an unfinished run ({path.name}); pass --resume to "
            "continue it, --overwrite to start over, or another --out"
        )


def check_claimed_pair(path: Path, rec: dict | None, pair: Mapping[str, Any]) -> None:
    """A kept record stands in for the run of ``pair`` only if it is that pair's: the same task, init
    state, t0 and k (a record of another run's pairs, copied in under these settings, is refused)."""
    if rec is None:
        return
    diff = {f: (rec.get(f), pair[f]) for f in ("task", "init_state", "t0", "k") if rec.get(f) != pair[f]}
    if diff:
        got = ", ".join(f"{f} {a!r} there, {b!r} in this run" for f, (a, b) in diff.items())
        raise UnreadableFileError(
            f"{path}: the {rec.get('method')} record of task {pair['task']!r}, init state "
            f"{pair['init_state']} is not of this run's pair ({got}); the file holds another run's "
            "records: pass --overwrite to start over"
        )


def read_records(
    path: Path, settings: dict, key=_pair_key, *, shape: Any = GOAL_RECORD_SHAPE
) -> dict[tuple, dict]:
    """The records of an unfinished run in ``path`` by ``key(record)`` (a goal pair's: k, task,
    init state, method). The file is trusted only when its first line is a settings line that parses
    and matches ``settings``; records of other settings are refused, and so is a file whose first
    line is missing or damaged (its records could be any run's). Every record must have ``shape``
    (:func:`~tclewm_rl.safe_io.check_shape`). Only a last line cut short by a kill (no newline after
    it) is dropped (its record is made again); any other damaged line is refused. A setting added
    since the file was written (``_SETTING_DEFAULTS``) is read there as its old value."""
    if not path.is_file():
        return {}
    data = path.read_bytes()
    if not data.strip():
        return {}
    lines = data.split(b"\n")
    cut_short = not data.endswith(b"\n")  # the last line was being written when the run was killed
    try:
        head = parse_json(lines[0], where=f"{path} line 1 (the settings line)", shape={"settings": dict})
    except UnreadableFileError as e:
        raise UnreadableFileError(f"{e}; {_DISTRUST_HINT}") from None
    stored = {**{f: v for f, v in _SETTING_DEFAULTS.items() if f in settings}, **head["settings"]}
    if stored != settings:
        changed = {f: (stored.get(f), settings.get(f)) for f in sorted({*stored, *settings})
                   if stored.get(f) != settings.get(f)}  # fmt: skip
        raise OtherSettingsError(
            path, changed, "pass --overwrite to start over, or the same settings to resume it"
        )
    out = {}
    for i, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        try:
            rec = parse_json(line, where=f"{path} line {i}", shape=shape)
        except UnreadableFileError as e:
            if cut_short and i == len(lines):
                continue
            raise UnreadableFileError(
                f"{e}; pass --overwrite to start over (or delete that line to run its pair again)"
            ) from None
        if "settings" in rec:
            raise UnreadableFileError(f"{path} line {i} is a second settings line; {_DISTRUST_HINT}")
        out[key(rec)] = rec
    return out


def restart_records(path: Path, settings: dict, records) -> None:
    """``path`` anew, atomically: the settings line, then ``records`` (those kept by a resumed
    run); each new record is appended as it finishes."""
    tmp = path.with_name(f".{path.name}.tmp")
    lines = [{"settings": settings}, *records]
    tmp.write_text("".join(json.dumps(r, default=str) + "\n" for r in lines))
    os.replace(tmp, path)


def _video(out: Path, write_video, pair, res, cameras, scale) -> str:
    frames = res["frames"]
    T = frames[cameras[0]].shape[0]
    views = [frames[c] for c in cameras] + [pair.goal_pixels[c][None].expand(T, -1, -1, -1) for c in cameras]
    flags = torch.zeros(T, dtype=torch.bool)
    if res["success"]:
        flags[-1] = True
    outcome = "success" if res["success"] else "fail"
    name = f"{pair.task}_k{pair.k}_init{pair.init_state:02d}_{outcome}.mp4"
    names = [*cameras, *(f"goal {c}" for c in cameras)]
    write_video(out / "videos" / name, views, flags, scale=scale, label=pair.task, view_names=names)
    return str(Path("videos") / name)
