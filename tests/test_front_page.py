"""The front page reads in one screen, and every result on it and in docs/ reads as the field reads
results: success-rate intervals inside [0, 100] %, no p for a single task, an average's spread
over the units it averages, one primary comparison per setting with its permutation p,
leave-one-out range and minimum detectable effect, and the other comparisons Holm-adjusted.

The numbers themselves are checked against ``results/`` by
``tests/analysis/test_results_files.py::test_readme_tables_match_the_results_files``; these
checks are about what any page says, generated or typed.
"""

from __future__ import annotations

import re
import statistics
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
LOGS = sorted((ROOT / "results").glob("*/log.md"))
PAGES = [README, *DOCS, *LOGS]
MAX_LINES = 150
FIRST_SCREEN = 40

NUM = r"[−+-]?\d+(?:\.\d+)?"
# a success rate's interval: "12.0 % [7.0, 19.8]", "29.0 ± 3.0 % [21.0, 37.0]", "12/100 [7.0, 19.8]",
# "[0.0, 3.7] %" (a rate in percent, whichever side the unit is written on)
RATE_INTERVALS = [
    re.compile(rf"\d(?:\.\d+)? %\)? \[({NUM}), ({NUM})\]"),
    re.compile(rf"(?<![\w./])\d+/\d+ \[({NUM}), ({NUM})\]"),
    re.compile(rf"\[({NUM}), ({NUM})\] ?%"),
]


def _float(x: str) -> float:
    return float(x.replace("−", "-"))


def rate_intervals(text: str) -> list[tuple[str, float, float]]:
    out = []
    for pat in RATE_INTERVALS:
        for m in pat.finditer(text):
            out.append((m.group(0), _float(m.group(1)), _float(m.group(2))))
    # the secondary summaries' IQM column is in % without the sign beside each cell
    for block in re.findall(r"<!-- results-aggregates: [\w.-]+ -->(.*?)<!-- /results-aggregates", text, re.S):
        for row in block.splitlines():
            cells = row.split(" | ")
            if len(cells) > 3 and (m := re.fullmatch(rf"{NUM} \[({NUM}), ({NUM})\]", cells[2].strip())):
                out.append((cells[2], _float(m.group(1)), _float(m.group(2))))
    return out


def test_the_readme_is_one_screen_then_one_table_and_within_its_length():
    text = README.read_text()
    lines = text.split("\n")
    assert text.count("\n") <= MAX_LINES, f"README.md has {text.count(chr(10))} lines; keep it to {MAX_LINES}"
    head = "\n".join(lines[:FIRST_SCREEN])
    # the two commands, each with what it does and how long it takes on each CPU kind
    assert "bash scripts/setup.sh && python examples/train_wm.py" in head
    assert "python -m pytest" in head
    for kind in ("AVX-512", "AVX2", "AMX"):
        assert re.search(
            rf"\| [^|\n]*{kind}[^|\n]* \| [^|\n]*\d+ min[^|\n]* \| [^|\n]*\d+[^|\n]*min", head
        ), kind
    # the quick next steps, each with its time
    for script in ("train_bc.py", "evaluate.py", "plan.py"):
        line = next((x for x in lines if f"examples/{script}" in x and "#" in x), "")
        assert re.search(r"# ~\d+ min", line), f"no quick {script} command with its time: {line!r}"
    # exactly one headline table (generated) and one figure
    assert text.count("<!-- results-headline -->") == 1
    assert "<!-- results-tables:" not in text, "the full tables belong on docs/results.md"
    assert len(re.findall(r"!\[[^\]]*\]\(", text)) == 1


def test_no_success_rate_interval_leaves_0_to_100_anywhere():
    found = 0
    bad = []
    for page in PAGES:
        for what, lo, hi in rate_intervals(page.read_text()):
            found += 1
            if not (0 <= lo <= hi <= 100):
                bad.append(f"{page.relative_to(ROOT)}: {what}")
    assert found > 60, f"the interval pattern found only {found} rate intervals: is it broken?"
    assert not bad, "success-rate intervals outside [0, 100] %:\n" + "\n".join(bad)


def test_the_scan_catches_what_it_must():
    bad = (
        "| T3 | 12.0 ± 11.3 % [-89.6, 113.6] (12/100) | 0.0 ± 0.0 % [−8.9, 8.9] (0/100) | 3/100 [−1.0, 8.5] |"
    )
    assert [(lo, hi) for _, lo, hi in rate_intervals(bad)] == [(-89.6, 113.6), (-8.9, 8.9), (-1.0, 8.5)]
    assert rate_intervals("+5.0 [−8.8, +18.8], p = 0.33; −5.9 points [−11.5, −0.3]") == []


def _section(text: str, experiment: str) -> str:
    m = re.search(
        rf"<!-- results-tables: {experiment} -->(.*?)<!-- /results-tables: {experiment} -->", text, re.S
    )
    assert m, f"docs/results.md has no tables of {experiment}"
    return m.group(1)


def test_no_p_for_a_task_or_a_suite_only_for_an_average():
    text = (ROOT / "docs" / "results.md").read_text()
    long = _section(text, "single-task-long-2026-12-24")
    task_rows = [row for row in long.splitlines() if re.match(r"\| T\d ", row)]
    assert len(task_rows) == 20  # 10 tasks, in the success and in the differences table
    assert not [row for row in task_rows if "p =" in row]
    decisive = _section(text, "decisive-2026-12-17")
    for row in decisive.splitlines():
        if row.startswith("| TC-LeWM − ") or row.startswith("| Raw LeWM − "):
            assert row.count("p = ") == 1 + ("Holm" in row), row  # the average's p (and its Holm p)


def test_the_averages_spread_is_over_the_units_it_averages():
    from tclewm_rl.analysis.results_files import arms_from_results, load_results

    text = (ROOT / "docs" / "results.md").read_text()
    for experiment in ("single-task-long-2026-12-24", "decisive-2026-12-17"):
        rec = load_results(ROOT / "results" / experiment)
        arms = arms_from_results(rec)
        block = _section(text, experiment)
        rows = [row for row in block.splitlines() if row.startswith("| ")]
        for a in rec["arms"]:
            units = [x for h in range(arms[a["label"]].num_suites) for x in arms[a["label"]].seed_success(h)]
            sd = 100 * statistics.stdev(units)
            shown = f"± {sd:.1f} %"
            cells = [r for r in rows if r.startswith("| average") or r.startswith(f"| {a['display']} |")]
            assert any(shown in r for r in cells), (experiment, a["label"], shown)
    # the single-task average row of Raw LeWM is 8.4 ± 8.4 %, not the 0.6 of seed-index means
    assert "| average | 8.4 ± 8.4 % [5.8, 11.0] (84/1000) |" in _section(text, "single-task-long-2026-12-24")


def test_each_primary_has_its_permutation_p_leave_one_out_and_mde_and_the_rest_are_holm_adjusted():
    text = (ROOT / "docs" / "results.md").read_text()
    for experiment, n_secondary in (("decisive-2026-12-17", 2), ("single-task-long-2026-12-24", 2)):
        block = _section(text, experiment)
        assert block.count("(primary)") == 1
        assert block.count("(exploratory)") == n_secondary and block.count("Holm p = ") == n_secondary
        line = next(x for x in block.splitlines() if x.startswith("Primary, TC-LeWM − Raw LeWM:"))
        assert "stratified permutation p = " in line and "at a time Δ ranges over [" in line
        assert re.search(r"minimum detectable effect \+\d+\.\d points", line)
    planning = _section(text, "planning-spatial-2026-12-25")
    for k in ("20", "40"):
        line = next(x for x in planning.splitlines() if x.startswith(f"k = {k}. Primary"))
        assert "exact over its 20 splits" in line and "minimum detectable effect" in line
    head = re.search(r"<!-- results-headline -->(.*?)<!-- /results-headline -->", README.read_text(), re.S)
    rows = [
        r
        for r in head.group(1).splitlines()
        if r.startswith("| ") and not r.startswith(("| setting", "| ---"))
    ]
    assert len(rows) == 4  # suite-wise, single-task, planning at k = 20 and 40
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split(" | ")]
        assert re.fullmatch(rf"{NUM} \[{NUM}, {NUM}\], p = [\d.]+", cells[1]), cells[1]
        assert re.match(r"[\d.]+", cells[2]) and re.match(rf"\[{NUM}, {NUM}\]", cells[3]), r
        assert re.fullmatch(rf"{NUM}", cells[4]), cells[4]


def test_logs_live_next_to_their_results_and_are_linked():
    for log in LOGS:
        rel = f"results/{log.parent.name}/log.md"
        assert any(rel in p.read_text() for p in DOCS), f"no page of docs/ links {rel}"
    assert {p.parent.name for p in LOGS} >= {"planning-spatial-2026-12-25", "single-task-long-2026-12-24"}
    for page in ("planning.md", "single-task-long.md", "experiments.md"):
        text = (ROOT / "docs" / page).read_text()
        dated = re.findall(r"^- 2026-\d\d-\d\d[^\n]*UTC", text, re.M)
        assert len(dated) <= 2, f"docs/{page} still holds a run log ({len(dated)} dated entries)"


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda p: p.name)
def test_one_spelling_of_the_interpreter(page):
    assert not re.search(r"(?<![\w/])python3(?![\w.])", page.read_text()), f"{page.name} says python3"
