"""The cells of the result tables (:mod:`tclewm_rl.analysis.results_files`), as markdown text.

A success rate in percent with its interval and counts; a difference in percentage points with its
interval and, where it has one, its p; the average's cells of a setting's comparisons (the primary
one named as such, the others with Holm's adjustment and labelled exploratory); and the line beside
a primary result (its permutation p, leave-one-out range and minimum detectable effect).
"""

from __future__ import annotations

from collections.abc import Mapping

from tclewm_rl.analysis.stats import wilson_interval

__all__ = ["primary_line"]

_MINUS = "\u2212"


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


def _task_cell(e: dict) -> str:
    """One task's row in the single-task setting: the mean of its units, each unit's value and the
    pooled counts with their Wilson interval (rollouts only: a description, no seed variance)."""
    lo, hi = wilson_interval(e["successes"], e["rollouts"])
    seeds = ", ".join(_pct(x) for x in e["per_seed"])
    return f"{_pct(e['mean'])} % ({seeds}; {e['successes']}/{e['rollouts']} [{_pct(lo)}, {_pct(hi)}])"


def _delta_cell(e: dict, p: bool = True) -> str:
    lo, hi = e["ci"]
    return f"{_signed(e['delta'])} [{_signed(lo)}, {_signed(hi)}]" + (f", p = {_p(e['p'])}" if p else "")


def _newcombe_cell(a: dict, b: dict) -> str:
    """Δ of one task's pooled counts with Newcombe's score interval (rollouts only, descriptive)."""
    from tclewm_rl.analysis.inference import newcombe_interval

    lo, hi = newcombe_interval(a["successes"], a["rollouts"], b["successes"], b["rollouts"])
    return f"{_signed(a['mean'] - b['mean'])} [{_signed(lo)}, {_signed(hi)}]"


def _avg_delta_cells(comps: list) -> list[str]:
    """The average's Δ [CI], p of every comparison: the first (the primary, named before the
    result) as it is, the others with their Holm-adjusted p over all of the setting's comparisons
    and labelled exploratory."""
    from tclewm_rl.analysis.inference import holm

    adj = holm([d["avg"]["p"] for *_, d in comps])
    cells = []
    for k, (*_, d) in enumerate(comps):
        cell = _delta_cell(d["avg"])
        if d["method"] != "seed level":
            cells.append(cell)
        elif k == 0:
            cells.append(f"**{cell}** (primary)")
        else:
            cells.append(f"{cell}; Holm p = {_p(adj[k])} (exploratory)")
    return cells


def primary_line(res: dict, display_a: str, display_b: str, unit: str) -> str:
    """The line beside a primary result: its permutation p, leave-one-out range and the design's
    minimum detectable effect (:func:`tclewm_rl.analysis.inference.primary_result`)."""
    perm = res["permutation"]
    how = (
        f"exact over its {perm['splits']:,} splits" if perm["exact"] else f"{perm['n_perm']:,} random splits"
    )
    parts = [
        f"stratified permutation p = {_p(perm['p'])} ({how}; the smallest it can give: {_p(perm['min_p'])})"
    ]
    loo = res["leave_one_out"]
    if loo:
        lo, hi = loo["range"]
        parts.append(
            f"leaving out one {'task' if loo['unit'] == 'task' or unit.startswith('(task') else 'suite'} "
            f"at a time Δ ranges over [{_signed(lo)}, {_signed(hi)}] (largest p {_p(loo['max_p'])})"
        )
    m = res["mde"]
    parts.append(
        f"minimum detectable effect {_signed(m['mde'])} points for a gain of {display_a} "
        f"(80 % power at α = 0.05, {m['replicates']:,} "
        f"simulated runs of this design, seed SD {_pct(m['seed_sd'])} points)"
        if m["reachable"]
        else "no effect reaches 80 % power in this design"
    )
    return f"Primary, {display_a} {_MINUS} {display_b}: " + "; ".join(parts) + "."


def _wilson_cell(c: Mapping[str, int] | None) -> str:
    if not c or not c["pairs"]:
        return "–"
    lo, hi = wilson_interval(c["successes"], c["pairs"])
    return f"{_pct(c['successes'] / c['pairs'])} % [{_pct(lo)}, {_pct(hi)}] ({c['successes']}/{c['pairs']})"
