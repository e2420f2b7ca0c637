"""The example scripts' front door: bad input ends in one line, ``error: <message>``, not a traceback.

Every ``examples/*.py`` ends with ``run(main)``. A *user error* — what the package raises for bad
input — is printed to stderr as ``error: <message>`` and the process exits with status 1. Any other
exception is a bug and keeps its traceback. User errors are:

- :class:`~tclewm_rl.errors.TclewmError` and its subclasses (``DatasetError``, unknown suites and
  tasks, unsafe or unreadable checkpoints, a non-finite loss);
- ``ValueError``: the package's config validation (``__post_init__``) and value checks;
- ``FileNotFoundError`` / ``FileExistsError``: a missing input or an output that already exists.

A plain ``KeyError`` or ``TypeError`` is *not* a user error: inside the package it means a bug.

Every example that writes results ends through :func:`finish`: what ran, where its outputs are, what
the numbers mean in one plain sentence, and the next command with this run's paths filled in.

Kept free of torch and every other heavy import, so that ``--help`` stays instant.
"""

from __future__ import annotations

import logging
import shlex
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from tclewm_rl.errors import TclewmError

__all__ = ["USER_ERRORS", "check_suite", "command", "finish", "run", "setup_logging", "without_option"]

USER_ERRORS: tuple[type[BaseException], ...] = (TclewmError, ValueError, FileNotFoundError, FileExistsError)


def run(main: Callable[..., Any], argv: list[str] | None = None) -> Any:
    """Call ``main(argv)``; on a user error print ``error: <message>`` to stderr and exit with 1.

    Examples:
        >>> def main(argv):
        ...     raise ValueError("steps=0 must be >= 1")
        >>> try:
        ...     run(main, [])
        ... except SystemExit as e:
        ...     print("exit status", e.code)
        exit status 1
    """
    try:
        return main(argv)
    except USER_ERRORS as e:
        sys.stderr.write(f"error: {e}\n")
        sys.stderr.flush()
        raise SystemExit(1) from None


def check_suite(suite: str, tasks: Sequence[str] | None = None) -> list[str]:
    """Refuse an unknown ``--suite`` (any benchmark: ours, ``metaworld``, or ``package.module:attribute``)
    or an unknown ``--tasks`` entry before any work starts, the error listing the valid names; returns the
    tasks (``None``: all of the suite's). Imports the envs only when called (``--help`` stays instant)."""
    from tclewm_rl.envs import check_tasks

    return check_tasks(suite, None if tasks is None else list(tasks))


def setup_logging(level: int = logging.INFO) -> None:
    """Console logging for the example scripts (the library itself only creates loggers)."""
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )


def without_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option`` and the values after it (``--option v1 v2`` or ``--option=v``):
    a next step's command line made from this one.

    Examples:
        >>> without_option(["--suite", "goal", "--window", "2", "4", "--out", "r"], "--window")
        ['--suite', 'goal', '--out', 'r']
        >>> without_option(["--stage=bc", "--seeds", "3"], "--stage")
        ['--seeds', '3']
    """
    out, skipping = [], False
    for a in argv:
        if a == option or a.startswith(option + "="):
            skipping = a == option
            continue
        if skipping and not a.startswith("--"):
            continue
        skipping = False
        out.append(a)
    return out


def command(script: str, *args: Any) -> str:
    """A shell command line for ``examples/<script>``, each argument quoted where the shell needs it.

    Examples:
        >>> command("train_bc.py", "--wm-checkpoint", "runs/my wm", "--out", "runs/bc")
        "python examples/train_bc.py --wm-checkpoint 'runs/my wm' --out runs/bc"
    """
    return " ".join(["python", f"examples/{script}", *(shlex.quote(str(a)) for a in args)])


def finish(
    done: str,
    outputs: Mapping[str, Any],
    meaning: str = "",
    next_steps: Sequence[tuple[str, str]] = (),
    *,
    stream=None,
) -> str:
    """Print the last lines of an example run (to stdout, after every log line) and return them.

    Args:
        done: what ran, one line (``"trained a TC-LeWM world model, 1500 steps"``).
        outputs: label -> path (or short text) of what it wrote: checkpoint, logs, results.
        meaning: what the headline numbers mean, one plain sentence (empty: none).
        next_steps: ``(command, why)`` pairs, the commands to run next with this run's paths filled
            in (build them with :func:`command`).

    Examples:
        >>> import io
        >>> text = finish("collected 2 demonstrations", {"dataset": "data/x"},
        ...               next_steps=[(command("train_wm.py", "--data", "data/x"), "a world model on it")],
        ...               stream=io.StringIO())
        >>> print(text)
        done: collected 2 demonstrations
          dataset      data/x
        next: python examples/train_wm.py --data data/x   # a world model on it
    """
    width = max([len(k) for k in outputs] + [10]) + 2
    lines = [f"done: {done}"]
    lines += [f"  {label:<{width}} {value}" for label, value in outputs.items()]
    if meaning:
        lines.append(f"  {meaning}")
    for i, (cmd, why) in enumerate(next_steps):
        lines.append(("next: " if i == 0 else "      ") + cmd + (f"   # {why}" if why else ""))
    text = "\n".join(lines)
    out = sys.stdout if stream is None else stream
    out.write(text + "\n")
    out.flush()
    return text
