"""Deprecated: the budget pilot moved to :mod:`tclewm_rl.experiments.pilot` (issue 22); this module
re-exports its names for one release. Import from there."""

from __future__ import annotations

import warnings

from tclewm_rl.experiments import pilot as _pilot

warnings.warn(
    "tclewm_rl.trainers.pilot moved to tclewm_rl.experiments.pilot; import from there, this alias goes in "
    "the next release",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = list(_pilot.__all__)


def __getattr__(name: str):
    try:
        return getattr(_pilot, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
