"""Results that survive the machine: an experiment's record under ``results/<experiment>/``.

A run directory holds checkpoints, datasets and caches and lives on one machine; when the machine
goes, so does any re-analysis. What a report needs is small, so it is committed to git instead:

- ``results.json`` (format ``tclewm-rl/results/1``): the arms and their display names, the strata
  (suites, or tasks in the single-task setting), the comparisons to report, and per arm, stratum
  and training seed the successes and rollouts (per task too where known), the config, the
  machines the stages ran on and, for an exported run, where the per-rollout records are;
- ``rollouts/<stratum>/<arm>-seed<k>.json`` (exported runs): every evaluation's per-rollout
  records with its evaluation config and policy metadata;
- ``stages.json`` (exported runs): every stage's kind, key, label, config, inputs, seconds, finish
  time and machine (no checkpoints, no datasets), and ``comparison.json``: the comparison's own
  ``results.json`` (representation summary, per-task and stage-wise tables);
- for a comparison with planning stages (``compare.py --planning-ks``), ``results.json["planning"]``
  (per k, arm, group and training seed the successes and pairs not solved at the start, per task;
  the pair counts; the baselines' counts; the open-loop R²) and ``planning/<group>/<stage>.json``:
  every planning stage's per-pair records with its config. A ``--planning-only`` comparison has no
  BC arms (``arms`` is empty) and only these.

:func:`export_comparison` gathers these from a finished comparison's run directory;
:func:`results_tables` (BC) and :func:`planning_tables` (planning) turn a ``results.json`` into the
README's result tables with the statistics of :mod:`tclewm_rl.analysis.stats`
(``scripts/readme_tables.py`` is their command line).

Examples:
    >>> rec = {"format": RESULTS_FORMAT, "experiment": "toy", "strata": ["goal"], "setting": "suite",
    ...        "arms": [{"label": "tc", "display": "TC"}, {"label": "raw", "display": "Raw"}],
    ...        "comparisons": [["tc", "raw"]],
    ...        "counts": {"tc": {"goal": [{"seed": 0, "successes": 120, "rollouts": 200},
    ...                                   {"seed": 1, "successes": 110, "rollouts": 200}]},
    ...                   "raw": {"goal": [{"seed": 0, "successes": 100, "rollouts": 200},
    ...                                    {"seed": 1, "successes": 96, "rollouts": 200}]}}}
    >>> print(results_tables(check_results(rec), replicates=200).splitlines()[-3])
    | TC − Raw | **+8.5 [−6.7, +23.7], p = 0.14** (primary) |
"""

from __future__ import annotations

import json
import math
import os
import statistics
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tclewm_rl.analysis.stats import Arm, arm_summary, compare_arms
from tclewm_rl.analysis.table_cells import (
    _MINUS,
    _arm_cell,
    _avg_delta_cells,
    _delta_cell,
    _newcombe_cell,
    _p,
    _pct,
    _task_cell,
    _wilson_cell,
    primary_line,
)
from tclewm_rl.errors import UnreadableFileError, UnsafeFileError
from tclewm_rl.safe_io import Each, check_shape, inside, read_json, write_inside

__all__ = [
    "MANY_STRATA",
    "RESULTS_FORMAT",
    "RESULTS_NAME",
    "arms_from_results",
    "check_results",
    "export_comparison",
    "figure_input",
    "load_results",
    "marked_block",
    "pair_counts",
    "planning_by_start_distance",
    "planning_statistics",
    "planning_tables",
    "replace_marked_block",
    "representation_table",
    "results_tables",
]

RESULTS_FORMAT = "tclewm-rl/results/1"
RESULTS_NAME = "results.json"
# more strata than this: tables get a row per stratum, rows and figure columns the tags T0, T1, ...
MANY_STRATA = 4


# ----------------------------------------------------------------------------------------------
# reading and checking
# ----------------------------------------------------------------------------------------------
def load_results(path: str | os.PathLike) -> dict[str, Any]:
    """The checked ``results.json`` of ``path`` (the file, or the experiment's folder)."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULTS_NAME
    if not p.is_file():
        raise FileNotFoundError(
            f"{p} does not exist; give an experiment folder under results/ or its {RESULTS_NAME}"
        )
    return check_results(read_json(p, shape=dict), where=str(p))


_RESULTS_SHAPE = {"experiment": str, "strata": [str], "arms": [{"label": str}], "comparisons": [[str]],
                  "counts": Each(Each([{"seed": int}]))}  # fmt: skip


def check_results(rec: Mapping[str, Any], where: str = "results") -> dict[str, Any]:
    """``rec`` itself once its structure is checked; a ValueError naming what is wrong otherwise."""
    if not isinstance(rec, Mapping) or rec.get("format") != RESULTS_FORMAT:
        got = rec.get("format") if isinstance(rec, Mapping) else type(rec).__name__
        raise ValueError(f"{where}: format {got!r} is not {RESULTS_FORMAT!r}")
    for k in ("experiment", "strata", "arms", "counts", "comparisons"):
        if k not in rec:
            raise ValueError(f"{where}: missing {k!r} (a {RESULTS_FORMAT} record needs it)")
    check_shape(rec, _RESULTS_SHAPE, where)
    labels = [a["label"] for a in rec["arms"]]
    for a, b in rec["comparisons"]:
        if a not in labels or b not in labels:
            raise ValueError(f"{where}: comparison {a} − {b} names an arm not in arms {labels}")
    for lab in labels:
        by = rec["counts"].get(lab)
        if by is None:
            raise ValueError(f"{where}: no counts for arm {lab!r}")
        for stratum in rec["strata"]:
            seeds = by.get(stratum)
            if not seeds:
                raise ValueError(f"{where}: arm {lab!r} has no seeds in {stratum!r}")
            for s in seeds:
                _check_seed(s, "rollouts", f"{where}: {lab}/{stratum}/seed {s.get('seed')}")
    if "representation" in rec:
        _check_representation(rec["representation"], rec["strata"], where)
    if "planning" in rec:
        _check_planning(rec["planning"], where)
    elif not labels:
        raise ValueError(f"{where}: no arms and no planning results: nothing to report")
    return dict(rec)


def _check_seed(
    s: Mapping[str, Any], n_field: str, where: str, *, min_n: int = 1, tasks_needed: bool = False
):
    """One training seed's counts: integer 0 <= successes <= ``n_field`` (>= ``min_n``), and per-task
    counts (where given, or always with ``tasks_needed``) that add up to them."""
    c, n = s.get("successes"), s.get(n_field)
    if not (isinstance(c, int) and isinstance(n, int) and 0 <= c <= n and n >= min_n):
        raise ValueError(
            f"{where}: need integer 0 <= successes <= {n_field}, {n_field} >= {min_n}; got {c} of {n}"
        )
    tasks = s.get("tasks") or {}
    if (tasks or tasks_needed) and (
        sum(t["successes"] for t in tasks.values()),
        sum(t[n_field] for t in tasks.values()),
    ) != (c, n):
        raise ValueError(f"{where}: per-task counts do not add up")


def _check_representation(rep: Any, strata, where: str) -> None:
    """``{"names": {key: name}, "values": {stratum: {label: {key: [one number per seed]}}}}``."""
    if not isinstance(rep, Mapping) or not isinstance(rep.get("values"), Mapping):
        raise ValueError(
            f"{where}: 'representation' must be an object with 'values' (per stratum, arm, metric)"
        )
    for stratum, by in rep["values"].items():
        if stratum not in strata:
            raise ValueError(f"{where}: representation names stratum {stratum!r}, not one of {list(strata)}")
        for lab, metrics in by.items():
            for key, xs in metrics.items():
                ok = (
                    isinstance(xs, list)
                    and xs
                    and all(
                        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                        for x in xs
                    )
                )
                if not ok:
                    raise ValueError(
                        f"{where}: representation {stratum}/{lab}/{key}: need a list of finite numbers "
                        f"(one per training seed), got {xs!r}"
                    )


def _check_planning(pl: Any, where: str) -> None:
    if not isinstance(pl, Mapping):
        raise ValueError(f"{where}: 'planning' must be an object, got {type(pl).__name__}")
    for k in ("ks", "groups", "arms", "comparisons", "counts", "pairs", "baselines"):
        if k not in pl:
            raise ValueError(f"{where}: planning: missing {k!r}")
    labels = [a["label"] for a in pl["arms"]]
    for a, b in pl["comparisons"]:
        if a not in labels or b not in labels:
            raise ValueError(f"{where}: planning comparison {a} − {b} names an arm not in {labels}")
    for k in map(str, pl["ks"]):
        for lab in labels:
            by = pl["counts"].get(k, {}).get(lab)
            if by is None or any(not by.get(g) for g in pl["groups"]):
                raise ValueError(f"{where}: planning k = {k}: arm {lab!r} lacks a group's seeds")
            for g in pl["groups"]:
                for s in by[g]:
                    at = f"{where}: planning k = {k} {lab}/{g}/seed {s.get('seed')}"
                    _check_seed(s, "pairs", at, min_n=0, tasks_needed=True)


def arms_from_results(rec: Mapping[str, Any]) -> dict[str, Arm]:
    """Per arm label an :class:`~tclewm_rl.analysis.stats.Arm` over ``rec["strata"]`` (per task
    where every seed of a stratum has per-task counts, else each seed as one pooled column)."""
    out = {}
    for a in rec["arms"]:
        succ, roll = [], []
        for stratum in rec["strata"]:
            seeds = rec["counts"][a["label"]][stratum]
            tasks = [list(s["tasks"]) for s in seeds if s.get("tasks")]
            if len(tasks) == len(seeds) and all(t == tasks[0] for t in tasks):
                succ.append([[s["tasks"][t]["successes"] for t in tasks[0]] for s in seeds])
                roll.append([[s["tasks"][t]["rollouts"] for t in tasks[0]] for s in seeds])
            else:
                succ.append([[s["successes"]] for s in seeds])
                roll.append([[s["rollouts"]] for s in seeds])
        out[a["label"]] = Arm.from_counts(succ, roll)
    return out


# ----------------------------------------------------------------------------------------------
# the README's tables
# ----------------------------------------------------------------------------------------------
def figure_input(rec: Mapping[str, Any]) -> dict[str, Any]:
    """What :func:`tclewm_rl.analysis.plots.plot_comparison` draws, computed from a committed
    results file with the same statistics as :func:`results_tables`, so that a figure can be
    redrawn whenever the method changes (``scripts/readme_tables.py --figure``).

    Examples:
        >>> rec = load_results(Path(__file__).parents[2] / "results" / "decisive-2026-12-17")
        >>> fig = figure_input(rec)
        >>> fig["suites"], [c["a"] + "-" + c["b"] for c in fig["statistics"]["comparisons"]]
        (['spatial', 'goal'], ['tc-raw', 'raw-random', 'tc-random'])
        >>> round(fig["statistics"]["comparisons"][0]["avg"]["delta"], 3)
        0.02
    """
    arms = arms_from_results(rec)
    strata = list(rec["strata"])
    out_arms = {}
    for lab, arm in arms.items():
        summ = arm_summary(arm)
        out_arms[lab] = {**dict(zip(strata, summ["suites"])), "avg": summ["avg"]}
    comps = []
    for a, b in rec["comparisons"]:
        d = compare_arms(arms[a], arms[b])
        comps.append({"a": a, "b": b, **dict(zip(strata, d["suites"])), "avg": d["avg"]})
    return {
        "suites": strata,
        "variants": [{"label": a["label"], "display": a.get("display", a["label"])} for a in rec["arms"]],
        "statistics": {"arms": out_arms, "comparisons": comps},
    }


def results_tables(rec: Mapping[str, Any], *, replicates: int | None = None) -> str:
    """The result tables of one experiment as markdown, from :mod:`tclewm_rl.analysis.stats`.

    Every arm's success per stratum and on average, then every comparison's Δ: the first
    comparison is the setting's primary (Δ [95 % CI], p, and below the table its permutation p,
    leave-one-out range and minimum detectable effect, :func:`tclewm_rl.analysis.inference.primary_result`
    with ``replicates`` simulated runs), the others carry their Holm-adjusted p and are exploratory.
    Only the average has a p. The single-task setting (or more than 4 strata) has one row per
    stratum: each arm's per-seed values and pooled counts with a Wilson interval, and each Δ with
    Newcombe's interval of the pooled counts, both of rollouts only and descriptive. An average's
    spread is the SD over the units it averages."""
    from tclewm_rl.analysis.inference import MDE_REPLICATES, primary_result

    if not rec.get("arms"):
        raise ValueError(
            f"{rec.get('experiment', 'this record')} has no BC arms (a --planning-only comparison?): "
            "its tables are planning_tables(rec), or marked_block(rec) for whatever it holds"
        )
    arms = arms_from_results(rec)
    strata = list(rec["strata"])
    display = {a["label"]: a.get("display", a["label"]) for a in rec["arms"]}
    summ = {lab: arm_summary(arm) for lab, arm in arms.items()}
    comps = [(a, b, compare_arms(arms[a], arms[b])) for a, b in rec["comparisons"]]
    cols = [*strata, "avg"] if len(strata) > 1 else strata
    # many strata are also T0, T1, ... (the figure's columns, as the paper's Table 1)
    tagged = [f"T{i} {st}" for i, st in enumerate(strata)] if len(strata) > MANY_STRATA else strata
    names = [*tagged, "average"] if len(strata) > 1 else strata

    def arm_entry(lab, col):
        s = summ[lab]
        return s["avg"] if col == "avg" else s["suites"][strata.index(col)]

    def comp_entry(d, col):
        return d["avg"] if col == "avg" else d["suites"][strata.index(col)]

    seeds = sorted({s["seed"] for lab in arms for st in strata for s in rec["counts"][lab][st]})
    method = next(iter(summ.values()))["method"]
    single = rec.get("setting") == "single-task"
    unit = "(task, training seed)" if single else "training seed"
    units = "units" if single else "(suite, training seed) units"
    transpose = single or len(strata) > MANY_STRATA
    labels = list(arms)
    seed_level = method == "seed level"
    if not seed_level:
        head = (
            f"training seed {seeds[0]} [95 % CI: Wilson score interval of the rollouts; rollouts only]; "
            "successes / rollouts"
        )
    elif transpose:
        head = (
            f"per {'task' if single else 'stratum'}: the mean of its training seeds (per seed "
            f"{', '.join(map(str, seeds))}; pooled successes / rollouts [Wilson 95 % interval of those "
            "rollouts: rollouts only, descriptive]); average: mean ± SD over the "
            f"{units} [95 % CI: t over the {units}]"
        )
    else:
        head = (
            "mean ± SD over training seeds [95 % CI: t over training seeds]; "
            f"per seed {', '.join(map(str, seeds))}; "
            f"successes / rollouts; the average: mean ± SD over the {units} [t interval]"
        )
    lines = [f"Success ({head}):", ""]
    if not transpose:
        lines += ["| Method | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(cols)]
        for lab in labels:
            lines.append(
                f"| {display[lab]} | "
                + " | ".join(_arm_cell(arm_entry(lab, c), c != "avg") for c in cols)
                + " |"
            )
    else:
        lines += ["| Stratum | " + " | ".join(display[lab] for lab in labels) + " |",
                  "| --- |" + " --- |" * len(labels)]  # fmt: skip
        for c, name in zip(cols, names):
            cells = [
                _arm_cell(arm_entry(lab, c), False)
                if c == "avg" or not seed_level
                else _task_cell(arm_entry(lab, c))
                for lab in labels
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if seed_level:
        per = (
            f"per {'task' if single else 'stratum'}: Δ of the pooled counts [Newcombe 95 % interval: "
            "rollouts "
            "only, descriptive, no p]"
            if transpose
            else "per suite: Δ [95 % CI, t over training seeds], no p"
        )
        test = (
            f"{per}; average: Δ [95 % CI], p — the seed-level t test and interval (the {unit} as the unit; "
            "Welch–Satterthwaite df; p < 0.05 exactly when the CI excludes 0); the first comparison is the "
            "primary one, named before the result, the others are exploratory, with Holm's adjustment over "
            f"the {len(comps)} comparisons"
        )
    else:
        test = (
            "rollouts only: Newcombe's score interval and Fisher's exact p on pooled rollouts, "
            "no seed variance"
        )
    lines += ["", f"Differences in percentage points ({test}):", ""]
    avg_cells = _avg_delta_cells(comps)
    if not transpose:
        lines += ["| Difference | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(cols)]
        for (a, b, d), avg in zip(comps, avg_cells):
            cells = [
                avg if c == "avg" or len(cols) == 1 else _delta_cell(comp_entry(d, c), p=not seed_level)
                for c in cols
            ]
            lines.append(f"| {display[a]} {_MINUS} {display[b]} | " + " | ".join(cells) + " |")
    else:
        heads = [f"{display[a]} {_MINUS} {display[b]}" for a, b, _ in comps]
        lines += ["| Stratum | " + " | ".join(heads) + " |", "| --- |" + " --- |" * len(comps)]
        for c, name in zip(cols, names):
            if c == "avg":
                cells = avg_cells
            elif seed_level:
                cells = [_newcombe_cell(arm_entry(a, c), arm_entry(b, c)) for a, b, _ in comps]
            else:
                cells = [_delta_cell(comp_entry(d, c)) for _, _, d in comps]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if seed_level and comps:
        a, b, _ = comps[0]
        res = primary_result(arms[a], arms[b], strata, replicates=replicates or MDE_REPLICATES)
        lines += ["", primary_line(res, display[a], display[b], unit)]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# planning (compare.py --planning-ks): the same statistics, a pair where BC has a rollout
# ----------------------------------------------------------------------------------------------
def _planning_arm(seeds: list[dict]) -> tuple[list[list[int]], list[list[int]]]:
    """[seeds, tasks] successes and pairs over the tasks with a pair left in every seed (the pairs
    do not depend on the model, so the same tasks in every seed)."""
    seeds = sorted(seeds, key=lambda s: s["seed"])
    if all(s.get("tasks") for s in seeds):
        tasks = [
            t for t in seeds[0]["tasks"] if all(s["tasks"].get(t, {}).get("pairs", 0) > 0 for s in seeds)
        ]
        return (
            [[s["tasks"][t]["successes"] for t in tasks] for s in seeds],
            [[s["tasks"][t]["pairs"] for t in tasks] for s in seeds],
        )
    return [[s["successes"]] for s in seeds], [[s["pairs"]] for s in seeds]


def _planning_arms(pl: Mapping[str, Any], k: str) -> dict[str, Arm]:
    """Per planning arm at ``k`` an :class:`Arm` over the groups (per task counts)."""
    arms = {}
    for a in pl["arms"]:
        got = [_planning_arm(pl["counts"][k][a["label"]][g]) for g in pl["groups"]]
        arms[a["label"]] = Arm.from_counts([x[0] for x in got], [x[1] for x in got])
    return arms


def planning_statistics(rec: Mapping[str, Any]) -> dict[str, dict]:
    """Per k (a string) each planning arm's success per group and on average (``arm_summary``) and
    every planning comparison's Δ (``compare_arms``): with >= 2 training seeds per arm the
    seed-level t interval and the test it inverts, with one the rollouts-only (here: pairs-only)
    bootstrap and Fisher's p; computed from the per-task counts of ``rec["planning"]``."""
    pl = rec["planning"]
    groups = list(pl["groups"])
    out = {}
    for k in map(str, pl["ks"]):
        arms = _planning_arms(pl, k)
        summ = {}
        for lab, arm in arms.items():
            s = arm_summary(arm)
            summ[lab] = {**dict(zip(groups, s["suites"])), "avg": s["avg"], "method": s["method"]}
        comps = []
        for a, b in pl["comparisons"]:
            d = compare_arms(arms[a], arms[b])
            comps.append(
                {"a": a, "b": b, **dict(zip(groups, d["suites"])), "avg": d["avg"], "method": d["method"]}
            )
        out[k] = {"arms": summ, "comparisons": comps}
    return out


def planning_tables(rec: Mapping[str, Any], *, replicates: int | None = None) -> str:
    """The planning result tables of one experiment as markdown: per k (and per group, with the
    average where there are several) each arm's success over the pairs not solved at the start, the
    baselines with Wilson intervals, every Δ with its 95 % CI, p and the CI's half-width, and the
    open-loop R² of every arm beside copying the last latent. Each k's first comparison (the
    primary) also gets its permutation p, leave-one-task-out range and minimum detectable effect
    (``replicates`` simulated runs), and Holm's adjustment over the k is shown beside each p."""
    from tclewm_rl.analysis.inference import MDE_REPLICATES, primary_result

    pl = rec["planning"]
    stats = planning_statistics(rec)
    groups = list(pl["groups"])
    display = {a["label"]: a.get("display", a["label"]) for a in pl["arms"]}
    cols = [*groups, "avg"] if len(groups) > 1 else groups
    names = {g: g for g in groups} | {"avg": "average"}
    labels = [a["label"] for a in pl["arms"]]
    bls = list(pl.get("baselines_run", []))
    methods = {arm["method"] for st in stats.values() for arm in st["arms"].values()}
    ci_name = "t over training seeds" if methods == {"seed level"} else "bootstrap of pairs; pairs only"
    lines = [
        f"Planning success over the pairs not solved at the start (mean ± std over training seeds [95 % CI: "
        f"{ci_name}]; per seed; successes / pairs); baselines on the same pairs [Wilson 95 % CI]:",
        "",
        "| k | group | pairs (solved at the start, left out) | "
        + " | ".join([*(display[lab] for lab in labels), *bls])
        + " |",
        "| --- | --- | --- |" + " --- |" * (len(labels) + len(bls)),
    ]
    for k, st in stats.items():
        for c in cols:
            if c == "avg":
                n = sum(pl["pairs"][k][g]["pairs"] for g in groups)
                s0 = sum(pl["pairs"][k][g]["solved_at_start"] for g in groups)
                have = [m for m in bls if all(m in pl["baselines"][k].get(g, {}) for g in groups)]
                pooled = {
                    m: {f: sum(pl["baselines"][k][g][m][f] for g in groups) for f in ("successes", "pairs")}
                    for m in have
                }
            else:
                n, s0 = pl["pairs"][k][c]["pairs"], pl["pairs"][k][c]["solved_at_start"]
                pooled = pl["baselines"][k].get(c, {})
            cells = [_arm_cell(st["arms"][lab][c], True) for lab in labels]
            cells += [_wilson_cell(pooled.get(m)) for m in bls]
            lines.append(f"| {k} | {names[c]} | {n} ({s0}) | " + " | ".join(cells) + " |")
    comps = [(k, d) for k, st in stats.items() for d in st["comparisons"]]
    if comps:
        test = (
            "the seed-level t test and interval (the training seed as the unit; Welch–Satterthwaite df; "
            "p < 0.05 exactly when the CI excludes 0)"
            if {d["method"] for _, d in comps} == {"seed level"}
            else "pairs only: bootstrap CI of pairs and Fisher's exact p on pooled pairs, no seed variance"
        )
        lines += [
            "",
            f"Differences in percentage points: Δ [95 % CI], p, and the CI's half-width — {test}:",
            "",
        ]
        from tclewm_rl.analysis.inference import holm

        heads = [f"{display[a]} {_MINUS} {display[b]}" for a, b in pl["comparisons"]]
        seed_level = {d["method"] for _, d in comps} == {"seed level"}
        # each k is read on its own, as the protocol fixed; Holm's adjustment over the k beside it
        adj = holm([d["avg"]["p"] for _, d in comps]) if seed_level and len(stats) > 1 else None
        lines += ["| k | group | " + " | ".join(heads) + " |", "| --- | --- |" + " --- |" * len(heads)]
        n = 0
        for k, st in stats.items():
            for c in cols:
                cells = []
                for j, d in enumerate(st["comparisons"]):
                    e = d[c]
                    cell = f"{_delta_cell(e)}; half-width {_pct((e['ci'][1] - e['ci'][0]) / 2)}"
                    if adj is not None and (c == "avg" or len(cols) == 1):
                        family = f"the {len(stats)} k" if len(adj) == len(stats) else f"the {len(adj)} tests"
                        cell += f"; Holm p over {family} = {_p(adj[n + j])}"
                    cells.append(cell)
                lines.append(f"| {k} | {names[c]} | " + " | ".join(cells) + " |")
            n += len(st["comparisons"])
        if seed_level:
            lines.append("")
            for k in stats:
                a, b = pl["comparisons"][0]
                arms = _planning_arms(pl, k)
                res = primary_result(arms[a], arms[b], groups, replicates=replicates or MDE_REPLICATES)
                lines.append(f"k = {k}. " + primary_line(res, display[a], display[b], "training seed"))
                lines.append("")
            lines.pop()
    r2 = pl.get("r2") or {}
    if r2:
        ks = next(iter(next(iter(r2.values())).values()))["k"]
        lines += ["", "Open-loop R² on the held-out episodes, k action blocks ahead (mean ± std over "
                  "training seeds), beside copying the last latent:", "",
                  "| Method | group | " + " | ".join(f"R²_{i}" for i in ks) + " | "
                  + " | ".join(f"copy R²_{i}" for i in ks) + " |",
                  "| --- | --- |" + " --- |" * (2 * len(ks))]  # fmt: skip
        for lab, row in r2.items():
            for g, e in row.items():
                cells = [
                    f"{x['mean']:.3f} ± {x['std']:.3f}".replace("-", _MINUS)
                    for x in [*e["r2"], *e["r2_copy"]]
                ]
                lines.append(f"| {display.get(lab, lab)} | {g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def representation_table(rec: Mapping[str, Any]) -> str:
    """The representation summary of an exported comparison as markdown: per metric of its
    analyses (``analyze_checkpoints``' scalars, one analysis per stratum and training seed) and per
    arm, the mean ± SD over those units and their number. Empty where the record has none."""
    rep = rec.get("representation") or {}
    values, names = rep.get("values") or {}, rep.get("names") or {}
    if not values:
        return ""
    display = {a["label"]: a.get("display", a["label"]) for a in rec["arms"]}
    labels = [a["label"] for a in rec["arms"] if any(a["label"] in by for by in values.values())]
    labels += sorted({lab for by in values.values() for lab in by} - set(labels))
    keys = list(dict.fromkeys(k for by in values.values() for m in by.values() for k in m))
    unit = "(task, training seed)" if rec.get("setting") == "single-task" else "(stratum, training seed)"
    lines = [f"Representations (mean ± SD over the {unit} units, one analysis each; n units):", "",
             "| Metric | " + " | ".join(display.get(lab, lab) for lab in labels) + " |",
             "| --- |" + " --- |" * len(labels)]  # fmt: skip
    for k in keys:
        cells = []
        for lab in labels:
            xs = [x for st in rec["strata"] for x in values.get(st, {}).get(lab, {}).get(k, [])]
            if not xs:
                cells.append("–")
                continue
            sd = statistics.stdev(xs) if len(xs) > 1 else 0.0  # sample SD over the units
            cells.append(f"{statistics.fmean(xs):.3f} ± {sd:.3f} ({len(xs)})")
        lines.append(f"| {names.get(k, k)} (`{k}`) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def marked_block(rec: Mapping[str, Any], *, replicates: int | None = None) -> str:
    """The experiment's tables (:func:`results_tables` for its BC arms, :func:`representation_table`
    where it has analyses, then :func:`planning_tables` where it has planning results) between its
    README markers (what ``--write`` puts in, and ``--check`` compares)."""
    name = rec["experiment"]
    parts = [results_tables(rec, replicates=replicates)] if rec["arms"] else []
    parts += [representation_table(rec)] if (rec.get("representation") or {}).get("values") else []
    parts += [planning_tables(rec, replicates=replicates)] if rec.get("planning") else []
    body = "\n".join(parts)
    return f"<!-- results-tables: {name} -->\n{body}<!-- /results-tables: {name} -->"


# ----------------------------------------------------------------------------------------------
# gathering a finished comparison
# ----------------------------------------------------------------------------------------------
_STAGE_FIELDS = (
    "stage",
    "key",
    "label",
    "config",
    "inputs",
    "seconds",
    "attempt_seconds",
    "finished",
    "machine",
)


def _read_json(path: Path, what: str, *, root: Path | None = None, shape: Any = dict) -> dict:
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} does not exist ({what}); is the comparison finished (its report stage run)?"
        )
    return read_json(path, shape=shape, what=what, root=root)


_EXPORT_HINT = (
    "a comparison's results.json names stage directories inside its run folder (it was edited or copied "
    "from elsewhere): export the comparison's own --out"
)


def _name(value: Any, where: str) -> str:
    """``value`` if it is a plain name (a suite, an arm's label, a group, a seed: no ``/``, ``\\``,
    ``..``), for it becomes a file or folder name under the export's ``dest``."""
    if not isinstance(value, str) or not value or value in (".", "..") or any(c in value for c in "/\\\0"):
        raise UnsafeFileError(
            f"{where} is {value!r}, not a name (no '/', '\\', '..'): it becomes a file name under the export "
            f"folder; {_EXPORT_HINT}"
        )
    return value


def _stratum(value: Any, where: str) -> str:
    """``value`` if it is a relative path of plain names (a suite, or ``suite/task`` in the single-task
    setting), for it becomes a folder under the export's ``dest``."""
    parts = value.split("/") if isinstance(value, str) else [""]
    for p in parts:
        _name(p, where)
    return value


def _unit(name: Any, where: str) -> tuple[str, int]:
    """``(label, seed)`` of an evaluation or planning entry's name ``<label>/seed<k>``."""
    label, sep, seed = name.rpartition("/seed") if isinstance(name, str) else ("", "", "")
    if not sep or not seed.isdigit():
        raise UnreadableFileError(f"{where}: entry {name!r} is not '<label>/seed<k>'; {_EXPORT_HINT}")
    return _name(label, f"{where}: the label of {name!r}"), int(seed)


_COMPARISON_SHAPE = {"runs": Each(dict), "variants": [{"label": str}], "suites": [str], "config?": dict,
                     "statistics?": {"comparisons?": [{"a": str, "b": str}]}, "metric_names?": dict,
                     "representation?": Each(Each(dict)), "planning?": dict}  # fmt: skip
_EVAL_SHAPE = {
    "config": {"tasks?": ([str], type(None))},
    "rollouts": [{"task": str, "success": (bool, int, float)}],
}


def export_comparison(
    run_dir: str | os.PathLike, dest: str | os.PathLike, experiment: str | None = None
) -> Path:
    """Gather a finished comparison's per-rollout records, configs and machines into ``dest``.

    Reads ``run_dir/results.json`` (the report stage's, which names every stage directory), every
    evaluation stage's ``results.json`` (its per-rollout records) and every stage's ``done.json``
    (config, key, seconds, machine). Writes ``dest/results.json`` (format ``tclewm-rl/results/1``,
    counts per arm, suite, training seed and task, recomputed from the records), ``dest/rollouts/``,
    ``dest/stages.json`` and ``dest/comparison.json``; no checkpoints, datasets or videos.
    Refuses a ``dest`` that already holds a ``results.json``. Every path the files name stays inside
    ``run_dir`` (links followed, :func:`~tclewm_rl.safe_io.inside`), every name that becomes a file
    under ``dest`` is a plain name, and nothing is written before everything is read and checked.
    """
    run_dir, dest = Path(run_dir), Path(dest)
    comp = _read_json(run_dir / "results.json", "the comparison's report")
    if "runs" not in comp or "variants" not in comp:
        raise ValueError(
            f"{run_dir / 'results.json'} is not a comparison's results.json (no 'runs' / 'variants')"
        )
    where = f"{run_dir / 'results.json'}"
    check_shape(comp, _COMPARISON_SHAPE, where)
    if (dest / RESULTS_NAME).exists():
        raise FileExistsError(f"{dest / RESULTS_NAME} exists; export into a new folder under results/")
    experiment = experiment or dest.name
    suites = [_stratum(st, f"{where}: suites[{i}]") for i, st in enumerate(comp["suites"])]
    arms = [{"label": _name(v["label"], f"{where}: variants[{i}].label"),
             "display": v.get("display", v["label"]),
             "kind": "method" if "method" in v and v.get("method") in ("raw", "tc") else "baseline"}
            for i, v in enumerate(comp["variants"])]  # fmt: skip
    counts: dict[str, dict] = {a["label"]: {} for a in arms}
    rollouts: dict[str, dict] = {}
    stages: list[dict] = []
    seen: set[str] = set()

    def stage_record(rel: Any, field: str = "runs") -> tuple[dict, Path]:
        d = inside(run_dir, rel, what=f"{where}: {field}", hint=_EXPORT_HINT)
        rec = _read_json(
            d / "done.json", f"the marker of stage {rel}", root=run_dir, shape={"outputs?": dict}
        )
        if rel not in seen:
            seen.add(rel)
            stages.append({"dir": rel, **{k: rec.get(k) for k in _STAGE_FIELDS}})
        return rec, d

    def stage_results(rel: Any, field: str, what: str, shape: Any) -> dict:
        rec, d = stage_record(rel, field)
        name = (rec.get("outputs") or {}).get("results", "results.json")
        path = inside(run_dir, name, what=f"stage record {str(d / 'done.json')!r}: outputs.results",
                      base=d, hint=_EXPORT_HINT)  # fmt: skip
        return _read_json(path, what, root=run_dir, shape=shape)

    files: list[tuple[str, dict]] = []
    for suite in suites:
        runs = check_shape(comp["runs"].get(suite), {"collect": str}, where, f"runs.{suite}")
        stage_record(runs["collect"], f"runs.{suite}.collect")
        for kind in ("wm", "bc", "analyze"):
            for name, rel in check_shape(
                runs.get(kind, {}), Each(str), where, f"runs.{suite}.{kind}"
            ).items():
                stage_record(rel, f"runs.{suite}.{kind}.{name}")
        for name, rel in sorted(
            check_shape(runs.get("eval", {}), Each(str), where, f"runs.{suite}.eval").items()
        ):
            label, seed = _unit(name, f"{where}: runs.{suite}.eval")
            ev = stage_results(rel, f"runs.{suite}.eval.{name}", f"evaluation {name}", _EVAL_SHAPE)
            tasks: dict[str, dict] = {}
            for r in ev["rollouts"]:
                t = tasks.setdefault(r["task"], {"successes": 0, "rollouts": 0})
                t["successes"] += int(bool(r["success"]))
                t["rollouts"] += 1
            order = list(ev["config"].get("tasks") or tasks)
            tasks = {t: tasks[t] for t in order if isinstance(t, str) and t in tasks}
            counts.setdefault(label, {}).setdefault(suite, []).append(
                {"seed": seed, "successes": sum(t["successes"] for t in tasks.values()),
                 "rollouts": sum(t["rollouts"] for t in tasks.values()), "tasks": tasks}
            )  # fmt: skip
            path = f"rollouts/{suite}/{label}-seed{seed}.json"
            rollouts.setdefault(suite, {}).setdefault(label, {})[str(seed)] = path
            files.append(
                (path, {"config": ev["config"], "policy": ev.get("policy"), "rollouts": ev["rollouts"]})
            )
    for label in counts:
        for suite in counts[label]:
            counts[label][suite].sort(key=lambda s: s["seed"])
    complete = [a for a in arms if all(counts[a["label"]].get(s) for s in suites)]
    labels = [a["label"] for a in complete]
    comparisons = [[c["a"], c["b"]] for c in comp.get("statistics", {}).get("comparisons", [])
                   if c["a"] in labels and c["b"] in labels]  # fmt: skip
    out = {
        "format": RESULTS_FORMAT,
        "experiment": experiment,
        "source": "exported",
        "note": f"exported from the comparison in {run_dir.resolve()} by tclewm_rl.analysis.results_files",
        "setting": comp.get("config", {}).get("setting", "suite"),
        "strata": suites,
        "arms": complete,
        "comparisons": comparisons,
        "counts": {lab: counts[lab] for lab in labels},
        "rollouts": rollouts,
        "config": {
            "compare": comp.get("config"),
            "resolved": comp.get("resolved"),
            "budget": comp.get("budget"),
        },
        "machines": comp.get("machines"),
        "created": comp.get("created"),
    }
    # the analyses' per-seed scalars, as the report's representation summary averaged them
    rep: dict[str, dict] = {}
    for st, by in (comp.get("representation") or {}).items():
        for lab, metrics in by.items() if st in suites else ():
            kept = {
                k: v["per_seed"] for k, v in metrics.items() if isinstance(v, Mapping) and v.get("per_seed")
            }
            if kept:
                rep.setdefault(st, {})[lab] = kept
    if rep:
        out["representation"] = {"names": comp.get("metric_names", {}), "values": rep}
    if comp.get("planning"):
        out["planning"] = _export_planning(comp["planning"], arms, stage_results, files, where)
    elif not files:
        raise ValueError(
            f"{run_dir / 'results.json'} names no evaluation and no planning stage: nothing to export"
        )
    check_results(out, where=str(dest / RESULTS_NAME))
    # every file through the path rule, results.json last (its presence marks the export whole)
    files += [("stages.json", stages), ("comparison.json", comp)]
    for path, content in files:
        write_inside(dest, path, (json.dumps(content, indent=1, default=str) + "\n").encode(),
                     what=f"export into {str(dest)!r}: {path}", hint=_EXPORT_HINT)  # fmt: skip
    text = json.dumps(out, indent=1, ensure_ascii=False, default=str) + "\n"
    write_inside(dest, RESULTS_NAME, text.encode(), what=f"export into {str(dest)!r}", hint=_EXPORT_HINT)
    return dest / RESULTS_NAME


def pair_counts(records: list[dict], method: str) -> dict[str, dict[str, int]]:
    """Per task (in record order) the pairs not solved at the start and the successes among them."""
    out: dict[str, dict[str, int]] = {}
    for r in records:
        if r["method"] == method:
            t = out.setdefault(r["task"], {"successes": 0, "pairs": 0})
            if not r["solved_at_start"]:
                t["pairs"] += 1
                t["successes"] += int(bool(r["success"]))
    return out


_PLANNING_SHAPE = {"ks": [int], "groups": [str], "runs": Each(Each(str)), "by_k": Each(dict)}
_PLANNING_RESULTS_SHAPE = {
    "config": dict,
    "by_k": Each({"counts": {"pairs": int, "too_short": int, "solved_at_start": int}, "horizon": None,
                  "records": [{"method": str, "task": str, "solved_at_start": (bool, int),
                               "success": (bool, int, float)}]}),
}  # fmt: skip


def _export_planning(pl: dict, arms: list[dict], stage_results, files: list, where: str) -> dict:
    """``results.json["planning"]`` of an export, recomputed from every planning stage's per-pair
    records (which go into ``files`` as ``planning/<group>/<stage>.json``)."""
    check_shape(pl, _PLANNING_SHAPE, where, "planning")
    ks = [str(k) for k in pl["ks"]]
    groups = [_name(g, f"{where}: planning.groups[{i}]") for i, g in enumerate(pl["groups"])]
    counts: dict[str, dict] = {k: {} for k in ks}
    pairs: dict[str, dict] = {k: {} for k in ks}
    baselines: dict[str, dict] = {k: {} for k in ks}
    records: dict[str, dict] = {}
    for g in groups:
        for name, rel in sorted(pl["runs"].get(g, {}).items()):
            if name != "baselines":
                _unit(name, f"{where}: planning.runs.{g}")
            res = stage_results(rel, f"planning.runs.{g}.{name}", f"planning {name}", _PLANNING_RESULTS_SHAPE)
            path = f"planning/{g}/{name.replace('/', '-')}.json"
            records.setdefault(g, {})[name] = path
            files.append((path, {"config": res["config"], "machine": res.get("machine"),
                                 "by_k": {k: {f: b[f] for f in ("counts", "horizon", "records")}
                                          for k, b in res["by_k"].items()}}))  # fmt: skip
            for k in ks:
                b = res["by_k"].get(k)
                if b is None:
                    continue
                seen = pairs[k].setdefault(
                    g, {f: b["counts"][f] for f in ("pairs", "too_short", "solved_at_start")}
                )
                if seen != {f: b["counts"][f] for f in seen}:
                    raise ValueError(
                        f"planning stage {rel}: its pair counts at k = {k} ({b['counts']}) differ from "
                        f"another stage's of {g} ({seen}); the pairs do not depend on the model, so they "
                        "must agree"
                    )
                if name == "baselines":
                    per_task = {
                        m: pair_counts(b["records"], m)
                        for m in dict.fromkeys(r["method"] for r in b["records"])
                    }
                    baselines[k][g] = {
                        m: {f: sum(t[f] for t in tasks.values()) for f in ("successes", "pairs")}
                        for m, tasks in per_task.items()
                    }
                else:
                    label, seed = name.rsplit("/seed", 1)
                    tasks = pair_counts(b["records"], "mpc")
                    counts[k].setdefault(label, {}).setdefault(g, []).append(
                        {"seed": int(seed), "successes": sum(t["successes"] for t in tasks.values()),
                         "pairs": sum(t["pairs"] for t in tasks.values()), "tasks": tasks}
                    )  # fmt: skip
    for by in counts.values():
        for lab in by:
            for g in by[lab]:
                by[lab][g].sort(key=lambda s: s["seed"])
    method_arms = [a for a in arms if all(counts[k].get(a["label"], {}).get(g) for k in ks for g in groups)]
    labels = [a["label"] for a in method_arms]
    comparisons = [[c["a"], c["b"]] for c in (pl["by_k"][ks[0]]["comparisons"] if ks else [])
                   if c["a"] in labels and c["b"] in labels]  # fmt: skip
    return {
        "ks": [int(k) for k in ks],
        "groups": groups,
        "pairs_per_task": pl.get("pairs_per_task"),
        "cem": pl.get("cem"),
        "baselines_run": list(pl.get("baselines_run", [])),
        "arms": method_arms,
        "comparisons": comparisons,
        "counts": counts,
        "pairs": pairs,
        "baselines": baselines,
        "r2": pl.get("r2", {}),
        "records": records,
    }


def replace_marked_block(
    text: str, rec: Mapping[str, Any], *, replicates: int | None = None
) -> tuple[str, bool]:
    """``text`` with the experiment's marked block replaced by a fresh one; and whether it had one."""
    name = rec["experiment"]
    start, end = f"<!-- results-tables: {name} -->", f"<!-- /results-tables: {name} -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        return text, False
    return text[:i] + marked_block(rec, replicates=replicates) + text[j + len(end) :], True


def planning_by_start_distance(
    rec_dir: str | os.PathLike, *, field: str = "start_ee_dist", bins: int = 4
) -> str:
    """A post-hoc description of an exported planning run (``results/<experiment>``): per k, its
    pairs split into ``bins`` quantile bins of the start's distance to the goal (``field`` of the
    per-pair records: ``start_ee_dist`` or ``start_object_dist``, metres; the same bins for every
    arm, since every arm sees the same pairs; tied quantiles, e.g. many zeros, merge into one bin)
    and each arm's success in each bin, pooled over its training seeds and leaving out the pairs
    solved at the start. Pooled counts, not a test: a description."""
    rec = load_results(rec_dir)
    pl, root = rec.get("planning"), Path(rec_dir)
    if not pl:
        raise ValueError(f"{rec_dir}: no planning results (compare.py --planning-ks): nothing to split")
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    display = {a["label"]: a.get("display", a["label"]) for a in pl["arms"]}
    lines = [
        f"Success by the start's distance to the goal (`{field}`, quantile bins over the pairs; "
        "successes / pairs, pooled over training seeds and groups; a description, not a test):",
        "",
    ]
    stages = []  # (arm, its planning stage's per-pair records): each file read once, not per k
    for g, files in pl["records"].items():
        for name, rel in files.items():
            lab = name.split("/")[0]
            if lab in display:  # not the baselines
                path = inside(root, rel, what=f"{root / RESULTS_NAME}: planning.records.{g}.{name}")
                stages.append((lab, _read_json(path, "planning records", root=root)))
    for k in map(str, pl["ks"]):
        rows: dict[str, list[tuple[float, bool]]] = {lab: [] for lab in display}
        for lab, recs in stages:
            for r in recs["by_k"][k]["records"]:
                if r["method"] == "mpc" and not r["solved_at_start"]:
                    if field not in r:
                        raise ValueError(
                            f"{rec_dir}: no {field!r} in {lab}'s planning records; "
                            "use start_ee_dist or start_object_dist"
                        )
                    rows[lab].append((float(r[field]), bool(r["success"])))
        every = np.array([d for v in rows.values() for d, _ in v])
        edges = np.unique(np.quantile(every, np.linspace(0, 1, bins + 1)))  # tied quantiles merge
        if len(edges) < 2:
            edges = np.array([edges[0], edges[0]])
        nb = len(edges) - 1
        heads = [f"{100 * edges[i]:.1f}–{100 * edges[i + 1]:.1f} cm" for i in range(nb)]
        lines += [f"k = {k}:", "", "| arm | " + " | ".join(heads) + " |", "| --- |" + " --- |" * nb]
        for lab, v in rows.items():
            d, s = np.array([x for x, _ in v]), np.array([y for _, y in v])
            idx = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, nb - 1)
            cells = []
            for i in range(nb):
                n, won = int((idx == i).sum()), int(s[idx == i].sum())
                cells.append(f"{_pct(won / n)} % ({won}/{n})" if n else "–")
            lines.append(f"| {display[lab]} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
