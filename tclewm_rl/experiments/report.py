"""The report stage of a comparison: ``out/results.json``, ``out/results.md`` and ``out/results.png``.

Its key holds the results format and the keys of every upstream stage, so it reruns whenever any
stage does; the numbers and tables come from :mod:`tclewm_rl.experiments.results`. With the planning
stages (``--planning-ks``) the key also holds their results format and their keys, and the results
add a ``"planning"`` section (:mod:`tclewm_rl.experiments.latentplan`); without them the key is what
it was before planning stages existed. A comparison without BC stages (``--planning-only``) reports
its planning alone, and its figure is the planning's.

The three files are written into the report stage's own (keyed) directory, and copied from there to
the root of ``--out`` by every command that reaches the report, whether it ran or was cached: one
``--out`` may hold several comparisons (spatial, then goal, then both), so the root always shows the
one just run, never a cached report's leftovers (``results.md``'s links are relative to ``--out``,
where it is read).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tclewm_rl.experiments.latentplan import (
    PLANNING_FORMAT,
    planning_figure_input,
    planning_markdown,
    planning_only_head,
    planning_results,
)
from tclewm_rl.experiments.presets import BUDGET_KEYS, COMPARE_PRESETS
from tclewm_rl.experiments.results import RESULTS_FIGURE, aggregate, machines_md, markdown, stage_times_md
from tclewm_rl.experiments.stage_cache import StageCache, stage_machines, write_json_atomic
from tclewm_rl.experiments.stages import stage_precision

if TYPE_CHECKING:
    from tclewm_rl.experiments.comparison import CompareConfig

__all__ = ["RESULTS_FILES", "RESULTS_FORMAT", "publish_results", "report_stage", "results_figure"]

RESULTS_FILES = ("results.json", "results.md", RESULTS_FIGURE)  # in the stage, copied to --out

# 3: per-stage wall times, concrete precision; 4: per-task success; 5: every arm's success with a CI
# 6: seed-level statistics (t over training seeds, its CI inverting its p) wherever >= 2 seeds per arm,
#    "rollouts only" labelled where one seed
RESULTS_FORMAT = "tclewm-rl/compare/6"


def results_figure(results: dict, root: Path) -> Path:
    """``root/results.png``: success per arm and every difference with its intervals."""
    from tclewm_rl.analysis.plots import plot_comparison

    return plot_comparison(results, root / RESULTS_FIGURE)


def report_stage(cache: StageCache, cfg: CompareConfig, variants, per_suite: dict) -> dict:
    upstream = {}
    for suite, s in per_suite.items():
        upstream[f"{suite}/collect"] = s["collect"]
        for stage in ("wm", "bc", "eval"):
            for (lab, seed), r in s[stage].items():
                upstream[f"{suite}/{stage}/{lab}/{seed}"] = r
        for seed, r in s["analyze"].items():
            upstream[f"{suite}/analyze/{seed}"] = r
        if s.get("union"):  # the all-suites setting's dataset of every suite
            upstream["union"] = s["union"]
        for (lab, seed), r in s.get("latentplan", {}).items():  # --planning-ks only
            upstream[f"{suite}/latentplan/{lab}/{seed}"] = r
        if s.get("latentplan_baselines"):
            upstream[f"{suite}/latentplan/baselines"] = s["latentplan_baselines"]
    conf = {
        "format": RESULTS_FORMAT,
        "variants": [dataclasses.asdict(v) for v in variants],
        "seeds": cfg.seeds,
        "n_boot": cfg.n_boot,
    }
    if cfg.setting != "suite":  # the setting's tables; the suite setting's key is as before settings
        conf["setting"] = cfg.setting
    planned = any(s.get("latentplan") or s.get("latentplan_baselines") for s in per_suite.values())
    if planned:  # the planning section's format; without planning stages the key is as before them
        conf["planning"] = PLANNING_FORMAT
    root = Path(cfg.out)

    def work(d: Path, resumed: bool) -> dict:
        agg = aggregate(cfg, variants, per_suite)
        timings: dict[str, dict] = {}
        # once per stage: the all-suites setting's world models are upstream of every suite
        stages, seen = {}, set()
        for name, r in upstream.items():
            if r["key"] not in seen:
                seen.add(r["key"])
                stages[name] = r
        for r in stages.values():
            t = timings.setdefault(r["stage"], {"runs": 0, "seconds": 0.0})
            t["runs"] += 1
            t["seconds"] += float(r.get("seconds") or 0.0)
        machines = stage_machines(stages.values())
        from tclewm_rl.config import describe_machine

        stage_times = [
            {
                "stage": r["stage"],
                "label": r.get("label") or name,
                "seconds": r.get("seconds"),
                "finished": r.get("finished"),
                "machine": describe_machine(r["machine"]) if r.get("machine") else None,
            }
            for name, r in stages.items()
        ]
        results = {
            "format": RESULTS_FORMAT,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "config": cfg.to_dict(),
            "resolved": {
                **{k: cfg.resolved(k) for k in (*COMPARE_PRESETS[cfg.preset], *BUDGET_KEYS)},
                "precision": {"wm": stage_precision(cfg, "wm"), "bc": stage_precision(cfg, "bc")},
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
            "setting": cfg.setting,
            "compute_seconds": timings,
            "stage_seconds": stage_times,  # the wall time of every stage, as recorded when it ran
            "machines": machines,
        }
        planning = planning_results(cfg, variants, per_suite) if planned else None
        if planning is not None:
            results["planning"] = planning
        write_json_atomic(d / "results.json", results)
        bc = any(s["eval"] for s in per_suite.values())
        if bc or planning is None:
            results_figure(results, d)
            md = markdown(cfg, variants, agg, per_suite, timings)
        else:  # --planning-only: no BC stage, the planning's figure and tables alone
            from tclewm_rl.analysis.plots import plot_comparison

            plot_comparison(planning_figure_input(planning, results["variants"]), d / RESULTS_FIGURE)
            md = planning_only_head(cfg, list(per_suite), timings)
        if planning is not None:
            md += planning_markdown(planning, {v.label: v.display for v in variants})
        md += stage_times_md(stage_times)
        md += machines_md(machines)
        tmp = d / "results.md.tmp"
        tmp.write_text(md)
        os.replace(tmp, d / "results.md")
        return {"results_json": "results.json", "results_md": "results.md", "results_png": RESULTS_FIGURE}

    rec = cache.run("report", conf, upstream, work, label="report")
    if cache.plan:  # listed with its key and status; a plan writes nothing
        return rec
    d = Path(rec["dir"])
    if not all((d / name).is_file() for name in RESULTS_FILES):
        # a report stage from before its results lived in its directory, or deleted files: the
        # upstream records are all here, so rewrite them (cheap: no stage reruns)
        work(d, False)
    publish_results(d, root)
    return rec


def publish_results(d: Path, root: Path) -> None:
    """Copy the report stage ``d``'s results files to ``root`` (each atomically: a temporary file
    beside it, then ``os.replace``), replacing whatever an earlier command left there."""
    for name in RESULTS_FILES:
        tmp = root / f".{name}.tmp-{os.getpid()}"
        try:
            shutil.copyfile(d / name, tmp)
            os.replace(tmp, root / name)
        finally:
            tmp.unlink(missing_ok=True)
