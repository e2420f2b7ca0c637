"""The recipes' stages as Ray tasks: ``compare.py --ray [ADDRESS]`` and ``pilot_budget.py --ray``.

The comparison builds its stage graph as ever (:class:`~tclewm_rl.experiments.scheduler.Job`\\ s with
the ids of the stages they read) and :func:`~tclewm_rl.experiments.scheduler.run_jobs` walks it as
ever; only the place where a stage's work runs changes. :class:`RayStageRunner` is the stage cache's
``runner``: where :meth:`StageCache.run <tclewm_rl.experiments.stage_cache.StageCache.run>` would
compute a stage in this process, it sends the stage's work to a Ray task, which computes it with the
same :func:`~tclewm_rl.experiments.stage_cache.compute_stage` on whatever node has the resources the
stage declares (:func:`stage_resources`): the same stage function, key, directory, files and
``done.json`` as on one machine. Every ready stage is submitted at once (a thread of this process
waits for each), so the cluster runs as many as its CPUs and GPUs allow.

What stays with this process (the driver): the stage graph and its order, each stage's lock (an
``flock`` on ``--out``, held from before the task is sent until its record is back, so a second
command on the same ``--out``, with ``--ray`` or without, finds the stage busy and computes nothing
twice) and the report. What a task needs from the cluster: ``--out`` on a file system every node
mounts at the same path (the records hold paths under it), and this package installed on every node.

A node that dies takes its tasks with it; Ray resubmits each to another node (``max_retries``, for
system failures only: a stage that raises is not retried, its error ends the command). The retried
task finds what the dead one left in the stage directory but no ``done.json``, the one mark of a
finished stage, so it resumes the stage by the stage's own mechanism (the collector's manifest, the
trainers' checkpoints) or starts it over, exactly as a rerun after a killed process does on one
machine; nothing a half-written stage holds is read as a result.

Progress is one log line per change: a stage queued (with what it asks for), running on a node (read
from the attempt the task writes into the stage directory as it begins, so a retry on another node
shows as a new attempt), done; each line ends with the counts of done, running, queued and left.

Ray is optional (``pip install 'tclewm-rl[ray]'``); without ``--ray`` nothing here is imported and the
stages run one at a time in the command's own process.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from tclewm_rl.errors import TclewmError
from tclewm_rl.experiments.stage_cache import StageCache, compute_stage, read_attempts

log = logging.getLogger(__name__)

__all__ = [
    "GPU_STAGES",
    "MAX_RETRIES",
    "RayMissingError",
    "RayStageRunner",
    "attempt_nodes",
    "ray_stage_runner",
    "require_ray",
    "stage_resources",
]

RAY_INSTALL = "pip install 'tclewm-rl[ray]'"
MAX_RETRIES = 5  # resubmissions of a task whose node or worker died (system failures only)
POLL_S = 5.0  # how often a driver looks again at stages another process holds (the scheduler's poll)
MONITOR_S = 2.0  # how often the driver reads the attempts of the stages it has sent out
PARALLEL = 512  # stages in flight at once (one waiting thread each); the cluster queues the rest
# stages that train or run a network: a GPU each under --device cuda
GPU_STAGES = frozenset({"wm", "bc", "latentplan", "analyze", "objpose"})
# An evaluation steps CPU envs and runs its BC policy on the device: under cuda it needs a share of
# a GPU (a task asking for none sees every GPU, unaccounted). The GPU stages ask for 0.9 of one, not
# all of it, so that an evaluation's policy (0.1) runs beside a training on the same GPU: otherwise
# every evaluation would wait for a GPU no stage trains on, behind all the training.
GPU_SHARE = 0.9
EVAL_GPU_SHARE = 0.1


class RayMissingError(TclewmError, ValueError):
    """``--ray`` on a machine without Ray."""


def require_ray() -> None:
    """Raise :class:`RayMissingError` (shown as ``error: ...``) unless Ray can be imported."""
    if importlib.util.find_spec("ray") is None:
        raise RayMissingError(
            f"--ray runs every stage as a Ray task, but Ray is not installed here: {RAY_INSTALL} (or "
            "'ray[default]>=2.40') on this machine and every node of the cluster, or leave out --ray to "
            "run the stages one at a time in this process"
        )


def stage_resources(
    stage: str, *, gpu: bool, threads: int = 0, collect_workers: int = 1, eval_workers: int = 1
) -> dict[str, float]:
    """What a stage's Ray task asks for: ``{"num_cpus", "num_gpus"}``.

    A collection asks for a CPU per env worker (``--collect-workers``), an evaluation for a CPU per
    env worker per task (``--eval-workers``, at least ``--threads``) and, with ``gpu``, a tenth of a
    GPU for its policy; the world-model and BC training, the analyses and the planning ask for
    ``--threads`` CPUs (at least 1: Ray sets the task's ``OMP_NUM_THREADS`` to it) and, with ``gpu``,
    0.9 of a GPU (no two of them share one; an evaluation may join); everything else (the report, the
    all-suites union) for one CPU.

    Examples:
        >>> stage_resources("wm", gpu=True)
        {'num_cpus': 1, 'num_gpus': 0.9}
        >>> stage_resources("collect", gpu=True, collect_workers=4)
        {'num_cpus': 4, 'num_gpus': 0}
        >>> stage_resources("eval", gpu=False, eval_workers=2)
        {'num_cpus': 2, 'num_gpus': 0}
    """
    cpus = max(1, int(threads))
    if stage == "collect":
        return {"num_cpus": max(1, int(collect_workers)), "num_gpus": 0}
    if stage == "eval":
        return {"num_cpus": max(int(eval_workers), cpus), "num_gpus": EVAL_GPU_SHARE if gpu else 0}
    if stage in GPU_STAGES:
        return {"num_cpus": cpus, "num_gpus": GPU_SHARE if gpu else 0}
    return {"num_cpus": 1, "num_gpus": 0}


def _where() -> str:
    """The node this task runs on, as an attempt names it: ``node-<first 8 hex of its id>@<ip>``."""
    import ray

    return f"node-{ray.get_runtime_context().get_node_id()[:8]}@{ray.util.get_node_ip_address()}"


def _stage_task(root: str, device: str, stage: str, key: str, config, in_keys, work, d: str, label: str):
    """The body of every stage's Ray task: the stage computed on this node by :func:`compute_stage`."""
    where = _where()
    rec, resumed = compute_stage(
        Path(root), device, stage, key, config, in_keys, work, Path(d), label, where=where
    )
    return rec, resumed, where


def attempt_nodes(d: Path) -> list[str]:
    """The node (``node-<id>@<ip>``, or the host off Ray) of each attempt at the stage in ``d``, in order."""
    return [name.split("/")[1] for name in read_attempts(Path(d)) if name.count("/") >= 3]


class RayStageRunner:
    """A :class:`StageCache` runner that computes each stage in a Ray task (see the module docstring).

    ``needs(stage) -> {"num_cpus", "num_gpus"}`` is what a stage's task asks for. Ray must already be
    initialised (:func:`ray_stage_runner` does both).
    """

    parallel = PARALLEL
    poll_s = POLL_S

    def __init__(self, needs: Callable[[str], dict[str, float]]):
        import ray

        self.needs = needs
        self._task = ray.remote(max_retries=MAX_RETRIES, retry_exceptions=False)(_stage_task)
        self._lock = threading.Lock()
        self._inflight: dict[str, dict[str, Any]] = {}  # stage dir name -> label, dir, attempts seen, node
        self._total = 0
        self._cache: StageCache | None = None
        self._stop = threading.Event()
        self._monitor = threading.Thread(target=self._watch, name="ray-stage-monitor", daemon=True)
        self._monitor.start()

    def expect(self, n: int) -> None:
        """``n`` more stages to come (the scheduler's jobs): the progress lines' count of what is left."""
        with self._lock:
            self._total += n

    def __call__(self, cache: StageCache, stage, key, config, in_keys, work, d: Path, label: str):
        import ray

        name = f"{stage}-{key}"
        res = self.needs(stage)
        earlier = set(read_attempts(d))  # of commands before this one (a stage resumed)
        with self._lock:
            self._cache = cache
            self._inflight[name] = {"label": label, "dir": Path(d), "seen": set(earlier), "node": None}
        asks = " and ".join(f"{v:g} {k[4:-1].upper()}" for k, v in res.items() if v)
        self._line(name, label, f"queued, asks for {asks}")
        ref = self._task.options(**res, name=f"{stage}:{label or key}").remote(
            str(cache.root), cache.device, stage, key, dict(config), dict(in_keys), work, str(d), label
        )
        try:
            rec, resumed, where = ray.get(ref)
        except ray.exceptions.RayTaskError as e:  # the stage raised (not retried): its own error
            log.error("stage %s (%s) failed in its Ray task (%s)", name, label or "-", type(e.cause).__name__)
            log.debug("the task's traceback: %s", e)
            raise (e.cause if isinstance(e.cause, Exception) else e) from None
        finally:
            info = self._inflight.get(name)
            if info is not None:  # attempts begun and ended between two looks of the monitor
                self._note_attempts(name, info)
            with self._lock:
                self._inflight.pop(name, None)
        attempts = len(set(read_attempts(d)) - earlier)  # this command's: more than one after a node died
        what = f"{'resumed and ' if resumed else ''}done on {where} in {float(rec.get('seconds') or 0):.1f} s"
        self._line(name, label, what + (f" ({attempts} attempts)" if attempts > 1 else ""), finished=1)
        return rec, resumed

    def _line(self, name: str, label: str, what: str, *, finished: int = 0) -> None:
        with self._lock:
            running = sum(1 for i in self._inflight.values() if i["node"])
            queued = len(self._inflight) - running
            done = len(self._cache.events) + finished if self._cache is not None else finished
            left = max(0, self._total - done - len(self._inflight))
        log.info(
            "stage %s (%s): %s | %d done, %d running, %d queued, %d left",
            name, label or "-", what, done, running, queued, left,
        )  # fmt: skip

    def _watch(self) -> None:
        """Log where each stage in flight began, and a retry's new attempt on another node."""
        while not self._stop.wait(MONITOR_S):
            with self._lock:
                items = list(self._inflight.items())
            for name, info in items:
                self._note_attempts(name, info)

    def _note_attempts(self, name: str, info: dict[str, Any]) -> None:
        """One line per attempt at stage ``name`` not seen yet: where it began (again, after a node died)."""
        for attempt in read_attempts(info["dir"]):
            if attempt in info["seen"]:
                continue
            node = attempt.split("/")[1] if attempt.count("/") >= 3 else "?"
            earlier = info["node"]
            with self._lock:
                info["seen"].add(attempt)
                info["node"] = node
            again = f" (again: its attempt on {earlier} ended with its node)" if earlier else ""
            self._line(name, info["label"], f"running on {node}{again}")

    def close(self) -> None:
        self._stop.set()
        self._monitor.join()


def _loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


@contextlib.contextmanager
def ray_session(address: str) -> Iterator[None]:
    """Ray for the stage tasks: a local runtime on loopback (``address`` empty or ``"local"``) or the
    cluster at ``address`` (``HOST:PORT`` of its head, or ``auto``). Shut down (or disconnected) at
    the end, unless Ray was already initialised by the caller."""
    require_ray()
    import ray
    from ray._private import ray_constants

    if ray.is_initialized():
        yield
        return
    # the rendering backend of this command, for the envs the tasks build (collection, evaluation)
    env = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    common = dict(
        log_to_driver=False, configure_logging=False, runtime_env={"env_vars": env} if env else None
    )
    if address in ("", "local"):
        # as the collectors' own Ray (collectors.demos._ray_init): nothing listens beyond loopback
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        ray_constants.ENABLE_RAY_CLUSTER = False
        ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=False, **common)
    else:
        # compare.py keeps Ray on loopback by default; a cluster's driver must be reachable from its
        # nodes, so use the machine's address unless the cluster itself is on loopback (tests)
        ray_constants.ENABLE_RAY_CLUSTER = not _loopback(address)
        try:
            ray.init(address=address, **common)
        except (ConnectionError, TimeoutError) as e:
            raise TclewmError(
                f"--ray {address}: no Ray cluster answers there ({type(e).__name__}: {e}); start its head "
                "with `ray start --head --port 6379` and give HEAD_IP:6379, or leave out the address for a "
                "local Ray"
            ) from None
    res = ray.cluster_resources()
    log.info(
        "Ray: %s, %d node(s), %g CPU, %g GPU",
        address or "local", sum(bool(n.get("Alive")) for n in ray.nodes()), res.get("CPU", 0),
        res.get("GPU", 0),
    )  # fmt: skip
    try:
        yield
    finally:
        ray.shutdown()


@contextlib.contextmanager
def ray_stage_runner(address: str, cfg) -> Iterator[RayStageRunner]:
    """A :class:`RayStageRunner` for a recipe's ``cfg`` (a ``CompareConfig`` or ``PilotConfig``: its
    ``device``, ``threads``, ``collect_workers``, ``eval_workers``), inside :func:`ray_session`."""
    from tclewm_rl.trainers.common import resolve_device

    gpu = resolve_device(cfg.device).type == "cuda"
    kw = {k: getattr(cfg, k, 1) or 0 for k in ("threads", "collect_workers", "eval_workers")}
    with ray_session(address):
        runner = RayStageRunner(lambda stage: stage_resources(stage, gpu=gpu, **kw))
        try:
            yield runner
        finally:
            runner.close()
