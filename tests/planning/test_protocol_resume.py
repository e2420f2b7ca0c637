"""The goal protocol's per-pair records: a killed run resumes with the pairs it lacks, and the
baselines alone need no world model."""

import json

import pytest

from tclewm_rl.planning.protocol import RECORDS_NAME, PlanConfig, evaluate_goals

BASE = dict(
    suite="smoke", tasks=["pick_place_bowl"], ks=[8], pairs_per_task=1, methods=["noop", "random", "replay"]
)


def test_the_baselines_need_no_world_model_and_a_resumed_run_keeps_its_records(tmp_path):
    out = tmp_path / "plan"
    full = evaluate_goals(PlanConfig(**BASE, out=str(out)))
    block = full["by_k"]["8"]
    assert block["counts"]["pairs"] == 1 and block["horizon"] == 0  # no planner, no horizon
    assert set(block["summary"]) == {"noop", "random", "replay"}
    lines = (out / RECORDS_NAME).read_text().splitlines()
    assert json.loads(lines[0])["settings"]["wm_sha256"] is None and len(lines) == 1 + 3
    # a run killed after its first record (and half a line): resumed, the first record is kept as it
    # was (its wall time too), the others run again and come out the same
    (out / RECORDS_NAME).write_text("\n".join(lines[:2]) + '\n{"k": 8, "ta')
    (out / "results.json").unlink()
    again = evaluate_goals(PlanConfig(**BASE, out=str(out), resume=True))
    first = json.loads(lines[1])
    recs = again["by_k"]["8"]["records"]
    assert recs[0] == first
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert strip(recs) == strip(block["records"])
    assert len((out / RECORDS_NAME).read_text().splitlines()) == 1 + 3
    # records of other settings are refused, not mixed in
    with pytest.raises(ValueError, match="other settings"):
        evaluate_goals(PlanConfig(**{**BASE, "seed": 1}, out=str(out), resume=True))
    with pytest.raises(FileExistsError, match="--resume"):
        evaluate_goals(PlanConfig(**BASE, out=str(out)))


def test_planning_needs_a_world_model():
    with pytest.raises(ValueError, match="wm_checkpoint is required"):
        PlanConfig(suite="smoke")


def test_planner_precision_is_checked_and_kept_in_the_records_settings():
    from tclewm_rl.planning.protocol import record_settings

    with pytest.raises(ValueError, match="planner_precision='fp16': choose one of"):
        PlanConfig(suite="smoke", methods=["noop"], planner_precision="fp16")
    fp32 = record_settings(PlanConfig(suite="smoke", methods=["noop"]))
    bf16 = record_settings(PlanConfig(suite="smoke", methods=["noop"], planner_precision="bf16"))
    assert fp32["planner_precision"] == "fp32" and bf16 == {**fp32, "planner_precision": "bf16"}


def test_records_written_before_a_setting_existed_resume_with_its_old_value(tmp_path):
    from tclewm_rl.planning.protocol import read_records, record_settings

    fp32 = record_settings(PlanConfig(suite="smoke", methods=["noop"]))
    bf16 = record_settings(PlanConfig(suite="smoke", methods=["noop"], planner_precision="bf16"))
    # fp32 was the only precision, and the CPU the only device
    old = {f: v for f, v in fp32.items() if f not in ("planner_precision", "device")}
    rec = {"k": 8, "task": "pick_place_bowl", "init_state": 0, "t0": 2, "method": "noop", "success": False,
           "solved_at_start": False, "steps": 8, "wall_s": 0.1}  # fmt: skip
    path = tmp_path / RECORDS_NAME
    path.write_text(json.dumps({"settings": old}) + "\n" + json.dumps(rec) + "\n")
    assert list(read_records(path, fp32).values()) == [rec]
    with pytest.raises(ValueError, match="other settings"):
        read_records(path, bf16)


def test_the_device_is_checked_and_its_kind_kept_in_the_records_settings(monkeypatch):
    import torch

    from tclewm_rl.planning.protocol import record_settings

    with pytest.raises(ValueError, match="not a torch device"):
        PlanConfig(suite="smoke", methods=["noop"], device="gpu0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="asked for CUDA"):  # a GPU that is not there: when it runs
        record_settings(PlanConfig(suite="smoke", methods=["noop"], wm_checkpoint="runs/wm", device="cuda"))
    # auto resolves to the CPU here; the settings name the kind that computed, never "auto"
    assert record_settings(PlanConfig(suite="smoke", methods=["noop"]))["device"] == "cpu"
    assert record_settings(PlanConfig(suite="smoke", methods=["noop"], device="cpu"))["device"] == "cpu"


def test_records_of_other_settings_name_the_settings_that_differ(tmp_path):
    from tclewm_rl.planning.protocol import OtherSettingsError, read_records, record_settings

    cpu = record_settings(PlanConfig(suite="smoke", methods=["noop"]))
    path = tmp_path / RECORDS_NAME
    path.write_text(json.dumps({"settings": {**cpu, "device": "cuda", "seed": 3}}) + "\n")
    before = path.read_bytes()
    with pytest.raises(OtherSettingsError, match="device: 'cuda' there, 'cpu' here, seed: 3 there") as e:
        read_records(path, cpu)
    assert e.value.changed == {"device": ("cuda", "cpu"), "seed": (3, cpu["seed"])}
    assert "--overwrite" in str(e.value) and path.read_bytes() == before  # nothing on disk changes
