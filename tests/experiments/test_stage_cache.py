"""The stage cache: content keys, done markers written last, resumed attempts and their seconds."""

import json
import time

import pytest

from tclewm_rl.config import machine_info
from tclewm_rl.experiments import stage_cache
from tclewm_rl.experiments.stage_cache import DONE_NAME, StageCache, stage_key


def test_stage_cache_marks_done_last_and_resumes_unfinished(tmp_path):
    cache = StageCache(tmp_path)
    calls = []

    def failing(d, resumed):
        calls.append(resumed)
        (d / "partial.bin").write_bytes(b"x")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        cache.run("s", {"a": 1}, {}, failing)
    key = stage_key("s", {"a": 1}, {})
    assert (cache.path("s", key) / "partial.bin").exists() and not (cache.path("s", key) / DONE_NAME).exists()
    rec = cache.run("s", {"a": 1}, {}, lambda d, resumed: calls.append(resumed) or {"ok": True})
    assert rec["status"] == "resumed" and calls == [False, True]
    done = json.loads((cache.path("s", key) / DONE_NAME).read_text())
    assert done["outputs"] == {"ok": True} and done["key"] == key
    # the record says which machine its seconds were measured on
    assert done["machine"] == machine_info() and done["machine"]["cpu"] and done["machine"]["isa"]
    # downstream keys follow upstream keys: a changed input changes the stage's key
    up1 = cache.run("u", {"n": 1}, {}, lambda d, r: {})
    up2 = cache.run("u", {"n": 2}, {}, lambda d, r: {})
    k1 = cache.run("v", {}, {"u": up1}, lambda d, r: {})["key"]
    k2 = cache.run("v", {}, {"u": up2}, lambda d, r: {})["key"]
    assert k1 != k2


def test_stage_cache_recomputes_a_marker_of_another_key_and_warns_once(tmp_path, caplog):
    cache = StageCache(tmp_path)
    key = stage_key("s", {"a": 1}, {})
    d = cache.path("s", key)
    d.mkdir(parents=True)
    (d / DONE_NAME).write_text(json.dumps({"stage": "s", "key": "0" * 16, "outputs": {"old": True}}))
    with caplog.at_level("WARNING", logger="tclewm_rl.experiments.stage_cache"):
        rec = cache.run("s", {"a": 1}, {}, lambda d, resumed: {"new": True})
    assert rec["status"] == "resumed" and json.loads((d / DONE_NAME).read_text())["outputs"] == {"new": True}
    assert sum("marker of another key" in r.getMessage() for r in caplog.records) == 1


def test_a_resumed_stage_reports_the_seconds_of_all_its_attempts(tmp_path, monkeypatch):
    monkeypatch.setattr(stage_cache, "HEARTBEAT_S", 0.05)
    cache = StageCache(tmp_path)

    def stopped(d, resumed):  # the first attempt is stopped after ~0.3 s, with files left
        (d / "checkpoint.pt").write_bytes(b"x")
        time.sleep(0.3)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cache.run("demo", {"n": 1}, {}, stopped)
    rec = cache.run("demo", {"n": 1}, {}, lambda d, resumed: (time.sleep(0.1), {"resumed": resumed})[1])
    assert rec["status"] == "resumed" and rec["outputs"]["resumed"] is True
    first, second = rec["attempt_seconds"]
    assert (
        first >= 0.25 and 0.1 <= second < first and rec["seconds"] == pytest.approx(first + second, abs=0.02)
    )
    # the clock's own file does not count as files left by an attempt
    fresh = StageCache(tmp_path / "other").run("demo", {"n": 2}, {}, lambda d, resumed: {"resumed": resumed})
    assert fresh["outputs"]["resumed"] is False and len(fresh["attempt_seconds"]) == 1
