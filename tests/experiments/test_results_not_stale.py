"""The results a comparison prints, returns and leaves at the root of ``--out`` are always those of the
command just run: the README's workflow (one suite, then another, then the first again, in one
``--out``) must not leave the second suite's results in place when the first one's report is cached."""

from __future__ import annotations

import json
from pathlib import Path

from tclewm_rl.envs import list_tasks
from tclewm_rl.experiments.comparison import CompareConfig, run_comparison
from tclewm_rl.experiments.stage_cache import DONE_NAME

TINY = dict(
    seeds=1, demos_per_task=2, wm_steps=2, wm_batch_size=4, num_directions=32, bc_steps=2, bc_batch_size=8,
    rollouts_per_task=1, eval_seeds=1, eval_max_steps=8, videos=0, attention_episodes=1, threads=1,
    progress=False, n_boot=200, preset="cpu", baselines=["random"],
)  # fmt: skip
# What a comparison may leave at the root of --out, besides its stage directories. A new file there
# must be written by the command that is running every time (or keyed): add it here only then.
ROOT_FILES = {"stages", "stages.jsonl", "token_cache", "results.json", "results.md", "results.png"}


def _run(out: Path, suite: str) -> dict:
    cfg = CompareConfig(out=str(out), suite=[suite], tasks=[list_tasks(suite)[0]], **TINY)
    return run_comparison(cfg)


def test_spatial_goal_spatial_ends_with_spatials_results_on_disk_and_returned(tmp_path):
    out = tmp_path / "cmp"
    first = _run(out, "spatial")
    assert first["results"]["suites"] == ["spatial"]
    second = _run(out, "goal")
    assert second["results"]["suites"] == ["goal"]
    third = _run(out, "spatial")  # every stage cached, the report included
    assert {e["status"] for e in third["stages"]} == {"cached"}
    # what run_comparison returns, and every results file at the root, are spatial's
    assert third["results"]["suites"] == ["spatial"], third["results"]["suites"]
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["suites"] == ["spatial"] and on_disk == third["results"]
    md = (out / "results.md").read_text()
    assert "spatial" in md and "goal" not in md
    # ... and byte for byte the report stage's own (keyed) copies, figure included
    (report,) = [e for e in third["stages"] if e["stage"] == "report"]
    keyed = out / "stages" / f"report-{report['key']}"
    assert (keyed / DONE_NAME).is_file()
    for name in ("results.json", "results.md", "results.png"):
        assert (out / name).read_bytes() == (keyed / name).read_bytes(), name
    # nothing else at the root that a later command could leave stale
    assert {p.name for p in out.iterdir()} <= ROOT_FILES, sorted(p.name for p in out.iterdir())
