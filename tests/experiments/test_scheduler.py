"""The scheduler of a recipe's stages (a stage another process holds is passed over) and the plan table."""

import pytest

from tclewm_rl.experiments import scheduler
from tclewm_rl.experiments.scheduler import plan_markdown
from tclewm_rl.experiments.stage_cache import LOCK_NAME, StageCache, StageLock, stage_key


def test_plan_estimates_the_time_left_from_the_finished_stages_of_each_kind():
    ev = [dict(stage="wm", status="cached", seconds=t, label="x", key="k") for t in (600, 1200, 3000)]
    ev += [{"stage": "wm", "status": st, "label": "y", "key": "k"} for st in ("running", "to do")]
    ev += [{"stage": "eval", "status": "to do", "label": "z", "key": "k"}]
    md = plan_markdown(ev)
    assert "3 done, 1 running, 2 to do" in md
    assert "about 0.7 h of stage time for 2 stage(s)" in md  # 2 x the median (1200 s)
    assert "no estimate yet for 1 eval" in md
    assert "Left:" not in plan_markdown(ev[:3])  # nothing left
    assert "Left: no estimate yet for 1 eval" in plan_markdown(ev[-1:])  # nothing of its kind finished


def test_a_stage_another_process_holds_is_passed_over_until_it_is_free(tmp_path, monkeypatch):
    """The scheduler of run_comparison: with stage a held elsewhere, this process runs c (ready, later
    in its order) instead of waiting, then a once its lock is free, then b, which reads a."""
    import threading

    monkeypatch.setattr(scheduler, "BUSY_POLL_S", 0.05)
    cache, order = StageCache(tmp_path), []

    def job(name, deps=()):
        def run():
            rec = cache.run("demo", {"n": name}, {}, lambda d, resumed: {"v": name})
            order.append((rec["outputs"]["v"], rec["status"]))

        return scheduler.Job((name,), deps, run)

    d = cache.path("demo", stage_key("demo", {"n": "a"}, {}))
    d.mkdir(parents=True)
    # another open file description: flock conflicts within a process as it does across processes
    held = StageLock(d / LOCK_NAME, "a").__enter__()
    threading.Timer(0.5, held.__exit__, args=(None, None, None)).start()
    scheduler.run_jobs(cache, [job("a"), job("b", (("a",),)), job("c")])
    assert order == [("c", "ran"), ("a", "ran"), ("b", "ran")]
    assert cache.wait  # restored
    with pytest.raises(RuntimeError, match="wait on inputs no job makes"):
        scheduler.run_jobs(cache, [scheduler.Job(("x",), (("y",),), lambda: None), job("y", (("x",),))])
