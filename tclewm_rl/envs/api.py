"""The public env API (``tclewm_rl.envs.make_env`` / ``make_expert`` / ``list_tasks`` / ``task_id``),
dispatched through the benchmark a suite name names (:func:`~tclewm_rl.envs.benchmark.get_benchmark`).

Every stage above ``envs/`` builds envs and experts through these functions and reads a benchmark's
facts from :func:`suite_spec`, so it runs on any benchmark: our suites, Meta-World, DeepMind Control,
or a user's own named ``"package.module:attribute"``.
"""

from __future__ import annotations

from tclewm_rl.envs import registry
from tclewm_rl.envs.benchmark import Benchmark, BenchmarkSpec, bind_env, env_benchmark, get_benchmark


def benchmark(suite: str | Benchmark) -> Benchmark:
    """The benchmark called ``suite`` (a :class:`Benchmark` passes through)."""
    return suite if isinstance(suite, Benchmark) else get_benchmark(suite)


def suite_spec(suite: str) -> BenchmarkSpec:
    """The static facts of ``suite`` (cameras, action size, proprio keys, ...).

    Examples:
        >>> suite_spec("goal").proprio_keys[0], suite_spec("goal").control_hz
        (('proprio', 'ee_pos'), 20.0)
    """
    return benchmark(suite).spec


def list_tasks(suite: str) -> list[str]:
    """Task names of ``suite`` in ``task_id`` order (our suites: ``[]`` if the suite has no module yet).

    Examples:
        >>> list_tasks("smoke")[0]
        'pick_place_bowl'
    """
    if suite in registry.SUITES + registry.EXTRA_SUITES:  # read now: a test may add a suite
        return registry.list_tasks(suite)
    return list(benchmark(suite).list_tasks())


def task_id(suite: str, task: str) -> int:
    """Index of ``task`` within ``suite`` (an unknown task lists the valid ones)."""
    if suite in registry.SUITES + registry.EXTRA_SUITES:
        return registry.task_id(suite, task)
    return benchmark(suite).task_id(task)


def check_tasks(suite: str, tasks) -> list[str]:
    """``tasks`` (``None``: all of the suite's), refused with the valid names when one is unknown.

    Examples:
        >>> check_tasks("smoke", ["nope"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        tclewm_rl.errors.UnknownNameError: unknown tasks ['nope'] for suite 'smoke'; valid tasks: [...]
    """
    from tclewm_rl.errors import UnknownNameError

    valid = list_tasks(suite)
    if tasks is None:
        return valid
    unknown = [t for t in tasks if t not in valid]
    if unknown:
        raise UnknownNameError(f"unknown tasks {unknown} for suite {suite!r}; valid tasks: {valid}")
    return list(tasks)


def make_env(suite: str, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs):
    """Build ``suite/task`` as a TorchRL env that knows its benchmark (see the env contract in
    :mod:`tclewm_rl.envs.benchmark`; our suites' ``kwargs``: :class:`~tclewm_rl.envs.TableTopEnv`).

    Examples:
        >>> env = make_env("smoke", "pick_place_bowl", seed=0)
        >>> env.reset()["pixels", "agentview"].shape
        torch.Size([3, 64, 64])
    """
    bench = benchmark(suite)
    bench.task_id(task)  # an unknown task fails here, with the valid names
    return bind_env(bench.make_env(task, image_size=image_size, seed=seed, **kwargs), bench, task)


def make_expert(env, *, seed: int | None = None):
    """The demonstrator of ``env``'s task, from the benchmark that built ``env``, as a batched
    ``TensorDictModule`` writing ``"action"``.

    Works on the env itself, on a ``TransformedEnv`` around it, and — built from one single env —
    on ``ParallelEnv``/``SerialEnv``/collectors of that same task (it reads only observation keys).

    Examples:
        >>> env = make_env("smoke", "pick_place_bowl", seed=0, cameras=())
        >>> expert = make_expert(env, seed=0)
        >>> env.rollout(2, expert)["action"].shape
        torch.Size([2, 7])
    """
    try:
        bench, _ = env_benchmark(env)
    except TypeError:
        bench = _untagged_table_top(env)
    return bench.make_expert(env, seed=seed)


def _untagged_table_top(env) -> Benchmark:
    """The suite of a ``TableTopEnv`` built directly (``TableTopEnv(spec)``), not by :func:`make_env`."""
    from tclewm_rl.envs.torchrl_env import TableTopEnv

    seen = env
    while not isinstance(seen, TableTopEnv):
        nxt = getattr(seen, "base_env", None)
        if nxt is None or nxt is seen:
            raise TypeError(
                "make_expert needs a TableTopEnv or another benchmark's env built by "
                f"tclewm_rl.envs.make_env (or a TransformedEnv around one), got {type(env).__name__}; for "
                "ParallelEnv/SerialEnv of one task pass one single env of that task: the expert is batched"
            )
        seen = nxt
    return get_benchmark(seen.task.suite)


def episode_length(suite: str, task: str) -> int:
    """Control steps after which an episode of ``suite/task`` is truncated."""
    return int(benchmark(suite).episode_length(task))
