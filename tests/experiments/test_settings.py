"""The comparison's three task-aggregation settings (``--setting suite | single-task | all-suites``): each
end to end on the real envs at a tiny budget, their stage keys, their tables and per-unit records."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tiny_comparison import SINGLE_TASK, SMOKE_TASKS, TINY

from tclewm_rl.experiments.comparison import (
    SINGLE_TASK_BC_STEPS,
    CompareConfig,
    make_groups,
    run_comparison,
)
from tclewm_rl.experiments.stage_cache import DONE_NAME

ROOT = Path(__file__).resolve().parents[2]


def _done(out: Path, stage: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "stages").glob(f"{stage}-*/{DONE_NAME}"))]


def _plan(tmp_path, **over) -> dict[tuple[str, str], dict]:
    cfg = CompareConfig(out=str(tmp_path / "plan"), plan=True, device="cpu", **{**TINY, **over})
    res = run_comparison(cfg)
    labels = {(e["stage"], e["key"]): e["label"] for e in res["stages"]}
    return {(r["stage"], labels[(r["stage"], r["key"])]): r for r in res["records"]}


def test_settings_config_groups_and_their_bc_default():
    single = CompareConfig(suite=["smoke"], tasks=SMOKE_TASKS, setting="single-task", preset="cpu")
    assert [(g.name, g.tasks) for g in make_groups(single)] == [
        ("smoke/pick_place_bowl", ("pick_place_bowl",)), ("smoke/open_drawer", ("open_drawer",)),
    ]  # fmt: skip
    # the paper's 4k BC steps per task, whatever the preset or the pilot's budget says; --bc-steps wins
    assert single.resolved("bc_steps") == SINGLE_TASK_BC_STEPS == 4000
    assert CompareConfig(suite=["goal"], setting="single-task").resolved("bc_steps") == 4000  # decisive
    assert CompareConfig(suite=["goal"], setting="single-task", bc_steps=7).resolved("bc_steps") == 7
    assert CompareConfig(suite=["goal"], preset="cpu").resolved("bc_steps") == 3000  # the suite setting's
    both = CompareConfig(suite=["smoke", "goal"], tasks=["smoke/open_drawer", "put_red_block_in_bowl"])
    assert [(g.name, g.tasks) for g in make_groups(both)] == [
        ("smoke", ("open_drawer", "put_red_block_in_bowl")), ("goal", ("put_red_block_in_bowl",)),
    ]  # fmt: skip
    with pytest.raises(ValueError, match="at least two --suite"):
        CompareConfig(suite=["goal"], setting="all-suites")
    with pytest.raises(ValueError, match="setting="):
        CompareConfig(suite=["goal"], setting="per-task")
    with pytest.raises(ValueError, match="name suites that are not compared"):
        CompareConfig(suite=["goal"], tasks=["spatial/pick_block_next_to_can"])
    with pytest.raises(ValueError, match="select no task of suite 'goal'"):
        make_groups(CompareConfig(suite=["smoke", "goal"], tasks=["smoke/open_drawer"]))


def test_each_setting_has_its_own_keys_and_the_suite_setting_is_the_default(tmp_path):
    """Single-task collects, trains and evaluates per task; all-suites trains its world models on a union
    dataset. Stages are content-addressed, so a stage two settings compute alike is one stage: a suite
    restricted to one task trains the same world models as that task's single-task run. (The suite
    setting's keys themselves are pinned by test_stage_keys.py.)"""
    common = dict(
        suite=["smoke", "goal"],
        tasks=["smoke/open_drawer", "smoke/close_drawer", "goal/put_red_block_in_bowl"],
    )
    default = _plan(tmp_path, **common)
    assert {k: e["key"] for k, e in _plan(tmp_path, setting="suite", **common).items()} == {
        k: e["key"] for k, e in default.items()
    }
    single = _plan(tmp_path, setting="single-task", **common)
    union = _plan(tmp_path, setting="all-suites", **common)

    def wm_keys(plan, prefix=""):
        return {e["key"] for (st, lab), e in plan.items() if st == "wm" and lab.startswith(prefix)}

    assert (len(wm_keys(default)), len(wm_keys(single)), len(wm_keys(union))) == (4, 6, 2)
    assert wm_keys(default) & wm_keys(single) == wm_keys(default, "goal/") == wm_keys(single, "goal/")
    assert not wm_keys(default) & wm_keys(union) and not wm_keys(single) & wm_keys(union)
    assert [e["config"]["tasks"] for (st, _), e in single.items() if st == "collect"] == [
        ["open_drawer"], ["close_drawer"], ["put_red_block_in_bowl"],
    ]  # fmt: skip
    assert [lab for st, lab in single if st == "eval"][:2] == [
        "smoke/open_drawer/raw/seed0", "smoke/open_drawer/tc/seed0",
    ]  # fmt: skip
    (u,) = [e for (st, _), e in union.items() if st == "union"]
    assert u["config"]["offsets"] == {"smoke": 0, "goal": 7} and u["config"]["num_tasks"] == 17
    assert all(e["inputs"]["data"] == u["key"] for (st, _), e in union.items() if st == "wm")
    bcs = {lab: e for (st, lab), e in union.items() if st == "bc"}
    assert (
        bcs["goal/tc/seed0"]["config"]["task_id_offset"] == 7
        and bcs["goal/tc/seed0"]["config"]["num_tasks"] == 17
    )
    assert "task_id_offset" not in bcs["smoke/tc/seed0"]["config"]  # offset 0: as the suite setting keys it
    assert all(e["inputs"]["union"] == u["key"] for e in bcs.values())
    # the suite setting's BC never sees the union's fields
    assert all("num_tasks" not in e["config"] for (st, _), e in default.items() if st == "bc")
    # the default single-task BC budget reaches the stage's key (the suite setting's is the preset's)
    plan = _plan(tmp_path, setting="single-task", **{**common, "bc_steps": None})
    assert {e["config"]["steps"] for (st, _), e in plan.items() if st == "bc"} == {SINGLE_TASK_BC_STEPS}
    plan = _plan(tmp_path, **{**common, "bc_steps": None})
    assert {e["config"]["steps"] for (st, _), e in plan.items() if st == "bc"} == {3000}


def test_single_task_setting_end_to_end(tmp_path, cli_args):  # ~55 s on the 2-core EPYC
    """examples/compare.py --setting single-task: per task a collection, a world model per method, a BC
    head and an evaluation, each task's results in its own column, and one unit per (task, seed)."""
    out = tmp_path / "single"
    cfg = SINGLE_TASK
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "compare.py"), *cli_args(cfg, out)],
        capture_output=True, text=True, timeout=600, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    groups = [f"smoke/{t}" for t in SMOKE_TASKS]
    assert f"| Method | {groups[0]} | {groups[1]} | Avg. |" in proc.stdout
    assert "Setting `single-task`" in proc.stdout
    collects = _done(out, "collect")
    assert sorted(c["config"]["tasks"] for c in collects) == [[t] for t in sorted(SMOKE_TASKS)]
    by_key = {c["key"]: c["config"]["tasks"][0] for c in collects}
    wms = _done(out, "wm")
    assert len(wms) == 4 and sorted(by_key[w["inputs"]["data"]] for w in wms) == sorted(SMOKE_TASKS * 2)
    assert len(_done(out, "bc")) == len(_done(out, "eval")) == 4 and len(_done(out, "analyze")) == 2
    for ev in _done(out, "eval"):  # each head is evaluated on its own task only
        assert list(ev["outputs"]["tasks"]) == [ev["label"].split("/")[1]]
    res = json.loads((out / "results.json").read_text())
    assert res["setting"] == "single-task" and res["suites"] == groups
    for lab in ("raw", "tc"):
        assert set(res["success"][lab]) == {*groups, "avg"}
        assert res["success"][lab]["avg"]["mean"] == pytest.approx(
            sum(res["success"][lab][g]["mean"] for g in groups) / 2
        )
    # the seed-level statistics' units: every (task, seed) pipeline on its own
    units = {(u["arm"], u["group"], u["seed"]): u for u in res["units"]}
    assert set(units) == {(a, g, 0) for a in ("raw", "tc") for g in groups}
    for (arm, g, _), u in units.items():
        assert u["rollouts"] == 1 and u["successes"] == round(res["success"][arm][g]["mean"])
        assert list(u["tasks"]) == [g.split("/")[1]]
    assert [(c["a"], c["b"]) for c in res["statistics"]["comparisons"]] == [("tc", "raw")]
    assert set(res["statistics"]["comparisons"][0]) >= {*groups, "avg"}

    # What the long run ends with: the export for results/ and the README tables from it, whose
    # statistics are the report's own (per task and the average Δ over the (task, seed) units)
    from tclewm_rl.analysis.results_files import export_comparison, figure_input, load_results, marked_block

    rec = load_results(export_comparison(out, tmp_path / "results" / "toy-single"))
    assert rec["setting"] == "single-task" and rec["strata"] == groups
    fig = figure_input(rec)
    (mine,) = fig["statistics"]["comparisons"]
    theirs = res["statistics"]["comparisons"][0]
    for col in (*groups, "avg"):
        for f in ("delta", "ci", "p"):
            assert mine[col][f] == pytest.approx(theirs[col][f], nan_ok=True), (col, f)
    for lab in ("raw", "tc"):
        assert fig["statistics"]["arms"][lab]["avg"]["mean"] == pytest.approx(
            res["success"][lab]["avg"]["mean"]
        )
    block = marked_block(rec)
    assert block.startswith("<!-- results-tables: toy-single -->") and "| Stratum |" in block
    # one seed per task here: the rollouts-only interval, labelled so (two seeds: the (task, seed) units)
    assert all(f"| {g} |" in block for g in groups) and "rollouts only" in block
    # the representation summary: every (task, seed) analysis of each arm, pooled over the tasks
    key = "variance/consecutive/residual_share"
    comp_rep = res["representation"]
    assert set(rec["representation"]["values"]) == set(groups)
    for lab in ("raw", "tc"):
        xs = [x for g in groups for x in comp_rep[g][lab][key]["per_seed"]]
        assert [x for g in groups for x in rec["representation"]["values"][g][lab][key]] == xs
        assert f"{sum(xs) / len(xs):.3f} ± " in block.split(f"(`{key}`)")[1].splitlines()[0]
    assert "Representations (mean ± SD over the (task, training seed) units" in block


@pytest.mark.slow  # ~100 s on the 2-core EPYC: a spatial collection and evaluation besides smoke's
def test_all_suites_setting_end_to_end(tmp_path):
    """One world model per method on the union of two suites' demonstrations, then per suite a BC head on
    its frozen encoder with the union's task ids and action statistics, evaluated on that suite."""
    from tclewm_rl.checkpoints import load_bc_policy
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.envs import list_tasks

    out = tmp_path / "union"
    tasks = ["smoke/pick_place_bowl", "spatial/pick_block_next_to_can"]
    res = run_comparison(
        CompareConfig(suite=["smoke", "spatial"], tasks=tasks, setting="all-suites", out=str(out), **TINY)
    )["results"]
    (u,) = _done(out, "union")
    offset = len(list_tasks("smoke"))
    assert u["config"]["offsets"] == {"smoke": 0, "spatial": offset}
    union = DemoDataset.open(out / "stages" / f"union-{u['key']}" / "data")
    collects = {c["config"]["suite"]: c for c in _done(out, "collect")}
    sources = {
        s: DemoDataset.open(out / "stages" / f"collect-{c['key']}" / "data") for s, c in collects.items()
    }
    assert union.num_episodes == sum(ds.num_episodes for ds in sources.values()) == 4
    assert union.task_names == {0: "smoke/pick_place_bowl", offset + 1: "spatial/pick_block_next_to_can"}
    ids = union.data.get("task_id")
    assert set(ids.tolist()) == {0, offset + 1}  # spatial's task 1, numbered after smoke's tasks
    wms = _done(out, "wm")
    assert len(wms) == 2 and {w["inputs"]["data"] for w in wms} == {u["key"]}
    bcs = _done(out, "bc")
    assert len(bcs) == 4 and {b["inputs"]["wm"] for b in bcs} == {w["key"] for w in wms}
    mean = union.stats["action"]["mean"]
    for b in bcs:
        suite = b["label"].split("/")[0]
        assert b["inputs"]["data"] == collects[suite]["key"] and b["inputs"]["union"] == u["key"]
        policy, meta = load_bc_policy(out / "stages" / f"bc-{b['key']}" / "checkpoint.pt")
        # the union's action statistics, not the suite's own
        assert torch.allclose(policy.normalizer.mean, mean)
        assert not torch.allclose(policy.normalizer.mean, sources[suite].stats["action"]["mean"])
        head = policy.head.cfg  # the embedding numbers the union's tasks; the head shifts the env's ids
        assert head.num_tasks == meta["env"]["num_tasks"] == u["config"]["num_tasks"]
        assert head.task_id_offset == u["config"]["offsets"][suite]
    evs = _done(out, "eval")
    assert sorted(e["label"] for e in evs) == [
        "smoke/raw/seed0",
        "smoke/tc/seed0",
        "spatial/raw/seed0",
        "spatial/tc/seed0",
    ]
    assert res["setting"] == "all-suites" and res["suites"] == ["smoke", "spatial"]
    assert set(res["success"]["tc"]) == {"smoke", "spatial", "avg"}
    # the shared world models count once in the stage times, the union stage too
    labels = [(t["stage"], t["label"]) for t in res["stage_seconds"]]
    assert len(labels) == len(set(labels)) and sum(t["stage"] == "wm" for t in res["stage_seconds"]) == 2
    assert "union" in {t["stage"] for t in res["stage_seconds"]}
    assert "Setting `all-suites`" in (out / "results.md").read_text()
    assert len(_done(out, "analyze")) == 2  # per suite, the union's world models on that suite's data
