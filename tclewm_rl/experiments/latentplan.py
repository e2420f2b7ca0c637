"""The comparison's planning stages (``latentplan``): each arm's world model plans under the goal protocol.

With ``--planning-ks`` (off by default), :func:`~tclewm_rl.experiments.comparison.run_comparison` adds
per group (a suite, or a task in the single-task setting):

- per method arm and training seed, a ``latentplan`` stage (:func:`latentplan_stage`): latent CEM-MPC
  with that arm's world model (its ``wm`` stage's checkpoint, whose action statistics and image size
  it plans with) on the goal protocol's start/goal pairs of the group's tasks (its ``collect`` stage's
  task list), run by :func:`tclewm_rl.planning.protocol.evaluate_goals` as ``examples/plan.py`` runs
  it, and the model's open-loop k-step R² on the collection's held-out episodes
  (:func:`tclewm_rl.planning.diagnostics.open_loop_r2`);
- one ``latentplan`` stage of the baselines (noop, random, replay: :func:`baselines_stage`) on the
  same pairs, which need no world model, so every arm and seed shares it.

The pairs depend on the suite, the tasks, k and the seed only, never on the model, so every stage of
a group sees the same pairs and the same pairs solved at the start. Each stage writes its per-pair
records into its directory (``records.jsonl`` as it goes, so a killed stage resumes with the pairs it
lacks; ``results.json`` / ``results.md`` / videos at its end).

The report (:func:`planning_results`, :func:`planning_markdown`) gives per k each arm's success over
the pairs not solved at the start with the statistics of the BC comparison
(:mod:`tclewm_rl.analysis.stats`): per training seed the pooled success over its tasks' pairs, the
seed-level t interval and test over training seeds (in the single-task setting every (task, seed) is
a unit), "rollouts only" (here: pairs only) with one seed; Δ(TC − Raw) per group and on average; the
pair counts (pairs, replays shorter than k, pairs solved at the start) and the baselines with a
Wilson interval; and the R² of every arm beside the copy-the-last-latent baseline.

Stage name: ``latentplan``, not ``plan``, which ``compare.py --plan`` (the table of stages) already is.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tclewm_rl.analysis.results_files import pair_counts
from tclewm_rl.experiments.arms import Variant, partner
from tclewm_rl.experiments.results import _mean_std, _pct
from tclewm_rl.experiments.stage_cache import StageCache
from tclewm_rl.experiments.stages import data_dir

if TYPE_CHECKING:
    from tclewm_rl.experiments.comparison import CompareConfig

log = logging.getLogger(__name__)

__all__ = [
    "LATENTPLAN",
    "PLANNING_BASELINES",
    "PLANNING_FORMAT",
    "baselines_stage",
    "latentplan_stage",
    "planning_figure_input",
    "planning_markdown",
    "planning_only_head",
    "planning_results",
]

LATENTPLAN = "latentplan"  # the stage's name (compare.py --plan is the table of stages)
# 1: per (group, arm, seed) MPC + open-loop R², per group the baselines; per-task counts in outputs
PLANNING_FORMAT = "tclewm-rl/latentplan/1"
PLANNING_BASELINES = ("noop", "random", "replay")
R2_MAX_K = 5  # open-loop R² for k = 1..5 action blocks (issue 23, item 7)
PLANNING_SEED = 0  # the pairs' replays and t0 draws, the planner's and the random baseline's noise
# PlanConfig fields that never change a result (paths, I/O, resumption, threads, the progress bar)
_PLAN_NON_KEY = {
    "wm_checkpoint",
    "out",
    "overwrite",
    "resume",
    "threads",
    "videos",
    "video_scale",
    "progress",
}
# the whole-task protocol's fields (plan.py --protocol task): the goal protocol's stages never use them
_PLAN_NON_KEY |= {"protocol", "rollouts_per_task", "max_steps", "workers"}
# the planner's speed options: the comparison leaves them at their defaults (eager, one worker, fp32)
_PLAN_NON_KEY |= {"compile_planner", "planner_workers", "planner_precision"}
# where the model plans: the comparison's --device, which is in no stage key (the training stages' neither)
_PLAN_NON_KEY |= {"device"}
_CEM_FIELDS = ("horizon", "execute_blocks", "iterations", "candidates", "top_k")  # MPC's alone
_COST_FIELDS = ("cost", "whiten_frames")  # the planners' cost (issue #37): the baselines have none
_PLAN_BOOT_SEED = 2000  # the arms' bootstrap streams (rollouts only), apart from the BC report's


def _plan_config(cfg: CompareConfig, data: dict, methods, wm_checkpoint: str = ""):
    from tclewm_rl.planning.protocol import PlanConfig

    c = data["config"]
    return PlanConfig(
        wm_checkpoint=wm_checkpoint, suite=c["suite"], tasks=list(c["tasks"]), ks=list(cfg.planning_ks),
        pairs_per_task=cfg.planning_pairs_per_task, methods=list(methods), iterations=cfg.planning_iterations,
        candidates=cfg.planning_candidates, top_k=cfg.planning_top_k, seed=PLANNING_SEED, videos=cfg.videos,
        image_size=int(c["image_size"]), device=cfg.device,
    )  # fmt: skip


def _by_k(res: dict, methods) -> dict[str, dict]:
    """The compact per-k outputs of an :func:`evaluate_goals` result (the stage record's)."""
    return {
        k: {
            "counts": b["counts"],
            "horizon": b["horizon"],
            "summary": b["summary"],
            "tasks": {m: pair_counts(b["records"], m) for m in methods},
            "start_distance_median": b["start_distance_median"],
            "planning_calls": b["planning_calls"],
            "pair_seconds": b["pair_seconds"],
        }
        for k, b in res["by_k"].items()
    }


def latentplan_stage(cache: StageCache, cfg: CompareConfig, data: dict, wm: dict, label: str) -> dict:
    """MPC with ``wm``'s world model on the goal protocol's pairs of ``data``'s tasks, and its R²."""
    from tclewm_rl.planning.protocol import evaluate_goals

    ckpt = str((cache.path("wm", wm["key"]) / wm["outputs"]["checkpoint"]).absolute())
    base = _plan_config(cfg, data, ["mpc"], ckpt)
    conf = {k: v for k, v in base.to_dict().items() if k not in _PLAN_NON_KEY | {"image_size"}}
    conf |= {"format": PLANNING_FORMAT, "r2_max_k": R2_MAX_K, "r2_split": "val"}
    # the cost options (issue #37) enter the key only away from LeWM's L2, so that the stages run
    # before they existed keep their keys
    for field, default in (("cost", "l2"), ("whiten_frames", 4096)):
        if conf.get(field) == default:
            conf.pop(field)

    def work(d: Path, resumed: bool) -> dict:
        # resume: an unfinished attempt's per-pair records (records.jsonl) are kept, the rest run
        run = dataclasses.replace(base, out=str(d), overwrite=True, resume=True, threads=cfg.threads)
        res = _resumed(evaluate_goals, run, d)
        return {
            "results": "results.json",
            "by_k": _by_k(res, ["mpc"]),
            "r2": _r2(ckpt, data_dir(cache, data)),
            "videos": res["videos"],
        }

    return cache.run(LATENTPLAN, conf, {"data": data, "wm": wm}, work, label=label)


def _resumed(evaluate, run, d: Path):
    """``evaluate(run)`` in stage directory ``d``, whose unfinished attempt's records must have been
    made with ``run``'s settings: where one that is in no stage key differs (the device's kind: a GPU's
    plans differ from the CPU's by rounding), the error says how to resume or restart the stage with
    compare.py's own options, not plan.py's."""
    from tclewm_rl.planning.protocol import OtherSettingsError

    try:
        return evaluate(run)
    except OtherSettingsError as e:
        then = e.changed.get("device", (None,))[0]
        how = f"run compare.py with --device {then} to resume it where it began, or " if then else ""
        raise OtherSettingsError(
            e.path,
            e.changed,
            f"they are this planning stage's unfinished attempt: {how}move {str(d)!r} out of stages/ to "
            "start the stage over (its finished pairs are planned again; nothing else is lost)",
        ) from None


def _r2(ckpt: str, data: str) -> dict[str, Any]:
    """Open-loop R² of the world model on the collection's held-out (val) episodes."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.planning.diagnostics import open_loop_r2

    wm, _ = load_world_model(ckpt)
    ds = DemoDataset.open(data)
    if not len(ds.split("val")):
        return {"skipped": "the collection has no held-out (val) episodes"}
    try:
        return open_loop_r2(wm, ds, max_k=R2_MAX_K, split="val")
    except ValueError as e:  # held-out episodes too short for h frames and R2_MAX_K steps
        return {"skipped": str(e)}


def baselines_stage(cache: StageCache, cfg: CompareConfig, data: dict, label: str) -> dict:
    """The baselines (``cfg.planning_baselines``) on the same pairs: no world model, no input stage
    (the pairs depend on the suite, tasks, k and seed alone), shared by every arm and seed."""
    from tclewm_rl.planning.protocol import evaluate_goals

    base = _plan_config(cfg, data, cfg.planning_baselines)
    # the baselines plan nothing: the planners' cost is not theirs either
    conf = {k: v for k, v in base.to_dict().items()
            if k not in _PLAN_NON_KEY and k not in _CEM_FIELDS and k not in _COST_FIELDS}  # fmt: skip
    conf["format"] = PLANNING_FORMAT

    def work(d: Path, resumed: bool) -> dict:
        run = dataclasses.replace(base, out=str(d), overwrite=True, resume=True, threads=cfg.threads)
        res = _resumed(evaluate_goals, run, d)
        return {"results": "results.json", "by_k": _by_k(res, cfg.planning_baselines)}

    return cache.run(LATENTPLAN, conf, {}, work, label=label)


# ----------------------------------------------------------------------------------------------
# The report's numbers and tables
# ----------------------------------------------------------------------------------------------
def _arm_counts(cfg: CompareConfig, s: dict, label: str, k: str):
    """Per training seed and task (successes, pairs) of one arm in one group at offset ``k``, over the
    tasks with a pair not solved at the start in every seed's stage; None if a seed's stage is missing."""
    recs = [s.get("latentplan", {}).get((label, seed)) for seed in range(cfg.seeds)]
    if any(r is None or k not in r["outputs"].get("by_k", {}) for r in recs):
        return None
    per_seed = [r["outputs"]["by_k"][k]["tasks"]["mpc"] for r in recs]
    tasks = [t for t in per_seed[0] if all(ps.get(t, {}).get("pairs", 0) > 0 for ps in per_seed)]
    if not tasks:
        return None
    return (
        [[ps[t]["successes"] for t in tasks] for ps in per_seed],
        [[ps[t]["pairs"] for t in tasks] for ps in per_seed],
        tasks,
    )


def _wilson(successes: int, n: int) -> dict:
    from tclewm_rl.planning.protocol import wilson_interval

    lo, hi = wilson_interval(successes, n)
    return {"successes": successes, "pairs": n, "success": successes / n if n else math.nan, "ci95": [lo, hi]}


def planning_results(cfg: CompareConfig, arms, per_suite: dict) -> dict | None:
    """``results.json["planning"]``: per k the arms' success with the seed-level statistics, Δ(TC −
    Raw), the pair counts and the baselines; the open-loop R² per arm; the units; the stage dirs.
    None when the comparison has no planning stage."""
    from tclewm_rl.analysis.stats import Arm, arm_summary, compare_arms

    if not any(s.get("latentplan") or s.get("latentplan_baselines") for s in per_suite.values()):
        return None
    groups = list(per_suite)
    methods = [a for a in arms if isinstance(a, Variant)]
    by_k: dict[str, dict] = {}
    units: list[dict] = []
    for k in (str(x) for x in cfg.planning_ks):
        counts: dict[str, Arm] = {}
        for m in methods:
            got = [_arm_counts(cfg, per_suite[g], m.label, k) for g in groups]
            if any(x is None for x in got):
                continue  # a stage missing (or no pair left in a group): the arm is left out
            counts[m.label] = Arm.from_counts([x[0] for x in got], [x[1] for x in got])
            for g, (succ, n, _tasks) in zip(groups, got):
                for seed in range(cfg.seeds):
                    units.append({"arm": m.label, "group": g, "seed": seed, "k": int(k),
                                  "successes": int(sum(succ[seed])), "pairs": int(sum(n[seed]))})  # fmt: skip
        out_arms = {}
        for j, (lab, arm) in enumerate(counts.items()):
            summ = arm_summary(arm, n_boot=cfg.n_boot, seed=_PLAN_BOOT_SEED + j)
            out_arms[lab] = {**dict(zip(groups, summ["suites"])), "avg": summ["avg"]}
        comparisons = []
        for i, a in enumerate(m for m in methods if m.method == "tc"):
            b = partner(a, methods)
            if b is None or a.label not in counts or b.label not in counts:
                continue
            seed = _PLAN_BOOT_SEED + 100 + i  # a fixed, distinct bootstrap stream per comparison
            d = compare_arms(counts[a.label], counts[b.label], n_boot=cfg.n_boot, seed=seed)
            comparisons.append(
                {"a": a.label, "b": b.label, **dict(zip(groups, d["suites"])), "avg": d["avg"],
                 **{f: d[f] for f in ("n_boot", "confidence", "seed", "method", "method_text")}}
            )  # fmt: skip
        pair_counts, baselines = {}, {}
        for g in groups:
            s = per_suite[g]
            recs = [s["latentplan_baselines"]] if s.get("latentplan_baselines") else []
            recs += list(s.get("latentplan", {}).values())
            recs = [r for r in recs if k in r["outputs"].get("by_k", {})]
            if recs:  # the pairs do not depend on the model: every stage of the group counts the same
                pair_counts[g] = recs[0]["outputs"]["by_k"][k]["counts"]
                dist = recs[0]["outputs"]["by_k"][k].get("start_distance_median")
                pair_counts[g] = {**pair_counts[g], "start_distance_median": dist}
                agree = {json.dumps(r["outputs"]["by_k"][k]["counts"], sort_keys=True) for r in recs}
                pair_counts[g]["stages_agree"] = len(agree) == 1
            bl = s.get("latentplan_baselines")
            if bl and k in bl["outputs"]["by_k"]:
                summ = bl["outputs"]["by_k"][k]["summary"]
                baselines[g] = {m: _wilson(int(v["successes"]), int(v["pairs"])) for m, v in summ.items()}
        pooled = {}
        for m in cfg.planning_baselines:
            if all(m in baselines.get(g, {}) for g in groups):
                pooled[m] = _wilson(sum(baselines[g][m]["successes"] for g in groups),
                                    sum(baselines[g][m]["pairs"] for g in groups))  # fmt: skip
        by_k[k] = {
            "arms": out_arms,
            "comparisons": comparisons,
            "counts": pair_counts,
            "baselines": baselines,
            "baselines_pooled": pooled,
        }
    r2: dict[str, dict] = {}
    for m in methods:
        row = {}
        for g in groups:
            recs = [per_suite[g].get("latentplan", {}).get((m.label, seed)) for seed in range(cfg.seeds)]
            got = [r["outputs"].get("r2") for r in recs if r is not None]
            got = [x for x in got if x and "r2" in x]
            if got:
                row[g] = {
                    "k": got[0]["k"],
                    "r2": [_mean_std([x["r2"][i] for x in got]) for i in range(len(got[0]["k"]))],
                    "r2_copy": [_mean_std([x["r2_copy"][i] for x in got]) for i in range(len(got[0]["k"]))],
                    "windows": [x["windows"] for x in got],
                }
        if row:
            r2[m.label] = row
    root = Path(cfg.out)
    runs = {}
    for g, s in per_suite.items():
        runs[g] = {
            f"{lab}/seed{sd}": os.path.relpath(r["dir"], root)
            for (lab, sd), r in s.get("latentplan", {}).items()
        }
        if s.get("latentplan_baselines"):
            runs[g]["baselines"] = os.path.relpath(s["latentplan_baselines"]["dir"], root)
    return {
        "format": PLANNING_FORMAT,
        "ks": [int(x) for x in cfg.planning_ks],
        "pairs_per_task": cfg.planning_pairs_per_task,
        "cem": {"candidates": cfg.planning_candidates, "iterations": cfg.planning_iterations,
                "top_k": cfg.planning_top_k, "horizon": "k / frame skip blocks", "execute": "the whole plan"},
        "baselines_run": list(cfg.planning_baselines),
        "groups": groups,
        "by_k": by_k,
        "r2": r2,
        "units": units,
        "runs": runs,
    }  # fmt: skip


def _wilson_cell(e: dict | None) -> str:
    if not e or not e["pairs"]:
        return "–"
    lo, hi = e["ci95"]
    return f"{100 * e['success']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] ({e['successes']}/{e['pairs']})"


def planning_markdown(planning: dict, display: dict[str, str]) -> str:
    """``results.md``'s planning section from ``results.json["planning"]``."""
    from tclewm_rl.experiments.results import _delta_cell

    groups = planning["groups"]
    cem = planning["cem"]
    cols = [*groups, "avg"]
    head = "| " + " | ".join(groups) + " | Avg. |"
    rule = "| --- | " + " | ".join("---" for _ in groups) + " | --- |"
    lines = [
        "",
        "## Planning: latent MPC with each world model (goal protocol, docs/planning.md)",
        "",
        f"Start/goal pairs from the scripted expert's replays from the fixed evaluation init states 0.."
        f"{planning['pairs_per_task'] - 1} of every task; the goal k control steps after a seeded start, a "
        f"budget of 2k steps. CEM {cem['candidates']} candidates × {cem['iterations']} iterations, top "
        f"{cem['top_k']}, horizon k / frame skip blocks, the whole plan executed before replanning. Success "
        "over the pairs not solved at the start; per training seed its pooled success over its tasks' "
        "pairs. The intervals and tests are the BC comparison's (a pair here is what a rollout is there).",
    ]
    for k, b in planning["by_k"].items():
        lines += ["", f"### k = {k} (budget {2 * int(k)} steps)", ""]
        lines += [
            "| Pairs | " + " | ".join(groups) + " |",
            "| --- | " + " | ".join("---" for _ in groups) + " |",
        ]  # noqa: E501
        c = b["counts"]
        for name, f in (("pairs", "pairs"), ("replays shorter than k (no pair)", "too_short"),
                        ("solved at the start (left out)", "solved_at_start")):  # fmt: skip
            lines.append(f"| {name} | " + " | ".join(str(c[g][f]) if g in c else "–" for g in groups) + " |")
        if any(not c[g].get("stages_agree", True) for g in c):
            lines += ["", "**The stages of a group disagree on the pair counts** (they should not: the pairs "
                      "do not depend on the model); see each stage's results.json."]  # fmt: skip
        lines += ["", "Success rate (%) — mean ± std over training seeds; 95 % CI (successes / pairs)", ""]
        lines += [f"| Method {head}", rule]
        for lab, arm in b["arms"].items():
            lines.append(
                f"| {display.get(lab, lab)} | " + " | ".join(_pct(arm.get(col)) for col in cols) + " |"
            )
        for lab, arm in b["arms"].items():
            cells = [
                f"[{100 * e['ci'][0]:.1f}, {100 * e['ci'][1]:.1f}] ({e['successes']}/{e['rollouts']})"
                if (e := arm.get(col)) and "ci" in e else "–"
                for col in cols
            ]  # fmt: skip
            lines.append(f"| {display.get(lab, lab)}: 95 % CI | " + " | ".join(cells) + " |")
        if b["comparisons"]:
            c0 = b["comparisons"][0]
            lines += ["", f"Δ (percentage points) [95 % CI], p — {c0['method_text']}; Avg.: mean of the "
                      "per-group Δ.", "", f"| Comparison {head}", rule]  # fmt: skip
            for cmp in b["comparisons"]:
                cells = [_delta_cell(cmp.get(col)) for col in cols]
                name = f"{display.get(cmp['a'], cmp['a'])} − {display.get(cmp['b'], cmp['b'])}"
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if b["baselines"]:
            lines += ["", "Baselines on the same pairs (%): success [Wilson 95 % CI] (successes / pairs); "
                      "pooled over the groups", "", "| Baseline | " + " | ".join(groups) + " | pooled |",
                      rule]  # fmt: skip
            for m in planning["baselines_run"]:
                cells = [_wilson_cell(b["baselines"].get(g, {}).get(m)) for g in groups]
                lines.append(
                    f"| {m} | " + " | ".join(cells) + f" | {_wilson_cell(b['baselines_pooled'].get(m))} |"
                )
    if planning["r2"]:
        lines += ["", "### Open-loop R² on the held-out episodes (mean ± std over training seeds)", "",
                  "R²_k = 1 − Σ‖ẑ_{t+k} − z_{t+k}‖² / Σ‖z_{t+k} − z̄‖² for k action blocks ahead, next to "
                  "copying the last latent (docs/planning.md, Diagnostics).", ""]  # fmt: skip
        ks = next(iter(next(iter(planning["r2"].values())).values()))["k"]
        lines += ["| Method | group | " + " | ".join(f"R²_{i}" for i in ks) + " | " +
                  " | ".join(f"copy R²_{i}" for i in ks) + " |",
                  "| --- | --- | " + " | ".join("---" for _ in range(2 * len(ks))) + " |"]  # fmt: skip
        for lab, row in planning["r2"].items():
            for g, e in row.items():
                cells = [f"{x['mean']:.3f} ± {x['std']:.3f}" for x in e["r2"]]
                cells += [f"{x['mean']:.3f} ± {x['std']:.3f}" for x in e["r2_copy"]]
                lines.append(f"| {display.get(lab, lab)} | {g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def planning_figure_input(planning: dict, variants: list[dict]) -> dict:
    """The planning results in the shape :func:`tclewm_rl.analysis.plots.plot_comparison` draws (one
    column per group and k): the figure of a comparison without BC stages."""
    cols, arms, comps = [], {}, []
    for k, b in planning["by_k"].items():
        for g in [*planning["groups"], *(["avg"] if len(planning["groups"]) > 1 else [])]:
            col = f"{g}, k={k}"
            cols.append(col)
            for lab, arm in b["arms"].items():
                if g in arm:
                    arms.setdefault(lab, {})[col] = arm[g]
            for i, c in enumerate(b["comparisons"]):
                while len(comps) <= i:
                    comps.append({"a": c["a"], "b": c["b"]})
                if g in c:
                    comps[i][col] = c[g]
    return {"suites": cols, "variants": variants, "statistics": {"arms": arms, "comparisons": comps}}


def planning_only_head(cfg: CompareConfig, groups: list[str], timings: dict) -> str:
    """The head of ``results.md`` for a comparison without BC stages (``--planning-only``)."""
    from tclewm_rl.experiments.results import RESULTS_FIGURE, SETTING_LINES

    lines = [
        "# Raw LeWM vs TC-LeWM: planning with the world models",
        "",
        *([SETTING_LINES[cfg.setting], ""] if cfg.setting != "suite" else []),
        f"Preset `{cfg.preset}`; {'tasks' if cfg.setting == 'single-task' else 'suites'} "
        f"{', '.join(groups)}; "
        f"{cfg.seeds} training seed(s); {cfg.resolved('demos_per_task')} demonstrations per task. "
        "`--planning-only`: the collection, the world models and the planning stages; no BC, evaluation "
        "or analysis.",
        "",
        f"![planning success per arm and the differences with their intervals]({RESULTS_FIGURE})",
        "",
        "## Compute (seconds, as recorded when each stage ran)",
        "",
        "| Stage | runs | seconds |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {st} | {t['runs']} | {t['seconds']:.1f} |" for st, t in timings.items()]
    return "\n".join(lines) + "\n"
