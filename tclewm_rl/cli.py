"""The example scripts' front door: bad input ends in one line, ``error: <message>``, not a traceback.

Every ``examples/*.py`` ends with ``run(main)``. A *user error* — what the package raises for bad
input — is printed to stderr as ``error: <message>`` and the process exits with status 1. Any other
exception is a bug and keeps its traceback. User errors are:

- :class:`~tclewm_rl.errors.TclewmError` and its subclasses (``DatasetError``, unknown suites and
  tasks, unsafe or unreadable checkpoints, a non-finite loss);
- ``ValueError``: the package's config validation (``__post_init__``) and value checks;
- ``FileNotFoundError`` / ``FileExistsError``: a missing input or an output that already exists.

A plain ``KeyError`` or ``TypeError`` is *not* a user error: inside the package it means a bug.

Kept free of torch and every other heavy import, so that ``--help`` stays instant.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import Any

from tclewm_rl.errors import TclewmError

__all__ = ["USER_ERRORS", "run", "setup_logging"]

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


def setup_logging(level: int = logging.INFO) -> None:
    """Console logging for the example scripts (the library itself only creates loggers)."""
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
