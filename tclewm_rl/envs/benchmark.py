"""The benchmark interface: what the pipeline reads about an environment without knowing which one it is.

A *benchmark* is a set of tasks that share one observation and action layout. Collection, world-model
training, BC, closed-loop evaluation, analyses, planning and the comparison read a benchmark only
through :class:`Benchmark` (and the envs it builds), never through a simulator's internals:

- :attr:`Benchmark.spec` (:class:`BenchmarkSpec`): the static facts every stage needs (cameras,
  action size, proprio keys, control rate, default frame skip, number of fixed evaluation init
  states, where the gripper command sits in the action if there is one, whether demonstrations keep
  failures, whether an episode ends on success);
- :meth:`Benchmark.list_tasks`, :meth:`Benchmark.task_id`, :meth:`Benchmark.episode_length`;
- :meth:`Benchmark.make_env`: a TorchRL ``EnvBase`` (batch size ``[]``) following the env contract
  below;
- :meth:`Benchmark.make_expert`: the policy that collects demonstrations (a scripted expert, or a
  seeded random data policy), a ``TensorDictModule`` writing ``"action"``.

The env contract (keys from :mod:`tclewm_rl.keys`): ``("pixels", cam)`` uint8 ``[3, H, W]`` for each
camera asked for (``cameras=()`` drops them); ``("proprio", name)`` float32 for each of
``spec.proprio_keys``; ``"action"`` float32 ``[spec.action_dim]`` in ``[-1, 1]``; ``"task_id"`` int64
``[]``; ``"step"`` int64 ``[]``; ``"success"`` bool ``[1]``; ``"reward"``, ``"done"``,
``"terminated"``, ``"truncated"``; ``("privileged", ...)`` float32 where ``spec.privileged``.
``env.reset(init_state_index=i)`` (or a reset tensordict holding ``"init_state_index"``) starts
from the task's fixed evaluation init state ``i`` (``0 <= i < spec.n_init_states``) and is
deterministic; ``make_env(..., eval_init_states=True)`` makes every reset take the next one in turn.
The stages pass these keyword arguments to :meth:`Benchmark.make_env`, which must take them:
``cameras`` (a subset of ``spec.cameras``, ``()`` for none), ``max_steps`` (the truncation horizon, default
:meth:`Benchmark.episode_length`), ``terminate_on_success`` (default ``spec.terminate_on_success``;
the goal protocol passes ``False``) and ``eval_init_states``.

An env knows the benchmark and task that built it (:func:`bind_env`, which :func:`tclewm_rl.envs.make_env`
applies to whatever :meth:`Benchmark.make_env` returns), so :func:`env_benchmark` finds them from the env,
also through ``TransformedEnv`` layers: that is how ``tclewm_rl.envs.make_expert(env)`` reaches the right
benchmark's expert. Optional parts (:meth:`Benchmark.has_lift_stage`, :meth:`Benchmark.task_language`,
:meth:`Benchmark.eval_start_guard`, :meth:`Benchmark.reseed_expert`, :meth:`Benchmark.scene`) have
defaults that fit a benchmark without them.

Benchmarks are found by name (the ``--suite`` of every example) through :func:`get_benchmark`:
built-in ones are imported lazily (an optional dependency such as ``metaworld`` is imported only
when its benchmark is asked for), a user's own are added with :func:`register_benchmark`, or named
as ``"package.module:attribute"`` (an attribute that is a :class:`Benchmark` or a callable
returning one). See ``docs/benchmarks.md``.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
import threading
from collections.abc import Callable

from tclewm_rl.errors import TclewmError, UnknownNameError


@dataclasses.dataclass(frozen=True)
class BenchmarkSpec:
    """The static facts of a benchmark, the same for all its tasks.

    Args:
        name: the benchmark's name (what ``--suite`` takes).
        cameras: pixel views, in the order the encoder concatenates them.
        action_dim: size of one action.
        proprio_keys: the ``("proprio", name)`` keys the envs emit, in the order policies read them.
        control_hz: control steps per second (videos, time axes).
        frame_skip: default number of actions between two frames the world model sees (and the
            planner's action block).
        n_init_states: fixed evaluation init states per task.
        gripper_index: index of the gripper command in the action (``None``: no gripper).
        keep_failed_demos: whether demonstrations that do not succeed are kept (a random data
            policy's episodes must be; a scripted expert's failures are dropped).
        terminate_on_success: whether an episode ends as soon as it succeeds.
        privileged: whether the envs carry a ``"privileged"`` state (oracle arm, analyses).
        image_sizes: the image sides the envs render (``None``: any).
    """

    name: str
    cameras: tuple[str, ...]
    action_dim: int
    proprio_keys: tuple[tuple[str, str], ...]
    control_hz: float
    frame_skip: int
    n_init_states: int
    gripper_index: int | None = None
    keep_failed_demos: bool = False
    terminate_on_success: bool = True
    privileged: bool = True
    image_sizes: tuple[int, ...] | None = None

    def __post_init__(self):
        if not self.name or ":" in self.name or "/" in self.name:
            raise ValueError(f"BenchmarkSpec: name={self.name!r} must be non-empty, without ':' or '/'")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"BenchmarkSpec: cameras={self.cameras!r} must be distinct names, at least one")
        for field in ("action_dim", "frame_skip", "n_init_states"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"BenchmarkSpec: {field}={value!r} must be an int >= 1")
        if not self.control_hz > 0:
            raise ValueError(f"BenchmarkSpec: control_hz={self.control_hz!r} must be > 0")
        if self.gripper_index is not None and not 0 <= self.gripper_index < self.action_dim:
            raise ValueError(
                f"BenchmarkSpec: gripper_index={self.gripper_index!r} must be None "
                f"or in [0, {self.action_dim})"
            )


class Benchmark(abc.ABC):
    """One benchmark: its facts (:attr:`spec`), its tasks, its envs and its demonstrator."""

    spec: BenchmarkSpec

    @abc.abstractmethod
    def list_tasks(self) -> list[str]:
        """Task names, in ``task_id`` order."""

    def task_id(self, task: str) -> int:
        """Index of ``task`` in :meth:`list_tasks`; an unknown name lists the valid ones."""
        tasks = self.list_tasks()
        if task not in tasks:
            raise UnknownNameError(f"unknown task {task!r} in suite {self.spec.name!r}; valid tasks: {tasks}")
        return tasks.index(task)

    @abc.abstractmethod
    def episode_length(self, task: str) -> int:
        """Control steps after which an episode of ``task`` is truncated."""

    @abc.abstractmethod
    def make_env(self, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs):
        """``task`` as a TorchRL ``EnvBase`` following the env contract (module docstring)."""

    @abc.abstractmethod
    def make_expert(self, env, *, seed: int | None = None):
        """The demonstrator of ``env``'s task: a ``TensorDictModule`` writing ``"action"``."""

    # ------------------------------------------------------------------ optional, with defaults
    def has_lift_stage(self, task: str) -> bool:
        """Whether ``task``'s envs emit a ``"grasped"`` stage flag (evaluation then reports the grasp
        rate and placement given grasp); default ``False``."""
        return False

    def task_language(self, task: str) -> str:
        """The task's instruction (dataset exports); default: the task name with spaces."""
        return task.replace("_", " ").replace("-", " ")

    def eval_start_guard(self, task: str):
        """An object whose ``match(episode) -> int | None`` tells which fixed evaluation init state a
        demonstration starts at (collection drops such episodes), or ``None`` (default): nothing to
        check, e.g. when evaluation starts are seeds that collection never uses."""
        return None

    def reseed_expert(self, expert, seed: int) -> None:
        """Re-seed the expert's own randomness before one evaluation rollout; default: a numpy
        ``Generator`` attribute ``rng`` of the expert's module, when it has one (a deterministic
        expert has nothing to re-seed)."""
        import numpy as np

        module = getattr(expert, "module", expert)
        if hasattr(module, "rng"):
            module.rng = np.random.default_rng(seed)

    def scene(self, env) -> dict:
        """The privileged scene the goal-reaching protocol (``tclewm_rl.planning.goals``) compares:
        ``{"ee_pos": [3], "objects": {name: [3]}, "joints": {name: fraction}, "gripper_closed": bool}``.
        Default: not available (that protocol then refuses the benchmark)."""
        raise NotImplementedError(
            f"benchmark {self.spec.name!r} defines no goal scene (Benchmark.scene), which the goal-reaching "
            "protocol needs; use the task protocol (success flag) instead"
        )


_ENV_BENCHMARK = "_tclewm_benchmark"
_ENV_TASK = "_tclewm_task"


def bind_env(env, benchmark: Benchmark, task: str):
    """Record on ``env`` the benchmark and task that built it (read back by :func:`env_benchmark`)."""
    object.__setattr__(env, _ENV_BENCHMARK, benchmark)
    object.__setattr__(env, _ENV_TASK, task)
    return env


def env_benchmark(env) -> tuple[Benchmark, str]:
    """``(benchmark, task)`` of an env built by :func:`tclewm_rl.envs.make_env` (also inside
    ``TransformedEnv`` layers).

    Raises:
        TypeError: ``env`` was not built through a benchmark (or is a batched ``ParallelEnv``: pass one
            single env of that task).
    """
    seen, visited = env, set()
    while id(seen) not in visited:
        visited.add(id(seen))
        bench = seen.__dict__.get(_ENV_BENCHMARK) if hasattr(seen, "__dict__") else None
        if bench is not None:
            return bench, seen.__dict__[_ENV_TASK]
        nxt = getattr(seen, "base_env", None)  # TransformedEnv's inner env
        if nxt is None:
            break
        seen = nxt
    raise TypeError(
        f"{type(env).__name__} does not know its benchmark: build envs with tclewm_rl.envs.make_env(suite, "
        "task, ...) (or tag your own with tclewm_rl.envs.benchmark.bind_env); for ParallelEnv/SerialEnv of "
        "one task pass one single env of that task"
    )


# our LIBERO-shaped suites (listed, then dev) are TableTopBenchmark(name); other built-ins are classes
_TABLETOP = "tclewm_rl.envs.tabletop:TableTopBenchmark"
_OUR_SUITES: tuple[str, ...] = ("spatial", "object", "goal", "long")
_DEV_SUITES: tuple[str, ...] = ("smoke",)
_BUILTIN: dict[str, str] = {
    "metaworld": "tclewm_rl.envs.metaworld:MetaWorldBenchmark",
    "dmc": "tclewm_rl.envs.dmc:DMCBenchmark",
}
_REGISTRY: dict[str, Callable[[], Benchmark] | Benchmark] = {}
_CACHE: dict[str, Benchmark] = {}
_LOCK = threading.Lock()


class BenchmarkError(TclewmError, LookupError):
    """A benchmark that cannot be found or built."""


def register_benchmark(name: str, factory: Callable[[], Benchmark] | Benchmark, *, replace: bool = False):
    """Make ``name`` a ``--suite``: ``factory`` is a :class:`Benchmark` or a callable returning one."""
    with _LOCK:
        if name in _REGISTRY and not replace:
            raise ValueError(f"benchmark {name!r} is already registered; pass replace=True to replace it")
        _REGISTRY[name] = factory
        _CACHE.pop(name, None)


def _resolve(target: str) -> Callable[[], Benchmark] | Benchmark:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise BenchmarkError(
            f"benchmark {target!r} needs the module {e.name!r}, which is not installed; "
            "see docs/benchmarks.md for how to install it"
        ) from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise BenchmarkError(f"module {module_name!r} has no attribute {attr!r} (from {target!r})") from None


def get_benchmark(name: str) -> Benchmark:
    """The benchmark called ``name`` (registered, built in, or ``"package.module:attribute"``)."""
    with _LOCK:
        if name in _CACHE:
            return _CACHE[name]
        factory = _REGISTRY.get(name)
    if factory is None and name in _OUR_SUITES + _DEV_SUITES:
        cls = _resolve(_TABLETOP)
        factory = lambda: cls(name)  # noqa: E731
    if factory is None:
        target = _BUILTIN.get(name) or (name if ":" in name else None)
        if target is None:
            others = [n for n in list_benchmarks() if n not in _OUR_SUITES + _DEV_SUITES]
            raise UnknownNameError(
                f"unknown suite {name!r}; valid suites: {list(_OUR_SUITES)} (and dev: {list(_DEV_SUITES)}), "
                f"other benchmarks: {others}, or a benchmark of your own as 'package.module:attribute' "
                "(docs/benchmarks.md)"
            )
        factory = _resolve(target)
    bench = factory if isinstance(factory, Benchmark) else factory()
    if not isinstance(bench, Benchmark):
        raise BenchmarkError(f"{name!r} gave a {type(bench).__name__}, not a tclewm_rl Benchmark")
    with _LOCK:
        _CACHE[name] = bench
    return bench


def list_benchmarks() -> list[str]:
    """Names :func:`get_benchmark` knows without importing anything: registered, then built in (our
    suites, the dev suite, then the others)."""
    with _LOCK:
        builtin = [*_OUR_SUITES, *_DEV_SUITES, *_BUILTIN]
        return list(_REGISTRY) + [n for n in builtin if n not in _REGISTRY]
