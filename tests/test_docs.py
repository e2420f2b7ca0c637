"""Docs that cannot rot: README.md and docs/*.md are checked against the code they describe.

- every relative link and ``#anchor`` resolves (GitHub's heading slugs);
- every ``examples/*.py`` option the docs name is one that script accepts;
- every command line of an example shown in the docs, or in an example's own ``--help``, parses and
  validates (``parse(argv)`` of the script: options and config checks, nothing run), so a documented
  combination that the code refuses fails here;
- the README stays a front page, every section the old README had still exists, and no measured
  figure of the old README was lost in the move to docs/ (figures retired on purpose are listed
  with their reason in ``RETIRED``);
- the main job ends by saying where its checkpoint and logs are, the variance allocation in one
  sentence, and next commands that themselves parse.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import os
import re
import shlex
import subprocess
import sys
import unicodedata
from functools import cache
from pathlib import Path
from unittest import mock

import pytest

from tclewm_rl.cli import USER_ERRORS

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
EXAMPLES = sorted(p.stem for p in (ROOT / "examples").glob("*.py"))
OLD_README = "25482cc"  # the README before it became a front page (issue 24)
MAX_README_LINES = 150


# ----------------------------------------------------------------------------------------------
# Markdown, as GitHub reads it (what these tests need of it)
# ----------------------------------------------------------------------------------------------
FENCE = re.compile(r"^(`{3,}|~{3,})(.*)$")


def blocks(text: str) -> list[tuple[str, str, int]]:
    """``(kind, text, first line)`` pieces of a page: kind ``"prose"`` or the fence's language
    (``"bash"``, ``"python"``, ``""``, ...) for fenced code."""
    out, cur, kind, start, fence = [], [], "prose", 1, None
    for i, line in enumerate(text.split("\n"), 1):
        m = FENCE.match(line.strip())
        if fence is None and m:
            out.append((kind, "\n".join(cur), start))
            cur, kind, start, fence = [], m.group(2).strip() or "", i + 1, m.group(1)
        elif fence is not None and line.strip() == fence:
            out.append((kind, "\n".join(cur), start))
            cur, kind, start, fence = [], "prose", i + 1, None
        else:
            cur.append(line)
    out.append((kind, "\n".join(cur), start))
    return out


def prose(text: str) -> str:
    """The page without its fenced code blocks (line numbers kept: code lines become empty)."""
    lines = text.split("\n")
    keep = [""] * len(lines)
    for kind, body, start in blocks(text):
        if kind == "prose":
            for j, line in enumerate(body.split("\n")):
                keep[start - 1 + j] = line
    return "\n".join(keep)


INLINE_CODE = re.compile(r"(`+)(.+?)\1")


def without_inline_code(line: str) -> str:
    return INLINE_CODE.sub("", line)


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading: the rendered text lowercased, punctuation other than ``-``
    and ``_`` dropped, each space a ``-`` (github-slugger's rule)."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links keep their text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").replace("*", "")
    text = text.strip().lower()
    kept = "".join(
        c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN" or unicodedata.category(c) == "Mn"
    )
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a page, duplicates numbered ``-1``, ``-2`` as GitHub does."""
    seen: dict[str, int] = {}
    out = set()
    for line in prose(path.read_text()).split("\n"):
        m = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = github_slug(m.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def links(path: Path) -> list[tuple[int, str]]:
    """``(line, target)`` of every Markdown link and image outside code."""
    out = []
    for i, line in enumerate(prose(path.read_text()).split("\n"), 1):
        out += [(i, m.group(1)) for m in LINK.finditer(without_inline_code(line))]
    return out


def link_problem(page: Path, target: str) -> str | None:
    """Why ``target`` (a link on ``page``) does not resolve, or None when it does."""
    if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto: ...: not ours to check
        return None
    path_part, _, anchor = target.partition("#")
    dest = (page.parent / path_part).resolve() if path_part else page
    if not dest.exists():
        return f"{path_part} does not exist"
    if anchor:
        if dest.suffix != ".md":
            return f"#{anchor} points into {dest.name}, which is not a Markdown page"
        if anchor not in anchors(dest):
            return f"{dest.relative_to(ROOT)} has no heading with anchor #{anchor}"
    return None


# ----------------------------------------------------------------------------------------------
# The examples: their parsers, their --help, parse(argv)
# ----------------------------------------------------------------------------------------------
@cache
def example(name: str):
    """``examples/<name>.py`` as a module (its ``main`` not called)."""
    spec = importlib.util.spec_from_file_location(f"docs_example_{name}", ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert callable(getattr(module, "parse", None)), (
        f"examples/{name}.py has no parse(argv): every example exposes its option parsing and config "
        "validation apart from running (docs/design.md), so that documented commands can be checked"
    )
    return module


@cache
def parser_and_help(name: str) -> tuple[argparse.ArgumentParser, str]:
    """The parser ``parse`` builds, and its ``--help`` text (what a user sees)."""
    seen: list[argparse.ArgumentParser] = []
    real = argparse.ArgumentParser.parse_args

    def record(self, *a, **k):  # observe the real parser; it still parses
        seen.append(self)
        return real(self, *a, **k)

    buf = io.StringIO()
    with mock.patch.object(argparse.ArgumentParser, "parse_args", record), contextlib.redirect_stdout(buf):
        with pytest.raises(SystemExit) as e:
            example(name).parse(["--help"])
    assert e.value.code == 0 and seen, f"examples/{name}.py --help failed"
    return seen[-1], buf.getvalue()


def accepted_options(name: str) -> set[str]:
    return {s for s in parser_and_help(name)[0]._option_string_actions if s.startswith("--")}


# The few inputs that a config reads while it is validated: a documented placeholder stands for a
# file an earlier step writes, so the check runs with a real file of that kind instead.
def _shipped_budget() -> str:
    found = sorted((ROOT / "tclewm_rl").rglob("decisive_budget.json"))
    assert found, "the shipped decisive_budget.json is missing"
    return str(found[0])


INPUT_FILES = {"--budget": _shipped_budget}


def validate(name: str, argv: list[str]) -> str | None:
    """Why ``examples/<name>.py argv`` is refused by its parsing and config validation, or None."""
    argv = list(argv)
    for i, tok in enumerate(argv[:-1]):
        if tok in INPUT_FILES:
            argv[i + 1] = INPUT_FILES[tok]()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            example(name).parse(argv)
    except SystemExit as e:
        return f"exit {e.code}: {err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else ''}"
    except USER_ERRORS as e:
        return f"{type(e).__name__}: {e}"
    return None


# ----------------------------------------------------------------------------------------------
# Command lines of the examples, wherever they are shown
# ----------------------------------------------------------------------------------------------
SCRIPT = re.compile(r"(?:^|/)examples/(\w+)\.py$")
SEPARATORS = {"&&", "||", ";", "|", "&"}
LAUNCHER = re.compile(r"(?:^|/)(?:python[\d.]*|torchrun)$")


def command_lines(text: str) -> list[tuple[int, str, list[str]]]:
    """``(line offset, script, argv)`` of every ``examples/<script>.py`` command in shell text."""
    out = []
    lines = text.split("\n")
    i = 0
    while i < len(lines):
        start, line = i, lines[i]
        while line.rstrip().endswith("\\") and i + 1 < len(lines):  # continuation lines
            i += 1
            line = line.rstrip()[:-1] + " " + lines[i]
        i += 1
        if "examples/" not in line:
            continue
        try:
            tokens = shlex.split(line, comments=True)
        except ValueError:  # not shell (prose with an apostrophe, say)
            continue
        cmd: list[str] = []
        for tok in [*tokens, ";"]:
            if tok in SEPARATORS:
                for j, t in enumerate(cmd):
                    m = SCRIPT.search(t)
                    # a command (launched, or the script and its arguments), not a mention of a script
                    ran = any(LAUNCHER.search(x) for x in cmd[:j]) or (j == 0 and len(cmd) > 1)
                    if m and m.group(1) in EXAMPLES and ran:
                        out.append((start, m.group(1), cmd[j + 1 :]))
                        break
                cmd = []
            else:
                cmd.append(tok)
    return out


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """``(where, script, argv)``: shell blocks and inline code of README/docs, and each example's --help."""
    out = []
    for page in PAGES:
        text = page.read_text()
        rel = page.relative_to(ROOT)
        for kind, body, start in blocks(text):
            if kind in ("bash", "sh", "shell", "console", "text"):  # text: what a run prints
                out += [(f"{rel}:{start + k}", s, a) for k, s, a in command_lines(body)]
            elif kind == "prose":
                for k, line in enumerate(body.split("\n")):
                    for m in INLINE_CODE.finditer(line):
                        out += [(f"{rel}:{start + k}", s, a) for _, s, a in command_lines(m.group(2))]
    for name in EXAMPLES:
        help_text = parser_and_help(name)[1]
        out += [(f"examples/{name}.py --help", s, a) for _, s, a in command_lines(help_text)]
    return out


def test_the_docs_show_commands_of_every_example():
    shown = {s for _, s, _ in documented_commands()}
    assert shown == set(EXAMPLES), f"no documented command line for {sorted(set(EXAMPLES) - shown)}"


def test_every_documented_command_line_parses_and_validates():
    refused = [
        f"{where}: examples/{s}.py {shlex.join(a)}\n    -> {why}"
        for where, s, a in documented_commands()
        if (why := validate(s, a)) is not None
    ]
    assert not refused, "documented commands that the code refuses:\n" + "\n".join(refused)


# ----------------------------------------------------------------------------------------------
# Options named in prose
# ----------------------------------------------------------------------------------------------
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
SCRIPT_NAME = re.compile(r"(?:examples/)?\b(\w+)\.py\b")
# Options of other tools that the prose names in inline code (not examples/*.py options).
OTHER_TOOLS = {"--nproc-per-node": "torchrun"}


def _scripts_named(text: str) -> set[str]:
    return {m.group(1) for m in SCRIPT_NAME.finditer(text) if m.group(1) in EXAMPLES}


def paragraphs(text: str) -> list[tuple[int, int, str]]:
    """``(first line, section number, text)`` of each paragraph of prose; a heading starts a section,
    and each table row or list item is a paragraph of its own."""
    out: list[tuple[int, int, str]] = []
    cur: list[str] = []
    start, section = 1, 0
    for i, line in enumerate(text.split("\n"), 1):
        new_item = re.match(r"^\s*(\||[-*] |\d+\. )", line) is not None
        if re.match(r"^#{1,6} ", line) or not line.strip() or new_item:
            if cur:
                out.append((start, section, "\n".join(cur)))
            cur = []
            if re.match(r"^#{1,6} ", line):
                section += 1
                out.append((i, section, line))
                continue
            if not line.strip():
                continue
        if not cur:
            start = i
        cur.append(line)
    if cur:
        out.append((start, section, "\n".join(cur)))
    return out


def prose_options(page: Path) -> list[tuple[int, str, set[str]]]:
    """``(line, option, candidate scripts)`` of each ``--option`` in the inline code of the prose.

    The candidates are the examples named on the page (in its prose or its code blocks); the option
    must be one that at least one of them accepts.
    """
    text = page.read_text()
    scripts = _scripts_named(text) or set(EXAMPLES)
    out = []
    for start, _, body in paragraphs(prose(text)):
        for m in INLINE_CODE.finditer(body):
            code = m.group(2)
            if command_lines(code) or re.match(r"\s*(python3?|torchrun|bash|pip)\b", code):
                continue  # a command line: checked with its own script
            line = start + body[: m.start()].count("\n")
            out += [(line, opt, scripts) for opt in OPTION.findall(code)]
    return out


def test_every_option_the_docs_name_is_accepted():
    wrong = []
    for page in PAGES:
        rel = page.relative_to(ROOT)
        for line, opt, scripts in prose_options(page):
            if opt in OTHER_TOOLS or any(opt in accepted_options(s) for s in scripts):
                continue
            wrong.append(f"{rel}:{line}: {opt} is not an option of {', '.join(sorted(scripts))}")
    for where, s, argv in documented_commands():
        for tok in argv:
            opt = tok.split("=", 1)[0]
            if OPTION.fullmatch(opt) and opt not in accepted_options(s):
                wrong.append(f"{where}: {opt} is not an option of examples/{s}.py")
    assert not wrong, "options the docs name that no script accepts:\n" + "\n".join(wrong)


# ----------------------------------------------------------------------------------------------
# Links and anchors
# ----------------------------------------------------------------------------------------------
def test_every_relative_link_and_anchor_resolves():
    broken = [
        f"{page.relative_to(ROOT)}:{line}: ({target}) {why}"
        for page in PAGES
        for line, target in links(page)
        if (why := link_problem(page, target)) is not None
    ]
    assert not broken, "links that do not resolve:\n" + "\n".join(broken)


def test_github_slugs():
    assert github_slug("Two commands on a fresh machine") == "two-commands-on-a-fresh-machine"
    assert github_slug("Choosing the budget before the comparison (pilot)") == (
        "choosing-the-budget-before-the-comparison-pilot"
    )
    assert github_slug("The benchmark: 4 suites × 10 tasks in dm_control/MuJoCo") == (
        "the-benchmark-4-suites--10-tasks-in-dm_controlmujoco"
    )
    assert github_slug("Method facts (from the paper and the public LeWM code; formulas, not code)") == (
        "method-facts-from-the-paper-and-the-public-lewm-code-formulas-not-code"
    )
    assert github_slug("`TokenCache` — *fast*") == "tokencache--fast"


# ----------------------------------------------------------------------------------------------
# The README as a front page, and the move to docs/
# ----------------------------------------------------------------------------------------------
def test_the_readme_is_a_front_page():
    lines = README.read_text().count("\n")
    assert lines <= MAX_README_LINES, (
        f"README.md has {lines} lines; the front page keeps to {MAX_README_LINES}"
    )
    text = README.read_text()
    for page in sorted((ROOT / "docs").glob("*.md")):  # the manual table links every page
        assert f"(docs/{page.name}" in text, f"README.md does not link docs/{page.name}"


@cache
def old_readme() -> str:
    try:
        return subprocess.run(
            ["git", "show", f"{OLD_README}:README.md"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"not a git checkout with commit {OLD_README} (a shallow clone?): nothing to compare")


# Where each section of the old README went (its heading -> page#anchor).
MOVED_SECTIONS = {
    "Two commands on a fresh machine": "README.md#two-commands-on-a-fresh-machine",
    "The pipeline": "README.md#the-pipeline",
    "The benchmark: 4 suites × 10 tasks in dm_control/MuJoCo": (
        "docs/benchmark.md#the-benchmark-4-suites--10-tasks-in-dm_controlmujoco"
    ),
    "Scripted experts: success on 50 fresh seeds per task": (
        "docs/benchmark.md#scripted-experts-success-on-50-fresh-seeds-per-task"
    ),
    "Demonstrations: collecting, the on-disk format, Foxglove, LIBERO HDF5": (
        "docs/data.md#data-collecting-the-on-disk-format-mcapfoxglove-libero-hdf5-lerobot-v3"
    ),
    "Collecting": "docs/data.md#collecting",
    "On-disk format": "docs/data.md#on-disk-format",
    "Viewing in Foxglove": "docs/data.md#viewing-in-foxglove",
    "Importing LIBERO HDF5": "docs/data.md#importing-libero-hdf5",
    "LeRobot v3.0 datasets (export, import, LIBERO)": (
        "docs/data.md#lerobot-v30-datasets-export-import-libero"
    ),
    "World model": "docs/world-model.md#world-model",
    "Losses that compose in your own loop": "README.md#the-losses-in-your-own-loop",
    "Policy: flow-matching BC on the frozen encoder": (
        "docs/policy.md#policy-flow-matching-bc-on-the-frozen-encoder"
    ),
    "Analyses": "docs/analyses.md#analyses",
    "Monte Carlo analysis (paper Fig. 2)": "docs/analyses.md#monte-carlo-analysis-paper-fig-2",
    "Representation analyses": "docs/analyses.md#representation-analyses",
    "Raw LeWM vs TC-LeWM end to end": "docs/experiments.md#the-comparison",
    "Choosing the budget before the comparison (pilot)": (
        "docs/experiments.md#choosing-the-budget-before-the-comparison-pilot"
    ),
    "Results": "docs/experiments.md#results",
    "Measured speed": "docs/speed.md#measured-speed",
    "Development": "docs/development.md#development",
    "The paper we rebuild": "README.md#the-paper-we-rebuild",
}


def test_every_section_of_the_old_readme_still_exists():
    old = {m.group(1) for m in re.finditer(r"^#{2,6} (.+)$", prose(old_readme()), re.M)}
    assert old == set(MOVED_SECTIONS), f"sections not mapped: {sorted(old - set(MOVED_SECTIONS))}"
    for title, target in MOVED_SECTIONS.items():
        why = link_problem(ROOT / "README.md", target)
        assert why is None, f"old section {title!r} -> {target}: {why}"


# A measured figure: a number with a unit, a p-value, or an interval.
UNITS = (
    r"%|ms|s|min|h|MB|GB|GiB|MiB|KB|GFLOP/s|GFLOP|steps/s|frames/s|windows/s|demos/s|episodes/s|"
    r"ms/step|ms/batch|×|px|cm|mm|Hz|rad|tests|rollouts|demonstrations|points"
)
FIGURE = re.compile(
    r"\b\d+ h \d+ min\b|\b\d+ min \d+ s\b"  # durations
    r"|\bp [=<≈] ?\d+(?:\.\d+)?(?:e-?\d+)?"  # p-values
    r"|\[[−+-]?\d[\d.]*(?: %)?, [−+-]?\d[\d.]*(?: %)?\]"  # intervals
    r"|\b\d+(?:\.\d+)? ± \d+(?:\.\d+)? ?%"  # mean ± std
    r"|(?<![\w./])\d+/\d+(?![\w/])"  # counts: successes / rollouts
    rf"|(?<![\w.])[−+]?\d[\d,]*(?:\.\d+)?(?:–\d[\d,]*(?:\.\d+)?)? ?(?:{UNITS})(?![\w])"
    r"|(?<![\w.])[−+]?\d+\.\d+(?![\w.])"  # any other decimal: a ratio, a loss, a share
)

# Figures of the old README that are gone on purpose: figure -> why. Extend it when a fix or a
# re-run retires a number (the seed-level statistics will retire today's p-values, for one).
RETIRED = {
    "20 min": "the EPYC main-job estimate ('about 20 min ... not timed end to end'), replaced by the "
    "EPYC time measured end to end (issue 24)",
    "1.3 steps/s": "the rounded EPYC step rate behind that estimate; the measured rates (1.32 / 1.36 steps/s "
    "eager / fast) stay in docs/speed.md",
    # 2026-12-19: the comparison's tables are generated from results/ (scripts/readme_tables.py),
    # which writes each arm's success as "mean ± std %": the same means, no longer as a bare "x %".
    **{
        f: "an arm's mean success in the old hand-written headline table; the generated tables give "
        "it as 'mean ± std %' (README and docs/experiments.md, checked against results/)"
        for f in (
            "27.3 %",
            "29.0 %",
            "34.0 %",
            "38.8 %",
            "43.3 %",
            "45.3 %",
            "50.2 %",
            "56.7 %",
            "57.7 %",
            "75.0 %",
            "83.7 %",
            "92.3 %",
        )  # fmt: skip
    },
    "2/3": "the format-5 percentile bootstrap's seed part (the resampled mean of 3 seeds has 2/3 of its "
    "variance), a property of a method the seed-level t test replaced (issue 22)",
    "7.6 points": "the stratified bootstrap's upper bound on TC − Raw, superseded by the seed-level "
    "interval's +8.5 (issue 22); the format-5 table with +7.6 stays under docs/experiments.md History",
}


def _normalise(text: str) -> str:
    return re.sub(r"\s+", " ", text.replace("\u00a0", " "))


def old_figures() -> list[str]:
    return sorted({m.group(0) for m in FIGURE.finditer(_normalise(old_readme()))})


def test_no_measured_figure_of_the_old_readme_is_lost():
    figures = old_figures()
    assert len(figures) > 300, f"the figure pattern found only {len(figures)} figures: is it broken?"
    now = _normalise("\n".join(p.read_text() for p in PAGES))
    missing = [
        f for f in figures if f not in RETIRED and not re.search(rf"(?<![\d.]){re.escape(f)}(?!\d)", now)
    ]
    assert not missing, (
        f"{len(missing)} measured figures of the old README are in neither README nor docs/: {missing}"
    )
    stale = [f for f in RETIRED if f not in figures]
    assert not stale, f"RETIRED lists figures the old README never had: {stale}"


# ----------------------------------------------------------------------------------------------
# How the main job ends
# ----------------------------------------------------------------------------------------------
def test_the_main_job_ends_with_its_outputs_their_meaning_and_the_next_commands(
    tmp_path, make_square_dataset
):
    data = make_square_dataset(tmp_path / "data", episodes=6, length=24)
    out = tmp_path / "wm"
    cmd = [sys.executable, str(ROOT / "examples" / "train_wm.py"), "--data", str(data), "--out", str(out),
           "--steps", "2", "--batch-size", "4", "--num-directions", "32", "--no-progress", "--precision",
           "fp32", "--threads", "1", "--val-every", "0", "--val-batches", "1"]  # fmt: skip
    res = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1")
    )
    assert res.returncode == 0, res.stderr[-3000:]
    last = res.stdout.strip().split("\n")
    done = next(i for i, line in enumerate(last) if line.startswith("done: "))
    tail = last[done:]
    assert tail[0].startswith("done: trained a TC-LeWM world model, 2 steps in ")
    assert f"checkpoint   {out / 'checkpoint.pt'}" in tail[1] and (out / "checkpoint.pt").is_file()
    assert "logs" in tail[2] and str(out / "logs") in tail[2] and (out / "logs").is_dir()
    sentence = next(line for line in tail if "variance allocation:" in line)
    shares = [float(x) for x in re.findall(r"(\d+\.\d) %", sentence)]
    assert len(shares) == 2 and abs(sum(shares) - 100) < 0.2, sentence
    nxt = [
        line.split("   # ")[0].removeprefix("next:").strip()
        for line in tail
        if line.startswith(("next:", "      "))
    ]
    assert len(nxt) >= 2
    scripts = [s for c in nxt for _, s, _ in command_lines(c)]
    assert scripts[:2] == ["train_bc", "analyze"]
    for c in nxt:
        for _, s, argv in command_lines(c):
            assert validate(s, argv) is None, c
            assert str(out) in argv  # this checkpoint filled in


def test_train_bc_random_architecture_from_the_cli(tmp_path, make_square_dataset):
    # Documented in train_bc.py --help; it was refused before the preset was combined with the options.
    data = make_square_dataset(tmp_path / "data", episodes=4, length=20)
    assert (
        validate("train_bc", ["--encoder", "random", "--random-architecture", "cpu", "--data", str(data)])
        is None
    )
    cmd = [sys.executable, str(ROOT / "examples" / "train_bc.py"), "--encoder", "random",
           "--random-architecture", "cpu", "--data", str(data), "--out", str(tmp_path / "bc"), "--steps", "2",
           "--batch-size", "4",
           "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--precision", "fp32", "--threads", "1",
           "--eval-rollouts", "0", "--val-every", "0", "--val-batches", "1"]  # fmt: skip
    res = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1")
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "done: trained a BC policy on the random frozen encoder, 2 steps" in res.stdout
    assert (tmp_path / "bc" / "checkpoint.pt").is_file()
    # what the config still refuses, with the reason
    why = validate("train_bc", ["--encoder", "random", "--random-architecture", "cpu"])
    assert why is not None and "--data" in why
    why = validate("train_bc", ["--encoder", "wm", "--random-architecture", "cpu", "--data", str(data)])
    assert why is not None and "random_architecture" in why


def test_every_example_ends_through_finish():
    # Every example writes results (a dataset, a checkpoint, a report, files), so every one ends the
    # same way: tclewm_rl.cli.finish says where they are, what they mean and what to run next.
    missing = [n for n in EXAMPLES if "finish(" not in (ROOT / "examples" / f"{n}.py").read_text()]
    assert not missing, f"examples that do not end through tclewm_rl.cli.finish: {missing}"
