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
  ``results.json`` (representation summary, per-task and stage-wise tables).

:func:`export_comparison` gathers these from a finished comparison's run directory;
:func:`results_tables` turns a ``results.json`` into the README's result tables with the
statistics of :mod:`tclewm_rl.analysis.stats` (``scripts/readme_tables.py`` is its command line).

Examples:
    >>> rec = {"format": RESULTS_FORMAT, "experiment": "toy", "strata": ["goal"], "setting": "suite",
    ...        "arms": [{"label": "tc", "display": "TC"}, {"label": "raw", "display": "Raw"}],
    ...        "comparisons": [["tc", "raw"]],
    ...        "counts": {"tc": {"goal": [{"seed": 0, "successes": 120, "rollouts": 200},
    ...                                   {"seed": 1, "successes": 110, "rollouts": 200}]},
    ...                   "raw": {"goal": [{"seed": 0, "successes": 100, "rollouts": 200},
    ...                                    {"seed": 1, "successes": 96, "rollouts": 200}]}}}
    >>> print(results_tables(check_results(rec)).splitlines()[-1])
    | TC − Raw | +8.5 [−6.7, +23.7], p = 0.14 |
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tclewm_rl.analysis.stats import Arm, arm_summary, compare_arms

__all__ = [
    "RESULTS_FORMAT",
    "RESULTS_NAME",
    "arms_from_results",
    "check_results",
    "export_comparison",
    "figure_input",
    "load_results",
    "marked_block",
    "replace_marked_block",
    "results_tables",
]

RESULTS_FORMAT = "tclewm-rl/results/1"
RESULTS_NAME = "results.json"
_MINUS = "\u2212"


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
    try:
        rec = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{p} is not JSON ({err})") from err
    return check_results(rec, where=str(p))


def check_results(rec: Mapping[str, Any], where: str = "results") -> dict[str, Any]:
    """``rec`` itself once its structure is checked; a ValueError naming what is wrong otherwise."""
    if not isinstance(rec, Mapping) or rec.get("format") != RESULTS_FORMAT:
        got = rec.get("format") if isinstance(rec, Mapping) else type(rec).__name__
        raise ValueError(f"{where}: format {got!r} is not {RESULTS_FORMAT!r}")
    for k in ("experiment", "strata", "arms", "counts", "comparisons"):
        if k not in rec:
            raise ValueError(f"{where}: missing {k!r} (a {RESULTS_FORMAT} record needs it)")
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
                c, n = s.get("successes"), s.get("rollouts")
                if not (isinstance(c, int) and isinstance(n, int) and 0 <= c <= n and n >= 1):
                    raise ValueError(
                        f"{where}: {lab}/{stratum}/seed {s.get('seed')}: need integer 0 <= successes <= "
                        f"rollouts, rollouts >= 1; got {c} of {n}"
                    )
                tasks = s.get("tasks")
                if tasks and (
                    sum(t["successes"] for t in tasks.values()),
                    sum(t["rollouts"] for t in tasks.values()),
                ) != (c, n):
                    raise ValueError(
                        f"{where}: {lab}/{stratum}/seed {s.get('seed')}: per-task counts do not add up"
                    )
    return dict(rec)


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
def _signed(x: float) -> str:
    return f"{100 * x:+.1f}".replace("-", _MINUS)


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _p(p: float) -> str:
    return f"{p:.2g}" if p >= 0.001 else "< 0.001"


def _arm_cell(e: dict, with_seeds: bool) -> str:
    lo, hi = e["ci"]
    several = e.get("n_seeds", 1) > 1  # one seed: no spread to show
    seeds = ", ".join(_pct(x) for x in e["per_seed"]) + "; " if with_seeds and several else ""
    std = f" ± {_pct(e['std'])}" if "std" in e and several else ""
    return f"{_pct(e['mean'])}{std} % [{_pct(lo)}, {_pct(hi)}] ({seeds}{e['successes']}/{e['rollouts']})"


def _delta_cell(e: dict) -> str:
    lo, hi = e["ci"]
    return f"{_signed(e['delta'])} [{_signed(lo)}, {_signed(hi)}], p = {_p(e['p'])}"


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


def results_tables(rec: Mapping[str, Any]) -> str:
    """The result tables of one experiment as markdown: every arm's success (mean ± std over
    training seeds, 95 % CI, per seed, successes / rollouts) and every comparison's Δ with its
    95 % CI and p, per stratum and on average, from :mod:`tclewm_rl.analysis.stats`. The
    single-task setting (or more than 4 strata) has one row per stratum instead of a column."""
    arms = arms_from_results(rec)
    strata = list(rec["strata"])
    display = {a["label"]: a.get("display", a["label"]) for a in rec["arms"]}
    summ = {lab: arm_summary(arm) for lab, arm in arms.items()}
    comps = [(a, b, compare_arms(arms[a], arms[b])) for a, b in rec["comparisons"]]
    cols = [*strata, "avg"] if len(strata) > 1 else strata
    names = [*strata, "average"] if len(strata) > 1 else strata

    def arm_entry(lab, col):
        s = summ[lab]
        return s["avg"] if col == "avg" else s["suites"][strata.index(col)]

    def comp_entry(d, col):
        return d["avg"] if col == "avg" else d["suites"][strata.index(col)]

    seeds = sorted({s["seed"] for lab in arms for st in strata for s in rec["counts"][lab][st]})
    method = next(iter(summ.values()))["method"]
    unit = "(task, training seed)" if rec.get("setting") == "single-task" else "training seed"
    ci_name = (
        "95 % CI: t over training seeds"
        if method == "seed level"
        else "95 % CI: bootstrap of rollouts; rollouts only"
    )
    head = (
        f"mean ± std over training seeds [{ci_name}]; per seed {', '.join(map(str, seeds))}"
        if len(seeds) > 1
        else f"training seed {seeds[0]} [{ci_name}]"
    )
    lines = [f"Success ({head}; successes / rollouts):", ""]
    transpose = rec.get("setting") == "single-task" or len(strata) > 4
    labels = list(arms)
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
            lines.append(
                f"| {name} | " + " | ".join(_arm_cell(arm_entry(lab, c), False) for lab in labels) + " |"
            )
    test = (
        f"the seed-level t test and interval (the {unit} as the unit; Welch–Satterthwaite df; p < 0.05 "
        "exactly when the CI excludes 0)"
        if comps and comps[0][2]["method"] == "seed level"
        else "rollouts only: bootstrap CI of rollouts and Fisher's exact p on pooled rollouts, "
        "no seed variance"
    )
    lines += ["", f"Differences in percentage points: Δ [95 % CI], p — {test}:", ""]
    if not transpose:
        lines += ["| Difference | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(cols)]
        for a, b, d in comps:
            lines.append(
                f"| {display[a]} {_MINUS} {display[b]} | "
                + " | ".join(_delta_cell(comp_entry(d, c)) for c in cols)
                + " |"
            )
    else:
        heads = [f"{display[a]} {_MINUS} {display[b]}" for a, b, _ in comps]
        lines += ["| Stratum | " + " | ".join(heads) + " |", "| --- |" + " --- |" * len(comps)]
        for c, name in zip(cols, names):
            lines.append(
                f"| {name} | " + " | ".join(_delta_cell(comp_entry(d, c)) for _, _, d in comps) + " |"
            )
    return "\n".join(lines) + "\n"


def marked_block(rec: Mapping[str, Any]) -> str:
    """:func:`results_tables` between the README markers of the experiment (what ``--write`` puts
    in, and ``--check`` compares)."""
    name = rec["experiment"]
    return f"<!-- results-tables: {name} -->\n{results_tables(rec)}<!-- /results-tables: {name} -->"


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


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} does not exist ({what}); is the comparison finished (its report stage run)?"
        )
    return json.loads(path.read_text())


def export_comparison(
    run_dir: str | os.PathLike, dest: str | os.PathLike, experiment: str | None = None
) -> Path:
    """Gather a finished comparison's per-rollout records, configs and machines into ``dest``.

    Reads ``run_dir/results.json`` (the report stage's, which names every stage directory), every
    evaluation stage's ``results.json`` (its per-rollout records) and every stage's ``done.json``
    (config, key, seconds, machine). Writes ``dest/results.json`` (format ``tclewm-rl/results/1``,
    counts per arm, suite, training seed and task, recomputed from the records), ``dest/rollouts/``,
    ``dest/stages.json`` and ``dest/comparison.json``; no checkpoints, datasets or videos.
    Refuses a ``dest`` that already holds a ``results.json``.
    """
    run_dir, dest = Path(run_dir), Path(dest)
    comp = _read_json(run_dir / "results.json", "the comparison's report")
    if "runs" not in comp or "variants" not in comp:
        raise ValueError(
            f"{run_dir / 'results.json'} is not a comparison's results.json (no 'runs' / 'variants')"
        )
    if (dest / RESULTS_NAME).exists():
        raise FileExistsError(f"{dest / RESULTS_NAME} exists; export into a new folder under results/")
    experiment = experiment or dest.name
    suites = list(comp["suites"])
    arms = [{"label": v["label"], "display": v.get("display", v["label"]),
             "kind": "method" if "method" in v and v.get("method") in ("raw", "tc") else "baseline"}
            for v in comp["variants"]]  # fmt: skip
    counts: dict[str, dict] = {a["label"]: {} for a in arms}
    rollouts: dict[str, dict] = {}
    stages: list[dict] = []
    seen: set[str] = set()

    def stage_record(rel: str) -> dict:
        d = run_dir / rel
        rec = _read_json(d / "done.json", f"the marker of stage {rel}")
        if rel not in seen:
            seen.add(rel)
            stages.append({"dir": rel, **{k: rec.get(k) for k in _STAGE_FIELDS}})
        return rec

    files: list[tuple[Path, dict]] = []
    for suite in suites:
        runs = comp["runs"][suite]
        stage_record(runs["collect"])
        for kind in ("wm", "bc"):
            for rel in runs.get(kind, {}).values():
                stage_record(rel)
        for rel in runs.get("analyze", {}).values():
            stage_record(rel)
        for name, rel in sorted(runs["eval"].items()):
            label, seed_txt = name.rsplit("/seed", 1)
            seed = int(seed_txt)
            rec = stage_record(rel)
            ev = _read_json(
                run_dir / rel / rec["outputs"].get("results", "results.json"), f"evaluation {name}"
            )
            tasks: dict[str, dict] = {}
            for r in ev["rollouts"]:
                t = tasks.setdefault(r["task"], {"successes": 0, "rollouts": 0})
                t["successes"] += int(bool(r["success"]))
                t["rollouts"] += 1
            order = list(ev["config"].get("tasks") or tasks)
            tasks = {t: tasks[t] for t in order if t in tasks}
            counts.setdefault(label, {}).setdefault(suite, []).append(
                {"seed": seed, "successes": sum(t["successes"] for t in tasks.values()),
                 "rollouts": sum(t["rollouts"] for t in tasks.values()), "tasks": tasks}
            )  # fmt: skip
            path = Path("rollouts") / suite / f"{label}-seed{seed}.json"
            rollouts.setdefault(suite, {}).setdefault(label, {})[str(seed)] = str(path)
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
    check_results(out, where=str(dest / RESULTS_NAME))
    dest.mkdir(parents=True, exist_ok=True)
    for path, content in files:
        (dest / path).parent.mkdir(parents=True, exist_ok=True)
        (dest / path).write_text(json.dumps(content, indent=1, default=str) + "\n")
    (dest / "stages.json").write_text(json.dumps(stages, indent=1, default=str) + "\n")
    (dest / "comparison.json").write_text(json.dumps(comp, indent=1, default=str) + "\n")
    (dest / RESULTS_NAME).write_text(json.dumps(out, indent=1, ensure_ascii=False, default=str) + "\n")
    return dest / RESULTS_NAME


def replace_marked_block(text: str, rec: Mapping[str, Any]) -> tuple[str, bool]:
    """``text`` with the experiment's marked block replaced by a fresh one; and whether it had one."""
    name = rec["experiment"]
    start, end = f"<!-- results-tables: {name} -->", f"<!-- /results-tables: {name} -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        return text, False
    return text[:i] + marked_block(rec) + text[j + len(end) :], True
