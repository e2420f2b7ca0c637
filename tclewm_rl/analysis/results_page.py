"""The front page's headline table and the results page's secondary summaries, from ``results/``.

- :func:`headline_table`: one row per setting's primary comparison (TC-LeWM − Raw LeWM), named
  before its result: Δ [95 % CI] and p of the seed-level t test, the stratified permutation p, the
  leave-one-out range, the design's minimum detectable effect, and the paper's figure beside it.
- :func:`aggregate_table`: per setting, rliable-style summaries over the units
  (:mod:`tclewm_rl.analysis.aggregate`): each arm's IQM and mean with stratified-bootstrap
  intervals, and the probability that a TC-LeWM unit beats a Raw LeWM unit on the same task.

Each sits in a page between markers (``<!-- results-headline -->``, ``<!-- results-aggregates: NAME
-->``, with their closing ``<!-- /... -->``) that ``scripts/readme_tables.py`` rewrites.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from tclewm_rl.analysis.aggregate import aggregate_summary
from tclewm_rl.analysis.inference import MDE_REPLICATES, primary_result
from tclewm_rl.analysis.results_files import _planning_arms, arms_from_results

__all__ = [
    "AGGREGATES",
    "HEADLINE",
    "PAPER",
    "aggregate_block",
    "aggregate_inputs",
    "aggregate_table",
    "headline_block",
    "headline_table",
    "settings",
]

HEADLINE = "results-headline"
AGGREGATES = "results-aggregates"
_MINUS = "\u2212"

# The paper's TC − Raw on LIBERO (tclewm-paper.tex): Table "suite-wise 10-task training" (Raw and
# TC per suite, 3 seeds) and Table 1 (independent single-task training on LIBERO-Long). It has no
# Raw-vs-TC planning comparison.
PAPER = {
    "suite": {"spatial": (62.4, 86.0), "object": (93.9, 97.0), "goal": (53.4, 88.4), "long": (44.7, 63.6)},
    "single-task": {"long": (26.1, 50.1)},
}


def _signed(x: float) -> str:
    return f"{x:+.1f}".replace("-", _MINUS)


def _p(p: float) -> str:
    return f"{p:.2g}" if p >= 0.001 else "< 0.001"


def _paper(setting: str, strata: Sequence[str]) -> str:
    if setting == "single-task":
        suites = sorted({s.split("/")[0] for s in strata})
        if suites == ["long"]:
            raw, tc = PAPER["single-task"]["long"]
            return f"{_signed(tc - raw)} (Raw {raw}, TC {tc} %; LIBERO-Long, Table 1)"
        return "–"
    have = [s for s in strata if s in PAPER["suite"]]
    if setting == "suite" and have and len(have) == len(strata):
        ds = [PAPER["suite"][s][1] - PAPER["suite"][s][0] for s in have]
        each = ", ".join(f"{s} {_signed(d)}" for s, d in zip(have, ds))
        return f"{_signed(sum(ds) / len(ds))} ({each}; LIBERO, suite-wise table)"
    return "–"


def settings(recs: Sequence[Mapping[str, Any]]) -> list[dict]:
    """Every primary comparison of ``recs``: ``{"name", "experiment", "arms" (label -> Arm), "a",
    "b", "display", "strata", "design", "paper", "setting"}``, BC first then planning per k.

    A record whose primary arms have one training seed somewhere (the budget pilot: rollouts
    only) has no seed-level primary result and is left out."""
    out = []
    for rec in recs:
        if rec.get("arms") and rec.get("comparisons"):
            arms = arms_from_results(rec)
            a, b = rec["comparisons"][0]
            if any(arms[x].num_seeds(h) < 2 for x in (a, b) for h in range(arms[x].num_suites)):
                continue
            display = {x["label"]: x.get("display", x["label"]) for x in rec["arms"]}
            strata = list(rec["strata"])
            single = rec.get("setting") == "single-task"
            S = arms[a].num_seeds(0)
            n = int(arms[a].rollouts[0].sum() / S)
            suites = sorted({s.split("/")[0] for s in strata})
            name = (
                f"BC, single-task, {'/'.join(suites)}" if single else f"BC, suite-wise, {' + '.join(strata)}"
            )
            design = (
                f"{len(strata)} tasks × {S} seeds per arm × {n} rollouts"
                if single
                else f"{len(strata)} suites × {S} seeds per arm × {n} rollouts"
            )
            out.append({"name": name, "experiment": rec["experiment"], "arms": arms, "a": a, "b": b,
                        "display": display, "strata": strata, "design": design,
                        "paper": _paper(rec.get("setting", "suite"), strata),
                        "setting": rec.get("setting", "suite")})  # fmt: skip
        pl = rec.get("planning")
        if pl and pl.get("comparisons"):
            a, b = pl["comparisons"][0]
            display = {x["label"]: x.get("display", x["label"]) for x in pl["arms"]}
            for k in map(str, pl["ks"]):
                arms = _planning_arms(pl, k)
                S = arms[a].num_seeds(0)
                pairs = int(arms[a].rollouts[0].sum() / S)
                out.append({"name": f"planning, {' + '.join(pl['groups'])}, k = {k}",
                            "experiment": rec["experiment"], "arms": arms, "a": a, "b": b,
                            "display": display, "strata": list(pl["groups"]),
                            "design": f"{S} seeds per arm × {pairs} start/goal pairs",
                            "paper": "– (the paper has no planning comparison)",
                            "setting": "planning"})  # fmt: skip
    # the same order whatever order the records come in: BC suite-wise, single-task, then planning
    rank = {"suite": 0, "all": 0, "single-task": 1, "planning": 2}
    return sorted(out, key=lambda st: (rank.get(st["setting"], 1), st["experiment"]))


def headline_table(recs: Sequence[Mapping[str, Any]], *, replicates: int = MDE_REPLICATES) -> str:
    """The headline table of every setting's primary comparison, as markdown."""
    lines = [
        "| setting (design) | TC − Raw, points: Δ [95 % CI], p | permutation p | leave-one-out Δ range | "
        "smallest gain detectable (80 % power) | the paper's TC − Raw |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for st in settings(recs):
        names = st["strata"]
        res = primary_result(st["arms"][st["a"]], st["arms"][st["b"]], names, replicates=replicates)
        lo, hi = res["ci"]
        perm = res["permutation"]
        loo = res["leave_one_out"]
        left = "tasks" if loo and (loo["unit"] == "task" or st["setting"] == "single-task") else "suites"
        loo_cell = (
            f"[{_signed(100 * loo['range'][0])}, {_signed(100 * loo['range'][1])}] ({left})" if loo else "–"
        )
        mde = res["mde"]
        mde_cell = f"{_signed(100 * mde['mde'])}" if mde["reachable"] else "none below 100"
        lines.append(
            f"| {st['name']}: {st['design']} | {_signed(100 * res['delta'])} [{_signed(100 * lo)}, "
            f"{_signed(100 * hi)}], p = {_p(res['p'])} | {_p(perm['p'])}"
            f"{' (exact)' if perm['exact'] else ''} | {loo_cell} | {mde_cell} | {st['paper']} |"
        )
    return "\n".join(lines) + "\n"


def headline_block(recs: Sequence[Mapping[str, Any]], *, replicates: int = MDE_REPLICATES) -> str:
    return f"<!-- {HEADLINE} -->\n{headline_table(recs, replicates=replicates)}<!-- /{HEADLINE} -->"


def aggregate_inputs(recs: Sequence[Mapping[str, Any]], *, n_boot: int | None = None) -> list[dict]:
    """Per setting (:func:`settings`) its :func:`~tclewm_rl.analysis.aggregate.aggregate_summary`."""
    out = []
    for st in settings(recs):
        kw = {"n_boot": n_boot} if n_boot else {}
        out.append({**st, "summary": aggregate_summary(st["arms"], st["a"], st["b"], **kw)})
    return out


def aggregate_table(rec: Mapping[str, Any], *, n_boot: int | None = None) -> str:
    """The rliable-style secondary summaries of one experiment's settings, as markdown."""
    lines = [
        "Secondary summaries over the units (rliable's definitions; 95 % percentile intervals of a "
        "stratified bootstrap that resamples the units of every arm and task on their own; "
        "descriptive, not tests, and narrower than the seed-level intervals where a unit spans several "
        "tasks, since each task's units are resampled on their own): the interquartile mean (IQM) of "
        "the unit success rates, and "
        "P(TC > Raw), the probability that a TC-LeWM unit beats a Raw LeWM unit on the same task "
        "(0.5: neither tends to win):",
        "",
        "| setting | arm | IQM, % [95 % CI] | unit scores (tasks) | P(TC > Raw) [95 % CI] |",
        "| --- | --- | --- | --- | --- |",
    ]
    for st in aggregate_inputs([rec], n_boot=n_boot):
        s = st["summary"]
        poi = s["poi"]
        for j, (lab, e) in enumerate(s["arms"].items()):
            iq = e["iqm"]
            poi_cell = f"{poi['value']:.2f} [{poi['ci'][0]:.2f}, {poi['ci'][1]:.2f}]" if j == 0 else ""
            lines.append(
                f"| {st['name'] if j == 0 else ''} | {st['display'][lab]} | {100 * iq['value']:.1f} "
                f"[{100 * iq['ci'][0]:.1f}, {100 * iq['ci'][1]:.1f}] | {e['runs']} ({s['n_tasks']} "
                f"{'tasks' if s['tasks'] == 'task' or st['setting'] == 'single-task' else 'suites'}) "
                f"| {poi_cell} |"
            )
    return "\n".join(lines) + "\n"


def aggregate_block(rec: Mapping[str, Any], *, n_boot: int | None = None) -> str:
    name = rec["experiment"]
    return (
        f"<!-- {AGGREGATES}: {name} -->\n{aggregate_table(rec, n_boot=n_boot)}<!-- /{AGGREGATES}: {name} -->"
    )
