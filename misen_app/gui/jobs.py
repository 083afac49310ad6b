"""Background jobs for the GUI: ``fn(progress, cancel)`` on a QThreadPool worker, results on the GUI thread.

A worker never touches widgets: progress, the result and errors cross back as Qt signals of a
:class:`JobSignals` object created on the GUI thread (so queued connections deliver them there).
"""

from __future__ import annotations

import logging
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

from PySide6 import QtCore

from misen_app.pipelines.progress import CancelToken, Cancelled

log = logging.getLogger(__name__)


class JobSignals(QtCore.QObject):
    progress = QtCore.Signal(float, str)
    done = QtCore.Signal(object)
    failed = QtCore.Signal(object, str)   # exception, formatted traceback
    cancelled = QtCore.Signal()


@dataclass
class Job:
    """A running or finished job. ``status`` is "running", "done", "failed", "cancelled" or "stale" (its
    volume was replaced before it finished: result discarded). ``volume`` is the volume it is bound to."""

    title: str
    token: CancelToken = field(default_factory=CancelToken)
    status: str = "running"
    fraction: float = 0.0
    message: str = ""
    result: Any = None
    error: BaseException | None = None
    started: float = field(default_factory=time.monotonic)
    finished: float | None = None
    volume: Any = None
    quiet: bool = False          # a cancel that is not the user's (superseded work): no notification
    display_only: bool = False   # only refreshes a view (e.g. an isosurface): quitting need not ask about it

    def cancel(self) -> None:
        self.token.cancel()

    @property
    def running(self) -> bool:
        return self.status == "running"

    @property
    def live(self) -> bool:
        """Running and not cancelled: a cancelled job still winding down is not one a new click may be
        handed back (it will never show its result)."""
        return self.running and not self.token.cancelled


class _Runnable(QtCore.QRunnable):
    def __init__(self, fn: Callable, job: Job, signals: JobSignals) -> None:
        super().__init__()
        self.fn = fn
        self.job = job
        self.signals = signals
        self.setAutoDelete(True)

    def run(self) -> None:  # worker thread
        last = [0.0]

        def progress(fraction: float, message: str = "") -> None:
            now = time.monotonic()
            if now - last[0] >= 0.05 or fraction >= 1.0:
                last[0] = now
                self.signals.progress.emit(float(fraction), str(message))

        try:
            result = self.fn(progress, self.job.token)
        except Cancelled:
            self.signals.cancelled.emit()
        except BaseException as exc:  # noqa: BLE001 - every failure goes to the notifier
            self.signals.failed.emit(exc, traceback.format_exc())
        else:
            if self.job.token.cancelled:
                self.signals.cancelled.emit()
            else:
                self.signals.done.emit(result)


def start_job(pool: QtCore.QThreadPool, title: str, fn: Callable, on_progress: Callable[[Job], None],
              on_finished: Callable[[Job, Callable | None, Callable | None], None],
              on_done: Callable | None, on_error: Callable | None, parent: QtCore.QObject) -> Job:
    """Start ``fn`` on ``pool``; ``on_progress(job)`` and ``on_finished(job, on_done, on_error)`` run on
    the GUI thread (``parent``'s)."""
    job = Job(title)
    signals = JobSignals(parent)

    def _progress(fraction: float, message: str) -> None:
        job.fraction, job.message = fraction, message
        on_progress(job)

    def _done(result: Any) -> None:
        job.status, job.result, job.finished = "done", result, time.monotonic()
        on_finished(job, on_done, on_error)
        signals.deleteLater()

    def _failed(exc: BaseException, tb: str) -> None:
        job.status, job.error, job.finished = "failed", exc, time.monotonic()
        if isinstance(exc, (ValueError, OSError)):  # bad input: the message says it; traceback for debugging
            log.info("job %r failed: %s", title, exc)
            log.debug("%s", tb)
        else:
            log.error("job %r failed:\n%s", title, tb)
        on_finished(job, on_done, on_error)
        signals.deleteLater()

    def _cancelled() -> None:
        job.status, job.finished = "cancelled", time.monotonic()
        on_finished(job, on_done, on_error)
        signals.deleteLater()

    qt = QtCore.Qt.ConnectionType.QueuedConnection
    signals.progress.connect(_progress, qt)
    signals.done.connect(_done, qt)
    signals.failed.connect(_failed, qt)
    signals.cancelled.connect(_cancelled, qt)
    pool.start(_Runnable(fn, job, signals))
    return job
