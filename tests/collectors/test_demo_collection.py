"""Expert demonstrations through TorchRL collectors into an on-disk dataset (real env, real physics).

Uses the env package's one-task ``smoke`` suite at the smallest image size so that collection
stays fast; the code path is the one ``--suite goal`` takes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

from tclewm_rl import keys as K
from tclewm_rl.collectors import CollectConfig, collect_demonstrations
from tclewm_rl.data import MANIFEST_NAME, DatasetError, DemoDataset, WindowConfig, WindowSampler

SUITE, TASK = "smoke", "pick_place_bowl"
ROOT = Path(__file__).resolve().parents[2]


def _cfg(out, **kw) -> CollectConfig:
    kw = {"tasks": [TASK], "demos_per_task": 2, **kw}
    return CollectConfig(suite=SUITE, out=str(out), image_size=64, progress=False, **kw)


def _check_demos(ds: DemoDataset, n: int) -> None:
    assert ds.num_episodes == n and ds.manifest["status"] == "complete"
    for e in range(n):
        ep = ds.episode(e)
        assert bool(ep[(K.NEXT, K.SUCCESS)][-1]), "a failed expert episode was stored"
        assert bool(ep[(K.NEXT, K.DONE)][-1]) and not bool(ep[(K.NEXT, K.DONE)][:-1].any())
        assert ep[K.PIXELS_AGENTVIEW].shape[1:] == (3, 64, 64) and ep[K.PIXELS_WRIST].dtype == torch.uint8
        assert torch.equal(ep[K.STEP], torch.arange(ep.shape[0]))
        # consecutive frames differ: real rendering of a moving arm, not a constant
        assert not torch.equal(ep[K.PIXELS_WRIST][0], ep[K.PIXELS_WRIST][-1])
    rec = ds.manifest["collection"]
    assert rec["attempts"] == rec["failures"] + n
    assert rec["expert_success_rate"] == pytest.approx(n / rec["attempts"])
    for stats in rec["per_task"].values():  # the expert success of each task
        counted = stats["attempts"] - stats["skipped_eval_init"]
        assert stats["expert_success_rate"] == pytest.approx(stats["successes"] / counted)


def test_collect_direct_two_tasks_resume_and_refusals(tmp_path):
    out = tmp_path / "demos"
    tasks = [TASK, "open_drawer"]  # different objects, hence different privileged entries
    ds = collect_demonstrations(_cfg(out, tasks=tasks, demos_per_task=1))
    _check_demos(ds, 2)
    m = ds.manifest
    assert m["suite"] == SUITE and m["tasks"] == tasks and ds.episode_task_ids.tolist() == [0, 1]
    assert m["env_config"]["image_size"] == 64 and m["env_config"]["control_hz"] == pytest.approx(20.0)
    assert m["env_config"]["cameras"] == ["agentview", "wrist"]
    assert set(m["stats"]) >= {"action", "proprio/ee_pos", "proprio/joint_vel"}
    assert m["collection"]["runs"][0]["backend"] == "direct"
    # union of the tasks' privileged entries; NaN exactly where a task lacks the object
    own = m["env_config"]["privileged_keys"]
    assert set(own[TASK]) != set(own["open_drawer"])
    for e, task in enumerate(tasks):
        for name in m["env_config"]["privileged"]:
            value = ds.episode(e)[K.PRIVILEGED, name]
            assert bool(value.isnan().all()) == (name not in own[task]), (task, name)
    # the finished dataset feeds the window sampler
    batch = WindowSampler(DemoDataset.open(out), WindowConfig(batch_size=4, split="all", seed=0)).sample()
    assert batch[K.ACTION].shape == (4, 4, 28)
    # re-running the finished collection adds nothing and changes nothing
    before = ds.data[K.ACTION].clone()
    again = collect_demonstrations(_cfg(out, tasks=tasks, demos_per_task=1))
    assert again.num_episodes == 2 and torch.equal(again.data[K.ACTION], before)
    # a different configuration is refused instead of mixed in
    with pytest.raises(DatasetError, match="different configuration"):
        collect_demonstrations(
            CollectConfig(
                suite=SUITE, tasks=tasks, out=str(out), demos_per_task=1, image_size=96, progress=False
            )
        )


def test_failed_expert_episodes_are_dropped_and_counted(tmp_path):
    # a 15-step horizon: the expert cannot finish, every episode is a truncated failure
    ds = collect_demonstrations(
        _cfg(tmp_path / "fail", max_attempts_per_task=2, env_kwargs={"max_steps": 15})
    )
    assert ds.num_episodes == 0 and ds.manifest["status"] == "incomplete"
    rec = ds.manifest["collection"]
    assert rec["attempts"] >= 2 and rec["failures"] == rec["attempts"] and rec["expert_success_rate"] == 0.0


def test_demos_never_start_at_an_evaluation_init_state(tmp_path, caplog):
    from tclewm_rl.collectors.demos import _derive_seed
    from tclewm_rl.envs.init_states import init_state_seed

    # Force the collision: a collection seed whose first env stream is the one the evaluation init
    # states were drawn from, so the env's first layouts are evaluation states 0, 1, 2, ...
    p, target = 2**31 - 1, init_state_seed(SUITE, TASK)
    seed = target * pow(1_000_003, -1, p) % p
    assert _derive_seed(seed, 0, 0) == target  # task 0, attempt 0, worker 0
    with caplog.at_level("WARNING", logger="tclewm_rl.collectors.demos"):
        ds = collect_demonstrations(
            _cfg(tmp_path / "forced", seed=seed, demos_per_task=1, max_attempts_per_task=2)
        )
    assert ds.num_episodes == 0 and ds.manifest["status"] == "incomplete"  # both starts were skipped
    rec = ds.manifest["collection"]
    assert rec["per_task"][TASK]["skipped_eval_init"] == 2 and rec["skipped_eval_init"] == 2
    assert rec["failures"] == 0  # skipped before the expert's outcome counted
    assert "starts at evaluation init state 0" in caplog.text and "state 1" in caplog.text
    # an ordinary seed: the demonstration is kept, and its start is no evaluation state
    from tclewm_rl.collectors.demos import EvalLayoutGuard

    ds = collect_demonstrations(_cfg(tmp_path / "ok", demos_per_task=1))
    assert ds.num_episodes == 1 and ds.manifest["collection"]["skipped_eval_init"] == 0
    guard = EvalLayoutGuard(SUITE, TASK)
    assert guard.match(ds.episode(0)) is None
    # the guard on real resets: exactly the evaluation state an env was reset to
    from tclewm_rl.envs import make_env

    env = make_env(SUITE, TASK, cameras=(), seed=0)
    assert [guard.match(env.reset(init_state_index=i)) for i in (0, 13, 49)] == [0, 13, 49]
    env.close()


def test_config_validation():
    with pytest.raises(ValueError, match="workers=0"):
        CollectConfig(workers=0)
    with pytest.raises(ValueError, match="backend='direct' runs one env"):
        CollectConfig(workers=2, backend="direct")
    with pytest.raises(ValueError, match="backend='mpi'"):
        CollectConfig(backend="mpi")


def _cli(out, *extra):
    return [sys.executable, str(ROOT / "examples" / "collect_demos.py"), "--suite", SUITE, "--out", str(out),
            "--tasks", TASK, "--image-size", "64", "--no-progress", *extra]  # fmt: skip


def test_cli_sigkill_mid_collection_then_resume(tmp_path):
    out = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_cli(out, "--demos-per-task", "2"), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 240
    count = 0
    while time.time() < deadline and proc.poll() is None:
        try:
            count = json.loads((out / MANIFEST_NAME).read_text())["episodes"]["count"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            count = 0
        if count >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "collection finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed = DemoDataset.open(out, verify="full")
    assert killed.num_episodes == 1 and killed.manifest["status"] == "partial"
    kept = killed.data[K.ACTION].clone()
    # without --overwrite nothing is lost: the re-run resumes
    subprocess.run(_cli(out, "--demos-per-task", "2"), env=env, check=True, timeout=400, capture_output=True)
    final = DemoDataset.open(out, verify="full")
    _check_demos(final, 2)
    assert torch.equal(final.data[K.ACTION][: kept.shape[0]], kept), "finished episodes changed on resume"
    runs = final.manifest["collection"]["runs"]
    assert len(runs) == 2 and runs[0]["seed"] != runs[1]["seed"], "the resumed run replays the same seeds"


@pytest.mark.slow
def test_multisync_collector_two_workers(tmp_path):
    ds = collect_demonstrations(_cfg(tmp_path / "multi", workers=2))
    _check_demos(ds, 2)
    assert ds.manifest["collection"]["runs"][0]["backend"] == "process"


def _listening_sockets_of_descendants() -> list[str]:
    """Local addresses (ip:port) of TCP sockets in LISTEN state owned by this process or its
    descendants, read from /proc (no ss/psutil needed)."""
    import socket
    import struct

    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    todo, mine = [os.getpid()], set()
    while todo:
        pid = todo.pop()
        mine.add(pid)
        todo += children.get(pid, [])
    inodes = set()
    for pid in mine:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:
            continue
    addrs = []
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A" or fields[9] not in inodes:  # 0A = LISTEN
                continue
            hex_ip, hex_port = fields[1].split(":")
            raw = bytes.fromhex(hex_ip)
            # /proc stores the address as native-endian 32-bit words
            raw = b"".join(
                struct.pack("<I", struct.unpack(">I", raw[i : i + 4])[0]) for i in range(0, len(raw), 4)
            )
            addrs.append(f"{socket.inet_ntop(family, raw)}:{int(hex_port, 16)}")
    return addrs


@pytest.mark.ray
def test_ray_collection_on_loopback(tmp_path):
    pytest.importorskip("ray")
    import ray

    out = tmp_path / "r"  # short: Ray's socket paths live below its temp dir
    cfg = _cfg(out, workers=2, backend="ray")
    # peek at the listening sockets while the Ray runtime is up
    from tclewm_rl.collectors import demos

    seen: list[str] = []
    original = demos._ray_init

    def spy(c):
        tmp = original(c)
        seen.extend(_listening_sockets_of_descendants())
        return tmp

    demos._ray_init = spy
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ds = collect_demonstrations(cfg)
    finally:
        demos._ray_init = original
    # the scripted experts have no weights: TorchRL's weight-sync warnings do not apply, and are not shown
    sync = [str(w.message) for w in caught if "weight synchronization" in str(w.message)]
    sync += [str(w.message) for w in caught if "not an nn.Module" in str(w.message)]
    assert not sync, sync
    assert not ray.is_initialized()
    _check_demos(ds, 2)
    rec = ds.manifest["collection"]
    assert rec["runs"][0]["backend"] == "ray"
    assert Path(rec["ray_tmpdir"]).resolve().is_relative_to(out.resolve()), (
        "Ray temp files outside the run folder"
    )
    assert any(Path(rec["ray_tmpdir"]).iterdir())
    assert seen, "no Ray listening sockets found"
    bad = [a for a in seen if not (a.startswith("127.0.0.1:") or a.startswith("::ffff:127.0.0.1:"))]
    assert not bad, f"Ray listens beyond loopback: {bad}"
