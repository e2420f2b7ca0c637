"""``ParallelEnv`` for machines without a spare core: the parent yields the CPU while it waits.

TorchRL's ``ParallelEnv`` (0.15, default ``use_buffers=True``) exchanges observations through
shared memory and, while the workers step, the parent *spin-polls* shared "done" flags
(``ParallelEnv._wait_for_workers``). On a machine with as many cores as workers the spinning parent
takes a core the workers need: on this project's 2-core VM, 2 workers ran at 1.08x one env,
although two independent env processes ran at 2.13x (``benchmarks/env_throughput.py --repeats 3``).
``use_buffers=False`` blocks on the pipes instead but pickles every observation (0.89x here).

:class:`YieldingParallelEnv` keeps the shared buffers and the flags and only changes the wait:
the parent calls ``os.sched_yield()`` between polls, so a runnable worker gets the core at once,
and the parent still sees the flags within microseconds once it is idle. Measured here at 64 px
with both cameras: 1.55x one standalone env and 1.69x its own 1-worker form (medians of 3 rounds);
the rest of the gap to 2x is the parent's serial work per step (about 2.2 ms of CPU).
Everything else (specs, seeding, resets, ``rollout``, collectors) is TorchRL's own.

This overrides one private method of the pinned TorchRL (0.15.0); if a TorchRL release renames
it, the class falls back to the parent's behaviour (it checks for the attributes it uses).
"""

from __future__ import annotations

import functools
import os
import time
from typing import Any

from torchrl.envs import ParallelEnv

__all__ = ["YieldingParallelEnv", "make_parallel_env"]


class YieldingParallelEnv(ParallelEnv):
    """A TorchRL ``ParallelEnv`` whose parent yields the CPU while waiting for its workers.

    Same constructor and behaviour as ``torchrl.envs.ParallelEnv``; only the parent's wait loop
    differs (see the module docstring). Build one for a benchmark task with
    :func:`make_parallel_env`.

    Examples:
        >>> issubclass(YieldingParallelEnv, ParallelEnv)
        True
    """

    def _wait_for_workers(self, workers_range):
        flags = getattr(self, "_shm_done_flags", None)
        index = getattr(self, "_worker_indices", None)
        if not getattr(self, "_use_buffers", False) or flags is None or index is None:
            return super()._wait_for_workers(workers_range)
        workers_range = list(workers_range)
        timeout = self.BATCHED_PIPE_TIMEOUT
        t0 = time.monotonic()
        polls = 0
        while True:
            if all(flags[index[i]] for i in workers_range):
                for i in workers_range:
                    flags[index[i]] = 0
                return
            os.sched_yield()
            polls += 1
            if polls & 0x3FF == 0:  # every ~1k polls: time limit and dead workers
                if time.monotonic() - t0 > timeout:
                    raise RuntimeError(
                        f"Failed to run all workers within the {timeout} sec time limit. This threshold "
                        "can be increased via the BATCHED_PIPE_TIMEOUT env variable."
                    )
                for i in workers_range:
                    if not flags[index[i]] and not self._workers[i].is_alive():
                        try:
                            self._shutdown_workers()
                        finally:
                            raise RuntimeError(f"Cannot proceed, worker {i} dead.")


def make_parallel_env(num_workers: int, suite: str, task: str, **env_kwargs: Any) -> YieldingParallelEnv:
    """``num_workers`` processes of ``make_env(suite, task, **env_kwargs)`` in one batched env.

    Workers start with ``spawn`` (a process that already rendered holds an EGL context that forked
    children cannot reuse). Each worker gets its own seed from ``set_seed`` as in TorchRL.

    Raises:
        ValueError: ``num_workers`` < 1, or an unknown suite or task.
    """
    from tclewm_rl.envs.api import make_env, task_id

    if num_workers < 1:
        raise ValueError(f"num_workers={num_workers} must be >= 1")
    task_id(suite, task)  # a bad suite/task fails here, with the valid names, not inside a worker
    create = functools.partial(make_env, suite, task, **env_kwargs)
    return YieldingParallelEnv(num_workers, create, mp_start_method="spawn")
