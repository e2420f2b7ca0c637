"""Golden stage keys of the suite-setting comparison: a refactor must not change them.

Every finished stage of a comparison lives in ``stages/<stage>-<key>/`` and is found again only by its
key, so a key that changes silently throws away every cached stage of every existing run (hours of
training). These keys were computed on main at commit 25482cc (before the comparison moved out of
``tclewm_rl.trainers``), without running any stage: ``run_comparison(plan=True)`` derives every key from
the configs and the upstream keys alone.

The concrete training precision (``"fp32"`` or ``"bf16"``, never ``"auto"``) is part of the key of every
WM and BC stage, hence of every evaluation, analysis and report downstream of them (the collection alone
does not train): an existing run's ``--plan`` shows its stages as done only on a machine that resolves the
same precision. The configs below fix the precision and the device, so the keys are the same on every
machine; the bf16 set shows that the precision changes every trained stage's key.

If a change is meant to change a key (a new result-affecting setting, a bumped ``STAGE_VERSION``), it
invalidates the cached stages of every existing run: say so in its commit and update the literal here.
The report's key includes ``RESULTS_FORMAT``, so a new results format changes the report's key alone.
"""

from __future__ import annotations

import pytest

from tclewm_rl.experiments import comparison as compare

BASE = dict(suite=["spatial"], seeds=2, device="cpu", progress=False)

# (stage, label) -> key, label as the plan lists it; computed on 25482cc. The report's keys are those of
# RESULTS_FORMAT tclewm-rl/compare/6 (8e529c6: seed-level statistics); format 5's are beside them.
GOLDEN: dict[str, dict[tuple[str, str], str]] = {
    "cpu-fp32": {
        ("collect", "spatial"): "adb2fd9e1f98a5f9",
        ("wm", "spatial/raw/seed0"): "7dbe1167925c1b25",
        ("wm", "spatial/tc/seed0"): "a9e80af4c2e7edbd",
        ("wm", "spatial/raw/seed1"): "af294832ba374849",
        ("wm", "spatial/tc/seed1"): "14e7692a6a25ee57",
        ("bc", "spatial/raw/seed0"): "f492424a6a2db2e6",
        ("bc", "spatial/tc/seed0"): "ef7abdc181f8d4b4",
        ("bc", "spatial/raw/seed1"): "17c7bfdbc1a9a67c",
        ("bc", "spatial/tc/seed1"): "d4afd39a26727ff7",
        ("bc", "spatial/random/seed0"): "eb9bd26a87055198",
        ("bc", "spatial/oracle/seed0"): "c20ec680b7f737b8",
        ("bc", "spatial/random/seed1"): "7143669de0e5581c",
        ("bc", "spatial/oracle/seed1"): "0621572704a11197",
        ("eval", "spatial/raw/seed0"): "35ba4e5a782a7887",
        ("eval", "spatial/tc/seed0"): "0f0d9af37026addc",
        ("eval", "spatial/raw/seed1"): "bfe5134cd6d36b7c",
        ("eval", "spatial/tc/seed1"): "1f071df7a49baea3",
        ("eval", "spatial/random/seed0"): "435eb850242364c8",
        ("eval", "spatial/oracle/seed0"): "3a888914b834b293",
        ("eval", "spatial/random/seed1"): "7c124fc117905db2",
        ("eval", "spatial/oracle/seed1"): "28f7c0d2e37396df",
        ("analyze", "spatial/seed0"): "111e50cf16ce3be3",
        ("analyze", "spatial/seed1"): "b93458226ee1c531",
        ("report", "report"): "029715d79945d79c",  # results format 6 (25482cc: 6f50bbc336938d88)
    },
    "cpu-bf16": {
        ("collect", "spatial"): "adb2fd9e1f98a5f9",
        ("wm", "spatial/raw/seed0"): "c4a60656fe3a6c46",
        ("wm", "spatial/tc/seed0"): "5bfb50633e865ae1",
        ("wm", "spatial/raw/seed1"): "b3970cf73ad2c59b",
        ("wm", "spatial/tc/seed1"): "dbb540a2558e6e2f",
        ("bc", "spatial/raw/seed0"): "0dff8722084c0220",
        ("bc", "spatial/tc/seed0"): "5df3deb2b51a678a",
        ("bc", "spatial/raw/seed1"): "b78bab987e453dfe",
        ("bc", "spatial/tc/seed1"): "247bef9f7c504325",
        ("bc", "spatial/random/seed0"): "941c93c7d772959f",
        ("bc", "spatial/oracle/seed0"): "f4b8a3b6112fee07",
        ("bc", "spatial/random/seed1"): "0e1271aafb870644",
        ("bc", "spatial/oracle/seed1"): "e0a48d6c7e2daf56",
        ("eval", "spatial/raw/seed0"): "5cdcb4e08c22c955",
        ("eval", "spatial/tc/seed0"): "afdbcc9f2497d9a0",
        ("eval", "spatial/raw/seed1"): "792245d7b41e644b",
        ("eval", "spatial/tc/seed1"): "7c5ba4837e67f612",
        ("eval", "spatial/random/seed0"): "df30c0ec2269b484",
        ("eval", "spatial/oracle/seed0"): "6e51b940cf5c7635",
        ("eval", "spatial/random/seed1"): "c146c046bd28a63d",
        ("eval", "spatial/oracle/seed1"): "9397047b6b787e98",
        ("analyze", "spatial/seed0"): "9893f93b697030ed",
        ("analyze", "spatial/seed1"): "c59759b02c69fe56",
        ("report", "report"): "cdd95813829ef1ae",  # results format 6 (25482cc: 004521cd93a9d13b)
    },
    "decisive-fp32": {
        ("collect", "spatial"): "83ede8e246249775",
        ("wm", "spatial/raw/seed0"): "cf6973d38947e0d0",
        ("wm", "spatial/tc/seed0"): "57ef98285f405158",
        ("wm", "spatial/raw/seed1"): "e5199b0f617b6d5d",
        ("wm", "spatial/tc/seed1"): "6f32281c2af4b171",
        ("bc", "spatial/raw/seed0"): "df806c4b8941f4f7",
        ("bc", "spatial/tc/seed0"): "9b7ba218393f85d1",
        ("bc", "spatial/raw/seed1"): "e76857863892d896",
        ("bc", "spatial/tc/seed1"): "7c2d6150197ff268",
        ("bc", "spatial/random/seed0"): "95076cc4df505184",
        ("bc", "spatial/oracle/seed0"): "123592ccb4241652",
        ("bc", "spatial/random/seed1"): "63ae048c46a357a6",
        ("bc", "spatial/oracle/seed1"): "73f70a3ed608f22c",
        ("eval", "spatial/raw/seed0"): "1156c7441a5ce2ca",
        ("eval", "spatial/tc/seed0"): "d14eb4b62e9675b8",
        ("eval", "spatial/raw/seed1"): "8cbefb82baeda643",
        ("eval", "spatial/tc/seed1"): "569413b50d3c81a6",
        ("eval", "spatial/random/seed0"): "d49ac79103310033",
        ("eval", "spatial/oracle/seed0"): "6cf3212c506a9077",
        ("eval", "spatial/random/seed1"): "1d749e98cc081ada",
        ("eval", "spatial/oracle/seed1"): "cf5dc412450fb19e",
        ("analyze", "spatial/seed0"): "f81d79cc48a85958",
        ("analyze", "spatial/seed1"): "c84bfa7021426b1b",
        ("report", "report"): "6c5b85ae97411225",  # results format 6 (25482cc: 9d41f43847e44d4e)
    },
}


def _plan_keys(tmp_path, **over) -> dict[tuple[str, str], str]:
    """Every stage key of the comparison ``over`` describes, the report's included, without running it
    (on 25482cc the plan stopped before the report; its key was derived from the plan's upstream keys as
    the report stage derives it, and equals the one the plan lists now)."""
    cfg = compare.CompareConfig(out=str(tmp_path / "cmp"), plan=True, **{**BASE, **over})
    res = compare.run_comparison(cfg)
    assert not (tmp_path / "cmp").exists()  # the plan wrote nothing
    return {(e["stage"], e["label"]): e["key"] for e in res["stages"]}


CASES = {
    "cpu-fp32": dict(preset="cpu", precision="fp32"),
    "cpu-bf16": dict(preset="cpu", precision="bf16"),
    # the decisive preset's budget is the shipped decisive_budget.json (50 demos, 5k WM, 20k BC steps)
    "decisive-fp32": dict(preset="decisive", precision="fp32"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_suite_setting_stage_keys_are_the_golden_ones(case, tmp_path):
    keys = _plan_keys(tmp_path, **CASES[case])
    # every stage kind: 1 collect, 2 methods x 2 seeds WMs, 4 arms x 2 seeds BCs and evals, 2 analyses
    kinds = [s for s, _ in keys]
    assert {k: kinds.count(k) for k in dict.fromkeys(kinds)} == {
        "collect": 1, "wm": 4, "bc": 8, "eval": 8, "analyze": 2, "report": 1,
    }  # fmt: skip
    golden = GOLDEN[case]
    report = ("report", "report")
    assert {k: v for k, v in keys.items() if k != report} == {k: v for k, v in golden.items() if k != report}
    assert keys[report] == golden[report], "the report's key changed (a new RESULTS_FORMAT changes it alone)"


def test_the_concrete_precision_changes_every_trained_stage_key_and_nothing_else():
    fp32, bf16 = GOLDEN["cpu-fp32"], GOLDEN["cpu-bf16"]
    same = {k for k in fp32 if fp32[k] == bf16[k]}
    assert same == {("collect", "spatial")}


def test_a_noisy_expert_collection_is_its_own_stage_and_really_noisy(tmp_path):
    """--collect-action-noise: off, every key is the golden one (above); on, the collection's key and
    every key downstream of it change, and the stage collects with the noise (its manifest says so)."""
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.experiments.stages import StageCache, collect_stage

    clean = _plan_keys(tmp_path / "a", preset="cpu", precision="fp32")
    noisy = _plan_keys(tmp_path / "b", preset="cpu", precision="fp32", collect_action_noise=0.05)
    assert clean.keys() == noisy.keys()
    assert all(clean[k] != noisy[k] for k in clean)  # the collection feeds every stage
    with pytest.raises(ValueError, match="collect_action_noise"):
        compare.CompareConfig(out=str(tmp_path / "c"), collect_action_noise=1.5, **BASE)

    cfg = compare.CompareConfig(out=str(tmp_path / "run"), suite=["smoke"], tasks=["pick_place_bowl"],
                                demos_per_task=1, collect_action_noise=0.05, progress=False)  # fmt: skip
    rec = collect_stage(StageCache(tmp_path / "run"), cfg, "smoke", tasks=["pick_place_bowl"])
    assert rec["config"]["action_noise"] == 0.05
    ds = DemoDataset.open(tmp_path / "run" / "stages" / f"collect-{rec['key']}" / "data")
    assert ds.manifest["collection"]["config"]["action_noise"] == 0.05
