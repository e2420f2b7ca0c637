"""Progress bars that start no thread.

tqdm starts a monitor thread (``tqdm_monitor``) with its first bar, even a disabled one, and it
outlives the bar: a library call that shows progress would leave a thread behind in the caller's
process (the library leaves the process alone: no thread outlives a call). Its bars here have the
monitor off (it only re-tunes ``miniters`` of bars that stall), nothing else changes.
"""

from __future__ import annotations

from typing import Any

__all__ = ["progress_bar"]

_BAR = None


def progress_bar(iterable: Any = None, **kw) -> Any:
    """``tqdm.auto.tqdm(iterable, **kw)`` without the monitor thread.

    Examples:
        >>> import threading
        >>> before = {t.name for t in threading.enumerate()}
        >>> sum(progress_bar(range(3), disable=True))
        3
        >>> {t.name for t in threading.enumerate()} - before
        set()
    """
    global _BAR
    if _BAR is None:
        from tqdm.auto import tqdm

        class _Bar(tqdm):  # a subclass: tqdm's own class attribute stays as the user set it
            monitor_interval = 0

        _BAR = _Bar
    return _BAR(iterable, **kw)
