"""Results under results/: the committed decisive record, the README tables regenerated from it
(scripts/readme_tables.py), and the export of a finished comparison's run directory."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tclewm_rl.analysis.results_files import (
    RESULTS_FORMAT,
    arms_from_results,
    check_results,
    export_comparison,
    load_results,
    marked_block,
    results_tables,
)
from tclewm_rl.analysis.stats import compare_arms, welch_interval

ROOT = Path(__file__).resolve().parents[2]
DECISIVE = ROOT / "results" / "decisive-2026-12-17"
SCRIPT = ROOT / "scripts" / "readme_tables.py"


def _script(*args, cwd=ROOT):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env=env)  # fmt: skip


def _main(script=SCRIPT):
    """The script's ``main``, imported from its file (each subprocess would import torch again)."""
    spec = importlib.util.spec_from_file_location(script.stem, script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_the_decisive_record_holds_what_the_readme_reported():
    rec = load_results(DECISIVE)
    assert rec["source"] == "transcribed" and rec["rollouts"] is None and "lost" in rec["note"]
    assert rec["strata"] == ["spatial", "goal"] and rec["config"]["precision"] == {"wm": "bf16", "bc": "bf16"}
    # the README's successes / rollouts per arm and suite (Results, 2026-12-17)
    totals = {"raw": (174, 346), "tc": (204, 340), "random": (164, 301), "oracle": (554, 450)}
    arms = arms_from_results(rec)
    for lab, (sp, go) in totals.items():
        assert [int(arms[lab].successes[i].sum()) for i in (0, 1)] == [sp, go]
        assert [int(arms[lab].rollouts[i].sum()) for i in (0, 1)] == [600, 600]
    assert arms["tc"].seed_success(0).tolist() == [0.415, 0.29, 0.315]  # 41.5, 29.0, 31.5 %


def test_tables_are_the_seed_level_statistics_and_agree_with_themselves():
    rec = load_results(DECISIVE)
    md = results_tables(rec)
    arms = arms_from_results(rec)
    d = compare_arms(arms["tc"], arms["random"])
    # spatial's TC − random: both seed spreads (6.6, 3.4 points) are above the binomial floor (3.3),
    # so it is Welch's t over seeds
    w = welch_interval(arms["tc"].seed_success(0), arms["random"].seed_success(0))
    assert d["suites"][0]["ci"] == pytest.approx(w["ci"]) and d["suites"][0]["p"] == pytest.approx(w["p"])
    assert "| Raw LeWM − Random frozen encoder | +1.7 [" in md
    cells = re.findall(r"([+−]\d+\.\d) \[([+−]\d+\.\d), ([+−]\d+\.\d)\], p = ([\d.e-]+)", md)
    assert len(cells) == 3  # a p on the average of each of the 3 differences only, none per suite
    assert (
        "| TC-LeWM − Raw LeWM | +5.0 [−8.8, +18.8] | −1.0 [−9.6, +7.6] | "
        "**+2.0 [−4.5, +8.5], p = 0.48** (primary) |" in md
    )
    # the secondaries: Holm over the three comparisons (0.087 x 3 = 0.26; 0.15 x 2 = 0.30, rounded 0.31
    # from the unrounded p), labelled exploratory
    assert "+6.6 [−1.3, +14.4], p = 0.087; Holm p = 0.26 (exploratory)" in md
    assert "+4.6 [−2.5, +11.6], p = 0.15; Holm p = 0.31 (exploratory)" in md
    # beside the primary: the exact permutation p over 20 x 20 splits, leave-one-suite-out, the MDE
    assert "stratified permutation p = 0.53 (exact over its 400 splits" in md
    assert "leaving out one suite at a time Δ ranges over [−1.0, +5.0]" in md
    assert re.search(r"minimum detectable effect \+\d+\.\d points for a gain of TC-LeWM \(80 % power", md)
    for _delta, lo, hi, p in cells:
        lo, hi = (float(x.replace("−", "-")) for x in (lo, hi))
        assert (float(p) < 0.05) == (lo > 0 or hi < 0)
    assert "29.0 ± 3.0 %" in md and "(25.5, 30.5, 31.0; 174/600)" in md and "(520/1200)" in md


def test_script_prints_checks_and_writes_the_marked_block(tmp_path, capsys):
    rec = load_results(DECISIVE)
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\nno markers\n")
    # end to end: the printed block, and a failed check as a one-line error with exit status 1
    out = _script(DECISIVE, "--check", readme)
    assert (
        out.returncode == 1 and out.stderr.startswith("error: ") and "results-tables: decisive" in out.stderr
    )
    main = _main()
    assert main([str(DECISIVE)]) == 0
    assert capsys.readouterr().out.strip() == marked_block(rec)
    name = rec["experiment"]
    readme.write_text(
        f"# x\n\n<!-- results-tables: {name} -->\nold\n<!-- /results-tables: {name} -->\n\nend\n"
    )
    with pytest.raises(SystemExit):  # stale tables fail the check
        main([str(DECISIVE), "--check", str(readme)])
    assert main([str(DECISIVE), "--write", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# x\n\n") and text.endswith("\n\nend\n") and marked_block(rec) in text
    assert main([str(DECISIVE), "--check", str(readme)]) == 0
    readme.write_text(text.replace("+2.0 [", "+2.1 ["))
    with pytest.raises(SystemExit):
        main([str(DECISIVE), "--check", str(readme)])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        main([str(tmp_path / "nope")])


def test_readme_tables_match_the_results_files():
    """The front page's headline and the manual's result tables are those the committed files give:
    every marked block of every page, for every experiment under results/ a page marks."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    results_md = (ROOT / "docs" / "results.md").read_text()
    for name in (
        "decisive-2026-12-17",
        "pilot-2026-12-17",
        "single-task-long-2026-12-24",
        "planning-spatial-2026-12-25",
    ):
        assert f"<!-- results-tables: {name} -->" in results_md, name
    assert "<!-- results-headline -->" in (ROOT / "README.md").read_text()
    exps = sorted(p.parent for p in (ROOT / "results").glob("*/results.json"))
    marked = [e for e in exps if any(f": {e.name} -->" in p.read_text() for p in pages)]
    assert len(marked) >= 4
    assert _main()([*map(str, marked), "--check", *map(str, pages)]) == 0


def test_the_figure_is_drawn_from_the_results_file(tmp_path):
    png = tmp_path / "results.png"
    assert _main()([str(DECISIVE), "--figure", str(png)]) == 0
    assert png.stat().st_size > 10_000


def test_every_committed_record_loads_and_renders():
    dirs = sorted(p.parent for p in (ROOT / "results").glob("*/results.json"))
    assert {d.name for d in dirs} >= {"decisive-2026-12-17", "pilot-2026-12-17"}
    for d in dirs:
        rec = load_results(d)
        assert rec["experiment"] == d.name and marked_block(rec).count("|") > 20
        if rec["arms"]:
            assert results_tables(rec)
        else:  # a --planning-only comparison: no BC tables, a clear refusal
            with pytest.raises(ValueError, match="no BC arms"):
                results_tables(rec)


def test_the_pilot_record_is_rollouts_only_with_the_readmes_fisher_p():
    from tclewm_rl.analysis.stats import fisher_exact_p

    rec = load_results(ROOT / "results" / "pilot-2026-12-17")
    md = results_tables(rec)
    assert "rollouts only" in md and "± " not in md  # one training seed: no spread, no seed-level test
    assert "+15.0 [" in md and f"p = {fisher_exact_p(79, 200, 49, 200):.2g}" == "p = 0.0018"
    assert "p = 0.0018" in md and "p = 0.069" in md  # the README's Fisher p of both rungs


def test_bad_records_are_refused_with_what_is_wrong():
    rec = load_results(DECISIVE)
    with pytest.raises(ValueError, match="format"):
        check_results({**rec, "format": "x"})
    with pytest.raises(ValueError, match="no counts for arm 'oracle'"):
        check_results({**rec, "counts": {k: v for k, v in rec["counts"].items() if k != "oracle"}})
    broken = json.loads(json.dumps(rec))
    broken["counts"]["tc"]["goal"][0]["successes"] = 300
    with pytest.raises(ValueError, match="tc/goal/seed 0"):
        check_results(broken)
    with pytest.raises(ValueError, match="names an arm"):
        check_results({**rec, "comparisons": [["tc", "nobody"]]})


# ----------------------------------------------------------------------------------------------
# export of a finished comparison
# ----------------------------------------------------------------------------------------------
TASKS = ["t0", "t1"]


def _stage(root: Path, name: str, stage: str, outputs: dict, label: str) -> str:
    """A finished stage directory as the stage cache leaves it (``done.json`` written last)."""
    d = root / "stages" / name
    d.mkdir(parents=True)
    (d / "checkpoint.pt").write_bytes(b"weights that must not be exported")
    done = {"stage": stage, "key": name.split("-")[1], "label": label, "config": {"what": stage},
            "inputs": {}, "outputs": outputs, "seconds": 1.5, "attempt_seconds": [1.5],
            "finished": "2026-12-18T00:00:00Z", "machine": {"cpu": "test cpu", "cores": 2}}  # fmt: skip
    (d / "done.json").write_text(json.dumps(done))
    return os.path.relpath(d, root)


def _comparison_dir(root: Path, rng) -> dict:
    """A comparison's run directory with the files the exporter reads (the report's results.json
    and every stage's done.json; evaluations with per-rollout records as ``evaluate`` writes them)."""
    from tclewm_rl.collectors.evaluate import summarize_rollouts

    runs, truth = {}, {}
    for suite in ("spatial", "goal"):
        r = {"collect": _stage(root, f"collect-{suite}00", "collect", {}, f"{suite}/collect"),
             "wm": {}, "bc": {}, "eval": {}, "analyze": {}}  # fmt: skip
        for lab in ("raw", "tc"):
            for seed in range(2):
                k = f"{suite}{lab}{seed}"
                r["wm"][f"{lab}/seed{seed}"] = _stage(
                    root, f"wm-{k}", "wm", {"checkpoint": "checkpoint.pt"}, k
                )
                r["bc"][f"{lab}/seed{seed}"] = _stage(
                    root, f"bc-{k}", "bc", {"checkpoint": "checkpoint.pt"}, k
                )
                rel = _stage(root, f"eval-{k}", "eval", {"results": "results.json"}, k)
                recs = [{"task": t, "seed": 0, "init_state": i, "slot": i, "grasped": True, "steps": 10,
                         "success": bool(rng.random() < 0.5)} for t in TASKS for i in range(5)]  # fmt: skip
                ev = {"config": {"suite": suite, "tasks": TASKS}, "policy": {"kind": "bc"},
                      **summarize_rollouts(recs, TASKS, 1), "rollouts": recs, "videos": []}  # fmt: skip
                (root / rel / "results.json").write_text(json.dumps(ev))
                r["eval"][f"{lab}/seed{seed}"] = rel
                truth[(suite, lab, seed)] = [sum(x["success"] for x in recs if x["task"] == t) for t in TASKS]
        runs[suite] = r
    comp = {"format": "tclewm-rl/compare/5", "suites": ["spatial", "goal"], "config": {"seeds": 2},
            "variants": [{"label": "raw", "method": "raw", "display": "Raw"},
                         {"label": "tc", "method": "tc", "display": "TC"}],
            "statistics": {"comparisons": [{"a": "tc", "b": "raw"}]}, "runs": runs,
            "machines": {"test cpu": 13}}  # fmt: skip
    (root / "results.json").write_text(json.dumps(comp))
    return truth


def test_export_gathers_records_configs_and_machines_without_checkpoints(tmp_path):
    run = tmp_path / "run"
    truth = _comparison_dir(run, np.random.default_rng(0))
    dest = tmp_path / "results" / "toy"
    path = _main(ROOT / "scripts" / "export_results.py")([str(run), str(dest)])  # export_comparison
    rec = load_results(dest)
    assert path == str(dest / "results.json") and rec["experiment"] == "toy" and rec["source"] == "exported"
    assert rec["comparisons"] == [["tc", "raw"]] and rec["machines"] == {"test cpu": 13}
    for (suite, lab, seed), per_task in truth.items():
        s = rec["counts"][lab][suite][seed]
        assert s["seed"] == seed and [s["tasks"][t]["successes"] for t in TASKS] == per_task
        assert s["rollouts"] == 10
        rolls = json.loads((dest / rec["rollouts"][suite][lab][str(seed)]).read_text())
        assert len(rolls["rollouts"]) == 10 and rolls["config"]["tasks"] == TASKS
    stages = json.loads((dest / "stages.json").read_text())
    assert len(stages) == 2 * (1 + 3 * 4) and all(s["machine"]["cpu"] == "test cpu" for s in stages)
    assert not list(dest.rglob("*.pt"))  # no checkpoints
    assert (
        json.loads((dest / "comparison.json").read_text())["runs"]
        == json.loads((run / "results.json").read_text())["runs"]
    )
    arms = arms_from_results(rec)
    assert arms["tc"].successes[0].shape == (2, 2)  # per task where the records give it
    assert "| TC − Raw |" in results_tables(rec)
    with pytest.raises(FileExistsError, match="exists"):
        export_comparison(run, dest)
    with pytest.raises(FileNotFoundError, match="is the comparison finished"):
        export_comparison(tmp_path / "empty", tmp_path / "results" / "other")
    assert RESULTS_FORMAT == rec["format"]


def test_export_of_a_comparison_with_no_evaluation_and_no_planning_is_refused(tmp_path):
    run = tmp_path / "run"
    collect = _stage(run, "collect-spatial00", "collect", {}, "spatial/collect")
    comp = {"format": "tclewm-rl/compare/5", "suites": ["spatial"], "config": {"seeds": 1},
            "variants": [{"label": "raw", "method": "raw"}],
            "runs": {"spatial": {"collect": collect}}}  # fmt: skip
    (run / "results.json").write_text(json.dumps(comp))
    with pytest.raises(ValueError, match="names no evaluation and no planning stage"):
        export_comparison(run, tmp_path / "results" / "empty")
    assert not (tmp_path / "results").exists()  # nothing written
    rec = {
        "format": RESULTS_FORMAT,
        "experiment": "x",
        "strata": [],
        "arms": [],
        "counts": {},
        "comparisons": [],
    }
    with pytest.raises(ValueError, match="no arms and no planning results"):
        check_results(rec)
    with pytest.raises(ValueError, match="planning: missing 'pairs'"):
        check_results({**rec, "planning": {"ks": [20], "groups": ["g"], "arms": [], "comparisons": [],
                                           "counts": {}, "baselines": {}}})  # fmt: skip


def test_single_task_tables_have_a_row_per_task_and_name_their_unit():
    """The single-task setting's tables (the long run's): one row per stratum (task), the average
    last, the (task, training seed) named as the unit, and the same numbers as the columns' layout."""
    rec = load_results(DECISIVE)
    single = results_tables({**rec, "setting": "single-task"})
    suite = results_tables(rec)
    assert "| Stratum | Raw LeWM | TC-LeWM |" in single and "(task, training seed) as the unit" in single
    assert "| Method |" not in single and "(the training seed as the unit" in suite
    rows = {line.split(" | ")[0]: line for line in single.splitlines() if line.startswith("| ")}
    assert list(rows)[-1] == "| average" and {"| spatial", "| goal"} <= set(rows)
    # the average Δ of TC − Raw is the same cell in both layouts
    assert "+2.0 [−4.5, +8.5], p = 0.48" in rows["| average"] and "+2.0 [−4.5, +8.5], p = 0.48" in suite


def test_representation_table_pools_the_units_and_bad_values_are_refused():
    """The exported analyses' per-seed scalars: one row per metric, each arm's mean ± SD over every
    (stratum, seed) unit; an arm with no value shows a dash; a non-number is refused by name."""
    from tclewm_rl.analysis.results_files import representation_table

    rec = load_results(DECISIVE)
    share = "variance/consecutive/residual_share"
    rec["representation"] = {
        "names": {share: "residual share"},
        "values": {
            "spatial": {"raw": {share: [0.1, 0.3]}, "tc": {share: [0.5, 0.7], "object_pose/z": [0.2]}},
            "goal": {"raw": {share: [0.2]}, "tc": {share: [0.6]}, "random": {"object_pose/z": [0.9]}},
        },
    }
    table = representation_table(check_results(rec))
    rows = {line.split(" | ")[0]: line for line in table.splitlines() if line.startswith("| ")}
    # arms in the record's order, only those with values (no oracle here; "random" is the random arm)
    assert "| Metric | Raw LeWM | TC-LeWM | Random frozen encoder |\n" in table
    assert rows[f"| residual share (`{share}`)"].startswith(
        f"| residual share (`{share}`) | 0.200 ± 0.100 (3) | 0.600 ± 0.100 (3) | – |"
    )
    assert rows["| object_pose/z (`object_pose/z`)"].endswith("| – | 0.200 ± 0.000 (1) | 0.900 ± 0.000 (1) |")
    assert table.startswith("Representations (mean ± SD over the (stratum, training seed) units")
    assert "Representations" in marked_block(rec) and "Representations" not in marked_block(
        load_results(DECISIVE)
    )
    for bad, match in (([float("nan")], "finite numbers"), ([], "finite numbers"), ("0.3", "finite numbers")):
        rec["representation"]["values"]["goal"]["raw"][share] = bad
        with pytest.raises(ValueError, match=f"representation goal/raw/{share}: need a list of " + match):
            check_results(rec)
    rec["representation"]["values"]["goal"]["raw"][share] = [0.2]
    rec["representation"]["values"]["long"] = {}
    with pytest.raises(ValueError, match="stratum 'long'"):
        check_results(rec)


PLANNING = ROOT / "results" / "planning-spatial-2026-12-25"


def test_the_planning_record_recounts_from_its_pairs_and_holds_what_the_readme_reports():
    """The Raw-vs-TC planning run on spatial (docs/planning.md): every seed's successes recounted
    from the committed per-pair records, the pairs solved at the start left out, the replay check
    passed, and the README's Δ per k with a p that agrees with its interval."""
    from tclewm_rl.analysis.results_files import planning_statistics, planning_tables

    rec = load_results(PLANNING)
    pl = rec["planning"]
    assert pl["ks"] == [20, 40] and pl["groups"] == ["spatial"]
    for k in ("20", "40"):
        for lab in ("raw", "tc"):
            for s in pl["counts"][k][lab]["spatial"]:
                recs = json.loads((PLANNING / pl["records"]["spatial"][f"{lab}/seed{s['seed']}"]).read_text())
                rows = [
                    r for r in recs["by_k"][k]["records"] if r["method"] == "mpc" and not r["solved_at_start"]
                ]
                assert (sum(r["success"] for r in rows), len(rows)) == (s["successes"], s["pairs"])
                assert s["pairs"] == 200 - pl["pairs"][k]["spatial"]["solved_at_start"]
        replay = pl["baselines"][k]["spatial"]["replay"]
        assert replay["successes"] >= 0.95 * replay["pairs"]  # the protocol's validity check
    stats = planning_statistics(rec)
    cells = {k: stats[k]["comparisons"][0]["spatial"] for k in ("20", "40")}
    for e in cells.values():
        assert (e["p"] < 0.05) == (e["ci"][0] > 0 or e["ci"][1] < 0)
    md = planning_tables(rec)
    assert (
        "| 20 | spatial | −5.9 [−11.5, −0.3], p = 0.044; half-width 5.6; Holm p over the 2 k = 0.088 |" in md
    )
    assert "| 40 | spatial | −0.8 [−4.4, +2.7], p = 0.55; half-width 3.5; Holm p over the 2 k = 0.55 |" in md
    # 3 against 3 seeds in one stratum: 20 splits, so the exact permutation p cannot go below 0.10
    assert (
        "k = 20. Primary, TC-LeWM − Raw LeWM: stratified permutation p = 0.1 (exact over its 20 splits" in md
    )
    assert "leaving out one task at a time Δ ranges over [−7.3, −3.4]" in md
    assert "−0.385 ± 0.249" in md  # R² cells sign with the minus the other cells use


def test_planning_by_start_distance_splits_the_same_pairs_for_every_arm(tmp_path):
    """scripts/planning_by_distance.py: every arm's bins hold the same pairs, and each arm's bins
    add up to its pooled successes and pairs of results.json; bad inputs are refused."""
    from tclewm_rl.analysis.results_files import planning_by_start_distance

    md = _main(ROOT / "scripts" / "planning_by_distance.py")([str(PLANNING)])
    assert md == planning_by_start_distance(PLANNING)
    pl = load_results(PLANNING)["planning"]
    tables = md.split("k = ")[1:]
    assert len(tables) == 2
    for k, table in zip(("20", "40"), tables, strict=True):
        rows = {
            r.split(" | ")[0]: re.findall(r"\((\d+)/(\d+)\)", r)
            for r in table.splitlines()
            if r.startswith("| ")
        }
        raw, tc = rows["| Raw LeWM"], rows["| TC-LeWM"]
        assert [n for _, n in raw] == [n for _, n in tc] and len(raw) == 4  # the same pairs per bin
        for lab, cells in (("raw", raw), ("tc", tc)):
            seeds = pl["counts"][k][lab]["spatial"]
            assert sum(int(w) for w, _ in cells) == sum(s["successes"] for s in seeds)
            assert sum(int(n) for _, n in cells) == sum(s["pairs"] for s in seeds)
    with pytest.raises(ValueError, match="use start_ee_dist or start_object_dist"):
        planning_by_start_distance(PLANNING, field="steps_dist")
    with pytest.raises(ValueError, match="no planning results"):
        planning_by_start_distance(DECISIVE)
    with pytest.raises(ValueError, match="bins must be >= 1"):
        planning_by_start_distance(PLANNING, bins=0)
    # a record path that leads out of the experiment's folder is refused, unread
    import shutil

    from tclewm_rl.errors import UnsafeFileError

    bad = tmp_path / "planning-bad"
    shutil.copytree(PLANNING, bad)
    rec = json.loads((bad / "results.json").read_text())
    rec["experiment"] = bad.name
    rec["planning"]["records"]["spatial"]["raw/seed0"] = "../../etc/passwd"
    (bad / "results.json").write_text(json.dumps(rec))
    with pytest.raises(UnsafeFileError, match="planning.records.spatial.raw/seed0"):
        planning_by_start_distance(bad)
