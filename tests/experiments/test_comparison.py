"""Raw vs TC comparison: the whole pipeline end to end on the real smoke env, its presets and config."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tclewm_rl.experiments.comparison import (
    COMPARE_PRESETS,
    STAGES,
    CompareConfig,
    make_variants,
    run_comparison,
)
from tclewm_rl.experiments.stage_cache import (
    DONE_NAME,
    EVENTS_NAME,
    LOCK_NAME,
    StageCache,
    StageLock,
    stage_key,
)
from tclewm_rl.experiments.stages import stage_precision, wm_config

ROOT = Path(__file__).resolve().parents[2]
SUITE, TASK = "smoke", "pick_place_bowl"

# 1 task, 2 demos, 2 WM / 2 BC steps, 1 seed, 1 rollout of 16 steps: every stage runs for real.
TINY = dict(
    suite=[SUITE], tasks=[TASK], seeds=1, demos_per_task=2, wm_steps=2, wm_batch_size=4, num_directions=32,
    bc_steps=2, bc_batch_size=8, rollouts_per_task=1, eval_seeds=1, eval_max_steps=16, videos=0,
    attention_episodes=1, threads=1, progress=False, n_boot=200, preset="cpu",
)  # fmt: skip


def _markers(out: Path) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in (out / "stages").glob(f"*/{DONE_NAME}")}


def _status(res: dict) -> dict[str, set[str]]:
    by: dict[str, set[str]] = {}
    for e in res["stages"]:
        by.setdefault(e["stage"], set()).add(e["status"])
    return by


def test_compare_script_end_to_end_then_everything_is_cached(tmp_path, cli_args):
    """Two processes share the run (the second with --order reverse): every stage runs once (the
    stage lock makes the other wait, then find it done), and both print the results."""
    out = tmp_path / "cmp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "examples" / "compare.py"), *cli_args(TINY, out)]
    procs = [
        subprocess.Popen(
            cmd + extra, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env
        )
        for extra in ([], ["--order", "reverse"])
    ]
    outs = [p.communicate(timeout=400) for p in procs]
    for p, (stdout, stderr) in zip(procs, outs):
        assert p.returncode == 0, stderr[-3000:]
        assert "| Raw LeWM |" in stdout and "| Δ (TC-LeWM − Raw LeWM) |" in stdout
    proc = subprocess.CompletedProcess(cmd, 0, *outs[0])
    events = [json.loads(x) for x in (out / EVENTS_NAME).read_text().splitlines()]
    computed = [e["key"] for e in events if e["status"] != "cached"]
    assert len(computed) == len(set(computed)) == len(list((out / "stages").glob(f"*/{DONE_NAME}")))

    assert "| Random encoder (untrained) |" in proc.stdout and "| Oracle state |" in proc.stdout
    # one stage directory per instance: 1 collect, 2 WMs, 2 + 2 BCs (random, oracle), 4 evals, 1 analysis,
    # 1 report
    names = sorted(p.name.split("-")[0] for p in (out / "stages").glob(f"*/{DONE_NAME}") for p in [p.parent])
    assert names == ["analyze", *["bc"] * 4, "collect", *["eval"] * 4, "report", "wm", "wm"]
    res = json.loads((out / "results.json").read_text())
    assert [v["label"] for v in res["variants"]] == ["raw", "tc", "random", "oracle"]
    bc_cfgs = {c["encoder"]: c for p in (out / "stages").glob(f"bc-*/{DONE_NAME}")
               for c in [json.loads(p.read_text())["config"]]}  # fmt: skip
    assert set(bc_cfgs) == {"wm", "random", "oracle"}
    assert bc_cfgs["random"]["steps"] == bc_cfgs["oracle"]["steps"] == TINY["bc_steps"]
    # statistics: per arm rollouts and success; Δ with a CI and p, for TC − Raw and trained − random
    st = res["statistics"]
    for lab in ("raw", "tc", "random", "oracle"):
        arm = st["arms"][lab][SUITE]
        assert arm["rollouts"] == 1 and arm["mean"] == res["success"][lab][SUITE]["mean"]
        assert arm["ci"][0] <= arm["mean"] <= arm["ci"][1]
    pairs = [(c["a"], c["b"]) for c in st["comparisons"]]
    assert pairs == [("tc", "raw"), ("raw", "random"), ("tc", "random")]
    for c in st["comparisons"]:
        e = c[SUITE]
        assert e["ci"][0] <= e["delta"] <= e["ci"][1] and 0 <= e["p"] <= 1 and e["rollouts"] == [1, 1]
        assert c["avg"]["delta"] == e["delta"] and c["n_boot"] == TINY["n_boot"]
        assert e["welch"] is None and c["avg"]["welch"] is None  # 1 seed: no interval over seeds
    assert "Differences (percentage points)" in proc.stdout
    for lab in ("raw", "tc"):
        cell = res["success"][lab][SUITE]
        assert cell["n"] == 1 and 0.0 <= cell["mean"] <= 1.0 and cell["std"] == 0.0
        assert res["success"][lab]["avg"]["mean"] == cell["mean"]
    assert res["delta"]["tc"]["vs"] == "raw"
    assert res["delta"]["tc"][SUITE] == pytest.approx(
        res["success"]["tc"][SUITE]["mean"] - res["success"]["raw"][SUITE]["mean"]
    )
    md = (out / "results.md").read_text()
    # the wall time of every upstream stage, and the concrete precision the stages trained in
    times = {(t["stage"], t["label"]): t for t in res["stage_seconds"]}
    assert len(times) == 1 + 2 + 4 + 4 + 1 and all(t["seconds"] > 0 and t["machine"] for t in times.values())
    assert f"| wm | {SUITE}/tc/seed0 |" in md and "Wall time of every stage" in md
    assert "Success rate (%) — 95 % CI" in md  # every arm's success with its interval
    # per task, every arm's success over the seeds, the same numbers as the suite's (one task here)
    assert list(res["per_task"][SUITE]) == [TASK]
    for lab in ("raw", "tc", "random", "oracle"):
        assert res["per_task"][SUITE][TASK][lab]["per_seed"] == res["success"][lab][SUITE]["per_seed"]
    assert f"Success per task (%) — {SUITE}" in md and f"| {TASK} | " in md
    assert set(res["resolved"]["precision"].values()) <= {"fp32", "bf16"}
    rep = res["representation"][SUITE]
    for k in ("variance/consecutive/residual_share", "ep/loss_1e2", "decodability/gripper/velocity",
              "decodability/ee/acceleration", "decodability/joints/state"):  # fmt: skip
        assert rep["raw"][k]["n"] == 1 and rep["tc"][k]["n"] == 1, k
    # object poses decoded from z and from the BC visual tokens, for Raw, TC and the random encoder
    report = json.loads(next((out / "stages").glob("analyze-*/report.json")).read_text())
    assert report["object_poses"]["labels"] == ["raw", "tc", "random"]
    assert report["object_poses"]["objects"]["0"]["objects"] == ["red_block", "bowl"]
    for lab in ("raw", "tc", "random"):
        for f in ("z", "tokens"):
            assert rep[lab][f"object_pose/{f}"]["n"] == 1, (lab, f)
    assert "| object poses from visual tokens (`object_pose/tokens`) |" in md
    # the two encoders were trained differently (only the SIGReg target differs): their latents differ
    assert rep["raw"]["ep/loss_1e2"]["mean"] != rep["tc"]["ep/loss_1e2"]["mean"]
    # same data, same architecture, same λ: the WM stage configs differ only in the method (and W)
    wm_cfgs = [json.loads(p.read_text())["config"] for p in (out / "stages").glob(f"wm-*/{DONE_NAME}")]
    a, b = sorted(wm_cfgs, key=lambda c: c["method"])
    assert {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)} == {"method", "window"}
    assert a["sigreg_weight"] == b["sigreg_weight"] == 0.09
    for fig in ("summary.png", "latent_norms.png", "task_pca_raw.png", "task_pca_tc.png"):
        assert fig in md
        link = md.split(fig)[0].rsplit("(", 1)[1] + fig
        assert (out / link).is_file(), link

    # Second run of the same comparison: every stage is cached, no marker rewritten.
    before = _markers(out)
    again = run_comparison(CompareConfig(out=str(out), **TINY))
    assert {s for st in _status(again).values() for s in st} == {"cached"}
    assert set(_status(again)) == set(STAGES)
    assert _markers(out) == before
    assert again["results"]["success"] == res["success"]
    # the figure of the result: linked from results.md, and redrawn from results.json when deleted
    assert "](results.png)" in md and (out / "results.png").stat().st_size > 10_000
    (out / "results.png").unlink()
    run_comparison(CompareConfig(out=str(out), **TINY))
    assert (out / "results.png").is_file() and _markers(out) == before

    # --plan lists every stage with its status and runs or writes nothing: a stage whose marker is
    # gone is "partial" (its files are there), one whose lock another process holds is "running",
    # and a changed option's stages are "to do".
    events_before = (out / "stages.jsonl").read_text()
    wm_dir = next((out / "stages").glob("wm-*"))
    (wm_dir / DONE_NAME).rename(wm_dir / "done.bak")
    bc_dir = next((out / "stages").glob("bc-*"))
    (bc_dir / DONE_NAME).rename(bc_dir / "done.bak")
    with StageLock(bc_dir / LOCK_NAME, "test"):
        plan = run_comparison(CompareConfig(out=str(out), plan=True, **{**TINY, "seeds": 2}))
    status = {(e["stage"], e["label"]): e["status"] for e in plan["stages"]}
    method = json.loads((wm_dir / "config.json").read_text())["config"]["method"]
    assert status[("wm", f"{SUITE}/{method}/seed0")] == "partial"
    assert "running" in status.values() and status[("collect", SUITE)] == "cached"
    assert {st for (_, lab), st in status.items() if lab.endswith("seed1")} == {"to do"}
    assert plan["results"] is None
    assert "| running | bc |" in plan["plan"] and "| done | collect |" in plan["plan"]
    # nothing written: no event, no marker, no new stage directory
    assert (out / "stages.jsonl").read_text() == events_before
    assert _markers(out).keys() < before.keys() and len(list((out / "stages").iterdir())) == len(before)
    (wm_dir / "done.bak").rename(wm_dir / DONE_NAME)
    (bc_dir / "done.bak").rename(bc_dir / DONE_NAME)

    # More eval seeds on a finished comparison: only the evaluations run, and each replays the first
    # eval seed's rollouts from the finished evaluation instead of running them again.
    more = run_comparison(CompareConfig(out=str(out), **{**TINY, "eval_seeds": 2}))
    status = _status(more)
    assert set(status["eval"]) == {"ran"} and set(status["wm"]) == set(status["bc"]) == {"cached"}
    firsts = {e["label"]: e for e in again["stages"] if e["stage"] == "eval"}
    for e in (e for e in more["stages"] if e["stage"] == "eval"):
        new = json.loads((out / "stages" / f"eval-{e['key']}" / "results.json").read_text())
        old = json.loads((out / "stages" / f"eval-{firsts[e['label']]['key']}" / "results.json").read_text())
        assert new["throughput"]["reused_rollouts"] == len(old["rollouts"]) == 1
        assert new["rollouts"][0] == old["rollouts"][0] and len(new["rollouts"]) == 2


@pytest.mark.slow
def test_stage_by_stage_resume_and_changed_option_reruns_only_affected(tmp_path):
    out = tmp_path / "cmp"
    # --stage wm: collection and the world models only
    first = run_comparison(CompareConfig(out=str(out), stage="wm", **TINY))
    assert set(_status(first)) == {"collect", "wm"} and first["results"] is None
    assert not list((out / "stages").glob("bc-*")) and not (out / "results.json").exists()

    # A WM killed after its last checkpoint but before its marker: resumed (not retrained from scratch).
    wm_dir = next((out / "stages").glob("wm-*"))
    (wm_dir / DONE_NAME).unlink()
    full = run_comparison(CompareConfig(out=str(out), **TINY))
    st = {(e["stage"], e["key"]): e["status"] for e in full["stages"]}
    assert st[("wm", wm_dir.name.split("-")[1])] == "resumed"
    assert _status(full)["collect"] == {"cached"}
    assert _status(full)["bc"] == _status(full)["eval"] == {"ran"}
    before = _markers(out)

    # More BC steps: only BC, evaluation and the report are recomputed (analyses read the WMs only).
    more = run_comparison(CompareConfig(out=str(out), **{**TINY, "bc_steps": 3}))
    s = _status(more)
    assert s["collect"] == s["wm"] == s["analyze"] == {"cached"}
    assert s["bc"] == s["eval"] == s["report"] == {"ran"}
    assert all(_markers(out)[k] == v for k, v in before.items())  # old stages kept, untouched

    # A window ablation reuses the Raw runs (Raw ignores W) and trains only the new TC windows.
    abl = run_comparison(CompareConfig(out=str(out), **{**TINY, "window": [2, 4], "stage": "wm"}))
    wm = {e["label"]: e["status"] for e in abl["stages"] if e["stage"] == "wm"}
    assert wm == {
        f"{SUITE}/raw/seed0": "cached",
        f"{SUITE}/tc_w2/seed0": "ran",
        f"{SUITE}/tc_w4/seed0": "cached",
    }


def test_a_second_collection_of_a_suite_names_what_differs(tmp_path, caplog):
    from tclewm_rl.experiments.stages import _warn_about_other_collections

    cache = StageCache(tmp_path)
    theirs = {
        "suite": "spatial",
        "tasks": ["a"],
        "demos_per_task": 50,
        "image_size": 64,
        "seed": 0,
        "workers": 2,
    }
    d = cache.path("collect", stage_key("collect", theirs, {}))
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"stage": "collect", "key": d.name[8:], "config": theirs}))
    mine = {**theirs, "workers": 1}
    with caplog.at_level("WARNING", logger="tclewm_rl.experiments.stages"):
        _warn_about_other_collections(cache, mine)
        _warn_about_other_collections(cache, theirs)  # the same collection: nothing to say
        _warn_about_other_collections(cache, {**mine, "suite": "goal"})  # another suite: nothing
        _warn_about_other_collections(cache, {**mine, "tasks": ["b"]})  # other tasks: nothing
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "--collect-workers" in msg and "'workers': (2, 1)" in msg


@pytest.mark.parametrize("bf16_cpu", [False, True])
def test_stage_precision_is_concrete_and_part_of_the_key(bf16_cpu, monkeypatch):
    """ "auto" is resolved as the trainers resolve it, so a bf16 (AMX) stage and an fp32 one never
    share a key; the decisive preset takes its precision from the pilot's budget file."""
    import tclewm_rl.config as config
    from tclewm_rl.trainers.bc import BCTrainer  # noqa: F401  (the trainers read the same flags)

    monkeypatch.setattr(config, "_cpuinfo", lambda: "flags : avx2 amx_bf16" if bf16_cpu else "flags : avx2")
    auto = CompareConfig(suite=["spatial"], device="cpu", preset="cpu")
    want = "bf16" if bf16_cpu else "fp32"
    assert stage_precision(auto, "wm") == stage_precision(auto, "bc") == want
    assert wm_config(auto, make_variants(auto)[1], seed=0).precision == want
    fixed = CompareConfig(suite=["spatial"], device="cpu", precision="fp32", preset="cpu")
    assert stage_precision(fixed, "wm") == stage_precision(fixed, "bc") == "fp32"
    k_auto, k_fp32 = (
        stage_key("wm", wm_config(c, make_variants(c)[1], 0).to_dict(), {}) for c in (auto, fixed)
    )
    assert (k_auto != k_fp32) if bf16_cpu else (k_auto == k_fp32)
    assert "precision" not in COMPARE_PRESETS["decisive"]


@pytest.mark.parametrize("bf16_cpu", [False, True])
def test_bf16_on_a_cpu_without_bf16_units_warns_and_a_bf16_pilot_falls_back_to_fp32(
    bf16_cpu, monkeypatch, caplog, tmp_path
):
    import tclewm_rl.config as config
    from tclewm_rl.experiments.comparison import _warn_about_precision

    monkeypatch.setattr(config, "_cpuinfo", lambda: "flags : avx2 amx_bf16" if bf16_cpu else "flags : avx2")
    budget = tmp_path / "budget.json"
    budget.write_text(json.dumps({"format": "tclewm-rl/pilot-budget/1", "demos_per_task": 2, "wm_steps": 3,
                                  "bc_steps": 4, "precision": {"wm": "bf16", "bc": "bf16"}}))  # fmt: skip
    from_pilot = CompareConfig(suite=["spatial"], device="cpu", preset="decisive", budget=str(budget))
    # the pilot's bf16 where this machine does it natively, else fp32 (emulated bf16 is ~12x slower)
    assert stage_precision(from_pilot, "wm") == ("bf16" if bf16_cpu else "fp32")
    with caplog.at_level("WARNING", logger="tclewm_rl.experiments.comparison"):
        _warn_about_precision(from_pilot)
        _warn_about_precision(CompareConfig(suite=["spatial"], device="cpu", precision="bf16"))
        _warn_about_precision(CompareConfig(suite=["spatial"], device="cpu", precision="fp32"))
    msgs = [r.getMessage() for r in caplog.records]
    if bf16_cpu:
        assert msgs == []
    else:
        assert len(msgs) == 2 and "differs in precision from the pilot" in msgs[0]
        assert "emulated" in msgs[1] and "--precision fp32" in msgs[1]


def test_budget_is_read_once_so_a_rewritten_file_cannot_change_a_running_comparison(tmp_path):
    budget = tmp_path / "budget.json"
    rec = {"format": "tclewm-rl/pilot-budget/1", "demos_per_task": 2, "wm_steps": 3, "bc_steps": 4,
           "precision": {"wm": "fp32", "bc": "fp32"}, "significant": True}  # fmt: skip
    budget.write_text(json.dumps(rec))
    cfg = CompareConfig(suite=["spatial"], device="cpu", preset="decisive", budget=str(budget))
    key = stage_key("wm", wm_config(cfg, make_variants(cfg)[1], 0).to_dict(), {})
    budget.write_text(json.dumps({**rec, "wm_steps": 30, "significant": False}))  # rewritten mid-run
    assert (cfg.resolved("wm_steps"), cfg.budget_record["significant"]) == (3, True)
    assert stage_key("wm", wm_config(cfg, make_variants(cfg)[1], 0).to_dict(), {}) == key
    assert "_budget_read" not in cfg.to_dict()
    # a new config reads the file anew
    assert CompareConfig(suite=["spatial"], device="cpu", budget=str(budget)).resolved("wm_steps") == 30


def test_reverse_order_walks_every_stage_kind_in_the_opposite_direction(tmp_path):
    """A second process (--order reverse) meets the first once per stage kind: were both to take the
    BCs or evaluations in one order, the second would wait behind the first at every stage."""
    runs = {}
    for order in ("forward", "reverse"):
        cfg = CompareConfig(out=str(tmp_path / "cmp"), plan=True, order=order, **{**TINY, "seeds": 2})
        runs[order] = run_comparison(cfg)["stages"]
    assert not (tmp_path / "cmp" / "stages.jsonl").exists()  # the plan wrote nothing
    for kind in ("wm", "bc", "eval", "analyze"):
        fwd = [e["key"] for e in runs["forward"] if e["stage"] == kind]
        rev = [e["key"] for e in runs["reverse"] if e["stage"] == kind]
        assert len(fwd) > 1 and rev == fwd[::-1], kind
    # the baselines' BCs, which need no world model, come first in reverse, last in forward
    assert runs["reverse"][1]["label"].split("/")[1] in ("random", "oracle")
    assert runs["forward"][1]["stage"] == "wm"


def test_config_validation_and_variants():
    cfg = CompareConfig(suite=["long"], window=[2, 4], sigreg_weight=[0.01, 0.09])
    labels = [v.label for v in make_variants(cfg)]
    assert labels == ["raw_l0.01", "tc_w2_l0.01", "tc_w4_l0.01", "raw_l0.09", "tc_w2_l0.09", "tc_w4_l0.09"]
    assert [v.display for v in make_variants(cfg)][:2] == ["Raw LeWM (λ=0.01)", "TC-LeWM (W=2, λ=0.01)"]
    assert CompareConfig(suite="goal", preset="paper").resolved("rollouts_per_task") == 50
    # The default comparison keeps the paper's clips (T = W = 4)
    assert wm_config(CompareConfig(suite=["long"]), make_variants(cfg)[0], seed=0).num_frames == 4
    with pytest.raises(ValueError, match="shorter than the largest window"):
        CompareConfig(suite=["long"], window=[8], num_frames=4)
    with pytest.raises(ValueError, match="do not divide"):
        CompareConfig(suite=["long"], window=[3, 4])
    assert CompareConfig(suite=["long"], window=[3, 4], num_frames=12).clip_frames == 12


@pytest.mark.parametrize("windows", [[4, 8, 16], [2, 4]])
def test_window_ablation_arms_differ_only_in_window_and_method(windows):
    """Issue 11: every arm of a window ablation (Raw included) trains on the same clips (T, hence the
    prediction pairs, SIGReg time steps and time span); only W (and the method) differ."""
    cfg = CompareConfig(suite=["long"], window=windows)
    variants = make_variants(cfg)
    confs = {v.label: wm_config(cfg, v, seed=0).to_dict() for v in variants}
    ref = confs["raw"]
    for lab, c in confs.items():
        diff = {k for k in ref if c[k] != ref[k]}
        assert diff <= {"method", "window"}, (lab, {k: (ref[k], c[k]) for k in diff})
    assert {c["num_frames"] for c in confs.values()} == {max(4, *windows)}
    assert sorted(c["window"] for lab, c in confs.items() if lab != "raw") == windows
    with pytest.raises(ValueError, match="suite"):
        CompareConfig(suite=[])
    with pytest.raises(ValueError, match="stage="):
        CompareConfig(suite=["goal"], stage="train")
    with pytest.raises(ValueError, match="seeds=0"):
        CompareConfig(suite=["goal"], seeds=0)


def test_cli_rejects_unknown_options_and_needs_a_suite(capsys):
    import runpy

    main = runpy.run_path(str(ROOT / "examples" / "compare.py"))["main"]
    from tclewm_rl.cli import UsageError

    with pytest.raises(UsageError, match="--bogus"):
        main(["--suite", "goal", "--bogus", "1"])
    with pytest.raises(UsageError, match="--suite is required"):
        main(["--out", "x"])
