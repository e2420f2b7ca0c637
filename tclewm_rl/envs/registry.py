"""Suite/task registry.

A suite is a module ``tclewm_rl.envs.tasks.<suite>`` exposing ``TASKS: list[TaskSpec]``; a task's
``task_id`` is its index in that list. Suites listed in :data:`SUITES` are the benchmark;
:data:`EXTRA_SUITES` (``smoke``) are development tasks reachable by name but not listed. A suite
whose module does not exist yet simply has no tasks (``list_tasks`` returns ``[]`` and logs why;
``get_task`` raises saying so).
"""

from __future__ import annotations

import functools
import importlib
import logging

from tclewm_rl.envs.tasks.base import TaskSpec
from tclewm_rl.errors import TclewmError, UnknownNameError

logger = logging.getLogger(__name__)

SUITES: tuple[str, ...] = ("spatial", "object", "goal", "long")
EXTRA_SUITES: tuple[str, ...] = ("smoke",)


class SuiteNotAvailable(TclewmError, LookupError):
    """A known suite whose task module has not been written yet."""


@functools.cache
def _load(suite: str) -> tuple[TaskSpec, ...]:
    if suite not in SUITES + EXTRA_SUITES:
        raise UnknownNameError(
            f"unknown suite {suite!r}; valid suites: {list(SUITES)} (and dev: {list(EXTRA_SUITES)})"
        )
    module_name = f"tclewm_rl.envs.tasks.{suite}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name != module_name:
            raise
        raise SuiteNotAvailable(
            f"suite {suite!r} has no tasks yet: module {module_name} does not exist"
        ) from None
    tasks = getattr(module, "TASKS", None)
    if not isinstance(tasks, list | tuple) or not all(isinstance(t, TaskSpec) for t in tasks):
        raise TypeError(f"{module_name}.TASKS must be a list of TaskSpec, got {type(tasks).__name__}")
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"{module_name}.TASKS has duplicate task names: {names}")
    bad = [t.name for t in tasks if t.suite != suite]
    if bad:
        raise ValueError(f"tasks {bad} in {module_name} must have suite={suite!r}")
    return tuple(tasks)


def list_suites() -> list[str]:
    """The benchmark suites, in canonical order.

    Examples:
        >>> list_suites()
        ['spatial', 'object', 'goal', 'long']
    """
    return list(SUITES)


def list_tasks(suite: str) -> list[str]:
    """Task names of ``suite`` in ``task_id`` order (``[]`` if the suite has no module yet).

    Examples:
        >>> list_tasks("smoke")[0]
        'pick_place_bowl'
    """
    try:
        return [t.name for t in _load(suite)]
    except SuiteNotAvailable as e:
        logger.warning("%s", e)
        return []


def get_task(suite: str, task: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``suite/task``; errors list the valid names."""
    tasks = _load(suite)
    for t in tasks:
        if t.name == task:
            return t
    raise UnknownNameError(
        f"unknown task {task!r} in suite {suite!r}; valid tasks: {[t.name for t in tasks]}"
    )


def task_id(suite: str, task: str) -> int:
    """Index of ``task`` within ``suite``."""
    return [t.name for t in _load(suite)].index(get_task(suite, task).name)
