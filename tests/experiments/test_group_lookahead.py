"""Two processes on one comparison: one that finds every ready stage of a group held by the other goes
on with the next group instead of waiting for that group's last stage."""

import fcntl
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from tiny_comparison import SINGLE_TASK as CFG

from tclewm_rl.experiments.comparison import CompareConfig, run_comparison
from tclewm_rl.experiments.stage_cache import DONE_NAME, LOCK_NAME

ROOT = Path(__file__).resolve().parents[2]


def test_a_process_goes_on_with_the_next_group_while_another_holds_a_stage(tmp_path, cli_args):  # ~60 s
    out = tmp_path / "cmp"
    plan = run_comparison(CompareConfig(out=str(out), device="cpu", plan=True, **CFG))["stages"]
    key = {(e["stage"], e["label"]): e["key"] for e in plan}
    held = out / "stages" / f"eval-{key[('eval', 'smoke/pick_place_bowl/raw/seed0')]}"
    later = [out / "stages" / f"eval-{key[('eval', f'smoke/open_drawer/{a}/seed0')]}" for a in ("raw", "tc")]
    held.mkdir(parents=True)
    fd = os.open(held / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)  # "the other process" runs the first task's Raw evaluation
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "compare.py"), *cli_args(CFG, out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 500
        while not all((d / DONE_NAME).is_file() for d in later):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, (
                "the second task's evaluations never ran while a stage was held"
            )
            time.sleep(1)
        # the second task is evaluated while the first task's held stage is still not done
        assert not (held / DONE_NAME).exists()
    finally:
        os.close(fd)  # the other process is done with it: this one now runs it
    stdout, stderr = proc.communicate(timeout=500)
    assert proc.returncode == 0, stderr[-3000:]
    assert (held / DONE_NAME).is_file()
    res = json.loads((out / "results.json").read_text())
    assert {(u["group"], u["arm"]) for u in res["units"]} == {
        (f"smoke/{t}", a) for t in ("pick_place_bowl", "open_drawer") for a in ("raw", "tc")
    }
