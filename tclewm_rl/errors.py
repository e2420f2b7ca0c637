"""The package's own exception types: errors in what a user gave (a path, a name, a value, a file).

Every error the package raises for bad input is a :class:`TclewmError` (or a ``ValueError``, the
Python convention for a bad value, which config validation uses throughout). The example scripts
print these as ``error: <message>`` without a traceback (:func:`tclewm_rl.cli.run`); any other
exception is a bug and keeps its traceback.

Each subclass also derives from the built-in type callers caught before it existed (``KeyError``
for an unknown name, ``ValueError`` for a bad checkpoint, ``RuntimeError`` for a bad dataset), so
``except KeyError`` around ``make_env`` keeps working.

Kept free of torch and every other heavy import: the scripts import it before argparse runs.
"""

from __future__ import annotations

__all__ = [
    "TclewmError",
    "UnknownNameError",
    "CheckpointError",
    "UnreadableFileError",
    "UnsafeFileError",
    "UnsafeCheckpointError",
]


class TclewmError(Exception):
    """Base class of the errors the package raises for bad input (shown without a traceback)."""


class UnknownNameError(TclewmError, KeyError):
    """An unknown suite, task, preset or other name; the message lists the valid ones.

    Examples:
        >>> str(UnknownNameError("unknown suite 'x'; valid suites: ['goal']"))
        "unknown suite 'x'; valid suites: ['goal']"
    """

    def __str__(self) -> str:  # KeyError would quote the message (str(KeyError("a")) == "'a'")
        return str(self.args[0]) if len(self.args) == 1 else super().__str__()


class CheckpointError(TclewmError, ValueError):
    """A checkpoint file cannot be read, or is not the kind of checkpoint that was asked for."""


class UnreadableFileError(TclewmError, ValueError):
    """A file that is not what it claims to be (not a torch file, invalid JSON metadata, an unknown
    dtype): damaged or of another kind, but not dangerous."""


class UnsafeFileError(TclewmError, ValueError):
    """A file that is refused unread because reading it could run code (a pickle, an object array, a
    non-tensor entry), or a record that points outside the folder it must stay in. The message names
    the file and says why (:mod:`tclewm_rl.safe_io` reads every such file)."""


class UnsafeCheckpointError(CheckpointError, UnsafeFileError):
    """A checkpoint that needs more than tensors and plain Python values to load (it could run code)."""
