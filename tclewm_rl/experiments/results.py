"""The results of a comparison from its stage records: aggregation, statistics glue and tables.

:func:`aggregate` turns the per-suite stage records into ``results.json``'s numbers (success as mean ±
std over training seeds per suite and on average; Δ(TC − Raw); per-arm success and Δ with the
intervals and tests of :mod:`tclewm_rl.analysis.stats` in ``"statistics"``; stage-wise and per-task
success; the representation summary), and :func:`markdown` renders them as ``results.md``'s tables.
The report stage that writes both is :mod:`tclewm_rl.experiments.report`.
"""

from __future__ import annotations

import math
import os
import statistics
from collections.abc import Sequence
from typing import TYPE_CHECKING

from tclewm_rl.experiments.arms import Variant, partner
from tclewm_rl.experiments.stages import eval_counts

if TYPE_CHECKING:
    from tclewm_rl.experiments.comparison import CompareConfig

__all__ = ["REPRESENTATION_KEYS", "RESULTS_FIGURE", "aggregate", "machines_md", "markdown", "stage_times_md",
           "units"]  # fmt: skip

# what a results table's columns are in each task-aggregation setting but the default (suite)
SETTING_LINES = {
    "single-task": "Setting `single-task`: one world model and one BC head per task, each trained on that "
    "task's demonstrations only; each (task, training seed) is an independent unit.",
    "all-suites": "Setting `all-suites`: one world model per method and seed on the union of every suite's "
    "demonstrations, then one BC head per suite on its frozen encoder (the union's task ids and action "
    "statistics).",
}
RESULTS_FIGURE = "results.png"  # beside results.md / results.json (analysis.plots.plot_comparison)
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


def _delta_cell(e: dict | None, p: bool = True) -> str:
    if not e:
        return "–"
    lo, hi = e["ci"]
    cell = f"{100 * e['delta']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]" + (
        f", p = {e['p']:.3g}" if p else ""
    )
    # one training seed somewhere: the CI and p see only these policies' rollouts (analysis.stats)
    return cell + " (rollouts only)" if e.get("method") == "rollouts only" else cell


def _statistics(cfg: CompareConfig, arms: Sequence, per_suite: dict) -> dict:
    """Per-arm success with rollouts and a 95 % CI, and Δ with a 95 % CI and p for every TC arm vs
    its Raw partner and every trained arm vs the random encoder (:mod:`tclewm_rl.analysis.stats`):
    with >= 2 training seeds per arm the seed-level t test and the interval it inverts (the
    training seed, or in the single-task setting the (task, seed) pair, as the unit), with one seed
    the rollouts-only bootstrap and Fisher's p. Arms without every (group, seed) evaluation are
    left out."""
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
            c = [eval_counts(r, tasks) for r in recs]
            succ.append([x[0] for x in c])
            roll.append([x[1] for x in c])
        else:
            counts[a.label] = Arm.from_counts(succ, roll)
    out_arms = {}
    for j, (lab, arm) in enumerate(counts.items()):
        # per arm a fixed bootstrap stream (rollouts only), apart from the comparisons' (seeds 0, 1, ...)
        summ = arm_summary(arm, n_boot=cfg.n_boot, seed=_ARM_BOOT_SEED + j)
        out_arms[lab] = {**dict(zip(suites, summ["suites"])), "avg": summ["avg"]}
    pairs = []
    for a in arms:
        if a.method == "tc" and (p := partner(a, [x for x in arms if isinstance(x, Variant)])) is not None:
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
             **{k: d[k] for k in ("n_boot", "confidence", "seed", "method", "method_text")}}
        )  # fmt: skip
    return {"arms": out_arms, "comparisons": comparisons}


_ARM_BOOT_SEED = 1000


def _eval_outputs(s: dict, label: str, seed: int) -> dict:
    """The outputs of one suite's evaluation of arm ``label`` at training seed ``seed`` ({} if none)."""
    return s["eval"].get((label, seed), {}).get("outputs", {})


def units(cfg: CompareConfig, variants: list, per_suite: dict) -> list[dict]:
    """One record per independent unit of the comparison: an arm's policy of one training seed on one
    group (a suite, or in the single-task setting one task, which trains its own world model and BC
    head), with its success counts per task and in all. The seed-level statistics take these units
    (with 2 seeds, a single-task comparison on 10 tasks has 20 units per arm, not 2)."""
    out = []
    for v in variants:
        for group, s in per_suite.items():
            tasks = s["collect"]["config"]["tasks"]
            for seed in range(cfg.seeds):
                rec = s["eval"].get((v.label, seed))
                if rec is None or not rec.get("outputs", {}).get("results"):
                    continue
                succ, roll = eval_counts(rec, tasks)
                out.append({
                    "arm": v.label, "group": group, "suite": s["collect"]["config"]["suite"], "seed": seed,
                    "successes": int(sum(succ)), "rollouts": int(sum(roll)),
                    "tasks": {t: {"successes": a, "rollouts": b} for t, a, b in zip(tasks, succ, roll)},
                })  # fmt: skip
    return out


def aggregate(cfg: CompareConfig, variants: list, per_suite: dict) -> dict:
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
            # Avg.: the mean over suites; its spread the SD over the (suite, seed) units it averages
            # (no seed of one suite is paired with a seed of another: they are independent runs)
            unit_values = [x for su in suites_done for x in row[su]["per_seed"]]
            row["avg"] = {
                **_mean_std(unit_values),
                "mean": statistics.fmean(row[su]["mean"] for su in suites_done),
            }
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
        p = partner(v, methods)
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
        "units": units(cfg, variants, per_suite),
        "stagewise": stagewise,
        "per_task": per_task,
        "representation": representation,
        "metric_names": names,
    }


def markdown(cfg: CompareConfig, variants: list, agg: dict, per_suite: dict, timings: dict) -> str:
    suites = list(per_suite)
    methods = [v for v in variants if isinstance(v, Variant)]
    display = {v.label: v.display for v in variants}
    st = agg["statistics"]
    lines = [
        "# Raw LeWM vs TC-LeWM",
        "",
        *([SETTING_LINES[cfg.setting], ""] if cfg.setting != "suite" else []),
        f"Preset `{cfg.preset}`; {'tasks' if cfg.setting == 'single-task' else 'suites'} "
        f"{', '.join(suites)}; {cfg.seeds} training seed(s); "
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
            "Success rate (%) — 95 % CI (the method of the differences below: t over training seeds, "
            "or rollouts only with one seed), successes / rollouts",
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
            (
                "CI and p: the seed-level t test over training seeds and the interval it inverts (p < 0.05 "
                "exactly when the 95 % CI excludes 0; Welch–Satterthwaite df, each arm's seed variance at "
                "least its rollouts' binomial variance; the average's variance is the sum of the groups' "
                "over their number squared: independent runs, no seed paired across groups)."
                if c0["method"] == "seed level"
                else "Rollouts only (one training seed): Newcombe's score interval of the pooled counts, "
                "p from Fisher's exact test on them; neither carries seed-to-seed variance."
            )
            + " Avg.: mean of the per-group Δ. Only the average has a p (a group's is uninformative "
            "with a few seeds); the first comparison is the primary one, the others are exploratory, "
            "with Holm's adjustment over all of them.",
            "",
            "| Comparison | " + " | ".join(suites) + " | Avg. |",
            "| --- | " + " | ".join("---" for _ in suites) + " | --- |",
        ]
        from tclewm_rl.analysis.inference import holm

        seed_level = c0["method"] == "seed level"
        adj = holm([c["avg"]["p"] for c in st["comparisons"]])
        for k, c in enumerate(st["comparisons"]):
            cells = [_delta_cell(c.get(col), p=not seed_level) for col in suites]
            avg = _delta_cell(c.get("avg"))
            if seed_level:
                avg += " (primary)" if k == 0 else f"; Holm p = {adj[k]:.3g} (exploratory)"
            lines.append(f"| {display[c['a']]} − {display[c['b']]} | " + " | ".join([*cells, avg]) + " |")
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


def stage_times_md(stage_times: list[dict]) -> str:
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


def machines_md(machines: dict[str, int]) -> str:
    lines = ["", "Machines the stages ran on (stage count): "]
    lines += [f"- {name}: {n}" for name, n in machines.items()]
    if len(machines) > 1:
        lines.append("- the seconds above add up stages from different machines; compare them per machine")
    return "\n".join(lines) + "\n"
