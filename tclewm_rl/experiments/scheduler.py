"""The scheduler of a recipe's stages, and the table of a ``--plan``.

A recipe (:func:`tclewm_rl.experiments.comparison.run_comparison`) lists its stages as :class:`Job`
records with the ids of the stages they read, in this process's order of preference; :func:`run_jobs` runs
each once its inputs are done, passing over a stage another process holds (``StageBusy``) for the
next one that is ready: one at a time in this process, or under ``--ray`` as many at once as are
ready, each a Ray task (:mod:`tclewm_rl.experiments.ray_runner`). :func:`plan_markdown` renders the
stages a ``--plan`` lists.
"""

from __future__ import annotations

import collections
import logging
import statistics
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

from tclewm_rl.estimates import REFERENCE, stage_seconds
from tclewm_rl.experiments.stage_cache import StageBusy, StageCache

log = logging.getLogger(__name__)

__all__ = ["BUSY_POLL_S", "Job", "plan_markdown", "run_jobs", "time_left_s"]


@dataclass(frozen=True)
class Job:
    """One stage of the recipe: its id, the ids it reads, and how to run it (which files its record)."""

    id: tuple
    deps: tuple
    run: Callable[[], None]


BUSY_POLL_S = 20.0  # how often a process with nothing else to do looks again at the stages others hold


def run_jobs(cache: StageCache, jobs: Sequence[Job], *, poll_s: float | None = None) -> None:
    """Run ``jobs`` in their order, each once its inputs are done. A stage another process holds is
    passed over for the next one that is ready (another kind of stage included, e.g. an evaluation
    while the other process trains the last BC), and taken up again when it is done there: the
    processes sharing a comparison wait only when nothing else is left to do.

    With ``cache.runner`` set (``--ray``: every stage a Ray task), up to ``runner.parallel`` ready
    jobs run at once, each in a thread of this process that holds its stage's lock and waits for
    its task; the cluster runs them as its resources allow. Without it, one job at a time, here.
    The order of preference, the dependencies and the passing over are the same either way: this is
    the only scheduler of the recipes' stages."""
    parallel = max(1, int(getattr(cache.runner, "parallel", 1) or 1))
    poll = (getattr(cache.runner, "poll_s", BUSY_POLL_S) if poll_s is None else poll_s) or BUSY_POLL_S
    pending, done = list(jobs), set()
    known = {j.id for j in jobs}
    busy_logged: set = set()
    passed: set = set()  # held elsewhere, passed over since the last job finished or the last poll
    running: dict[Future, Job] = {}
    pool = ThreadPoolExecutor(parallel, thread_name_prefix="stage") if parallel > 1 else None
    if cache.runner is not None and hasattr(cache.runner, "expect"):
        cache.runner.expect(len(jobs))  # the progress lines' count of what is left
    previous, cache.wait = cache.wait, False
    try:
        while pending:
            started = {j.id for j in running.values()}
            ready = [
                j for j in pending
                if j.id not in started and j.id not in passed
                and all(d in done or d not in known for d in j.deps)
            ]  # fmt: skip
            if not ready and not running:
                if not passed:
                    raise RuntimeError(f"stages {[j.id for j in pending]} wait on inputs no job makes")
                time.sleep(poll)  # everything ready is held elsewhere: look again
                passed.clear()
                continue
            for j in ready[: parallel - len(running)]:
                running[_start(pool, j)] = j
                if pool is None:
                    break  # one at a time: its outcome decides what comes next
            finished, _ = wait(running, timeout=poll if passed else None, return_when=FIRST_COMPLETED)
            if not finished:  # a poll went by with stages held elsewhere: look at them again
                passed.clear()
            for fut in finished:
                j = running.pop(fut)
                try:
                    fut.result()
                except StageBusy as e:
                    passed.add(j.id)
                    if j.id not in busy_logged:
                        log.info("stage %s is running in another process; going on with the next one", e)
                        busy_logged.add(j.id)
                    continue
                pending.remove(j)
                done.add(j.id)
                passed.clear()  # from the top: an earlier job of this order may have become ready
    finally:
        cache.wait = previous
        if pool is not None:
            # a failure leaves the other jobs' threads waiting on their tasks: they end with the Ray
            # session (the command exits), each stage resumable where its task stopped
            pool.shutdown(wait=not running, cancel_futures=True)


def _start(pool: ThreadPoolExecutor | None, job: Job) -> Future:
    """``job.run()`` in a thread of ``pool``, or (no pool) here and now, as a finished future."""
    if pool is not None:
        return pool.submit(job.run)
    fut: Future = Future()
    try:
        job.run()
    except StageBusy as e:
        fut.set_exception(e)
    else:
        fut.set_result(None)
    return fut


def plan_markdown(events: list[dict]) -> str:
    """The table of ``run_comparison(plan=True)``'s stages: status, stage, run, key, minutes if done."""
    lines = ["| status | stage | run | key | min |", "| --- | --- | --- | --- | --- |"]
    for e in events:
        status = "done" if e["status"] == "cached" else e["status"]
        minutes = f"{e['seconds'] / 60:.1f}" if e["status"] == "cached" and e.get("seconds") else ""
        ref = stage_seconds(e["stage"], e.get("config") or {}) if status != "done" else None
        minutes = minutes or (f"~{ref / 60:.0f}" if ref is not None else "")  # ~: the reference estimate
        lines.append(f"| {status} | {e['stage']} | {e['label'] or '-'} | {e['key']} | {minutes} |")
    counts = collections.Counter("done" if e["status"] == "cached" else e["status"] for e in events)
    lines += ["", ", ".join(f"{n} {st}" for st, n in counts.items())]
    left = _time_left(events)
    if left is not None:
        lines += ["", left]
    return "\n".join(lines) + "\n"


def time_left_s(events: list[dict]) -> float | None:
    """Seconds of stage time the unfinished stages need (:func:`_time_left`'s sum, reference estimates
    included); None when some stage has no estimate."""
    done = _finished_seconds(events)
    total = 0.0
    for e in events:
        if e["status"] == "cached":
            continue
        sec = statistics.median(done[e["stage"]]) if e["stage"] in done else None
        sec = sec if sec is not None else stage_seconds(e["stage"], e.get("config") or {})
        if sec is None:
            return None
        total += sec
    return total


def _finished_seconds(events: list[dict]) -> dict[str, list[float]]:
    done: dict[str, list[float]] = collections.defaultdict(list)
    for e in events:
        if e["status"] == "cached" and e.get("seconds"):
            done[e["stage"]].append(float(e["seconds"]))
    return done


def _time_left(events: list[dict]) -> str | None:
    """A rough estimate of the stage time the unfinished stages need: per stage kind, the median
    seconds of its finished stages (as recorded where they ran) times the number left; for a kind
    none of whose stages finished, each stage's reference estimate from its config
    (:func:`tclewm_rl.estimates.stage_seconds`, the project's 2-core CPU)."""
    done = _finished_seconds(events)
    left = [e["stage"] for e in events if e["status"] != "cached"]
    if not left:
        return None
    known = [k for k in left if k in done]
    # a stage without its config (an event of an older plan) has no reference estimate: "no estimate
    # yet", rather than the near-zero time of an empty config
    refs = [(e["stage"], stage_seconds(e["stage"], e["config"]) if e.get("config") else None)
            for e in events if e["status"] != "cached" and e["stage"] not in done]  # fmt: skip
    unknown = collections.Counter(k for k, sec in refs if sec is None)
    parts = []
    estimated = [sec for _, sec in refs if sec is not None]
    if estimated:
        parts.append(
            f"about {sum(estimated) / 3600:.1f} h for {len(estimated)} stage(s) none of whose kind finished "
            f"(reference times {REFERENCE}, cpu model sizes: tclewm_rl.estimates)"
        )
    if known:
        sec = sum(statistics.median(done[k]) for k in known)
        parts.append(
            f"about {sec / 3600:.1f} h of stage time for {len(known)} stage(s) (each kind's median over its "
            "finished stages; running and partial stages counted whole; divide by the processes that "
            "share it)"
        )
    if unknown:
        kinds = ", ".join(f"{n} {k}" for k, n in unknown.items())
        parts.append(f"no estimate yet for {kinds} (none of their kind finished)")
    return "Left: " + "; ".join(parts) + "."
