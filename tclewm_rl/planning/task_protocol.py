"""The whole-task protocol: latent MPC follows the expert's subgoal images, every k steps, through
the evaluation collectors (the same fixed init states, seeds and workers as BC evaluation), and
succeeds by the task's own predicate.

For init state i the task's scripted expert is replayed once (seed
``derive_seed(seed, GOAL_STREAM, task_index, i)``, as in :mod:`~tclewm_rl.planning.goals`); its
frames at steps k, 2k, … and its last frame are the subgoals. At episode step t the MPC actor plans
towards subgoal ``min(t // k + 1, n)``: the expert's frame k steps ahead of where the expert was at
t, and its final frame once the replay has ended. The env is
:func:`~tclewm_rl.collectors.evaluate.make_eval_env` (success terminates the episode, as in LIBERO)
with the actor's primer appended, run by :func:`~tclewm_rl.collectors.demos.make_collector`.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import math
import os
import time
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from tclewm_rl import keys
from tclewm_rl.safe_io import read_json

log = logging.getLogger(__name__)

__all__ = [
    "SubgoalMPC",
    "compare_task_runs",
    "evaluate_task_protocol",
    "expert_subgoal_frames",
    "expert_subgoals",
    "run_task_protocol",
    "subgoal_index",
]


_REPLAYS: collections.OrderedDict[tuple, dict[str, Any]] = collections.OrderedDict()
_REPLAYS_KEPT = 8  # the last replays of this process (a few hundred kB each)


def expert_subgoal_frames(suite: str, task: str, init_state: int, *, k: int, seed: int, cameras,
                          image_size: int = 64, max_steps: int | None = None) -> dict[str, Any]:  # fmt: skip
    """The expert's replay from ``init_state``: its frames at steps k, 2k, … and its last frame
    (``{"frames": {camera: uint8 [n, 3, H, W]}, "success": bool, "steps": int}``).

    The replay stops at the task's success or after ``max_steps`` (default: the task's own limit),
    so an expert that fails still gives its last frame as the final subgoal.

    A replay is deterministic (a seeded expert from a fixed init state), so the process keeps its
    last few and returns the same (read-only) result for the same arguments: the whole-task runner
    asks for the replay the rollout's actor made (its record and video need it), and with one
    collector worker (the direct backend: one process) it no longer replays the expert twice."""
    key = (suite, task, int(init_state), int(k), int(seed), tuple(cameras), int(image_size),
           None if max_steps is None else int(max_steps))  # fmt: skip
    if key in _REPLAYS:
        _REPLAYS.move_to_end(key)
        return _REPLAYS[key]
    out = _replay_expert(*key)
    _REPLAYS[key] = out
    while len(_REPLAYS) > _REPLAYS_KEPT:
        _REPLAYS.popitem(last=False)
    return out


def _replay_expert(suite, task, init_state, k, seed, cameras, image_size, max_steps) -> dict[str, Any]:
    """:func:`expert_subgoal_frames` without the cache."""
    from tclewm_rl.collectors.evaluate import derive_seed
    from tclewm_rl.envs import episode_length, list_tasks, make_expert
    from tclewm_rl.planning.goals import GOAL_STREAM, make_goal_env

    limit = int(max_steps or episode_length(suite, task))
    env = make_goal_env(suite, task, image_size=image_size, cameras=cameras)
    frames, ended, t = [], False, 0
    try:
        s = derive_seed(seed, GOAL_STREAM, list_tasks(suite).index(task), int(init_state))
        expert = make_expert(env, seed=s)
        td = env.reset(init_state_index=int(init_state))
        for t in range(1, limit + 1):
            td = env.step(expert(td))
            nxt = td.get("next")
            ended = bool(nxt.get(keys.SUCCESS).any())
            if t % k == 0 or ended or t == limit:
                frames.append({c: nxt.get((keys.PIXELS, c)) for c in cameras})
            td = step_mdp(td)
            if ended:
                break
    finally:
        env.close()
    stacked = {c: torch.stack([f[c] for f in frames]) for c in cameras}
    return {"frames": stacked, "success": ended, "steps": t}


@torch.no_grad()
def expert_subgoals(suite: str, task: str, init_state: int, *, k: int, seed: int, encoder, cameras,
                    image_size: int = 64, max_steps: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip  # noqa: E501
    """The expert's subgoals from ``init_state``: latents [n, D] and agentview images [n, 3, H, W]
    of its frames at steps k, 2k, … and its last frame (:func:`expert_subgoal_frames`)."""
    rep = expert_subgoal_frames(suite, task, init_state, k=k, seed=seed, cameras=cameras,
                                image_size=image_size, max_steps=max_steps)  # fmt: skip
    f = rep["frames"]
    dev = next(encoder.parameters()).device  # the model's (a GPU's): the latents stay there
    z = encoder(*(f[c].to(dev) for c in cameras), return_tokens=False)
    return z, f[cameras[0]]


def subgoal_index(step: int, k: int, n: int) -> int:
    """The subgoal an episode plans towards at ``step``: the expert's frame at step
    (⌊step / k⌋ + 1)·k, i.e. index ⌊step / k⌋, and its last frame (index n − 1) after that.

    Examples:
        >>> [subgoal_index(t, 20, 3) for t in (0, 19, 20, 45, 100)]
        [0, 0, 1, 2, 2]
    """
    return min(int(step) // int(k), int(n) - 1)


class SubgoalMPC(TensorDictModuleBase):
    """Writes the current subgoal latent of the episode (from its ``eval_slot`` and ``step``), then
    runs the MPC actor. Subgoals are replayed once per init state, when first needed."""

    def __init__(self, actor, *, suite: str, task: str, k: int, seed: int, rollouts_per_task: int,
                 image_size: int, max_steps: int | None = None) -> None:  # fmt: skip
        super().__init__()
        self.actor, self.k = actor, int(k)
        self.spec = dict(suite=suite, task=task, seed=seed, image_size=image_size, max_steps=max_steps)
        self.rollouts = int(rollouts_per_task)
        self.subgoals: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.in_keys = [*actor.in_keys, "eval_slot", keys.STEP]
        self.out_keys = list(actor.out_keys)

    def subgoals_of(self, init_state: int):
        if init_state not in self.subgoals:
            self.subgoals[init_state] = expert_subgoals(
                init_state=init_state, k=self.k, encoder=self.actor.encoder, cameras=self.actor.cameras,
                **self.spec,
            )  # fmt: skip
        return self.subgoals[init_state]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from tclewm_rl.planning.latent_env import GOAL_LATENT

        slot = int(tensordict.get("eval_slot").reshape(-1)[0])
        z, _ = self.subgoals_of(slot % self.rollouts)
        t = int(tensordict.get(keys.STEP).reshape(-1)[0])
        tensordict.set(GOAL_LATENT, z[subgoal_index(t, self.k, len(z))].expand(*tensordict.batch_size, -1))
        return self.actor(tensordict)


def make_subgoal_actor(wm_checkpoint: str, suite: str, task: str, *, k: int, horizon: int, execute_blocks,
                       optim_steps: int, num_candidates: int, top_k: int, seed: int, task_index: int,
                       rollouts_per_task: int, image_size: int, max_steps: int | None = None,
                       threads: int = 0, compile: bool = False, planner_workers: int = 1,
                       planner_precision: str = "fp32", device: str = "cpu"):  # fmt: skip
    """Built in each collector worker: the world model's MPC actor behind subgoals and a seeder."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.collectors.evaluate import RolloutSeeder
    from tclewm_rl.planning.mpc import make_mpc_actor

    if threads:
        torch.set_num_threads(int(threads))
    wm, meta = load_world_model(wm_checkpoint, device=device)
    cameras = tuple(meta["model_config"]["encoder"]["views"])
    actor = make_mpc_actor(wm, horizon=horizon, execute_blocks=execute_blocks, optim_steps=optim_steps,
                           num_candidates=num_candidates, top_k=top_k, cameras=cameras, compile=compile,
                           workers=planner_workers, precision=planner_precision)  # fmt: skip
    sub = SubgoalMPC(actor, suite=suite, task=task, k=k, seed=seed, rollouts_per_task=rollouts_per_task,
                     image_size=image_size, max_steps=max_steps)  # fmt: skip
    # the planner draws from torch's global stream: each rollout reseeds it (RolloutSeeder)
    return RolloutSeeder(sub, torch.manual_seed, base_seed=seed, task_index=task_index,
                         rollouts_per_task=rollouts_per_task)  # fmt: skip


def _primed_env(actor_primer, **kw):
    from tclewm_rl.collectors.evaluate import make_eval_env

    env = make_eval_env(**kw)
    env.append_transform(actor_primer())
    return env


def evaluate_task_protocol(
    wm_checkpoint: str,
    suite: str,
    tasks: list[str],
    *,
    k: int = 20,
    horizon: int = 5,
    execute_blocks: int | None = None,
    optim_steps: int = 30,
    num_candidates: int = 300,
    top_k: int = 30,
    rollouts_per_task: int = 10,
    workers: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    threads: int = 0,
    compile: bool = False,
    planner_workers: int = 1,
    planner_precision: str = "fp32",
    device: str = "cpu",
    skip: Collection[tuple[str, int]] = (),
    on_episode: Callable[[dict, TensorDictBase], None] | None = None,
) -> dict[str, Any]:
    """Roll the subgoal-following MPC out from the first ``rollouts_per_task`` fixed evaluation init
    states of each task through the evaluation collector; success is the task's own predicate.

    Each rollout depends only on (world model, settings, task, init state): the planner is reseeded
    per rollout from the init state (:class:`RolloutSeeder`), so ``skip`` (``(task, init_state)``
    pairs run before) leaves every other rollout as it would be. ``on_episode(record, episode)`` is
    called as each rollout finishes (the runner writes its record and video).

    Returns ``{"tasks": {task: {"success", "rollouts"}}, "rollouts": [records]}`` (the rollouts run
    now, without the skipped ones). ``device``: where each worker's world model encodes and plans
    (the scenes stay on the CPU).
    """
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.collectors.demos import make_collector, split_rollout
    from tclewm_rl.collectors.evaluate import ENV_STREAM, NOISE_STREAM, derive_seed
    from tclewm_rl.envs import list_tasks
    from tclewm_rl.planning.mpc import make_mpc_actor

    wm, meta = load_world_model(wm_checkpoint)
    enc = meta["model_config"]["encoder"]
    image_size, cameras = int(enc["image_size"]), tuple(enc["views"])
    probe = make_mpc_actor(wm, horizon=horizon, execute_blocks=execute_blocks, optim_steps=1,
                           num_candidates=2, top_k=2, cameras=cameras)  # fmt: skip
    primer = probe.make_tensordict_primer
    suite_tasks = list_tasks(suite)
    skip = {(t, int(i)) for t, i in skip}
    records: list[dict] = []
    R = rollouts_per_task
    for task in tasks:
        tid = suite_tasks.index(task)
        slots = [s for s in range(R) if (task, s) not in skip]
        if not slots:
            continue
        nw = min(workers, len(slots))
        env_fns = [
            functools.partial(_primed_env, primer, suite=suite, task=task, slots=slots[w::nw], num_states=R,
                              image_size=image_size, cameras=cameras, max_steps=max_steps,
                              seed=derive_seed(seed, ENV_STREAM, tid, w))
            for w in range(nw)
        ]  # fmt: skip
        factory = functools.partial(
            make_subgoal_actor, wm_checkpoint, suite, task, k=k, horizon=horizon,
            execute_blocks=execute_blocks, optim_steps=optim_steps, num_candidates=num_candidates,
            top_k=top_k, seed=seed, task_index=tid, rollouts_per_task=R, image_size=image_size,
            max_steps=max_steps, threads=threads, compile=compile, planner_workers=planner_workers,
            planner_precision=planner_precision, device=device,
        )  # fmt: skip
        collector = make_collector(env_fns, factory, backend="direct" if nw == 1 else "process",
                                   frames_per_batch=64, trajs_per_batch=nw)  # fmt: skip
        pending = set(slots)
        try:
            for batch in collector:
                for ep in split_rollout(batch):
                    slot = int(ep.get("eval_slot").reshape(-1)[0])
                    if slot not in pending:
                        continue
                    pending.discard(slot)
                    rec = {"task": task, "init_state": slot,
                           "success": bool(ep.get(("next", keys.SUCCESS)).any()), "steps": ep.shape[0],
                           "noise_seed": derive_seed(seed, NOISE_STREAM, tid, 0, slot),
                           # where the gripper ended: tells two runs of the same rollout apart
                           "final_ee_pos": [round(float(v), 5)
                                            for v in ep.get(("next", *keys.EE_POS))[-1]]}  # fmt: skip
                    records.append(rec)
                    if on_episode is not None:
                        on_episode(rec, ep)
                if not pending:
                    break
        finally:
            collector.shutdown()
        log.info(
            "task protocol %s: %d of %d", task, sum(r["success"] for r in records if r["task"] == task),
            len(slots),
        )  # fmt: skip
    per_task = {
        t: {"success": sum(r["success"] for r in rs) / len(rs), "rollouts": len(rs)}
        for t in tasks
        if (rs := [r for r in records if r["task"] == t])
    }
    return {"tasks": per_task, "rollouts": records}


# ----------------------------------------------------------------------------------------------
# examples/plan.py --protocol task: files, resumption, videos, the report
# ----------------------------------------------------------------------------------------------
TASK_RECORDS_NAME = "task_records.jsonl"
_TASK_SETTINGS = ("suite", "ks", "horizon", "execute_blocks", "iterations", "candidates", "top_k",
                  "seed", "max_steps", "compile_planner", "planner_workers", "planner_precision",
                  "device")  # fmt: skip


# what a kept whole-task record must hold before it stands in for a rollout (read_records checks it)
TASK_RECORD_SHAPE = {"task": str, "init_state": int, "success": (bool, int), "steps": int, "plans": int,
                     "expert_success": (bool, int, float)}  # fmt: skip


def _rollout_key(rec: dict) -> tuple[str, int]:
    return rec["task"], int(rec["init_state"])


def _task_video(out: Path, ep: TensorDictBase, rec: dict, subgoals: dict, cameras, k: int, scale: int) -> str:
    """Both views of the rollout with the subgoal the planner was given beside them, frame by frame."""
    from tclewm_rl.collectors.video import episode_frames, write_video

    views, flags = episode_frames(ep, cameras)
    goal_frames = subgoals["frames"][cameras[0]]  # [n, 3, H, W]
    n, T = goal_frames.shape[0], views[0].shape[0]
    idx = torch.tensor([subgoal_index(min(t, T - 2), k, n) for t in range(T)])
    outcome = "success" if rec["success"] else "fail"
    name = f"{rec['task']}_init{rec['init_state']:02d}_{outcome}.mp4"
    write_video(
        out / "videos" / name,
        [*views, goal_frames[idx]],
        flags,
        scale=scale,
        label=rec["task"],
        view_names=[*cameras, f"subgoal {cameras[0]}"],
    )
    return str(Path("videos") / name)


def _task_summary(records: list[dict], tasks: list[str]) -> dict[str, Any]:
    from tclewm_rl.planning.protocol import wilson_interval

    per_task = {}
    for t in tasks:
        rs = [r for r in records if r["task"] == t]
        s = sum(r["success"] for r in rs)
        expert = sum(r["expert_success"] for r in rs) / len(rs) if rs else math.nan
        per_task[t] = {"rollouts": len(rs), "successes": s, "success": s / len(rs) if rs else math.nan,
                       "ci95": list(wilson_interval(s, len(rs))), "expert_success": expert}  # fmt: skip
    s, n = sum(r["success"] for r in records), len(records)
    rates = [v["success"] for v in per_task.values() if v["rollouts"]]
    overall = {"rollouts": n, "successes": s, "success": s / n if n else math.nan,
               "ci95": list(wilson_interval(s, n)),
               "task_mean": sum(rates) / len(rates) if rates else math.nan,
               "expert_success": sum(r["expert_success"] for r in records) / n if n else math.nan,
               "plans": sum(r["plans"] for r in records),
               "steps": sum(r["steps"] for r in records)}  # fmt: skip
    return {"tasks": per_task, "overall": overall}


def _task_markdown(results: dict) -> str:
    c = results["config"]
    o = results["overall"]
    lo, hi = o["ci95"]
    lines = [
        f"# Whole-task protocol: {c['suite']} ({c['wm_checkpoint']})",
        "",
        f"Latent MPC follows the expert's subgoal images every k = {results['k']} steps (horizon "
        f"{results['horizon']} blocks, CEM {c['candidates']} × {c['iterations']}, top {c['top_k']}); "
        "success is the task's own predicate, from the fixed evaluation init states "
        f"0..{c['rollouts_per_task'] - 1}. One world model: the intervals are over rollouts only (Wilson), "
        "with no training-seed spread.",
        "",
        "| task | success | 95 % CI (Wilson, rollouts only) | rollouts | expert replay success |",
        "| --- | --- | --- | --- | --- |",
    ]
    for t, v in results["tasks"].items():
        a, b = v["ci95"]
        lines.append(f"| {t} | {100 * v['success']:.1f} % | [{100 * a:.1f}, {100 * b:.1f}] | "
                     f"{v['rollouts']} | {100 * v['expert_success']:.0f} % |")  # fmt: skip
    lines.append(f"| **all** | **{100 * o['success']:.1f} %** | [{100 * lo:.1f}, {100 * hi:.1f}] | "
                 f"{o['rollouts']} | {100 * o['expert_success']:.0f} % |")  # fmt: skip
    lines += ["", f"{o['plans']} planning calls (one every {results['execute_blocks']} blocks) over "
              f"{o['steps']} env steps; wall {results['wall_s']:.0f} s (this attempt's).", ""]  # fmt: skip
    return "\n".join(lines)


def run_task_protocol(cfg) -> dict[str, Any]:
    """``examples/plan.py --protocol task``: the whole-task protocol for a
    :class:`~tclewm_rl.planning.protocol.PlanConfig`; writes ``results.json``, ``results.md``,
    ``task_records.jsonl`` (each rollout's record as it finishes: ``resume`` runs only the rollouts
    it lacks) and ``videos/`` (the first ``videos`` rollouts per task, the subgoal beside them)."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.config import machine_info, resolve_device
    from tclewm_rl.planning.protocol import (
        checked_tasks,
        model_views,
        read_records,
        record_settings,
        refuse_unfinished,
        restart_records,
    )
    from tclewm_rl.threads import configure_threads

    threads = configure_threads(cfg.threads)
    device = str(resolve_device(cfg.device))
    if cfg.workers > 1 and device != "cpu":
        raise ValueError(
            f"--protocol task with --workers {cfg.workers} plans in each collector worker process, on the "
            f"CPU only (not on {device}); pass --workers 1 to plan on {device}, or --device cpu"
        )
    out = Path(cfg.out)
    if (out / "results.json").exists() and not (cfg.overwrite or cfg.resume):
        raise FileExistsError(
            f"{out} already holds results (results.json); pass --overwrite, --resume or another --out"
        )
    refuse_unfinished(out / TASK_RECORDS_NAME, cfg)
    tasks = checked_tasks(cfg)
    _, meta = load_world_model(cfg.wm_checkpoint)
    image_size, cameras, frame_skip = model_views(meta)
    (k,) = cfg.ks
    H = cfg.horizon or max(1, math.ceil(k / frame_skip))
    R = cfg.execute_blocks or H
    out.mkdir(parents=True, exist_ok=True)
    # what a rollout depends on: not the rollouts per task, nor the workers (its init state alone)
    settings = {**record_settings(cfg, _TASK_SETTINGS), "protocol": "task"}
    path = out / TASK_RECORDS_NAME
    kept = read_records(path, settings, key=_rollout_key, shape=TASK_RECORD_SHAPE) if cfg.resume else {}
    # every kept record stays in the file (a run of fewer tasks or init states loses none); these
    # tasks' first N init states are this run's
    done = {key: r for key, r in kept.items() if key[0] in tasks and key[1] < cfg.rollouts_per_task}
    restart_records(path, settings, kept.values())
    replays: dict[tuple[str, int], dict] = {}

    def replay(task: str, i: int) -> dict:
        if (task, i) not in replays:
            replays[(task, i)] = expert_subgoal_frames(
                cfg.suite, task, i, k=k, seed=cfg.seed, cameras=cameras, image_size=image_size,
                max_steps=cfg.max_steps or None,
            )  # fmt: skip
        return replays[(task, i)]

    t0 = time.perf_counter()
    with path.open("a") as log_file:

        def on_episode(rec: dict, ep: TensorDictBase) -> None:
            rep = replay(rec["task"], rec["init_state"])
            # a plan at the episode's first step and every R blocks after it (the queue runs out)
            rec |= {"plans": -(-rec["steps"] // (R * frame_skip)), "expert_success": rep["success"],
                    "expert_steps": rep["steps"],
                    "subgoals": int(rep["frames"][cameras[0]].shape[0])}  # fmt: skip
            if rec["init_state"] < cfg.videos:
                rec["video"] = _task_video(out, ep, rec, rep, cameras, k, cfg.video_scale)
            replays.pop((rec["task"], rec["init_state"]), None)
            log_file.write(json.dumps(rec) + "\n")
            log_file.flush()

        res = evaluate_task_protocol(
            cfg.wm_checkpoint, cfg.suite, tasks, k=k, horizon=H, execute_blocks=cfg.execute_blocks or None,
            optim_steps=cfg.iterations, num_candidates=cfg.candidates, top_k=cfg.top_k,
            rollouts_per_task=cfg.rollouts_per_task, workers=cfg.workers, max_steps=cfg.max_steps or None,
            seed=cfg.seed, threads=threads if cfg.workers > 1 else 0, compile=cfg.compile_planner,
            planner_workers=cfg.planner_workers, planner_precision=cfg.planner_precision, device=device,
            skip=set(done),
            on_episode=on_episode,
        )  # fmt: skip
    records = [*done.values(), *res["rollouts"]]
    records.sort(key=lambda r: (tasks.index(r["task"]), r["init_state"]))
    results = {"config": cfg.to_dict(), "machine": machine_info(device), "protocol": "task", "k": k,
               "horizon": H, "execute_blocks": R, **_task_summary(records, tasks),
               "rollouts": records, "videos": [r["video"] for r in records if r.get("video")],
               "resumed_rollouts": len(done), "wall_s": round(time.perf_counter() - t0, 2)}  # fmt: skip
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (out / "results.md").write_text(_task_markdown(results))
    return results


_MUST_MATCH = ("suite", "ks", "horizon", "execute_blocks", "iterations", "candidates", "top_k", "seed",
               "max_steps")  # fmt: skip


def compare_task_runs(a: dict | str | os.PathLike, b: dict | str | os.PathLike, *, labels=("a", "b")) -> dict:
    """Δ = success(a) − success(b) of two whole-task runs (``results.json`` dicts or their folders)
    on the same tasks, init states and settings, from :func:`tclewm_rl.analysis.stats.compare_arms`
    with the tasks as the cells of one stratum. With one world model per run that is the
    ``"rollouts only"`` interval and test: these two models, not their methods' seed spread.

    Returns ``{"labels", "tasks": {task: {label: success}}, "success": {label: rate}, "delta"}``
    (``delta``: compare_arms' average entry with its ``method``) and ``"markdown"``.
    """
    from tclewm_rl.analysis.stats import Arm, compare_arms

    runs = []
    for r in (a, b):
        if not isinstance(r, dict):
            path = Path(r) / "results.json" if Path(r).is_dir() else Path(r)
            if not path.is_file():
                raise FileNotFoundError(f"{r}: no results.json of examples/plan.py --protocol task")
            r = read_json(path, shape={"config": dict, "rollouts": [{"task": str, "init_state": int}]},
                          what="whole-task results")  # fmt: skip
        if r.get("protocol") != "task":
            raise ValueError("compare_task_runs takes results of examples/plan.py --protocol task")
        runs.append(r)
    ra, rb = runs
    differ = [f for f in _MUST_MATCH if ra["config"].get(f) != rb["config"].get(f)]
    cells = [sorted((x["task"], x["init_state"]) for x in r["rollouts"]) for r in runs]
    if differ or cells[0] != cells[1]:
        what = f"settings {differ}" if differ else "tasks or init states"
        raise ValueError(f"the two runs differ in their {what}; compare runs of the same protocol")
    tasks = list(dict.fromkeys(x["task"] for x in ra["rollouts"]))

    def counts(r):
        s = [sum(x["success"] for x in r["rollouts"] if x["task"] == t) for t in tasks]
        n = [sum(1 for x in r["rollouts"] if x["task"] == t) for t in tasks]
        return s, n

    (sa, na), (sb, nb) = counts(ra), counts(rb)
    res = compare_arms(Arm.from_counts([[sa]], [[na]]), Arm.from_counts([[sb]], [[nb]]))
    la, lb = labels
    per_task = {t: {la: sa[i] / na[i], lb: sb[i] / nb[i]} for i, t in enumerate(tasks)}
    rate = {la: sum(sa) / sum(na), lb: sum(sb) / sum(nb)}
    d = res["avg"]
    lines = [f"| task | {la} | {lb} | Δ ({la} − {lb}) |", "| --- | --- | --- | --- |"]
    for t, v in per_task.items():
        lines.append(f"| {t} | {100 * v[la]:.0f} % | {100 * v[lb]:.0f} % | {100 * (v[la] - v[lb]):+.0f} |")
    lo, hi = d["ci"]
    lines += [
        f"| **all** ({sum(na)} rollouts each) | **{100 * rate[la]:.1f} %** | **{100 * rate[lb]:.1f} %** | "
        f"**{100 * d['delta']:+.1f}** [{100 * lo:+.1f}, {100 * hi:+.1f}], p = {d['p']:.3g} ({d['method']}) |",
    ]
    return {"labels": list(labels), "tasks": per_task, "success": rate, "delta": d,
            "method_text": res["method_text"], "markdown": "\n".join(lines) + "\n"}  # fmt: skip
