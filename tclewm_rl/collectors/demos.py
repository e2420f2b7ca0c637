"""Expert demonstrations through TorchRL collectors, into a :class:`~tclewm_rl.data.DemoDataset`.

One collector per task runs the task's scripted expert: ``Collector`` (one env in this process),
``MultiSyncCollector`` (``workers`` env processes) or TorchRL's ``RayCollector``
(``backend="ray"``, ``workers`` Ray actors on a loopback-only local Ray runtime). Collectors
yield complete trajectories only (``trajs_per_batch`` with ``traj_format="cat"``); successful
ones are appended to the dataset, failed ones are dropped and counted (kept too, where the benchmark's
``spec.keep_failed_demos`` says so: a random data policy's episodes). The dataset's manifest is
committed after every batch, so a killed run resumes where it stopped: it recounts the committed
episodes per task and only collects what is missing, with fresh seeds derived from
``(seed, task, attempts so far)``.

A demonstration never starts at one of the task's fixed evaluation init states (the benchmark's
:meth:`~tclewm_rl.envs.benchmark.Benchmark.eval_start_guard`; ours: :class:`.tabletop.EvalLayoutGuard`):
an episode whose initial object layout coincides with one (every object within 5 mm) is skipped, logged
and counted as ``skipped_eval_init`` in the manifest's collection record (it uses up an attempt, so
a seed stream that reproduces the evaluation states cannot stall the collection).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import logging
import os
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from tclewm_rl import keys as K
from tclewm_rl.data.dataset import MANIFEST_NAME, DatasetError, DemoDataset, read_manifest
from tclewm_rl.safe_io import torch_dtype

logger = logging.getLogger(__name__)

BACKENDS = ("auto", "direct", "process", "ray")


@dataclass
class CollectConfig:
    """Configuration of :func:`collect_demonstrations`.

    Attributes:
        suite: benchmark suite: any name ``tclewm_rl.envs.get_benchmark`` knows (``list_suites()``,
            ``metaworld``, or a user's ``"package.module:attribute"``).
        out: dataset directory.
        demos_per_task: successful demonstrations to keep per task.
        tasks: task names to collect (``None`` = every task of the suite).
        workers: env workers (processes or Ray actors) per task.
        backend: ``"direct"`` (``Collector``, one env), ``"process"`` (``MultiSyncCollector``),
            ``"ray"`` (TorchRL's ``RayCollector``), or ``"auto"`` (direct for 1 worker, else process).
        image_size: camera resolution (H = W).
        seed: base seed; per-run env seeds derive from it, the task and the attempts so far.
        overwrite: replace an existing dataset at ``out`` (otherwise an existing one is resumed).
        max_attempts_per_task: give up on a task after this many expert episodes
            (default ``3 * demos_per_task + 10``).
        frames_per_batch: collector polling granularity (frames per internal rollout).
        val_fraction: fraction of each task's episodes in the validation split.
        env_kwargs: extra keyword arguments for ``make_env`` (e.g. ``max_steps``: the horizon).
        ray_tmpdir: Ray's temp dir (default ``out/.ray``, falling back to a short /tmp path when
            that would exceed the Unix-socket path limit).
        progress: show a tqdm bar.
        action_noise: a noisy expert, DART-style (Laskey et al. 2017, arXiv:1703.09327): Gaussian
            noise of this std (action units) on the six motion dims of every executed action; the
            closed-loop expert sees the perturbed state and corrects it, so the demonstrations
            cover states off the expert's own path (what a world model that a planner queries off
            that path needs). The stored action is the executed one. 0 (default): the clean expert,
            and the manifest records nothing new.

    Examples:
        >>> from tclewm_rl.collectors import CollectConfig
        >>> CollectConfig(suite="goal", out="data/goal", workers=4).resolved_backend
        'process'
        >>> CollectConfig(workers=0)
        Traceback (most recent call last):
        ...
        ValueError: workers=0 must be >= 1
    """

    suite: str = "goal"
    out: str = "data/goal"
    demos_per_task: int = 50
    tasks: list[str] | None = None
    workers: int = 1
    backend: str = "auto"
    image_size: int = 64
    seed: int = 0
    overwrite: bool = False
    max_attempts_per_task: int | None = None
    frames_per_batch: int = 64
    val_fraction: float = 0.1
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    ray_tmpdir: str | None = None
    progress: bool = True
    action_noise: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(
                f"action_noise={self.action_noise} must be in [0, 1] (std of the noise on actions in [-1, 1])"
            )
        if self.demos_per_task < 1:
            raise ValueError(f"demos_per_task={self.demos_per_task} must be >= 1")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers} must be >= 1")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r} must be one of {BACKENDS}")
        if self.backend == "direct" and self.workers != 1:
            raise ValueError(
                f"backend='direct' runs one env; got workers={self.workers} (use backend='process')"
            )
        if self.image_size < 8:
            raise ValueError(f"image_size={self.image_size} must be >= 8")
        if self.frames_per_batch < 1:
            raise ValueError(f"frames_per_batch={self.frames_per_batch} must be >= 1")
        if self.max_attempts_per_task is not None and self.max_attempts_per_task < self.demos_per_task:
            raise ValueError(
                f"max_attempts_per_task={self.max_attempts_per_task} must be >= "
                f"demos_per_task={self.demos_per_task}"
            )

    @property
    def resolved_backend(self) -> str:
        if self.backend == "auto":
            return "direct" if self.workers == 1 else "process"
        return self.backend


# ---------------------------------------------------------------------------- env + expert
def make_expert_env(suite: str, task: str, image_size: int, seed: int, env_kwargs: dict | None = None):
    """The env of one task with its scripted expert (picklable for process / Ray workers)."""
    from tclewm_rl.envs import make_env

    return make_env(suite, task, image_size=image_size, seed=seed, **(env_kwargs or {}))


def make_expert_policy(
    suite: str, task: str, seed: int, env_kwargs: dict | None = None, action_noise: float = 0.0
):
    """The task's scripted expert as a TensorDictModule (built where the collector runs it).

    The expert reads observation keys only, so it is built from a camera-less env of the task
    (no renderer, no images) and then drives the collector's own env(s). With ``action_noise`` > 0
    its actions pass through :class:`ActionNoise` (seeded from ``seed``).
    """
    from tclewm_rl.envs import make_env, make_expert

    env = make_env(suite, task, seed=seed, **{**(env_kwargs or {}), "cameras": ()})
    try:
        expert = make_expert(env, seed=seed)
    finally:
        env.close()
    if action_noise <= 0:
        return expert
    from tensordict.nn import TensorDictModule, TensorDictSequential

    from tclewm_rl.envs import suite_spec

    gripper = suite_spec(suite).gripper_index
    noise = TensorDictModule(
        ActionNoise(action_noise, seed=seed, gripper_index=gripper), in_keys=[K.ACTION], out_keys=[K.ACTION]
    )
    return TensorDictSequential(expert, noise)


class ActionNoise(torch.nn.Module):
    """Adds N(0, std²) to every action dim but the gripper command (``gripper_index``, the benchmark's
    ``spec.gripper_index``; ``None``: no gripper, every dim is motion) and clips to [-1, 1]; draws from
    its own generator. The default, 6, is our suites' gripper (what this class did before benchmarks
    had specs); collection passes the benchmark's own.

    Examples:
        >>> noise = ActionNoise(0.2, seed=0)
        >>> a = noise(torch.zeros(7))
        >>> bool(a[:6].abs().sum() > 0), float(a[6])
        (True, 0.0)
        >>> bool(ActionNoise(0.2, seed=0, gripper_index=None)(torch.zeros(2)).abs().min() > 0)
        True
    """

    def __init__(self, std: float, *, seed: int = 0, gripper_index: int | None = 6) -> None:
        super().__init__()
        self.std = float(std)
        self.gripper_index = gripper_index
        self.generator = torch.Generator().manual_seed(int(seed))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        eps = torch.randn(action.shape, generator=self.generator, dtype=torch.float32) * self.std
        if self.gripper_index is not None:
            eps[..., self.gripper_index] = 0.0
        return (action + eps.to(action.device, action.dtype)).clamp(-1.0, 1.0)


def __getattr__(name: str):
    # EvalLayoutGuard reads our simulator's layouts, so it lives in envs/ (tclewm_rl.envs.tabletop);
    # the old import path stays, resolved lazily (importing this module imports no simulator)
    if name == "EvalLayoutGuard":
        from tclewm_rl.envs.tabletop import EvalLayoutGuard

        return EvalLayoutGuard
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _derive_seed(base: int, task_index: int, attempt: int) -> int:
    # distinct, reproducible seeds per (task, resume point); workers add their index
    return (base * 1_000_003 + task_index * 10_007 + attempt * 101) % (2**31 - 1)


def split_rollout(batch: TensorDictBase) -> list[TensorDictBase]:
    """Split a flat ``[sum L_i]`` batch of complete trajectories at ``("next", "done")``."""
    batch = batch.reshape(-1)
    done = batch[(K.NEXT, K.DONE)].reshape(batch.shape[0], -1).any(-1)
    ends = done.nonzero().flatten().tolist()
    out, start = [], 0
    for end in ends:
        out.append(batch[start : end + 1])
        start = end + 1
    if start != batch.shape[0]:
        logger.warning("dropping %d trailing steps of an unfinished trajectory", batch.shape[0] - start)
    return out


def episode_succeeded(episode: TensorDictBase) -> bool:
    """Expert success: the success flag is set at the episode's last step."""
    success = episode.get((K.NEXT, K.SUCCESS), None)
    if success is None:
        raise DatasetError(
            "the env's rollouts carry no ('next', 'success') flag; cannot tell successful demonstrations "
            f"from failures. Keys present: {sorted(map(str, episode.keys(True, True)))}"
        )
    return bool(success.reshape(episode.shape[0], -1)[-1].any())


# ---------------------------------------------------------------------------- collector factory
def _ray_init(cfg: CollectConfig) -> tuple[str, str | None]:
    """Start a loopback-only local Ray runtime with its temp files inside the run folder.

    Returns:
        (Ray's temp dir, the short-symlink directory to delete after ``ray.shutdown()`` or None).
    """
    # Must be set before ray is imported: otherwise Ray's GCS and raylet listen on every interface.
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    if "ray" in sys.modules:
        # torchrl imports ray with torchrl.data, usually before we get here; Ray reads the variable
        # into this constant at import time, so set the constant too (checked with `ss -ltn`).
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
    tmp = Path(cfg.ray_tmpdir or Path(cfg.out).absolute() / ".ray")
    tmp.mkdir(parents=True, exist_ok=True)
    ray_dir, link_dir = str(tmp), None
    # Ray's socket paths live ~60 characters below its temp dir and Unix sockets allow 107 bytes:
    # for a long run folder, Ray gets a short symlink in /tmp pointing into it (files stay there).
    if len(ray_dir) > 45:
        link = Path(tempfile.mkdtemp(prefix="tclewm-ray-")) / "r"
        link.symlink_to(tmp, target_is_directory=True)
        logger.info("Ray temp dir %s is long for Unix socket paths; Ray uses the symlink %s to it", tmp, link)
        ray_dir, link_dir = str(link), str(link.parent)
    os.environ["RAY_TMPDIR"] = ray_dir
    import ray

    if not ray.is_initialized():
        ray.init(
            address="local",
            _node_ip_address="127.0.0.1",
            include_dashboard=False,
            num_cpus=max(cfg.workers, 1),
            _temp_dir=ray_dir,
            log_to_driver=False,
            configure_logging=False,
            # Ray runs an actor's methods on another thread than its constructor, and an EGL context
            # is bound to the thread that made it current (EGL_BAD_ACCESS otherwise). OSMesa (the same
            # Mesa rasteriser; identical frames in our check) has no such binding.
            runtime_env={"env_vars": {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}},
        )
    return str(tmp), link_dir


# TorchRL 0.15 defines its legacy weight updaters (VanillaWeightUpdater, MultiProcessedWeightUpdater,
# RemoteModuleWeightUpdater, RayWeightUpdater, ...) as subclasses of the deprecated WeightUpdaterBase,
# whose __init_subclass__ warns once per class when torchrl.collectors (or its distributed part) is
# first imported, whatever API the caller uses: we never create a weight updater (our policies are
# built in the worker by policy_factory and never synced), so no current API avoids the import.
# Only exactly these warnings are silenced, and only around that import.
_WEIGHT_UPDATER_DEPRECATION = r"Creating \w+ which inherits from WeightUpdaterBase is deprecated"


@contextlib.contextmanager
def _quiet_weight_updater_deprecation():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_WEIGHT_UPDATER_DEPRECATION, category=DeprecationWarning)
        yield


# Ray's weight synchronisation does not apply here: every actor builds its own scripted expert
# from ``policy_factory`` (no parameters to sync), which is the case both warnings say to ignore.
_RAY_WEIGHT_SYNC = (
    r"RayCollector iteration started before weight synchronization was initialized",
    r"The policy is not an nn\.Module\. TorchRL will assume that the parameter set is empty",
)


@contextlib.contextmanager
def _quiet_ray_weight_sync():
    with warnings.catch_warnings():
        for msg in _RAY_WEIGHT_SYNC:
            warnings.filterwarnings("ignore", message=msg, category=UserWarning)
        yield


def _batches(collector, backend: str):
    """Iterate ``collector``; for Ray, without the weight-sync warnings its first step raises."""
    it = iter(collector)
    if backend == "ray":
        with _quiet_ray_weight_sync():
            first = next(it, None)
        if first is None:
            return
        yield first
    yield from it


def torchrl_collectors():
    """``(Collector, MultiSyncCollector)``, imported without TorchRL's WeightUpdaterBase warnings.

    Every importer of ``torchrl.collectors`` here (package and benchmarks) goes through this helper:
    the first import is the one that warns.
    """
    with _quiet_weight_updater_deprecation():
        from torchrl.collectors import Collector, MultiSyncCollector
    return Collector, MultiSyncCollector


def make_collector(
    env_fns: Sequence[Callable],
    policy_factory: Callable | Sequence[Callable],
    *,
    backend: str,
    frames_per_batch: int,
    trajs_per_batch: int = 1,
):
    """A TorchRL collector yielding batches of ``trajs_per_batch`` complete trajectories (flat).

    ``policy_factory`` builds the policy inside the worker that runs it (one per env, or one for all):
    the scripted experts are stateful per env.

    ``backend="direct"`` -> ``Collector``; ``"process"`` -> ``MultiSyncCollector`` (one env process
    per entry of ``env_fns``); ``"ray"`` -> ``RayCollector`` (one actor per entry).
    """
    Collector, MultiSyncCollector = torchrl_collectors()

    # the expert is stateless per step (no recurrent state), so no policy transforms are needed
    local = dict(traj_format="cat", auto_register_policy_transforms=False)
    common = dict(frames_per_batch=frames_per_batch, total_frames=-1, trajs_per_batch=trajs_per_batch)
    if isinstance(policy_factory, Sequence):
        if len(policy_factory) != len(env_fns):
            raise ValueError(
                f"got {len(policy_factory)} policy factories for {len(env_fns)} env constructors"
            )
        policy_factory = list(policy_factory)
    if backend == "direct":
        if len(env_fns) != 1:
            raise ValueError(f"backend='direct' runs one env, got {len(env_fns)} env constructors")
        factory = policy_factory[0] if isinstance(policy_factory, list) else policy_factory
        return Collector(env_fns[0], policy_factory=factory, **local, **common)
    if backend == "process":
        return MultiSyncCollector(
            list(env_fns), policy_factory=policy_factory, cat_results="stack", **local, **common
        )
    if backend == "ray":
        # RayCollector loops while collected_frames < total_frames, so -1 ("endless") would yield
        # nothing; a practically endless budget instead (we stop the loop ourselves).
        common["total_frames"] = frames_per_batch * 10**12
        with (
            _quiet_weight_updater_deprecation(),
            _quiet_ray_weight_sync(),
        ):  # imports torchrl's distributed collectors
            return Collector(
                list(env_fns),
                backend="ray",
                num_collectors=len(env_fns),
                policy_factory=policy_factory,
                collector_kwargs=local,
                remote_configs={"num_cpus": 1, "memory": 1024**3},
                **common,
            )
    raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS[1:]}")


# ---------------------------------------------------------------------------- main entry point
def _env_info(cfg: CollectConfig, tasks: list[str]) -> tuple[dict, int]:
    """Env config recorded in the manifest and the episode horizon (probing every task's env)."""
    from tclewm_rl.envs import episode_length, make_env, suite_spec

    privileged: dict[str, dict] = {}
    per_task: dict[str, list[str]] = {}
    bench = suite_spec(cfg.suite)
    control_hz = round(float(bench.control_hz), 6)
    for task in tasks:
        # camera-less probe: no renderer (and no GL context) in the collecting process
        env = make_env(cfg.suite, task, image_size=cfg.image_size, **{**cfg.env_kwargs, "cameras": ()})
        try:
            spec = env.observation_spec.get(K.PRIVILEGED, None)
            if spec is None:  # a benchmark without privileged state
                continue
            per_task[task] = sorted(spec.keys())
            for name in per_task[task]:
                entry = {
                    "shape": list(spec[name].shape),
                    "dtype": str(spec[name].dtype).removeprefix("torch."),
                }
                if privileged.setdefault(name, entry) != entry:
                    raise DatasetError(
                        f"privileged entry {name!r} has {entry} in {cfg.suite}/{task} but {privileged[name]} "
                        "in another task of the suite; one dataset needs one layout per key"
                    )
        finally:
            env.close()
    if "max_steps" in cfg.env_kwargs:
        horizons = {t: int(cfg.env_kwargs["max_steps"]) for t in tasks}
    else:
        horizons = {t: episode_length(cfg.suite, t) for t in tasks}
    info = {
        "image_size": cfg.image_size,
        "cameras": list(cfg.env_kwargs.get("cameras", bench.cameras)),
        "control_hz": control_hz,
        "max_episode_steps": horizons,
        "env_kwargs": cfg.env_kwargs,
        # Tasks differ in their objects: the dataset stores the union of the suite's privileged
        # entries, NaN where a task has no such object (privileged_keys lists the real ones).
        "privileged": privileged,
        "privileged_keys": per_task,
    }
    return info, max(horizons.values())


def pad_privileged(episode: TensorDictBase, layout: dict[str, dict]) -> TensorDictBase:
    """Add the suite's missing ``("privileged", name)`` entries to an episode, filled with NaN."""
    n = episode.shape[0]
    for name, spec in layout.items():
        if episode.get((K.PRIVILEGED, name), None) is None:
            dtype = torch_dtype(spec["dtype"], f"privileged layout entry {name!r}")
            episode.set((K.PRIVILEGED, name), torch.full((n, *spec["shape"]), float("nan"), dtype=dtype))
    return episode


def collect_demonstrations(cfg: CollectConfig) -> DemoDataset:
    """Collect ``demos_per_task`` successful expert demonstrations per task into ``cfg.out``.

    Resumes an interrupted collection at ``cfg.out`` (unless ``cfg.overwrite``), refusing to mix a
    different suite, task list or env config into an existing dataset.

    Returns:
        the dataset (status ``"complete"`` unless a task ran out of attempts: ``"incomplete"``).
    """
    from tclewm_rl.envs import benchmark, list_tasks

    if cfg.resolved_backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ImportError("backend='ray' needs Ray: pip install 'tclewm-rl[ray]' (or 'ray[default]')")
    all_tasks = list_tasks(cfg.suite)
    if not all_tasks:
        raise ValueError(f"suite {cfg.suite!r} has no tasks (yet); nothing to collect")
    tasks = list(cfg.tasks) if cfg.tasks is not None else all_tasks
    unknown = [t for t in tasks if t not in all_tasks]
    if unknown:
        raise ValueError(f"unknown tasks {unknown} for suite {cfg.suite!r}; available: {all_tasks}")
    task_ids = {t: all_tasks.index(t) for t in tasks}
    bench = benchmark(cfg.suite)
    keep_failed = bool(bench.spec.keep_failed_demos)
    out = Path(cfg.out)
    env_config, horizon = _env_info(cfg, tasks)
    identity = {"suite": cfg.suite, "tasks": tasks, "env_config": env_config}

    if (out / MANIFEST_NAME).exists() and not cfg.overwrite:
        manifest = read_manifest(out)
        theirs = {k: manifest.get(k) for k in identity}
        if theirs != identity:
            diff = {k: (theirs[k], identity[k]) for k in identity if theirs[k] != identity[k]}
            raise DatasetError(
                f"{out} holds a dataset collected with a different configuration {diff} "
                "(existing, requested); "
                "pass --overwrite to replace it or choose another --out"
            )
        ds = DemoDataset.open(out, writable=True)
        logger.info("resuming collection in %s: %d episodes already committed", out, ds.num_episodes)
    else:
        capacity = len(tasks) * cfg.demos_per_task * horizon
        ds = DemoDataset.create(
            out,
            capacity=capacity,
            overwrite=cfg.overwrite,
            val_fraction=cfg.val_fraction,
            split_seed=cfg.seed,
            info={**identity, "source": "collect", "collection": _new_record(cfg, tasks)},
        )
    record = ds.manifest.get("collection") or _new_record(cfg, tasks)
    record["demos_per_task"] = cfg.demos_per_task
    need = len(tasks) * cfg.demos_per_task
    if ds.num_frames + (need - ds.num_episodes) * horizon > ds.capacity:
        raise DatasetError(
            f"{out} was sized for {ds.capacity} frames; {need} demonstrations of up to {horizon} steps "
            "may not fit. Collect into a new --out (or --overwrite) to resize."
        )
    ray_link = None
    if cfg.resolved_backend == "ray":
        record["ray_tmpdir"], ray_link = _ray_init(cfg)
    counts = {t: int((ds.episode_task_ids == task_ids[t]).sum()) for t in tasks}
    bar = tqdm(
        total=need,
        initial=min(sum(counts.values()), need),
        desc=f"collect {cfg.suite}",
        unit="demo",
        disable=not cfg.progress,
    )
    t_start, new_eps = time.perf_counter(), 0
    complete = True
    try:
        for task in tasks:
            if counts[task] >= cfg.demos_per_task:
                continue
            stats = record["per_task"].setdefault(task, {"attempts": 0, "successes": 0, "failures": 0})
            stats.setdefault("skipped_eval_init", 0)
            guard = bench.eval_start_guard(task)  # None: nothing to check
            max_attempts = cfg.max_attempts_per_task or 3 * cfg.demos_per_task + 10
            seed = _derive_seed(cfg.seed, task_ids[task], stats["attempts"])
            run = {
                "task": task,
                "seed": seed,
                "worker_seeds": [seed + w for w in range(cfg.workers)],
                "workers": cfg.workers,
                "backend": cfg.resolved_backend,
                "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
            record["runs"].append(run)
            env_fns = [
                functools.partial(make_expert_env, cfg.suite, task, cfg.image_size, seed + w, cfg.env_kwargs)
                for w in range(cfg.workers)
            ]
            # one expert per env: each is stateful and draws its own "demonstrator style" per episode
            policy_factory = [
                functools.partial(
                    make_expert_policy, cfg.suite, task, seed + w, cfg.env_kwargs, cfg.action_noise
                )
                for w in range(cfg.workers)
            ]
            collector = make_collector(
                env_fns,
                policy_factory,
                backend=cfg.resolved_backend,
                frames_per_batch=cfg.frames_per_batch,
                trajs_per_batch=cfg.workers,
            )
            try:
                bar.set_description(f"collect {cfg.suite}/{task}")
                stopped = True
                for batch in _batches(collector, cfg.resolved_backend):
                    keep, infos = [], []
                    for ep in split_rollout(batch):
                        if counts[task] + len(keep) >= cfg.demos_per_task:
                            continue  # surplus episode of the last batch (other workers): not an attempt
                        stats["attempts"] += 1
                        hit = guard.match(ep) if guard is not None else None
                        if hit is not None:
                            # never train on an evaluation start: a seed stream reproduced the state
                            stats["skipped_eval_init"] += 1
                            logger.warning(
                                "task %s: an episode of run seed %d starts at evaluation init state %d; "
                                "skipped (demonstrations never start at an evaluation init state)",
                                task, seed, hit,
                            )  # fmt: skip
                            continue
                        succeeded = episode_succeeded(ep)
                        if succeeded or keep_failed:
                            keep.append(pad_privileged(ep, env_config["privileged"]))
                            info = {"task": task, "run_seed": seed, "attempt": stats["attempts"]}
                            infos.append(info if not keep_failed else {**info, "success": succeeded})
                        stats["successes" if succeeded else "failures"] += 1
                    _update_totals(record)
                    ds.append_episodes(keep, episode_info=infos, update={"collection": record})
                    counts[task] += len(keep)
                    new_eps += len(keep)
                    bar.update(len(keep))
                    elapsed = time.perf_counter() - t_start
                    bar.set_postfix(
                        eps_per_s=f"{new_eps / max(elapsed, 1e-9):.2f}",
                        expert_success=f"{record['expert_success_rate']:.2f}",
                    )
                    if counts[task] >= cfg.demos_per_task:
                        stopped = False
                        break
                    if stats["attempts"] >= max_attempts:
                        stopped = False
                        logger.warning(
                            "task %s: expert succeeded %d/%d times; stopping at max_attempts_per_task=%d",
                            task,
                            stats["successes"],
                            stats["attempts"],
                            max_attempts,
                        )
                        complete = False
                        break
                if stopped:
                    raise RuntimeError(
                        f"the {cfg.resolved_backend} collector for {cfg.suite}/{task} stopped yielding after "
                        f"{counts[task]}/{cfg.demos_per_task} demonstrations (a worker died?); committed "
                        f"episodes are safe, re-run the same command to resume"
                    )
            finally:
                collector.shutdown()
    finally:
        bar.close()
        if cfg.resolved_backend == "ray":
            import ray

            if ray.is_initialized():
                ray.shutdown()
            if ray_link is not None:
                shutil.rmtree(ray_link, ignore_errors=True)
    _update_totals(record)
    ds.set_status("complete" if complete else "incomplete", update={"collection": record})
    logger.info(
        "collected %d new demonstrations in %.1fs (%s); expert success %.3f",
        new_eps,
        time.perf_counter() - t_start,
        ds,
        record["expert_success_rate"],
    )
    return ds


def _new_record(cfg: CollectConfig, tasks: list[str]) -> dict:
    return {
        # action_noise only when set: a clean collection's record is what it was before the option
        "config": {
            k: v
            for k, v in asdict(cfg).items()
            if k not in ("out", "overwrite", "progress") and not (k == "action_noise" and not v)
        },
        "demos_per_task": cfg.demos_per_task,
        "seed": cfg.seed,
        "per_task": {},
        "runs": [],
        "attempts": 0,
        "failures": 0,
        "expert_success_rate": 0.0,
    }


def _update_totals(record: dict) -> None:
    for stats in record["per_task"].values():
        # the expert's success on each task (the protocol's check that a demonstrator is good enough)
        counted = stats["attempts"] - stats.get("skipped_eval_init", 0)
        stats["expert_success_rate"] = stats["successes"] / counted if counted > 0 else 0.0
    attempts = sum(s["attempts"] for s in record["per_task"].values())
    successes = sum(s["successes"] for s in record["per_task"].values())
    skipped = sum(s.get("skipped_eval_init", 0) for s in record["per_task"].values())
    record["attempts"] = attempts
    record["skipped_eval_init"] = skipped  # attempts dropped before the expert counted: not failures
    record["failures"] = attempts - skipped - successes
    record["expert_success_rate"] = successes / (attempts - skipped) if attempts > skipped else 0.0
