"""LIBERO-shaped manipulation benchmark on dm_control/MuJoCo, exposed as TorchRL envs.

Public API (fixed names, docs/design.md): :func:`list_suites`, :func:`list_tasks`, :func:`make_env`,
:func:`make_expert`, dispatched through the benchmark interface (:mod:`.benchmark`: any
``--suite``, ours being :class:`.tabletop.TableTopBenchmark`; docs/benchmarks.md). Framework for
writing tasks: :mod:`.tasks.base` (``TaskSpec``, layouts),
:mod:`.objects`, :mod:`.predicates`, :mod:`.experts`; simulator: :mod:`.core`; evaluation init
states: :mod:`.init_states`. See ``docs/benchmark.md`` for the guide.

Rendering is headless: unless the user chose a backend, ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``)
default to ``egl`` here, before MuJoCo or dm_control are imported (:mod:`tclewm_rl.gl`).
"""

from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.envs.api import (  # noqa: E402
    benchmark,
    check_tasks,
    episode_length,
    list_tasks,
    make_env,
    make_expert,
    suite_spec,
    task_id,
)
from tclewm_rl.envs.benchmark import (  # noqa: E402
    Benchmark,
    BenchmarkSpec,
    env_benchmark,
    get_benchmark,
    list_benchmarks,
    register_benchmark,
)
from tclewm_rl.envs.parallel import YieldingParallelEnv, make_parallel_env  # noqa: E402
from tclewm_rl.envs.registry import get_task, list_suites  # noqa: E402
from tclewm_rl.envs.tabletop import TableTopBenchmark  # noqa: E402
from tclewm_rl.envs.torchrl_env import TableTopEnv  # noqa: E402

__all__ = [
    "Benchmark",
    "BenchmarkSpec",
    "TableTopBenchmark",
    "TableTopEnv",
    "YieldingParallelEnv",
    "benchmark",
    "check_tasks",
    "env_benchmark",
    "episode_length",
    "get_benchmark",
    "get_task",
    "list_benchmarks",
    "list_suites",
    "list_tasks",
    "make_env",
    "make_expert",
    "make_parallel_env",
    "register_benchmark",
    "suite_spec",
    "task_id",
]
