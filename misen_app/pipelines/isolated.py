"""Run a heavy function in a child process, with progress and cancel, so the GUI thread never stalls.

Why a process and not only a worker thread: much of the heavy numerics (``scipy.ndimage`` distance
transforms, labelling and filters, ``skimage`` graph searches) holds the GIL for seconds, so a worker
*thread* running them freezes the GUI thread just the same (the Kocher preset blocked it 6.6 s of its
25 s; a distance map 23 s). A child process has its own interpreter: the calling worker thread only waits
on a queue (GIL released) and the GUI keeps painting.

``run_isolated(fn, *args, progress=..., cancel=..., **kwargs)``: ``fn`` must be a module-level function
(picklable); it receives ``progress=`` (a callable forwarding ``(fraction, message)`` to the caller's
``progress``) and ``cancel=None`` if it accepts them (``pass_progress=True``). Cancel terminates the
child at once and raises :class:`~misen_app.pipelines.progress.Cancelled`. An exception in the child is
re-raised in the caller (same type when it pickles, else ``RuntimeError`` with its text). The "spawn"
start method is used (no fork of a process that runs Qt and VTK threads). ``MISEN_IN_PROCESS=1`` runs
``fn`` in the calling thread instead (debugging, or platforms where processes cannot be started).

The standard library's ``concurrent.futures.ProcessPoolExecutor`` has no progress channel and cannot
stop a running task, which is why this small loop exists.
"""

from __future__ import annotations

import logging
import os
import pickle
import queue as _queue
import time
from typing import Any, Callable

from misen_app.pipelines.progress import CancelToken, Cancelled, ProgressFn, report

log = logging.getLogger(__name__)


class _ChildProgress:
    def __init__(self, q) -> None:
        self.q = q
        self.last = 0.0

    def __call__(self, fraction: float, message: str = "") -> None:
        now = time.monotonic()
        if now - self.last >= 0.05 or fraction >= 1.0:
            self.last = now
            self.q.put(("progress", float(fraction), str(message)))


def _child(q, fn, args, kwargs, pass_progress) -> None:  # runs in the child process
    try:
        if pass_progress:
            kwargs = dict(kwargs, progress=_ChildProgress(q), cancel=None)
        result = fn(*args, **kwargs)
        q.put(("done", result))
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        import traceback

        tb = traceback.format_exc()
        try:
            pickle.dumps(exc)
            q.put(("error", exc, tb))
        except Exception:  # noqa: BLE001 - an exception that does not pickle
            q.put(("error", RuntimeError(f"{type(exc).__name__}: {exc}"), tb))


def run_isolated(fn: Callable, *args: Any, progress: ProgressFn | None = None, cancel: CancelToken | None = None,
                 pass_progress: bool = True, poll_s: float = 0.05, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a child process (module docstring)."""
    if os.environ.get("MISEN_IN_PROCESS") == "1":
        if pass_progress:
            kwargs = dict(kwargs, progress=progress, cancel=cancel)
        return fn(*args, **kwargs)
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_child, args=(q, fn, args, kwargs, pass_progress), daemon=True,
                       name=f"misen-{getattr(fn, '__name__', 'job')}")
    proc.start()
    try:
        while True:
            if cancel is not None and cancel.cancelled:
                proc.terminate()
                raise Cancelled()
            try:
                msg = q.get(timeout=poll_s)
            except _queue.Empty:
                if not proc.is_alive():
                    try:  # the result may have arrived just before the process ended
                        msg = q.get(timeout=1.0)
                    except _queue.Empty:
                        raise RuntimeError(f"the worker process ended without a result (exit code "
                                           f"{proc.exitcode})") from None
                else:
                    continue
            kind = msg[0]
            if kind == "progress":
                report(progress, msg[1], msg[2])
            elif kind == "done":
                return msg[1]
            elif kind == "error":
                log.debug("isolated %s failed:\n%s", getattr(fn, "__name__", fn), msg[2])
                raise msg[1]
    finally:
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)
        q.close()
