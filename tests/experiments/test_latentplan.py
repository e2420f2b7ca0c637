"""The comparison's planning stages (``--planning-ks``): off, every stage key is the golden one; on, the
``latentplan`` stages join the plan beside unchanged keys; ``--planning-only`` runs collect, wm,
latentplan and the report, end to end on the smoke env, with the seed-level statistics."""

import importlib.util
import json
from pathlib import Path

import pytest

from tclewm_rl.experiments.comparison import CompareConfig, run_comparison
from tclewm_rl.experiments.latentplan import LATENTPLAN
from tclewm_rl.experiments.stage_cache import DONE_NAME

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("golden_keys", Path(__file__).with_name("test_stage_keys.py"))
golden_keys = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden_keys)


def _plan(tmp_path, **over) -> dict[tuple[str, str], str]:
    cfg = CompareConfig(out=str(tmp_path / "cmp"), plan=True, **{**golden_keys.BASE, **over})
    res = run_comparison(cfg)
    assert not (tmp_path / "cmp").exists()  # the plan wrote nothing
    return {(e["stage"], e["label"]): e["key"] for e in res["stages"]}


@pytest.mark.parametrize("case", ["decisive-fp32", "cpu-fp32"])
def test_planning_stages_join_the_plan_and_every_other_key_stays_golden(case, tmp_path):
    golden = golden_keys.GOLDEN[case]
    report = ("report", "report")
    keys = _plan(tmp_path, **golden_keys.CASES[case], planning_ks=[20, 40], planning_pairs_per_task=20)
    plans = {lab: k for (st, lab), k in keys.items() if st == LATENTPLAN}
    assert sorted(plans) == sorted(
        ["spatial/baselines", *(f"spatial/{m}/seed{s}" for s in range(2) for m in ("raw", "tc"))]
    )
    assert len(set(plans.values())) == 5
    rest = {k: v for k, v in keys.items() if k[0] != LATENTPLAN}
    assert {k: v for k, v in rest.items() if k != report} == {k: v for k, v in golden.items() if k != report}
    assert keys[report] != golden[report]  # the report reads the planning stages too
    # --planning-only: the collection, the world models, the planning stages and the report; the
    # planning stages' keys are the same as in the full comparison (BC is not their input)
    only = _plan(tmp_path, **golden_keys.CASES[case], planning_ks=[20, 40], planning_pairs_per_task=20,
                 planning_only=True)  # fmt: skip
    assert {st for st, _ in only} == {"collect", "wm", LATENTPLAN, "report"}
    assert {k: v for k, v in only.items() if k[0] != "report"} == {
        k: v for k, v in keys.items() if k[0] in ("collect", "wm", LATENTPLAN)
    }
    # --stage wm stops before them; the planning settings reach the MPC stages' keys, not the baselines'
    assert {st for st, _ in _plan(tmp_path, **golden_keys.CASES[case], planning_ks=[20], stage="wm")} == {
        "collect", "wm",
    }  # fmt: skip
    fewer = _plan(tmp_path, **golden_keys.CASES[case], planning_ks=[20, 40], planning_pairs_per_task=20,
                  planning_iterations=10)  # fmt: skip
    assert fewer[(LATENTPLAN, "spatial/baselines")] == plans["spatial/baselines"]
    assert fewer[(LATENTPLAN, "spatial/tc/seed0")] != plans["spatial/tc/seed0"]


# The keys of the Raw-vs-TC planning run fixed in docs/planning.md (`compare.py --suite spatial --seeds 3
# --precision fp32 --collect-workers 2 --planning-ks 20 40 --planning-pairs-per-task 20 --planning-only`),
# as its --plan listed them on 05ca4d1 (2026-12-23), 9985dcf and b94b0e1: a change to a planning setting or to
# PlanConfig must not orphan that run's stages
PLANNING_RUN = dict(suite=["spatial"], seeds=3, precision="fp32", collect_workers=2, planning_ks=[20, 40],
                    planning_pairs_per_task=20, planning_only=True, device="cpu", progress=False)  # fmt: skip
PLANNING_RUN_KEYS = {
    ("collect", "spatial"): "a7a95bbca555b032",
    ("wm", "spatial/raw/seed0"): "9de0b514ec762f1e",
    ("wm", "spatial/tc/seed0"): "63cde2efbf24a182",
    ("wm", "spatial/raw/seed1"): "4955660d21b912f0",
    ("wm", "spatial/tc/seed1"): "4b71e0457f4be9b4",
    ("wm", "spatial/raw/seed2"): "c05aed397040e7e3",
    ("wm", "spatial/tc/seed2"): "f061aaadf581b34b",
    (LATENTPLAN, "spatial/raw/seed0"): "6e261beefafcb81c",
    (LATENTPLAN, "spatial/tc/seed0"): "d349198ba4838c4c",
    (LATENTPLAN, "spatial/raw/seed1"): "6708ee7d5364ea04",
    (LATENTPLAN, "spatial/tc/seed1"): "9720c176eb2a7105",
    (LATENTPLAN, "spatial/raw/seed2"): "9240810c2743b5ee",
    (LATENTPLAN, "spatial/tc/seed2"): "721df17cf601b1c8",
    (LATENTPLAN, "spatial/baselines"): "ffb2f5e8f22c6f9b",
    ("report", "report"): "9b4a1cf8d0d81243",
}


@pytest.mark.parametrize("device", ["cpu", "auto"])  # where the model plans is in no key
def test_the_fixed_planning_runs_keys_are_golden(tmp_path, device):
    cfg = CompareConfig(out=str(tmp_path / "cmp"), plan=True, **{**PLANNING_RUN, "device": device})
    keys = {(e["stage"], e["label"]): e["key"] for e in run_comparison(cfg)["stages"]}
    assert keys == PLANNING_RUN_KEYS


@pytest.mark.parametrize("order", ["forward", "reverse"])
def test_each_world_model_is_planned_with_before_the_next_one_trains(tmp_path, order):
    # run_jobs takes the first ready job from the top: a world model's planning stage comes right after
    # it, so a run cut off between sittings keeps every world model it had planned with; the baselines
    # (collection only) come last in either order
    cfg = CompareConfig(out=str(tmp_path / "cmp"), plan=True, **{**PLANNING_RUN, "order": order})
    seq = [(e["stage"], e["label"]) for e in run_comparison(cfg)["stages"]]
    wms = [f"spatial/{m}/seed{s}" for s in range(3) for m in ("raw", "tc")]
    wms = wms if order == "forward" else wms[::-1]
    assert seq == [
        ("collect", "spatial"), *((st, w) for w in wms for st in ("wm", LATENTPLAN)),
        (LATENTPLAN, "spatial/baselines"), ("report", "report"),
    ]  # fmt: skip


def test_a_planning_stage_begun_on_another_device_says_how_to_resume_it_with_compare(tmp_path):
    from tclewm_rl.experiments.latentplan import _resumed
    from tclewm_rl.planning.protocol import (
        RECORDS_NAME,
        OtherSettingsError,
        PlanConfig,
        read_records,
        record_settings,
    )  # fmt: skip

    d = tmp_path / "stages" / f"{LATENTPLAN}-0123456789abcdef"
    d.mkdir(parents=True)
    cpu = record_settings(PlanConfig(suite="smoke", methods=["noop"]))
    (d / RECORDS_NAME).write_text(json.dumps({"settings": {**cpu, "device": "cuda"}}) + "\n")
    with pytest.raises(OtherSettingsError) as e:
        _resumed(lambda run: read_records(d / RECORDS_NAME, cpu), None, d)
    msg = str(e.value)
    assert "device: 'cuda' there, 'cpu' here" in msg and "compare.py with --device cuda" in msg
    assert f"move {str(d)!r} out of stages/" in msg and "--overwrite" not in msg  # not plan.py's option
    # another setting (the world model's bytes, after it was recomputed): no --device advice
    (d / RECORDS_NAME).write_text(json.dumps({"settings": {**cpu, "wm_sha256": "ab"}}) + "\n")
    with pytest.raises(OtherSettingsError, match="unfinished attempt: move") as e:
        _resumed(lambda run: read_records(d / RECORDS_NAME, cpu), None, d)
    assert "--device" not in str(e.value)


def test_planning_options_are_validated():
    with pytest.raises(ValueError, match="planning_ks is empty"):
        CompareConfig(suite=["smoke"], planning_only=True)
    with pytest.raises(ValueError, match="planning_ks"):
        CompareConfig(suite=["smoke"], planning_ks=[20, 20])
    with pytest.raises(ValueError, match="planning_baselines"):
        CompareConfig(suite=["smoke"], planning_ks=[20], planning_baselines=["mpc"])
    with pytest.raises(ValueError, match="planning_top_k"):
        CompareConfig(suite=["smoke"], planning_ks=[20], planning_candidates=8, planning_top_k=9)
    with pytest.raises(ValueError, match="1..50"):
        CompareConfig(suite=["smoke"], planning_ks=[20], planning_pairs_per_task=51)
    assert (
        CompareConfig(suite=["smoke"], planning_ks=[20], planning_baselines=["none"]).planning_baselines == []
    )
    off = CompareConfig(suite=["smoke"])
    assert off.planning_ks == [] and not off.runs(LATENTPLAN) and off.runs("bc")
    on = CompareConfig(suite=["smoke"], planning_ks=[20], planning_only=True)
    assert (
        on.runs(LATENTPLAN) and on.runs("report") and not any(on.runs(s) for s in ("bc", "eval", "analyze"))
    )


# 1 task, 2 demos, 2 WM steps, 2 training seeds; 2 pairs at k = 8 (init state 0's is solved at the start,
# 1's is not) with a tiny CEM
TINY = dict(
    suite=["smoke"], tasks=["pick_place_bowl"], seeds=2, demos_per_task=2, wm_steps=2, wm_batch_size=4,
    num_directions=32, threads=1, progress=False, n_boot=200, preset="cpu", precision="fp32", videos=0,
    planning_ks=[8], planning_pairs_per_task=2, planning_iterations=2, planning_candidates=8,
    planning_top_k=2, planning_only=True,
)  # fmt: skip


def test_planning_only_comparison_end_to_end_then_cached(tmp_path, cli_args, capsys):
    import runpy

    out = tmp_path / "cmp"
    main = runpy.run_path(str(ROOT / "examples" / "compare.py"))["main"]
    main(cli_args(TINY, out))  # compare.py in this process (the CLI's parsing and its tables)
    stdout = capsys.readouterr().out
    assert "## Planning: latent MPC" in stdout
    names = sorted(p.parent.name.split("-")[0] for p in (out / "stages").glob(f"*/{DONE_NAME}"))
    assert names == ["collect", *[LATENTPLAN] * 5, "report", "wm", "wm", "wm", "wm"]  # no BC, eval, analysis
    res = json.loads((out / "results.json").read_text())
    pl = res["planning"]
    assert pl["ks"] == [8] and pl["groups"] == ["smoke"]
    b = pl["by_k"]["8"]
    counts = b["counts"]["smoke"]
    assert (counts["pairs"], counts["solved_at_start"], counts["too_short"]) == (2, 1, 0) and counts[
        "stages_agree"
    ]
    # the pair solved at the start is left out of every rate: one pair per seed is counted
    bl = b["baselines"]["smoke"]
    assert set(bl) == {"noop", "random", "replay"} and bl["replay"]["pairs"] == 1
    assert bl["replay"]["successes"] == 1 and bl["noop"]["successes"] == 0  # replay reaches it, noop not
    for lab in ("raw", "tc"):
        arm = b["arms"][lab]["smoke"]
        assert arm["method"] == "seed level" and arm["n_seeds"] == 2 and arm["rollouts"] == 2
        assert arm["ci"][0] <= arm["mean"] <= arm["ci"][1]
    (c,) = b["comparisons"]
    assert (c["a"], c["b"]) == ("tc", "raw") and c["method"] == "seed level"
    e = c["smoke"]
    assert e["ci"][0] <= e["delta"] <= e["ci"][1] and 0 <= e["p"] <= 1 and e["rollouts"] == [2, 2]
    assert (e["p"] < 0.05) == (not e["ci"][0] <= 0 <= e["ci"][1])  # the CI inverts the test
    units = [u for u in pl["units"] if u["k"] == 8]
    assert sorted((u["arm"], u["seed"]) for u in units) == [("raw", 0), ("raw", 1), ("tc", 0), ("tc", 1)]
    assert arm["per_seed"] == [u["successes"] / u["pairs"] for u in units if u["arm"] == "tc"]
    assert "| TC-LeWM − Raw LeWM |" in stdout
    # the open-loop R² of every world model on the held-out episode, next to the copy baseline
    for lab in ("raw", "tc"):
        r2 = pl["r2"][lab]["smoke"]
        assert r2["k"] == [1, 2, 3, 4, 5] and len(r2["r2"]) == 5 and r2["r2"][0]["n"] == 2
    # every MPC stage's per-pair records in its directory, and the stage dirs in the results
    for lab, rel in pl["runs"]["smoke"].items():
        d = out / rel
        recs = json.loads((d / "results.json").read_text())["by_k"]["8"]["records"]
        assert len(recs) == (6 if lab == "baselines" else 2) and (d / "records.jsonl").is_file()
        done = json.loads((d / DONE_NAME).read_text())
        assert ("wm" in done["inputs"]) == (lab != "baselines")
    md = (out / "results.md").read_text()
    assert md.startswith("# Raw LeWM vs TC-LeWM: planning with the world models")
    assert "### k = 8" in md and "| solved at the start (left out) |" in md and "| replay |" in md
    assert "Open-loop R²" in md and (out / "results.png").stat().st_size > 5_000

    # Again: every stage cached, the same results
    again = run_comparison(CompareConfig(out=str(out), **TINY))
    assert {e["status"] for e in again["stages"]} == {"cached"}
    assert again["results"]["planning"]["by_k"] == pl["by_k"]

    # The export for results/: every stage's per-pair records, and counts recomputed from them that
    # give the report's own numbers through the same statistics
    from tclewm_rl.analysis.results_files import (
        export_comparison,
        load_results,
        marked_block,
        planning_statistics,
    )

    dest = tmp_path / "results" / "toy-planning"
    rec = load_results(export_comparison(out, dest))
    assert rec["arms"] == [] and rec["comparisons"] == []  # --planning-only: no BC arms
    ex = rec["planning"]
    assert [a["label"] for a in ex["arms"]] == ["raw", "tc"] and ex["comparisons"] == [["tc", "raw"]]
    assert ex["pairs"]["8"]["smoke"] == {"pairs": 2, "too_short": 0, "solved_at_start": 1}
    assert ex["baselines"]["8"]["smoke"]["replay"] == {"successes": 1, "pairs": 1}
    for name, rel in ex["records"]["smoke"].items():
        got = json.loads((dest / rel).read_text())["by_k"]["8"]["records"]
        assert (
            got
            == json.loads((out / pl["runs"]["smoke"][name] / "results.json").read_text())["by_k"]["8"][
                "records"
            ]
        )
    st = planning_statistics(rec)["8"]
    for lab in ("raw", "tc"):
        mine, theirs = st["arms"][lab]["smoke"], b["arms"][lab]["smoke"]
        assert (mine["mean"], mine["ci"], mine["successes"]) == (
            theirs["mean"],
            theirs["ci"],
            theirs["successes"],
        )
    (mine,) = st["comparisons"]
    assert (
        mine["smoke"]["delta"] == e["delta"]
        and mine["smoke"]["ci"] == e["ci"]
        and mine["smoke"]["p"] == e["p"]
    )
    block = marked_block(rec)
    assert (
        block.startswith("<!-- results-tables: toy-planning -->\nPlanning success")
        and "| 8 | smoke | 2 (1) |" in block
    )
    assert "| TC-LeWM − Raw LeWM |" in block and "R²_1" in block and not list(dest.rglob("*.pt"))
    # a record whose counts do not add up is refused with what is wrong
    bad = json.loads((dest / "results.json").read_text())
    bad["planning"]["counts"]["8"]["tc"]["smoke"][0]["successes"] += 5
    (dest / "results.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="planning k = 8 tc/smoke/seed 0"):
        load_results(dest)

    # The planning run outlives its machine as the long run does: the archive of its closed stages
    # (records and per-pair results, no checkpoint), restored into a new --out, gives the same
    # planning results without running a stage again but the report
    arch = tmp_path / "arch"
    run_comparison(CompareConfig(out=str(out), archive=str(arch), **TINY))
    files = [p for p in arch.rglob("*") if p.is_file()]
    assert files and not [p for p in files if p.suffix not in (".json", ".jsonl", ".md", ".csv", ".txt")]
    restored = run_comparison(CompareConfig(out=str(tmp_path / "machine2"), restore=str(arch), **TINY))
    ran = {(e["stage"], e["label"]) for e in restored["stages"] if e["status"] in ("ran", "resumed")}
    assert ran <= {("report", "report")}, ran
    assert restored["results"]["planning"]["by_k"] == pl["by_k"]
