"""The CPU thread policy of tclewm-rl's command-line entry points, and of users who ask for it.

Importing tclewm_rl changes nothing here: no environment variable, no thread count, no thread (the
library leaves the process alone; ``torch.set_num_threads`` is the caller's call). The policy is
switched on by :func:`use_thread_policy`, which every ``examples/*.py`` calls through
:func:`tclewm_rl.cli.run` before it imports torch, and which a user's own program may call too.

Why a policy: torch's CPU kernels run on GNU OpenMP (libgomp). At the end of every parallel region a
libgomp thread busy-waits (spins) for up to ``GOMP_SPINCOUNT`` iterations -- 300,000 by default
-- before it sleeps. On a machine whose cores are shared with another busy process (this
project's 2-core box, a laptop running a build, a CI runner), one of torch's threads is often
descheduled; its sibling then spins away the very core time the late thread needs, at every one
of the thousands of small ops of a training step. Measured here: BC training fell from ~27 to ~1
step/s (25x) beside a few short Python commands. libgomp's own throttling does not help, since it
only counts this process's threads, not the neighbour's.

The policy (:func:`use_thread_policy`):

1. **Short spin.** ``GOMP_SPINCOUNT`` is set to :data:`SPIN_COUNT` unless the user set it (or
   ``OMP_WAIT_POLICY``) already. libgomp reads it once, when torch loads it, so this only works
   before ``torch`` is imported -- the examples call it first; a process that imported torch
   earlier keeps libgomp's default and gets one warning.
2. **Threads = the CPUs this process may run on** (``os.sched_getaffinity``), not the machine's
   core count that torch picks at import: a process pinned to one core (``taskset``, a container
   limit) then does not oversubscribe it. ``--threads N`` (or ``OMP_NUM_THREADS``) overrides.
3. **Threads follow the free cores** (:class:`ThreadGovernor`, polled by the training loops while
   the policy is on): every couple of seconds the loop reads how much CPU *other* processes used
   (``/proc/stat`` minus this process's own time) and sets torch's threads to the cores left free
   (at least 1). A short spin alone does not save a 2-thread run beside one busy process on 2
   cores: each parallel region ends in a barrier, and the thread that shares its core with the
   neighbour arrives a scheduler time slice (milliseconds) late at every one of them (measured: WM
   5.2 -> 0.64 steps/s). One thread per free core never waits for a descheduled sibling.

Without the policy, a training config's ``threads=0`` leaves torch's thread count as the caller set
it, and no governor runs; ``threads=N > 0`` is an explicit request and sets N.

``benchmarks/shared_cores.py`` measures the result: each training's slowdown beside a CPU-bound
neighbour against the same run alone.
"""

from __future__ import annotations

import logging
import os
import sys

log = logging.getLogger(__name__)

__all__ = [
    "SPIN_COUNT",
    "ThreadGovernor",
    "apply_openmp_policy",
    "available_cpus",
    "configure_threads",
    "openmp_policy",
    "thread_policy_enabled",
    "use_thread_policy",
]

# Spin iterations before an idle OpenMP thread sleeps. Chosen with benchmarks/shared_cores.py on
# the project's 2-core CPU (see the README's speed table): short enough that a thread whose
# sibling was descheduled sleeps instead of spinning away that sibling's core, long enough that
# back-to-back small ops of one step still find their threads awake.
SPIN_COUNT = 10_000

_ENV_SET_BY_US = False
_WARNED = False
_POLICY_ON = False


def use_thread_policy() -> bool:
    """Switch the thread policy on for this process (the module docstring): the short OpenMP spin
    where torch is not imported yet, one thread per available CPU in :func:`configure_threads`, and the
    governor in the training loops. Returns whether the spin part is in effect. The command-line
    entry points call it first (:func:`tclewm_rl.cli.run`); a library user calls it, or not.
    """
    global _POLICY_ON
    _POLICY_ON = True
    return apply_openmp_policy()


def thread_policy_enabled() -> bool:
    """Whether :func:`use_thread_policy` was called in this process."""
    return _POLICY_ON


def apply_openmp_policy() -> bool:
    """Set ``GOMP_SPINCOUNT`` for libgomp before torch loads it; True if the short spin is in effect.

    Part of :func:`use_thread_policy`. A user's own ``GOMP_SPINCOUNT`` or ``OMP_WAIT_POLICY`` wins.
    """
    global _ENV_SET_BY_US
    if "GOMP_SPINCOUNT" in os.environ or "OMP_WAIT_POLICY" in os.environ:
        return True  # the user's choice
    if "torch" in sys.modules:
        return False  # libgomp has read its environment already
    os.environ["GOMP_SPINCOUNT"] = str(SPIN_COUNT)
    _ENV_SET_BY_US = True
    return True


def openmp_policy() -> str:
    """A one-line description of the OpenMP wait policy in effect (for logs and benchmarks)."""
    if _ENV_SET_BY_US:
        return f"GOMP_SPINCOUNT={os.environ['GOMP_SPINCOUNT']} (tclewm_rl thread policy)"
    user = {k: os.environ[k] for k in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY") if k in os.environ}
    if user:
        return " ".join(f"{k}={v}" for k, v in user.items()) + " (set by the user)"
    if _POLICY_ON:
        return "libgomp default (torch was imported before the thread policy was switched on)"
    return "libgomp default (thread policy off: tclewm_rl.threads.use_thread_policy not called)"


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def configure_threads(threads: int = 0) -> int:
    """Set torch's intra-op threads for a training or evaluation run; returns their number.

    ``threads > 0`` is used as given (an explicit request). ``0`` leaves torch's setting alone unless
    the thread policy is on (:func:`use_thread_policy`); then it keeps ``OMP_NUM_THREADS`` if the user
    set it, else uses :func:`available_cpus`, and warns once when the OpenMP spin could not be applied
    (torch imported before the policy was switched on, with neither variable set).
    """
    global _WARNED
    import torch

    if threads < 0:
        raise ValueError(f"{threads=} must be >= 0 (0: one thread per available CPU)")
    if threads == 0 and not _POLICY_ON:
        return torch.get_num_threads()  # the caller's setting: the library leaves it alone
    if threads == 0 and not os.environ.get("OMP_NUM_THREADS"):
        threads = available_cpus()
    if threads:
        torch.set_num_threads(threads)
    if not _ENV_SET_BY_US and not _WARNED and "GOMP_SPINCOUNT" not in os.environ:
        if "OMP_WAIT_POLICY" not in os.environ and torch.get_num_threads() > 1:
            log.warning(
                "torch was imported before tclewm_rl.threads.use_thread_policy(), so OpenMP keeps its long "
                "spin-wait and training can slow down many-fold beside other busy processes; call it before "
                "importing torch or set GOMP_SPINCOUNT=%d",
                SPIN_COUNT,
            )
            _WARNED = True
    return torch.get_num_threads()


def _cpu_ticks() -> tuple[int, int] | None:
    """(busy ticks of all CPUs, this process's ticks) from /proc, or None where unavailable."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
        with open("/proc/self/stat") as f:
            own = f.read().rsplit(")", 1)[1].split()
    except (OSError, ValueError, IndexError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    busy = sum(fields[:8]) - idle  # user nice system idle iowait irq softirq steal
    return busy, int(own[11]) + int(own[12])  # utime + stime


class ThreadGovernor:
    """Keeps torch's intra-op threads at the number of cores other processes leave free.

    Call :meth:`poll` from a training loop (cheap: it reads ``/proc`` at most every ``interval_s``).
    Disabled (a no-op) when the user fixed the threads (``threads > 0`` or ``OMP_NUM_THREADS``) or
    ``/proc`` cannot be read.

    Examples:
        >>> gov = ThreadGovernor(max_threads=2, enabled=False)
        >>> gov.poll() is None
        True
    """

    def __init__(self, max_threads: int | None = None, *, interval_s: float = 2.0, enabled: bool = True):
        import time

        self._time = time.monotonic
        self.max_threads = max_threads or available_cpus()
        self.interval_s = interval_s
        self.enabled = enabled and self.max_threads > 1 and _cpu_ticks() is not None
        self._last = (self._time(), _cpu_ticks())
        self.changes = 0

    @classmethod
    def for_run(cls, threads: int = 0, **kw) -> ThreadGovernor:
        """The governor of a run configured with ``--threads threads``: active only for 0 and only under
        the thread policy (:func:`use_thread_policy`); a library call without it changes no threads."""
        return cls(enabled=_POLICY_ON and threads == 0 and not os.environ.get("OMP_NUM_THREADS"), **kw)

    def poll(self) -> int | None:
        """Re-check the free cores if ``interval_s`` has passed; returns the new thread count if changed."""
        if not self.enabled:
            return None
        now = self._time()
        t0, ticks0 = self._last
        if now - t0 < self.interval_s:
            return None
        ticks = _cpu_ticks()
        self._last = (now, ticks)
        if ticks is None or ticks0 is None:
            return None
        hz = os.sysconf("SC_CLK_TCK")
        others = max(0.0, ((ticks[0] - ticks0[0]) - (ticks[1] - ticks0[1])) / hz / (now - t0))  # CPUs
        want = max(1, min(self.max_threads, int(available_cpus() - others + 0.5)))
        import torch

        if want != torch.get_num_threads():
            log.debug("thread policy: other processes use %.2f CPUs -> %d threads", others, want)
            torch.set_num_threads(want)
            self.changes += 1
            return want
        return None
