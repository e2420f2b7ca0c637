"""``compare.py --ray``: every stage a Ray task on a real multi-node Ray cluster on this machine
(``ray.cluster_utils.Cluster``, 1 CPU per node), against the same tiny comparison run in one process:
the same stage keys, per-rollout records and report; a worker node removed while a stage runs on it;
two drivers on one ``--out``; and ``--ray`` without Ray installed."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tiny_comparison import TINY

from tclewm_rl.experiments.stage_cache import DONE_NAME, EVENTS_NAME, read_attempts

ROOT = Path(__file__).resolve().parents[2]
# one task: collect, 2 world models (Raw, TC), 2 BC heads, 2 evaluations, 1 analysis, the report;
# the analysis on one episode's frames (the shortest smoke demonstration has 160)
CFG = dict(suite=["smoke"], tasks=["pick_place_bowl"], **TINY, analysis_max_frames=160)
STAGE_KINDS = ["analyze", "bc", "bc", "collect", "eval", "eval", "report", "wm", "wm"]
# the parts of results.json that are results (the rest: where and when it ran, its config and paths)
NOT_RESULTS = {"created", "config", "compute_seconds", "stage_seconds", "machines"}


def _stage_dirs(out: Path) -> dict[str, Path]:
    return {p.parent.name: p.parent for p in (out / "stages").glob(f"*/{DONE_NAME}")}


def _results(out: Path) -> dict:
    res = json.loads((out / "results.json").read_text())
    return {k: v for k, v in res.items() if k not in NOT_RESULTS}


def _rollouts(out: Path) -> dict[str, dict]:
    """Per evaluation stage (by its directory name: kind and key), its per-rollout records and totals."""
    return {
        name: {k: json.loads((d / "results.json").read_text())[k] for k in ("rollouts", "tasks", "overall")}
        for name, d in _stage_dirs(out).items()
        if name.startswith("eval-")
    }


def _same_as_one_machine(out: Path, base: Path) -> None:
    assert sorted(_stage_dirs(out)) == sorted(_stage_dirs(base))  # the same stages, the same keys
    assert _rollouts(out) == _rollouts(base)
    # nan != nan: compare the JSON text of the results
    assert json.dumps(_results(out), sort_keys=True) == json.dumps(_results(base), sort_keys=True)


def _computed(out: Path) -> list[str]:
    events = [json.loads(x) for x in (out / EVENTS_NAME).read_text().splitlines()]
    return [f"{e['stage']}-{e['key']}" for e in events if e["status"] != "cached"]


def _node_name(node) -> str:
    """How an attempt names a Ray node (tclewm_rl.experiments.ray_runner._where)."""
    return f"node-{node.node_id[:8]}"


def _driver(cli_args, address: str, out: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "examples" / "compare.py"), *cli_args(CFG, out), "--ray", address]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def _wait(proc: subprocess.Popen, timeout: float = 900) -> tuple[str, str]:
    stdout, stderr = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, stderr[-4000:]
    return stdout, stderr


@pytest.fixture(scope="module")
def one_machine(tmp_path_factory, cli_args) -> Path:
    """The tiny comparison run by ``compare.py`` without Ray: one stage at a time in its process."""
    out = tmp_path_factory.mktemp("one") / "cmp"
    cmd = [sys.executable, str(ROOT / "examples" / "compare.py"), *cli_args(CFG, out)]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster of two nodes on loopback (the head and one worker node, 1 CPU each)."""
    pytest.importorskip("ray")
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    was = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False  # nodes on 127.0.0.1: nothing listens beyond loopback
    c = Cluster(
        initialize_head=True,
        head_node_args=dict(num_cpus=1, object_store_memory=80 << 20, include_dashboard=False),
        enable_token_auth=False,
    )
    c.add_node(num_cpus=1, object_store_memory=80 << 20)
    c.wait_for_nodes()
    yield c
    c.shutdown()
    ray_constants.ENABLE_RAY_CLUSTER = was


@pytest.fixture
def drivers():
    """The ``compare.py --ray`` processes a test starts, ended (by their pid) if it fails before they do."""
    procs: list[subprocess.Popen] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate()


@pytest.mark.ray
def test_the_comparison_on_a_two_node_ray_cluster(cluster, one_machine, tmp_path, cli_args, drivers):
    """One test, so that its cluster and its one-process run are made once whatever the test runner's
    workers (``pytest -n``): first every stage on both nodes with a second driver beside the first,
    then a worker node removed while a stage runs on it."""
    _two_drivers_spread_the_stages_and_compute_nothing_twice(
        cluster, one_machine, tmp_path / "a", cli_args, drivers
    )
    _a_stage_whose_node_is_removed_reruns_elsewhere(cluster, one_machine, tmp_path / "b", cli_args, drivers)


def _two_drivers_spread_the_stages_and_compute_nothing_twice(
    cluster, one_machine, tmp_path, cli_args, drivers
):
    """Every stage a Ray task: they ran on both nodes, and the stage keys, per-rollout records and
    report are those of the one-process run. A second ``compare.py --ray`` on the same ``--out``,
    started while the first runs, computes no stage the first one does (each stage once in all)."""
    out = tmp_path / "cmp"
    first = _driver(cli_args, cluster.address, out)
    drivers.append(first)
    t0 = time.monotonic()
    while not list((out / "stages").glob("collect-*/.attempts.json")):  # the first stage has begun
        assert first.poll() is None, first.communicate()[1][-4000:]
        assert time.monotonic() - t0 < 600
        time.sleep(0.2)
    second = _driver(cli_args, cluster.address, out)
    drivers.append(second)
    (stdout, stderr), (stdout2, _) = _wait(first), _wait(second)
    for text in (stdout, stdout2):
        assert "| Raw LeWM |" in text and "| Δ (TC-LeWM − Raw LeWM) |" in text
    computed = _computed(out)
    assert len(computed) == len(set(computed)) == len(_stage_dirs(out))  # each stage computed once
    assert sorted(n.split("-")[0] for n in _stage_dirs(out)) == STAGE_KINDS
    _same_as_one_machine(out, one_machine)
    # where each stage ran: one attempt each, on the cluster's nodes, both of them used
    nodes = {n: [a.split("/")[1] for a in read_attempts(d)] for n, d in _stage_dirs(out).items()}
    assert all(len(v) == 1 for v in nodes.values()), nodes
    names = {_node_name(n) for n in [cluster.head_node, *cluster.worker_nodes]}
    used = {v[0].split("@")[0] for v in nodes.values()}
    assert used == names, (used, names)
    # progress: one line per change, with where each stage runs and what is left
    assert "running on node-" in stderr and " left" in stderr and "queued, asks for 1 CPU" in stderr


def _a_stage_whose_node_is_removed_reruns_elsewhere(cluster, one_machine, tmp_path, cli_args, drivers):
    """A worker node is removed while a stage runs on it: Ray resubmits the stage's task to the other
    node, which finds no ``done.json`` and computes the stage again (no stage reads its half-written
    files: every stage that reads it began after its rerun finished), and the report is complete and
    equal to the one-process run's."""
    out = tmp_path / "cmp"
    # a comparison whose collection is done (copied from the one-process run: the same stage), so that
    # the stages left are the ones that train and evaluate
    collect = next((one_machine / "stages").glob("collect-*"))
    shutil.copytree(collect, out / "stages" / collect.name)
    proc = _driver(cli_args, cluster.address, out)
    drivers.append(proc)
    killed, t0 = None, time.monotonic()
    while killed is None:
        assert proc.poll() is None, proc.communicate()[1][-4000:]
        assert time.monotonic() - t0 < 600, "no stage ran on a worker node"
        worker = next(iter(cluster.worker_nodes))
        for d in (out / "stages").glob("*-*"):
            if any(_node_name(worker) in a for a in read_attempts(d)) and not (d / DONE_NAME).exists():
                cluster.remove_node(worker)
                if (d / DONE_NAME).exists():  # it finished before its node went: try with the next
                    cluster.add_node(num_cpus=1, object_store_memory=80 << 20)
                    break
                killed = d
                break
        time.sleep(0.1)
    _, stderr = _wait(proc)
    assert f"running on {_node_name(worker)}" in stderr and "(again: its attempt on" in stderr
    _same_as_one_machine(out, one_machine)
    attempts = [a.split("/")[1].split("@")[0] for a in read_attempts(killed)]
    assert attempts[0] == _node_name(worker) and attempts[-1] != _node_name(worker), attempts
    rec = json.loads((killed / DONE_NAME).read_text())
    assert len(rec["attempt_seconds"]) == len(attempts) >= 2  # the lost attempt is counted
    # every stage that reads the killed one began after the rerun had written its done.json
    key = killed.name.split("-", 1)[1]
    for name, d in _stage_dirs(out).items():
        r = json.loads((d / DONE_NAME).read_text())
        if key in r["inputs"].values():
            first_began = min(a.split("/")[0] for a in read_attempts(d))
            assert first_began >= rec["finished"], (name, first_began, rec["finished"])


PILOT = dict(
    suite="smoke", tasks=["pick_place_bowl"], budgets=["2:2:2"], rollouts_per_task=1, min_rollouts=1,
    eval_max_steps=16, wm_batch_size=4, num_directions=32, bc_batch_size=8, n_boot=200, threads=1,
    object_pose_max_frames=4000, progress=False, precision="fp32",
)  # fmt: skip
PILOT_NOT_RESULTS = {"seconds", "stage_seconds", "machines"}


@pytest.mark.ray
@pytest.mark.slow  # two pilots: 8 min on the shared 2-core machine; the CI runs the comparison's test
def test_the_pilot_on_a_local_ray_is_the_pilot_without_it(tmp_path, cli_args):
    """``pilot_budget.py --ray`` (no address: a local Ray) runs each stage as a Ray task and chooses
    from the same stages and rollouts as the pilot without Ray (its stage graph per budget is the
    one ``tests/experiments/test_pilot.py`` runs without Ray)."""
    pytest.importorskip("ray")
    rows = {}
    for name, extra in (("one", []), ("ray", ["--ray"])):
        out = tmp_path / name
        proc = subprocess.run(
            [sys.executable, str(ROOT / "examples" / "pilot_budget.py"), *cli_args(PILOT, out), *extra],
            capture_output=True, text=True, timeout=900, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-4000:]
        res = json.loads((out / "pilot.json").read_text())
        rows[name] = [{k: v for k, v in r.items() if k not in PILOT_NOT_RESULTS} for r in res["rows"]]
        where = {a.split("/")[1] for d in _stage_dirs(out).values() for a in read_attempts(d)}
        assert all(w.startswith("node-") for w in where) == (name == "ray"), where
    assert json.dumps(rows["ray"], sort_keys=True) == json.dumps(rows["one"], sort_keys=True)
    assert sorted(_stage_dirs(tmp_path / "ray")) == sorted(_stage_dirs(tmp_path / "one"))


def test_ray_without_the_extra_is_an_error_that_says_how_to_install_it(tmp_path):
    """Where Ray cannot be imported (here made so in the subprocess), ``--ray`` ends in ``error:``
    naming the extra, before anything is written; the pilot likewise."""
    out = tmp_path / "cmp"
    for script, args in (("compare.py", ["--suite", "smoke"]), ("pilot_budget.py", [])):
        code = (
            "import runpy, sys; sys.modules['ray'] = None; "  # as if Ray were not installed
            "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
        )
        proc = subprocess.run(
            [sys.executable, "-c", code, str(ROOT / "examples" / script), *args, "--ray", "--out", str(out)],
            capture_output=True, text=True, cwd=ROOT, timeout=300,
        )  # fmt: skip
        assert proc.returncode == 1, proc.stderr[-3000:]
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("error: --ray") and "pip install 'tclewm-rl[ray]'" in last, proc.stderr
        assert "Traceback" not in proc.stderr
        assert not out.exists()
