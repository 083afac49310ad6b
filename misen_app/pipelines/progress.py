"""Progress reporting and cooperative cancellation for long jobs (no Qt).

A long function takes ``progress: ProgressFn | None`` and ``cancel: CancelToken | None``.
It calls ``report(progress, fraction, message)`` now and then and ``check_cancel(cancel)`` between
steps; a cancelled job raises :class:`Cancelled`, which the GUI shows as "cancelled", not as an error.
"""

from __future__ import annotations

import threading
from typing import Callable

ProgressFn = Callable[[float, str], None]


class Cancelled(Exception):
    """The user cancelled the job."""


class CancelToken:
    """A thread-safe cancel flag shared between the GUI thread and a worker."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()


def check_cancel(cancel: CancelToken | None) -> None:
    """Raise :class:`Cancelled` if ``cancel`` has been set."""
    if cancel is not None and cancel.cancelled:
        raise Cancelled()


def report(progress: ProgressFn | None, fraction: float, message: str = "") -> None:
    """Call ``progress`` if given, with ``fraction`` clipped to [0, 1]."""
    if progress is not None:
        progress(min(1.0, max(0.0, float(fraction))), message)


def sub_progress(progress: ProgressFn | None, start: float, stop: float) -> ProgressFn | None:
    """A progress function mapping [0, 1] of a sub-step onto [start, stop] of the parent."""
    if progress is None:
        return None

    def _sub(fraction: float, message: str = "") -> None:
        progress(start + (stop - start) * min(1.0, max(0.0, fraction)), message)

    return _sub
