"""The scripts' command lines (tclewm_rl.cli, tclewm_rl.cli_schema): ``--help`` instant (no torch)
and showing the effective defaults, every example command in every ``--help`` valid, usage errors
one ``error:`` line with exit 1, one option name per thing across the scripts."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from unittest import mock

import pytest

from tclewm_rl.cli import ArgumentParser, UsageError, config_parser
from tclewm_rl.cli_schema import static_fields

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.stem for p in (ROOT / "examples").glob("*.py"))
HEAVY = ("torch", "numpy", "tensordict", "torchrl", "mujoco", "dm_control", "cv2", "matplotlib")


def _example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CONFIG_SCRIPTS = [n for n in SCRIPTS if hasattr(_example(n), "CONFIG")]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


@pytest.fixture(scope="module")
def helps() -> dict:
    """Each script's ``--help`` (and train_bc's with ``--preset paper``), all in one fresh interpreter:
    its exit status, its text and the heavy modules loaded so far."""
    code = (
        "import contextlib, io, json, runpy, sys\n"
        f"scripts, heavy, out = {SCRIPTS!r}, {HEAVY!r}, {{}}\n"
        "for name, extra in [(s, []) for s in scripts] + [('train_bc', ['--preset', 'paper'])]:\n"
        "    sys.argv = [name + '.py', *extra, '--help']\n"
        "    buf = io.StringIO()\n"
        "    with contextlib.redirect_stdout(buf):\n"
        "        try:\n"
        f"            runpy.run_path('{ROOT}/examples/' + name + '.py', run_name='__main__')\n"
        "            status = None\n"
        "        except SystemExit as e:\n"
        "            status = e.code\n"
        "    loaded = [m for m in heavy if m in sys.modules]\n"
        "    out[' '.join([name, *extra])] = [status, buf.getvalue(), loaded]\n"
        "print(json.dumps(out))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**_env(), "COLUMNS": "100"},
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout)


def test_help_imports_nothing_heavy(helps):
    # torch alone takes seconds to import: a --help that imports nothing heavy is instant.
    for name, (status, text, heavy) in helps.items():
        assert status == 0 and text.startswith("usage:"), (name, status, text[:300])
        assert heavy == [], f"{name} --help imported {heavy}"


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_help_shows_the_presets_defaults_and_no_empty_ones(helps):
    bc = _flat(helps["train_bc"][1])
    assert "frames per step (default: 64, the cpu preset)" in bc  # TrainBCConfig's own default is 256
    assert "optimizer steps (default: 20000, the cpu preset)" in bc
    paper = _flat(helps["train_bc --preset paper"][1])
    assert "frames per step (default: 256, the paper preset)" in paper
    assert "optimizer steps (default: 40000, the paper preset)" in paper
    assert "optimizer steps (default: 1500, the cpu preset)" in _flat(helps["train_wm"][1])
    for name, (_, text, _) in helps.items():
        assert "(default: )" not in text and "(default: None)" not in text, name


@pytest.mark.parametrize("name", CONFIG_SCRIPTS)
def test_help_from_the_source_equals_the_help_from_the_class(name, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    mod = _example(name)
    fields, _ = static_fields(mod.CONFIG)  # raises where the source reader would fall back to importing
    assert fields
    module, _, cls = mod.CONFIG.partition(":")
    cls = getattr(importlib.import_module(module), cls)
    for argv in (["--help"], ["--preset", "paper", "--help"]):
        static = config_parser(mod.CONFIG, description=mod.__doc__, argv=argv).format_help()
        live = config_parser(cls, description=mod.__doc__, argv=argv).format_help()
        assert static == live


def _help_examples(doc: str) -> list[tuple[str, list[str]]]:
    """The command lines of a docstring: ``python examples/X.py ...`` (or ``torchrun ... X.py``), with
    ``\\`` continuations joined and ``# comments`` dropped."""
    lines, cmds = doc.splitlines(), []
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        while line.endswith("\\") and i + 1 < len(lines):
            i += 1
            line = line[:-1] + " " + lines[i].strip()
        i += 1
        if not line.startswith(("python examples/", "torchrun ")):
            continue
        toks = shlex.split(line, comments=True)
        at = next(j for j, t in enumerate(toks) if t.startswith("examples/") and t.endswith(".py"))
        cmds.append((Path(toks[at]).stem, toks[at + 1 :]))
    return cmds


def test_help_examples_keep_their_line_breaks():
    # A '\' at a line's end inside a plain docstring joins the lines with the indentation in between
    # ("pick_place_bowl         --rollouts-per-task"): the examples' docstrings are raw strings.
    for name in SCRIPTS:
        for line in _example(name).__doc__.splitlines():
            assert not re.search(r"\S {4,}--", line.split("#")[0]), (name, line)
    assert _help_examples("    python examples/a.py --x 1 \\\n        --y 2   # why\n") == [
        ("a", ["--x", "1", "--y", "2"])
    ]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A folder where the examples' paths exist: runs/wm (a 2-step world model), runs/bc (a 3-step BC
    policy on a dataset whose manifest says suite spatial) and ~/runs/pilot/budget.json."""
    from tclewm_rl.experiments.presets import DECISIVE_BUDGET
    from tclewm_rl.trainers.bc import TrainBCConfig, train_bc
    from tests.trainers.test_bc import make_dataset, make_wm

    root = tmp_path_factory.mktemp("cwd")
    data = make_dataset(root / "data" / "spatial")
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["suite"] = "spatial"  # a policy that records its suite, like one trained on spatial demos
    (data / "manifest.json").write_text(json.dumps(manifest))
    make_wm(data, root / "runs" / "wm")
    cfg = dict(wm_checkpoint=str(root / "runs" / "wm"), out=str(root / "runs" / "bc"), steps=3, batch_size=8,
               progress=False, precision="fp32", eval_rollouts=0, logger="none", val_every=0)  # fmt: skip
    train_bc(TrainBCConfig.from_preset("cpu", **cfg))
    (root / "home" / "runs" / "pilot").mkdir(parents=True)
    shutil.copyfile(DECISIVE_BUDGET, root / "home" / "runs" / "pilot" / "budget.json")
    return root


def _names_exist(cfg) -> int:
    """Check the suites and tasks a parsed config names; returns how many suites it named."""
    from tclewm_rl.envs import list_tasks

    suite = getattr(cfg, "suite", None)
    if suite is None:
        return 0
    suites = [suite] if isinstance(suite, str) else list(suite)
    for s in suites:
        known = list_tasks(s)  # an unknown suite raises
        tasks = cfg.suite_tasks(s) if hasattr(cfg, "suite_tasks") else getattr(cfg, "tasks", None)
        assert not set(tasks or []) - set(known), f"tasks {tasks} are not all tasks of suite {s!r}"
    return len(suites)


def test_every_example_in_every_help_is_a_valid_command(runs, monkeypatch):
    # Each command parses with its script's own parse() (options, values, the configs' validation) in
    # a folder where the paths it names exist, and the suites and tasks it names exist.
    monkeypatch.chdir(runs)
    cmds = [c for name in SCRIPTS for c in _help_examples(_example(name).__doc__)]
    assert len(cmds) >= 40 and {c[0] for c in cmds} >= set(SCRIPTS) - {"render_contact_sheet", "mc_analysis"}
    named = 0
    for script, argv in cmds:
        argv = [a.replace("~", str(runs / "home"), 1) if a.startswith("~") else a for a in argv]
        try:
            parsed = _example(script).parse(argv)
        except Exception as e:
            raise AssertionError(f"examples/{script}.py {shlex.join(argv)}: {type(e).__name__}: {e}") from e
        for cfg in parsed if isinstance(parsed, tuple) else [parsed]:
            named += _names_exist(cfg.get("config") if isinstance(cfg, dict) else cfg)
    assert named >= 30
    # the suite the policy recorded fills --suite in: evaluate.py --policy runs/bc --out ...
    assert _example("evaluate").parse(["--policy", "runs/bc"]).suite == "spatial"
    # another suite: refused with the suite it was trained on (not as ten unknown task names)
    from tclewm_rl.collectors.evaluate import evaluate

    with pytest.raises(ValueError, match="the policy was trained on suite 'spatial', not 'goal'"):
        evaluate(_example("evaluate").parse(["--policy", "runs/bc", "--suite", "goal", "--out", "e"]))


def _run(script: str, *args) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "examples" / f"{script}.py"), *map(str, args)]
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env={**_env(), "OMP_NUM_THREADS": "1"}
    )


@pytest.mark.parametrize(
    "script, args, message",
    [
        ("analyze", [], "the following arguments are required: --wm-checkpoint, --data, --out"),
        ("compare", ["--setting", "single-task", "--plan"], "--suite is required (e.g. --suite goal)"),
        ("export_mcap", ["--out", "x.mcap"], "--data DIR is required: the dataset"),
        ("import_demos", ["--out", "x"], "one of the arguments --hdf5 --mcap --lerobot is required"),
        ("train_wm", ["--stpes", "3"], "unrecognized arguments: --stpes 3"),
        ("evaluate", ["--out", "x"], "--policy is required"),
    ],
)
def test_a_usage_error_is_one_error_line_and_exit_1(script, args, message):
    res = _run(script, *args)
    assert res.returncode == 1, res.stderr[-2000:]
    assert res.stderr.startswith(f"error: {message}") and len(res.stderr.strip().splitlines()) == 1, (
        res.stderr
    )


def _parser(name: str) -> ArgumentParser:
    seen = []
    real = ArgumentParser.parse_args

    def record(self, *a, **k):
        seen.append(self)
        return real(self, *a, **k)

    with mock.patch.object(ArgumentParser, "parse_args", record), contextlib.redirect_stdout(io.StringIO()):
        with pytest.raises(SystemExit):
            _example(name).parse(["--help"])
    return seen[-1]


def _visible(p: ArgumentParser) -> set[str]:
    text = p.format_help()
    return {
        o for a in p._actions for o in a.option_strings if re.search(rf"(^|[\s\[,]){re.escape(o)}\b", text)
    }


def test_one_name_per_thing_across_the_scripts():
    parsers = {name: _parser(name) for name in SCRIPTS}
    for name, p in parsers.items():
        shown, parses = _visible(p), set(p._option_string_actions)
        # old spellings parse but are not shown
        assert not shown & {"--checkpoint", "--encoder-checkpoint", "--dataset", "--size", "--suites"}, name
        assert all(a.dest != "dataset" or a.help == "==SUPPRESS==" for a in p._actions), name
        if "--no-progress" in parses:  # the progress switch is --progress / --no-progress everywhere
            assert {"--progress", "--no-progress"} <= shown, name
    for name in ("train_bc", "plan", "analyze", "evaluate"):
        assert "--wm-checkpoint" in _visible(parsers[name]), name
    for name in ("train_wm", "train_bc", "analyze", "export_mcap", "export_lerobot"):
        assert "--data" in _visible(parsers[name]), name
    assert "--checkpoint" in parsers["analyze"]._option_string_actions  # the old spellings still parse
    assert "--encoder-checkpoint" in parsers["evaluate"]._option_string_actions
    assert _example("export_mcap").parse(["data/x", "--out", "x.mcap"]).dataset == "data/x"
    assert _example("export_mcap").parse(["--data", "data/x", "--out", "x.mcap"]).dataset == "data/x"
    with pytest.raises(UsageError, match="two datasets"):
        _example("export_mcap").parse(["data/x", "--data", "data/y", "--out", "x.mcap"])
    analyze = _example("analyze").parse(
        ["--checkpoint", "a", "--wm-checkpoint", "b", "--data", "d", "--out", "o"]
    )
    assert analyze["checkpoints"] == ["a", "b"]


# ----------------------------------------------------------------------------------------------
# Closing blocks: every "next:" line with a time, and a quick variant
# ----------------------------------------------------------------------------------------------
def _check_next(steps) -> None:
    assert steps, "no next step"
    for cmd, why, *when in steps:
        assert cmd.startswith("python examples/") and len(when) == 1 and when[0], (cmd, why, when)
    assert any(why.startswith("quick:") for _, why, *_ in steps), steps


def test_next_steps_carry_a_time_and_a_quick_variant(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.json").write_text(json.dumps({"suite": "spatial", "tasks": ["a", "b"], "episodes": {
        "lengths": [100, 120]}}))  # fmt: skip
    wm = _example("train_wm")
    cfg = wm.parse(["--data", str(data), "--out", str(tmp_path / "wm")])
    final = {"var_persistent": 1.0, "var_residual": 1.0}
    summary = {"checkpoint": "c.pt", "steps": cfg.steps, "train_wall_s_this_session": 10.0,
               "precision": "fp32", "device": "cpu", "final_val": final}  # fmt: skip
    end = wm.ending(cfg, summary, [])
    _check_next(end["next_steps"])
    assert "about 22 min on a 2-core CPU" in end["next_steps"][0][2]  # 20,000 cpu-preset BC steps
    bc = _example("train_bc")
    cfg = bc.parse(
        ["--wm-checkpoint", "w", "--out", str(tmp_path / "bc"), "--cache-dir", str(tmp_path / "tc")]
    )
    (tmp_path / "tc" / "entry").mkdir(parents=True)
    (tmp_path / "tc" / "entry" / "tokens.bin").write_bytes(b"0" * 3_000_000)
    summary = {"checkpoint": "c.pt", "steps": cfg.steps, "precision": "fp32", "device": "cpu",
               "dataset": str(data)}  # fmt: skip
    end = bc.ending(cfg, summary, [])
    _check_next(end["next_steps"])
    assert end["outputs"]["token cache"].startswith(f"{tmp_path / 'tc'} (3 MB;")  # outside --out: named
    assert (
        "(300 rollouts)" in end["next_steps"][0][1]
        and end["next_steps"][0][2] == "about 36 min on a 2-core CPU"
    )
    ev = _example("evaluate")
    cfg = ev.parse(
        ["--policy", "expert", "--suite", "smoke", "--rollouts-per-task", "2", "--eval-seeds", "1"]
    )
    o = {"success_mean": 0.5, "success_std": 0.0, "successes": 4, "rollouts": 8}
    end = ev.ending(cfg, {"overall": o, "throughput": {"wall_s": 80.0, "reused_rollouts": 0}})
    _check_next(end["next_steps"])
    assert [s[2] for s in end["next_steps"]] == [
        "about 3 min at this run's pace",
        "about 80 s at this run's pace",
    ]


def test_plan_with_baselines_only_says_so_and_shows_progress(tmp_path):
    args = ["--suite", "smoke", "--tasks", "open_drawer", "--methods", "noop", "--pairs-per-task", 1]
    res = _run("plan", *args, "--videos", 0, "--threads", 1, "--out", tmp_path / "plan")
    assert res.returncode == 0, res.stderr[-3000:]
    done = next(line for line in res.stdout.splitlines() if line.startswith("done: "))
    assert done.startswith("done: ran the baselines (noop) on smoke") and "planned with  on" not in res.stdout
    nxt = next(line for line in res.stdout.splitlines() if line.startswith("next: "))
    assert "--wm-checkpoint" not in nxt and "--methods noop" in nxt and "at this run's pace" in nxt
    assert "plan smoke" in res.stderr and "pair" in res.stderr  # the progress bar
    assert "\x1b[" not in res.stdout  # no coloured log line among the results


def test_compare_plan_estimates_every_stage_and_a_long_run_says_so(tmp_path, caplog):
    # No stage finished yet: every stage's time comes from the presets' reference times, and the
    # default single-task comparison on the long suite (341 stages) warns before it starts.
    import logging

    from tclewm_rl.experiments.comparison import run_comparison

    compare = _example("compare")
    cfg = compare.parse(
        ["--setting", "single-task", "--suite", "long", "--preset", "cpu", "--out", str(tmp_path)]
    )
    plan = run_comparison(__import__("dataclasses").replace(cfg, plan=True))["plan"]
    rows = [r for r in plan.splitlines() if r.startswith("| to do")]
    assert len(rows) > 300 and all(r.rstrip(" |").split("|")[-1].strip().startswith("~") for r in rows), rows[
        :3
    ]
    assert "no estimate yet" not in plan and "Left: about" in plan
    with caplog.at_level(logging.INFO, logger="compare"):
        sec = compare._say_how_long(cfg)
    assert sec > 3600 and "this runs for a long time" in caplog.text and not (tmp_path / "stages").exists()
