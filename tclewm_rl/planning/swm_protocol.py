"""stable-worldmodel's goal protocol (LeWM's DeepMind Control Reacher evaluation) for benchmarks whose
privileged state holds the joint angles (``("privileged", "qpos")``) and whose envs restore a recorded
state (``env.reset(state=...)``): ``examples/plan.py --suite dmc`` (``--protocol swm``).

The protocol (stable-worldmodel ``scripts/plan/config/reacher.yaml`` and ``custom_tasks/reacher.py``;
le-wm ``eval.py``), fixed before any result:

- start and goal from held-out data episodes, never training ones: for each pair i, the benchmark's
  data policy (its ``make_expert``, a seeded random policy for dmc) runs from the fixed evaluation
  init state i (training data start from the envs' random resets) with the seed
  ``derive_seed(seed, SWM_STREAM, task_index, i)``; the start step t0 is drawn uniformly from
  ``[0, L - k - 1]`` (stable-worldmodel's ``max_start_idx = length - goal_offset - 1``) with a generator
  of the same seed, L the benchmark's episode length;
- the goal is the episode's state k = 25 env steps after the start (its joint angles, and its image
  for the planner); the start is the episode's recorded physics state at t0, set exactly
  (``reset(state=...)``), as stable-worldmodel's ``set_state(qpos, qvel)``;
- the budget is 2k = 50 env steps; success, checked after every step: every joint within
  :data:`QPOS_THRESHOLD` = 0.05 rad of the goal's (``|qpos - goal| < 0.05`` elementwise, unwrapped, as
  ``ReacherQPosMatchTask.get_termination``); pairs that already succeed at the start are counted and
  left out;
- the planner: CEM 300 samples / 30 iterations / top 30 over horizon 5 blocks of frame skip 5 actions,
  the whole plan executed before replanning (receding horizon 5): ``PlanConfig``'s defaults with
  ``k = 25`` and the model's frame skip.

Baselines on the same pairs: ``noop`` (zero action), ``random`` (uniform in the box, seeded per pair)
and ``replay`` (the episode's own k actions from the restored start, open loop, then zero: it checks the
state restoration and the success test, and must succeed on >= 95 % of the pairs).

Outputs as :func:`tclewm_rl.planning.protocol.evaluate_goals` (``results.json``, ``results.md``,
``records.jsonl`` with ``--resume``, ``videos/`` of the MPC rollouts, the goal's image beside them).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from tclewm_rl import keys
from tclewm_rl.planning.goals import GoalPair

log = logging.getLogger(__name__)

__all__ = ["GOAL_OFFSET", "QPOS_THRESHOLD", "SWM_STREAM", "StatePair", "build_state_pairs", "qpos_match",
           "run_state_pair", "evaluate_swm"]  # fmt: skip

SWM_STREAM = 3  # derive_seed stream of the held-out data episodes (evaluation 0, 1; expert goals 2)
GOAL_OFFSET = 25  # env steps from start to goal (stable-worldmodel goal_offset_steps)
QPOS_THRESHOLD = 0.05  # rad, every joint (stable-worldmodel's since 2026-03-16; 0.1 before)
QPOS = (keys.PRIVILEGED, "qpos")


@dataclasses.dataclass
class StatePair(GoalPair):
    """A start/goal pair of a held-out data episode: :class:`GoalPair` (``actions`` [t0 + k, A] the data
    policy's, ``goal_scene = {"qpos": [nq]}``) and the recorded physics state at the start."""

    start_state: dict[str, torch.Tensor]  # the env's privileged entries at t0 (reset(state=...))


def qpos_match(qpos, goal, threshold: float = QPOS_THRESHOLD) -> bool:
    """stable-worldmodel's ``qpos_match`` success: every joint strictly within ``threshold`` of the goal.

    Examples:
        >>> qpos_match([0.0, 1.0], [0.04, 0.96]), qpos_match([0.0, 1.0], [0.06, 1.0])
        (True, False)
    """
    diff = np.abs(np.asarray(qpos, dtype=np.float64) - np.asarray(goal, dtype=np.float64))
    return bool(np.all(diff < threshold))


def _qpos(td) -> np.ndarray:
    return td.get(QPOS).double().cpu().numpy()


def build_state_pairs(
    bench, task: str, *, k: int = GOAL_OFFSET, init_states, seed: int = 0, env, cameras=None
) -> tuple[list[StatePair], dict[str, int]]:
    """Start/goal pairs of ``bench``'s ``task`` (module docstring), one per fixed init state, run in
    ``env`` (the one the pairs will be evaluated in). Returns ``(pairs, {"replays", "too_short"})``."""
    from tclewm_rl.collectors.evaluate import derive_seed

    L = bench.episode_length(task)
    if not 1 <= k < L:
        raise ValueError(f"{k=} must be in [1, {L}) env steps (the episode length of {task})")
    tid = bench.task_id(task)
    cameras = tuple(bench.spec.cameras if cameras is None else cameras)
    pairs = []
    for i in init_states:
        s = derive_seed(seed, SWM_STREAM, tid, int(i))
        t0 = int(np.random.default_rng(s).integers(0, L - k))  # [0, L - k - 1]
        policy = bench.make_expert(env, seed=s)
        td = env.reset(init_state_index=int(i))
        actions, start = [], None
        for t in range(t0 + k):  # the episode up to its goal: the rest of it decides nothing here
            if t == t0:
                start = td.get(keys.PRIVILEGED).clone()
            td = policy(td)
            actions.append(td.get(keys.ACTION).clone())
            td = step_mdp(env.step(td))
        if start is None:  # t0 == t0 + k cannot happen (k >= 1); kept for a clear failure
            raise RuntimeError(f"no start state recorded for {task} pair {i}")
        goal_pixels = {c: td.get((keys.PIXELS, c)).clone() for c in cameras}
        pairs.append(StatePair(bench.spec.name, task, int(i), t0, k, torch.stack(actions), goal_pixels,
                               {"qpos": _qpos(td)}, L, start))  # fmt: skip
    return pairs, {"replays": len(pairs), "too_short": 0}


def run_state_pair(
    env,
    pair: StatePair,
    policy,
    *,
    budget: int | None = None,
    threshold: float = QPOS_THRESHOLD,
    goal_latent: torch.Tensor | None = None,
    keep_frames: bool = False,
) -> dict[str, Any]:
    """Set the pair's start state, then run ``policy`` for ``budget`` steps (default 2k), testing the
    joint angles against the goal's after every step. Returns ``{"solved_at_start",
    "start_joint_dist" (the largest joint difference, rad), "success", "steps", "frames"?}``."""
    from tclewm_rl.planning.latent_env import GOAL_LATENT

    budget = 2 * pair.k if budget is None else int(budget)
    goal = pair.goal_scene["qpos"]
    td = env.reset(state=pair.start_state)
    q0 = _qpos(td)
    out: dict[str, Any] = {
        "solved_at_start": qpos_match(q0, goal, threshold),
        "start_joint_dist": float(np.abs(q0 - goal).max()),
    }
    cameras = list(pair.goal_pixels)
    frames = {c: [td.get((keys.PIXELS, c)).clone()] for c in cameras} if keep_frames else None
    success, steps = False, budget
    for t in range(budget):
        td.set(keys.IS_INIT, torch.tensor([t == 0]))
        if goal_latent is not None:
            td.set(GOAL_LATENT, goal_latent)
        td = env.step(policy(td))
        if frames is not None:
            for c in cameras:
                frames[c].append(td.get(("next", keys.PIXELS, c)).clone())
        td = step_mdp(td, keep_other=True)
        if qpos_match(_qpos(td), goal, threshold):
            success, steps = True, t + 1
            break
    out.update(success=success, steps=steps)
    if frames is not None:
        out["frames"] = {c: torch.stack(v) for c, v in frames.items()}
    return out


def _markdown(results: dict) -> str:
    cfg = results["config"]
    lines = [f"# stable-worldmodel goal protocol: {cfg['suite']} ({cfg['wm_checkpoint'] or 'baselines'})", ""]
    for k, block in results["by_k"].items():
        c = block["counts"]
        plan = f", horizon {block['horizon']} blocks of {block['frame_skip']}" if block["horizon"] else ""
        lines += [
            f"## goal {k} steps ahead (budget {block['budget']} steps{plan}; every joint within "
            f"{block['threshold']} rad)",
            "",
            f"{c['pairs']} pairs from held-out data episodes; {c['solved_at_start']} already solved at the "
            f"start, left out. Median largest joint difference of the others' start from the goal: "
            f"{block['start_distance_median']['joint']:.3f} rad.",
            "",
            "| method | success | 95 % CI (Wilson) | pairs |",
            "| --- | --- | --- | --- |",
        ]
        for m, s in block["summary"].items():
            lo, hi = s["ci95"]
            row = f"| {m} | {100 * s['success']:.1f} % | [{100 * lo:.1f}, {100 * hi:.1f}] | {s['pairs']} |"
            lines.append(row)
        lines.append("")
    return "\n".join(lines)


def evaluate_swm(cfg) -> dict[str, Any]:
    """Run the protocol for a :class:`~tclewm_rl.planning.protocol.PlanConfig` (``protocol="swm"``)."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.config import resolve_device
    from tclewm_rl.envs.benchmark import get_benchmark
    from tclewm_rl.planning.protocol import (
        RECORDS_NAME,
        _with_cost_info,
        model_views,
        planning_cost,
        read_records,
        record_settings,
        refuse_unfinished,
        restart_records,
    )
    from tclewm_rl.threads import configure_threads

    configure_threads(cfg.threads)
    device = resolve_device(cfg.device)
    bench = get_benchmark(cfg.suite)
    out = Path(cfg.out)
    if (out / "results.json").exists() and not (cfg.overwrite or cfg.resume):
        raise FileExistsError(
            f"{out} already holds results (results.json); pass --overwrite, --resume or another --out"
        )
    refuse_unfinished(out / RECORDS_NAME, cfg)
    tasks = list(cfg.tasks or bench.list_tasks())
    for t in tasks:
        bench.task_id(t)  # an unknown task lists the valid ones
    if cfg.pairs_per_task > bench.spec.n_init_states:
        raise ValueError(f"pairs_per_task={cfg.pairs_per_task}: {cfg.suite} has {bench.spec.n_init_states} "
                         "fixed evaluation init states, one pair each")  # fmt: skip
    if cfg.wm_checkpoint:
        wm, meta = load_world_model(cfg.wm_checkpoint, device=device)
        image_size, cameras, frame_skip = model_views(meta, bench.spec.action_dim)
        cost_transform, cost_info = planning_cost(cfg, wm, meta)
        if not set(cameras) <= set(bench.spec.cameras):
            raise ValueError(
                f"the world model sees {list(cameras)} but {cfg.suite} renders {list(bench.spec.cameras)}: "
                "pass a world model trained on this suite"
            )
    else:
        wm, image_size, cameras, frame_skip = None, cfg.image_size, tuple(bench.spec.cameras), None
        cost_transform, cost_info = None, {"cost": cfg.cost}
    out.mkdir(parents=True, exist_ok=True)
    settings = {**record_settings(cfg), "protocol": "swm"}
    done = read_records(out / RECORDS_NAME, settings) if cfg.resume else {}
    restart_records(out / RECORDS_NAME, settings, done.values())
    with (out / RECORDS_NAME).open("a") as log_file:
        views = (image_size, cameras, frame_skip, cost_transform)
        results = _evaluate(cfg, bench, out, tasks, wm, views, done, log_file, device)
    return _with_cost_info(out, results, cost_info)


def _evaluate(cfg, bench, out, tasks, wm, views, done, log_file, device):
    image_size, cameras, frame_skip, cost_transform = views
    from tclewm_rl.collectors.video import write_video
    from tclewm_rl.config import machine_info
    from tclewm_rl.planning.goals import make_baseline
    from tclewm_rl.planning.protocol import _summary, _video, make_planners

    t_start = time.perf_counter()
    results: dict[str, Any] = {"config": cfg.to_dict(), "protocol": "swm", "machine": machine_info(device),
                               "by_k": {}}  # fmt: skip
    videos: list[str] = []
    frame_skip_used = frame_skip or bench.spec.frame_skip
    for k in cfg.ks:
        H = cfg.horizon or max(1, math.ceil(k / frame_skip_used))
        actors = make_planners(cfg, wm, H, cameras, cost_transform)
        actor = next(iter(actors.values()), None)  # any of them encodes the goal (one encoder)
        records: list[dict] = []
        counts = {"pairs": 0, "replays": 0, "too_short": 0, "solved_at_start": 0}
        t_k = time.perf_counter()
        for task in tasks:
            # the protocol's own episode ends: no truncation inside a pair, no end on the task's success
            env = bench.make_env(task, image_size=image_size, cameras=cameras, seed=cfg.seed,
                                 max_steps=10_000, terminate_on_success=False)  # fmt: skip
            try:
                pairs, c = build_state_pairs(bench, task, k=k, init_states=range(cfg.pairs_per_task),
                                             seed=cfg.seed, env=env, cameras=cameras)  # fmt: skip
                counts["replays"] += c["replays"]
                counts["pairs"] += len(pairs)
                for j, pair in enumerate(pairs):
                    kept = {m: done.get((k, task, pair.init_state, m)) for m in cfg.methods}
                    goal_latent = None
                    if actor is not None and any(kept[m] is None for m in actors):
                        goal_latent = actor.encode(*(pair.goal_pixels[v][None] for v in cameras))[0]
                    solved0 = None
                    for m in cfg.methods:
                        if kept[m] is not None:
                            records.append(kept[m])
                            solved0 = kept[m]["solved_at_start"]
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
                        t0, plans0 = time.perf_counter(), actors[m].num_plans if m in actors else 0
                        res = run_state_pair(env, pair, policy, goal_latent=goal_latent,
                                             keep_frames=want_video)  # fmt: skip
                        rec = {**pair.record(), "method": m, "success": res["success"], "steps": res["steps"],
                               "solved_at_start": res["solved_at_start"],
                               "start_joint_dist": round(res["start_joint_dist"], 5),
                               "wall_s": round(time.perf_counter() - t0, 3),
                               "plans": actors[m].num_plans - plans0 if m in actors else 0}  # fmt: skip
                        solved0 = res["solved_at_start"]
                        if want_video:
                            rec["video"] = _video(out, write_video, pair, res, cameras, cfg.video_scale)
                            videos.append(rec["video"])
                        records.append(rec)
                        log_file.write(json.dumps(rec, default=str) + "\n")
                        log_file.flush()
                    counts["solved_at_start"] += int(bool(solved0))
            finally:
                env.close()
            log.info("k=%d %s: %d pairs", k, task, len(pairs))
        first = [r for r in records if r["method"] == cfg.methods[0] and not r["solved_at_start"]]
        results["by_k"][str(k)] = {
            "start_distance_median": {
                "joint": statistics.median(r["start_joint_dist"] for r in first) if first else math.nan
            },
            "budget": 2 * k,
            "threshold": QPOS_THRESHOLD,
            "horizon": H if actor is not None else 0,
            "frame_skip": frame_skip_used,
            "execute_blocks": cfg.execute_blocks or H,
            "counts": counts,
            "summary": _summary(records, cfg.methods),
            "records": records,
            "wall_s": round(time.perf_counter() - t_k, 2),
            "planning_calls": sum(r.get("plans", 0) for r in records),
            "pair_seconds": round(sum(r["wall_s"] for r in records), 2),
        }
    results["videos"] = videos
    results["wall_s"] = round(time.perf_counter() - t_start, 2)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (out / "results.md").write_text(_markdown(results))
    return results
