"""The budget pilot end to end on the real smoke env (tiny budgets), and the decisive preset it feeds."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tclewm_rl.experiments.comparison import CompareConfig, make_variants, run_comparison
from tclewm_rl.experiments.pilot import PilotConfig, run_pilot
from tclewm_rl.experiments.stages import wm_config

ROOT = Path(__file__).resolve().parents[2]
TINY = dict(
    suite="smoke", tasks=["pick_place_bowl"], budgets=["2:2:2", "2:3:2"], rollouts_per_task=1, min_rollouts=1,
    eval_max_steps=16, wm_batch_size=4, num_directions=32, bc_batch_size=8, n_boot=200, threads=1,
    object_pose_max_frames=4000, progress=False,
)  # fmt: skip


def test_pilot_script_end_to_end_then_cached_and_the_decisive_preset_reads_its_budget(tmp_path, cli_args):
    out = tmp_path / "pilot"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "pilot_budget.py"), *cli_args(TINY, out)],
        capture_output=True, text=True, timeout=400, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| demos/task | WM steps | BC steps |" in proc.stdout
    res = json.loads((out / "pilot.json").read_text())
    assert res["config"]["method"] == "tc" and [r["label"] for r in res["rows"]] == TINY["budgets"]
    for r in res["rows"]:
        for arm in ("trained", "random"):
            s = r["success"][arm]
            assert s["rollouts"] == 1 and s["ci"][0] <= s["mean"] <= s["ci"][1]
            assert isinstance(r["val_action_mse"][arm], float)
            for f in ("z", "tokens"):
                assert -1 <= r["object_pose"][f][arm] <= 1, (f, arm)
        assert 0 <= r["p"] <= 1 and r["delta_ci"][0] <= r["delta"] <= r["delta_ci"][1]
        assert r["statistics"] == "rollouts only"  # one training seed: no seed-level test
    md = (out / "pilot.md").read_text()
    assert "**Rollouts only:**" in md and "| Δ [95 % CI], rollouts only | Fisher p, rollouts only |" in md
    # only the fixed method was trained: one WM per budget, no Raw anywhere
    wms = [json.loads(p.read_text())["config"] for p in (out / "stages").glob("wm-*/done.json")]
    assert sorted(c["steps"] for c in wms) == [2, 3] and {c["method"] for c in wms} == {"tc"}
    bcs = [json.loads(p.read_text())["config"] for p in (out / "stages").glob("bc-*/done.json")]
    assert sorted(c["encoder"] for c in bcs) == ["random", "wm", "wm"]  # the random BC is shared
    assert len(list((out / "stages").glob("collect-*"))) == 1  # same demos for both budgets

    budget = json.loads((out / "budget.json").read_text())
    chosen = next(r for r in res["rows"] if r["budget"]["wm_steps"] == budget["wm_steps"])
    assert budget["significant"] == chosen["significant"] == (chosen["p"] < 0.05 and chosen["delta"] > 0)
    # a re-run computes nothing
    again = run_pilot(PilotConfig(out=str(out), **TINY))
    assert {e["status"] for e in again["stages"]} == {"cached"}

    cfg = CompareConfig(suite=["spatial"], preset="decisive", budget=str(out / "budget.json"))
    assert cfg.resolved("demos_per_task") == budget["demos_per_task"] == 2
    assert cfg.resolved("bc_steps") == 2 and cfg.resolved("rollouts_per_task") == 20
    wm = wm_config(cfg, make_variants(cfg)[1], seed=0)
    assert wm.steps == budget["wm_steps"] and wm.preset == "cpu"
    # ... and trains in the precision the pilot trained in (--precision overrides it)
    assert budget["precision"] == chosen["precision"] and budget["precision"]["wm"] in ("fp32", "bf16")
    assert cfg.resolved("precision") == wm.precision == budget["precision"]["wm"]
    other = "fp32" if wm.precision == "bf16" else "bf16"
    over = CompareConfig(
        suite=["spatial"], preset="decisive", budget=str(out / "budget.json"), precision=other
    )
    assert wm_config(over, make_variants(over)[1], seed=0).precision == other
    # the decisive comparison in the same --out reuses the pilot's demonstrations, trains its own seeds
    dec_cfg = dict(
        suite=["smoke"], tasks=TINY["tasks"], preset="decisive", out=str(out),
        budget=str(out / "budget.json"), seeds=1, baselines=["none"], rollouts_per_task=1,
        eval_max_steps=16, wm_batch_size=4, num_directions=32, bc_batch_size=8, videos=0,
        attention_episodes=0, n_boot=200, threads=1, progress=False,
    )  # fmt: skip
    dec = run_comparison(CompareConfig(**dec_cfg))
    st = {(e["stage"], e["status"]) for e in dec["stages"]}
    assert ("collect", "cached") in st and ("wm", "ran") in st
    assert dec["results"]["budget"] == budget and dec["results"]["resolved"]["bc_steps"] == 2
    assert "chosen by the pilot" in (out / "results.md").read_text()


def test_pilot_stops_at_the_first_significant_budget(tmp_path, monkeypatch):
    """A significant cheap budget ends the pilot: the costlier ones are listed as not run."""
    import tclewm_rl.analysis.stats as stats

    real = stats.compare_arms

    def significant(*a, **kw):  # the real statistics, with a significant p (1 rollout cannot give one)
        out = real(*a, **kw)
        out["avg"].update(delta=0.5, ci=[0.1, 0.9], p=0.001)
        return out

    monkeypatch.setattr(stats, "compare_arms", significant)
    out = tmp_path / "pilot"
    res = run_pilot(PilotConfig(out=str(out), **TINY))["results"]
    assert [r["label"] for r in res["rows"]] == ["2:2:2"] and res["skipped"] == ["2:3:2"] and res["complete"]
    assert not list((out / "stages").glob("wm-*/done.json"))[1:]  # the 3-step WM never trained
    budget = json.loads((out / "budget.json").read_text())
    assert budget["label"] == "2:2:2" and budget["significant"] and budget["wm_steps"] == 2
    assert "Not run: 2:3:2" in (out / "pilot.md").read_text()
    # --no-stop-when-significant runs every budget
    res = run_pilot(PilotConfig(out=str(out), **{**TINY, "stop_when_significant": False}))["results"]
    assert [r["label"] for r in res["rows"]] == TINY["budgets"] and res["skipped"] == []


def test_random_arm_alone_then_both_arms_reuse_it(tmp_path):
    """`--arms random` (a second process beside the first) trains no world model; the full pilot
    then finds that arm cached. Its encoder, built from the preset, is the one a WM checkpoint of
    that preset gives."""
    import torch

    from tclewm_rl.checkpoints import build_frozen_encoder
    from tclewm_rl.modules.presets import get_preset

    out = tmp_path / "pilot"
    one = {**TINY, "budgets": ["2:2:2"]}
    alone = run_pilot(PilotConfig(out=str(out), arms=["random"], **one))
    assert alone["results"] is None and not (out / "pilot.json").exists()
    assert {e["stage"] for e in alone["stages"]} == {"collect", "bc", "eval"}
    both = run_pilot(PilotConfig(out=str(out), **one))
    st = {(e["stage"], e["label"].rsplit("/", 1)[-1]): e["status"] for e in both["stages"]}
    assert st[("bc", "random")] == st[("eval", "random")] == "cached"
    assert st[("wm", "seed1000")] == st[("bc", "tc")] == "ran"
    wm = next((out / "stages").glob("wm-*"))
    from_ckpt, info_ckpt = build_frozen_encoder("random", wm / "checkpoint.pt", seed=1000)
    arch = dataclasses.asdict(get_preset("cpu").encoder)
    from_preset, info_preset = build_frozen_encoder("random", encoder_config=arch, seed=1000)
    assert info_ckpt["digest"] == info_preset["digest"]
    x = {v: torch.randint(0, 255, (2, 3, 64, 64), dtype=torch.uint8) for v in arch["views"]}
    assert all(torch.equal(a, b) for a, b in zip(from_ckpt.encode_tokens(x), from_preset.encode_tokens(x)))
    with pytest.raises(ValueError, match="'trained', 'random' or both"):
        PilotConfig(arms=["oracle"])


def test_decisive_preset_needs_the_pilot_budget(tmp_path, monkeypatch):
    import tclewm_rl.experiments.comparison as comparison

    monkeypatch.setattr(comparison, "DECISIVE_BUDGET", tmp_path / "not-shipped.json")
    with pytest.raises(ValueError, match="pilot_budget.py"):
        CompareConfig(suite=["spatial"], preset="decisive")
    shipped = tmp_path / "shipped.json"
    shipped.write_text(json.dumps({"format": "tclewm-rl/pilot-budget/1", "demos_per_task": 5, "wm_steps": 6,
                                   "bc_steps": 7, "precision": {"wm": "fp32", "bc": "fp32"}}))  # fmt: skip
    monkeypatch.setattr(comparison, "DECISIVE_BUDGET", shipped)
    cfg = CompareConfig(suite=["spatial"], preset="decisive")  # the shipped budget is the default
    assert cfg.budget == str(shipped) and cfg.resolved("demos_per_task") == 5
    assert cfg.resolved("precision") == "fp32" and cfg.resolved("bc_steps") == 7
    with pytest.raises(FileNotFoundError, match="run the pilot first"):
        CompareConfig(suite=["spatial"], preset="decisive", budget=str(tmp_path / "nope.json"))
    bad = tmp_path / "b.json"
    bad.write_text(json.dumps({"format": "tclewm-rl/pilot-budget/1", "demos_per_task": 0}))
    with pytest.raises(ValueError, match="integers >= 1"):
        CompareConfig(suite=["spatial"], preset="decisive", budget=str(bad))
    ok = {"format": "tclewm-rl/pilot-budget/1", "demos_per_task": 2, "wm_steps": 3, "bc_steps": 4}
    bad.write_text(json.dumps({**ok, "precision": {"wm": "fp16", "bc": "fp16"}}))
    with pytest.raises(ValueError, match="must be 'fp32' or 'bf16'"):
        CompareConfig(suite=["spatial"], preset="decisive", budget=str(bad)).resolved("precision")
    bad.write_text(json.dumps(ok))  # a budget file without a precision: the machine's (auto)
    assert CompareConfig(suite=["spatial"], preset="decisive", budget=str(bad)).resolved("precision") is None


def test_pilot_refuses_too_few_rollouts_and_bad_budgets():
    with pytest.raises(ValueError, match="DEMOS:WM_STEPS:BC_STEPS"):
        PilotConfig(budgets=["10:100"])
    with pytest.raises(ValueError, match="twice"):
        PilotConfig(budgets=["1:2:3", "1:2:3"])
    assert PilotConfig().min_rollouts == 200 and PilotConfig().rollouts_per_task * 10 >= 200
