"""The budget pilot of the Raw-vs-TC comparison: at which budget does a trained encoder matter?

For each budget (demonstrations per task, world-model steps, BC steps) of a ladder, on one suite
(``spatial`` by default), the pilot trains ONE method's world model (``--method``, fixed in advance
and recorded; the default ``tc`` was chosen before any TC-vs-Raw policy result of the decisive
comparison existed) and BC on its frozen encoder, and BC on a random frozen encoder of the same
architecture, evaluates both in closed loop (>= 200 rollouts each by default), and reports the
success of each with a 95 % CI, Δ(trained − random) with a bootstrap 95 % CI, Fisher's exact
two-sided p, and two cheap proxies: the BC validation action error and the held-out linear
decodability of the task's object poses (from z and from the visual tokens, both encoders). With one
training seed per arm these statistics are *rollouts only* (``"statistics": "rollouts only"`` in
every row, and so labelled in ``pilot.md``): they test these two policies' rollouts, not the
methods, since no seed-to-seed variance can be estimated from one seed
(:mod:`tclewm_rl.analysis.stats`).

It then writes ``budget.json``: the first budget of the ladder (order them by cost) at which the
trained encoder beats the random one with p < ``alpha``, or, when none does, the budget with the
largest Δ, marked ``"significant": false``. ``examples/compare.py --preset decisive --budget
DIR/budget.json`` reads it. The pilot never trains the other method, so its choice cannot depend on
a TC-vs-Raw result.

Every step is a stage of the comparison's content-addressed cache
(:mod:`tclewm_rl.experiments.stages`: the same ``collect``, ``wm``, ``bc`` and ``eval`` stages, plus an
``objpose`` stage), so a killed pilot resumes where it stopped, and a budget shared with an
earlier run is not retrained. The pilot's training seed (``seed``, default 1000) lies outside the
comparison's seeds 0..N-1, so no policy the pilot looked at is reused by the comparison it chose
(the demonstrations, whose seed is ``data_seed``, are).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tclewm_rl.config import config_field as _f
from tclewm_rl.experiments.arms import Variant
from tclewm_rl.experiments.comparison import CompareConfig
from tclewm_rl.experiments.presets import BUDGET_FORMAT
from tclewm_rl.experiments.stage_cache import StageCache, stage_machines, write_json_atomic
from tclewm_rl.experiments.stages import bc_stage, collect_stage, data_dir, eval_counts, eval_stage, wm_stage

log = logging.getLogger(__name__)

__all__ = ["PilotConfig", "parse_budget", "run_pilot", "PILOT_FORMAT"]

PILOT_FORMAT = "tclewm-rl/pilot/1"
# Cheapest first: the pilot picks the first budget that reaches significance. Wall-time estimates on
# this project's 2-core CPU (README timings: WM 0.44 s/step, BC 20k steps ~22 min, 100 rollouts
# ~5.5 min): about 1.4 h, 2 h and 3 h.
DEFAULT_BUDGETS: tuple[str, ...] = ("20:1500:20000", "50:5000:20000", "50:10000:40000")


def parse_budget(text: str) -> dict[str, int]:
    """``"DEMOS:WM_STEPS:BC_STEPS"`` -> ``{"demos_per_task", "wm_steps", "bc_steps"}``.

    Examples:
        >>> parse_budget("20:1500:20000")
        {'demos_per_task': 20, 'wm_steps': 1500, 'bc_steps': 20000}
        >>> parse_budget("20:1500")
        Traceback (most recent call last):
        ...
        ValueError: budget '20:1500' must be DEMOS:WM_STEPS:BC_STEPS, three integers >= 1 (e.g. 20:1500:20000)
    """
    parts = text.split(":")
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or min(vals) < 1:
        raise ValueError(
            f"budget {text!r} must be DEMOS:WM_STEPS:BC_STEPS, three integers >= 1 (e.g. 20:1500:20000)"
        )
    return dict(zip(("demos_per_task", "wm_steps", "bc_steps"), vals))


@dataclass
class PilotConfig:
    """Configuration of :func:`run_pilot` (every field is a ``--flag`` of ``examples/pilot_budget.py``)."""

    suite: str = _f("spatial", "suite of the pilot")
    tasks: list[str] | None = _f(None, "restrict the suite to these tasks (default: all)")
    method: Literal["tc", "raw"] = _f(
        "tc", "the ONE method whose encoder is trained; fixed before any TC-vs-Raw policy result"
    )
    budgets: tuple[str, ...] = _f(DEFAULT_BUDGETS, "DEMOS:WM_STEPS:BC_STEPS per budget, cheapest first")
    out: str = _f("runs/pilot", "output directory: stages/, pilot.md, pilot.json, budget.json")
    seed: int = _f(1000, "training seed of the pilot's WM, BC heads and random encoder")
    data_seed: int = _f(0, "seed of the demonstration collection (the comparison's)")
    collect_workers: int = _f(1, "env workers of the demonstration collection")
    rollouts_per_task: int = _f(20, "evaluation init states per task")
    eval_seeds: int = _f(1, "evaluation repetitions with fresh policy noise")
    min_rollouts: int = _f(200, "refuse a protocol with fewer closed-loop rollouts per encoder")
    alpha: float = _f(0.05, "significance level of the trained-vs-random test")
    arms: tuple[str, ...] = _f(
        ("trained", "random"),
        "which arms to run: both (default) compare them; 'random' alone (or 'trained' alone) runs only that "
        "arm's stages, e.g. in a second process beside the first (`--threads 1` in each); a later run with "
        "both finds them cached",
    )
    stop_when_significant: bool = _f(
        True,
        "stop at the first significant budget (the costlier ones cannot be chosen); "
        "--no-stop-when-significant runs every budget",
    )
    wm_batch_size: int | None = _f(None, "world-model batch size (default: the WM preset's)")
    num_directions: int | None = _f(None, "SIGReg random directions J (default: the WM preset's)")
    bc_batch_size: int | None = _f(None, "BC batch size (default: the BC preset's)")
    eval_max_steps: int = _f(0, "evaluation episode horizon (0: each task's own)")
    eval_workers: int = _f(1, "env workers per task of the evaluation")
    object_pose_max_frames: int = _f(4000, "frames of the object-pose probe")
    n_boot: int = _f(10_000, "bootstrap resamples of the confidence intervals")
    precision: Literal["auto", "fp32", "bf16"] = _f(
        "auto",
        "training precision of WM and BC: auto (bf16 where this machine does it natively, else fp32), "
        "fp32 or bf16. budget.json records the concrete one and the decisive comparison trains in it",
    )
    device: str = _f("auto", "auto, cpu or cuda[:N] (not part of the stage keys)")
    threads: int = _f(0, "torch intra-op threads (0: torch's default)")
    progress: bool = _f(True, "show progress bars")
    ray: str | None = _f(
        None,
        "run every stage as a Ray task (needs the ray extra): '' or 'local' for a local Ray, else the "
        "address of a cluster's head (HOST:PORT); --out on storage every node mounts (docs/cluster.md)",
    )

    def __post_init__(self):
        self.budgets = tuple(self.budgets)
        self.arms = tuple(self.arms)
        if not self.arms or set(self.arms) - {"trained", "random"} or len(set(self.arms)) != len(self.arms):
            raise ValueError(f"arms={self.arms} must be 'trained', 'random' or both, each once")
        if not self.budgets:
            raise ValueError("budgets=[] gives the pilot nothing to try; pass --budgets D:W:B ...")
        parsed = [parse_budget(b) for b in self.budgets]
        if len({tuple(p.values()) for p in parsed}) != len(parsed):
            raise ValueError(f"budgets={self.budgets} lists a budget twice")
        if self.method not in ("tc", "raw"):
            raise ValueError(f"method={self.method!r} must be 'tc' or 'raw'")
        if not 0 < self.alpha < 1:
            raise ValueError(f"alpha={self.alpha} must be in (0, 1)")
        for name in ("rollouts_per_task", "eval_seeds", "min_rollouts", "collect_workers", "eval_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.ray is not None:
            from tclewm_rl.experiments.ray_runner import require_ray

            require_ray()  # before anything runs: the error says how to install it

    def compare_config(self, budget: dict[str, int]) -> CompareConfig:
        """The comparison config of one budget (cpu model sizes, one seed, the random baseline)."""
        return CompareConfig(
            suite=[self.suite], tasks=self.tasks, seeds=1, preset="cpu", out=self.out, baselines=["random"],
            data_seed=self.data_seed, collect_workers=self.collect_workers,
            rollouts_per_task=self.rollouts_per_task, eval_seeds=self.eval_seeds,
            wm_batch_size=self.wm_batch_size, num_directions=self.num_directions,
            bc_batch_size=self.bc_batch_size, eval_max_steps=self.eval_max_steps,
            eval_workers=self.eval_workers,
            videos=0, n_boot=self.n_boot, precision=self.precision, device=self.device, threads=self.threads,
            progress=self.progress,
            **budget,
        )  # fmt: skip


def _objpose_stage(cache: StageCache, pcfg: PilotConfig, data: dict, wm: dict, seed: int, label: str) -> dict:
    """Object-pose decodability of ``wm``'s encoder and of the random encoder of ``seed``."""
    from tclewm_rl.analysis.report import ReportConfig, load_encoder, object_pose_section
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.trainers.common import resolve_device

    rcfg = ReportConfig(object_pose_max_frames=pcfg.object_pose_max_frames, random_encoder_seed=seed)
    conf = {k: getattr(rcfg, k) for k in ("object_pose_max_frames", "random_encoder_seed", "test_fraction",
                                          "ridge_alpha", "seed")}  # fmt: skip

    def work(d: Path, resumed: bool) -> dict:
        device = resolve_device("cpu" if pcfg.device == "auto" else pcfg.device)
        ckpt = load_encoder(cache.path("wm", wm["key"]) / wm["outputs"]["checkpoint"], label="trained",
                            device=device)  # fmt: skip
        ds = DemoDataset.open(data_dir(cache, data))
        op = object_pose_section(ds, [ckpt], np.arange(ds.num_episodes), rcfg, device)
        (d / "object_poses.json").write_text(json.dumps(op, indent=1, default=float))
        return {f: {lab: op[f][lab]["pearson"] for lab in op["labels"]} for f in ("z", "tokens")}

    return cache.run("objpose", conf, {"data": data, "wm": wm}, work, label=label)


def _final_val(bc: dict) -> float | None:
    v = (bc["outputs"].get("final_val") or {}).get("action_mse")
    return None if v is None else float(v)


def run_pilot(cfg: PilotConfig) -> dict[str, Any]:
    """Run (or resume) every budget of the pilot; writes ``pilot.json``, ``pilot.md``, ``budget.json``."""
    import torch

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.ray is None:
        return _run_pilot(cfg, StageCache(cfg.out, device=cfg.device))
    from tclewm_rl.experiments.ray_runner import ray_stage_runner

    # the records' and stages' paths as every node sees them (a task's working directory is not ours)
    cfg = dataclasses.replace(cfg, out=os.path.abspath(cfg.out))
    with ray_stage_runner(cfg.ray, cfg) as runner:  # every stage a Ray task
        return _run_pilot(cfg, StageCache(cfg.out, device=cfg.device, runner=runner))


def _budget_stages(cache: StageCache, cfg: PilotConfig, ccfg, data: dict, variant: Variant, tag: str):
    """One budget's stages after its collection ``data`` (those of ``cfg.arms``) as one graph, run by the
    recipes' scheduler, so that under ``--ray`` the random arm's BC and evaluation run beside the world
    model. Returns the records by name: ``wm``, ``bc/trained``, ``eval/trained``, ``objpose``,
    ``bc/random``, ``eval/random``."""
    from tclewm_rl.experiments.scheduler import Job, run_jobs

    r: dict[str, dict] = {}
    tasks = data["config"]["tasks"]
    stages = {  # name: (the names it reads, how to run it)
        "wm": ((), lambda: wm_stage(cache, ccfg, data, variant, cfg.seed)),
        "bc/trained": (("wm",), lambda: bc_stage(cache, ccfg, data, r["wm"], cfg.seed,
                                                 f"{tag}/{cfg.method}")),
        "eval/trained": (("bc/trained",), lambda: eval_stage(cache, ccfg, cfg.suite, tasks, r["bc/trained"],
                                                              f"{tag}/trained")),
        "objpose": (("wm",), lambda: _objpose_stage(cache, cfg, data, r["wm"], cfg.seed, tag)),
        # the random arm's BC does not depend on the world model (its key has no WM input)
        "bc/random": ((), lambda: bc_stage(cache, ccfg, data, None, cfg.seed, f"{tag}/random",
                                           encoder="random")),
        "eval/random": (("bc/random",), lambda: eval_stage(cache, ccfg, cfg.suite, tasks, r["bc/random"],
                                                            f"{tag}/random")),
    }  # fmt: skip
    arm = {"wm": "trained", "bc/trained": "trained", "eval/trained": "trained", "objpose": "trained"}

    def job(name: str) -> Job:
        deps, fn = stages[name]
        return Job((name,), tuple((d,) for d in deps), lambda: r.__setitem__(name, fn()))

    run_jobs(cache, [job(n) for n in stages if arm.get(n, "random") in cfg.arms])
    return r


def _run_pilot(cfg: PilotConfig, cache: StageCache) -> dict[str, Any]:
    """:func:`run_pilot`'s body on ``cache``."""
    from tclewm_rl.analysis.stats import Arm, bootstrap_success, compare_arms

    t0 = time.perf_counter()
    variant = Variant(cfg.method, cfg.method, 4, 0.09)
    rows = []
    for i, text in enumerate(cfg.budgets):
        budget = parse_budget(text)
        ccfg = cfg.compare_config(budget)
        data = collect_stage(cache, ccfg, cfg.suite)
        tasks = data["config"]["tasks"]
        n = cfg.rollouts_per_task * cfg.eval_seeds * len(tasks)
        if n < cfg.min_rollouts:
            raise ValueError(
                f"{cfg.rollouts_per_task} init states x {cfg.eval_seeds} seed(s) x {len(tasks)} task(s) = "
                f"{n} rollouts per encoder < min_rollouts={cfg.min_rollouts}; raise --rollouts-per-task"
            )
        tag = f"{cfg.suite}/{text}"
        r = _budget_stages(cache, cfg, ccfg, data, variant, tag)
        if len(cfg.arms) == 1:  # one arm only: nothing to compare
            continue
        wm, op = r["wm"], r["objpose"]
        bcs = {k: r[f"bc/{k}"] for k in ("trained", "random")}
        evs = {k: r[f"eval/{k}"] for k in ("trained", "random")}
        arms = {}
        for k, ev in evs.items():
            s, r = eval_counts(ev, tasks)
            arms[k] = Arm.from_counts([[s]], [[r]])
        cmp = compare_arms(arms["trained"], arms["random"], n_boot=cfg.n_boot, seed=i)
        d = cmp["avg"]
        success = {}
        for k, arm in arms.items():
            reps = bootstrap_success(arm, 0, cfg.n_boot, np.random.default_rng(100 + i))
            lo, hi = (float(x) for x in np.quantile(reps, [0.025, 0.975]))
            success[k] = {
                "mean": float(arm.seed_success(0)[0]),
                "ci": [lo, hi],
                "successes": int(arm.successes[0].sum()),
                "rollouts": int(arm.rollouts[0].sum()),
            }
        stages = {"collect": data, "wm": wm, "bc/trained": bcs["trained"], "bc/random": bcs["random"],
                  "eval/trained": evs["trained"], "eval/random": evs["random"], "objpose": op}  # fmt: skip
        rows.append(
            {
                "budget": budget,
                "label": text,
                "success": success,
                "delta": d["delta"],
                "delta_ci": d["ci"],
                "p": d["p"],
                "statistics": cmp["method"],  # "rollouts only": one training seed per arm
                "significant": bool(d["p"] < cfg.alpha and d["delta"] > 0),
                "val_action_mse": {k: _final_val(bc) for k, bc in bcs.items()},
                "object_pose": {
                    f: {("random" if lab == "random" else "trained"): v for lab, v in by.items()}
                    for f, by in op["outputs"].items()
                },  # fmt: skip
                "seconds": round(sum(float(r.get("seconds") or 0.0) for r in stages.values()), 1),
                "stage_seconds": {k: r.get("seconds") for k, r in stages.items()},
                "stages": {k: r["key"] for k, r in stages.items()},
                "machines": stage_machines(stages.values()),
                "precision": {"wm": wm["config"]["precision"], "bc": bcs["trained"]["config"]["precision"]},
            }
        )
        _write_results(cfg, rows, [], done=False)
        if cfg.stop_when_significant and rows[-1]["significant"]:
            break
    if len(cfg.arms) == 1:
        log.info(
            "the %s arm of every budget is done; run the pilot with both arms to compare them", cfg.arms[0]
        )
        return {"stages": cache.events, "results": None, "wall_s": round(time.perf_counter() - t0, 2)}
    skipped = list(cfg.budgets[len(rows) :])
    if skipped:
        log.info("budget %s is significant; not running the costlier %s", rows[-1]["label"], skipped)
    result = _write_results(cfg, rows, skipped, done=True)
    log.info("pilot done in %.1f s; chosen %s (significant: %s)", time.perf_counter() - t0,
             result["chosen"]["label"], result["chosen"]["significant"])  # fmt: skip
    return {"stages": cache.events, "results": result, "wall_s": round(time.perf_counter() - t0, 2)}


def _write_results(cfg: PilotConfig, rows: list[dict], skipped: list[str], *, done: bool) -> dict:
    """Write ``pilot.json``, ``pilot.md`` and (once ``done``) ``budget.json``; return pilot.json's dict.

    Called after every budget, so a pilot stopped part-way leaves the table of what it has.
    """
    chosen = next((r for r in rows if r["significant"]), None)
    significant = chosen is not None
    if chosen is None:
        chosen = max(rows, key=lambda r: r["delta"])
    budget = {
        "format": BUDGET_FORMAT,
        **chosen["budget"],
        "label": chosen["label"],
        # the concrete training precision the pilot ran in; the decisive comparison trains in it too
        "precision": chosen["precision"],
        "method": cfg.method,
        "significant": significant,
        "delta": chosen["delta"],
        "delta_ci": chosen["delta_ci"],
        "p": chosen["p"],
        "rule": (
            f"first budget (in the given order) where trained ({cfg.method}) beats random with Fisher p < "
            f"{cfg.alpha} (rollouts only)"
            if significant
            else f"no budget reached p < {cfg.alpha}: the largest Δ"
        ),
        "pilot": str(Path(cfg.out) / "pilot.json"),
    }
    result = {
        "format": PILOT_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": dataclasses.asdict(cfg),
        "rows": rows,
        "skipped": skipped,
        "complete": done,
        "chosen": budget,
    }
    root = Path(cfg.out)
    write_json_atomic(root / "pilot.json", result)
    if done:
        write_json_atomic(root / "budget.json", budget)
    (root / "pilot.md").write_text(_markdown(cfg, rows, budget, skipped, done))
    return result


def _pct_ci(s: dict) -> str:
    lo, hi = s["ci"]
    return f"{100 * s['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] ({s['successes']}/{s['rollouts']})"


def _f3(x) -> str:
    return "–" if x is None else f"{x:.3f}"


def _markdown(cfg: PilotConfig, rows: list[dict], budget: dict, skipped: list[str], done: bool) -> str:
    lines = [
        "# Budget pilot: trained vs random frozen encoder",
        "",
        f"Suite `{cfg.suite}`; trained encoder: **{cfg.method}** (fixed before any TC-vs-Raw policy "
        f"result); training seed {cfg.seed}; evaluation: {cfg.rollouts_per_task} init states × "
        f"{cfg.eval_seeds} seed(s) per task. **Rollouts only:** with one training seed per arm, the CIs "
        "and p below resample or pool these two policies' rollouts and carry no seed-to-seed variance, so "
        "they say how these policies differ, not how the methods do. Success % with a 95 % bootstrap CI "
        "(rollouts resampled within tasks) and counts; Δ = trained − random with its bootstrap 95 % CI; p: "
        "two-sided Fisher exact test on the pooled rollouts. Proxies: BC "
        "validation action MSE and held-out linear decodability (Pearson) of the task's object poses, from "
        "z / from the visual tokens.",
        "",
        "| demos/task | WM steps | BC steps | trained % | random % | Δ [95 % CI], rollouts only | "
        "Fisher p, rollouts only | val action MSE "
        "trained / random | object poses z: trained / random | tokens: trained / random | stage s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        b, s, op = r["budget"], r["success"], r["object_pose"]
        lines.append(
            f"| {b['demos_per_task']} | {b['wm_steps']} | {b['bc_steps']} | {_pct_ci(s['trained'])} | "
            f"{_pct_ci(s['random'])} | {100 * r['delta']:+.1f} [{100 * r['delta_ci'][0]:+.1f}, "
            f"{100 * r['delta_ci'][1]:+.1f}] | {r['p']:.3g} | {_f3(r['val_action_mse']['trained'])} / "
            f"{_f3(r['val_action_mse']['random'])} | {_f3(op['z'].get('trained'))} / "
            f"{_f3(op['z'].get('random'))} | "
            f"{_f3(op['tokens'].get('trained'))} / {_f3(op['tokens'].get('random'))} | {r['seconds']:.0f} |"
        )
    machines: dict[str, int] = {}
    for r in rows:
        for name, n in r.get("machines", {}).items():
            machines[name] = machines.get(name, 0) + n
    concrete = sorted({f"WM {r['precision']['wm']}, BC {r['precision']['bc']}" for r in rows})
    lines += ["", f"Training precision: {cfg.precision} ({'; '.join(concrete)}). Machines the stages ran on "
              "(stage count): " + "; ".join(f"{k}: {v}" for k, v in machines.items()) + "."]  # fmt: skip
    if not done:
        lines += ["", f"Incomplete: {len(rows)} of {len(cfg.budgets)} budgets so far."]
        return "\n".join(lines) + "\n"
    if skipped:
        lines += ["", f"Not run: {', '.join(skipped)} (a cheaper budget was already significant)."]
    lines += [
        "",
        f"Chosen: {budget['demos_per_task']} demos per task, {budget['wm_steps']} WM steps, "
        f"{budget['bc_steps']} BC steps ({budget['rule']}; significant: {budget['significant']}). "
        "Written to budget.json, read by "
        "`examples/compare.py --preset decisive --budget budget.json`.",
    ]
    return "\n".join(lines) + "\n"
