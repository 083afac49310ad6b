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

Large arrays (a CT is ~300 MB) do not go through pickle, which would copy them while holding the GIL
(seconds of frozen GUI): arrays above :data:`SHARE_MIN_BYTES` -- top-level arguments, ``Volume.array``, and
the arrays of the result (top-level, in a tuple, or fields of a dataclass) -- travel through
``multiprocessing.shared_memory`` (numpy copies into and out of it with the GIL released).
"""

from __future__ import annotations

import logging
import os
import pickle
import queue as _queue
import time
from typing import Any, Callable

import numpy as np

from misen_app.pipelines.progress import CancelToken, Cancelled, ProgressFn, report

log = logging.getLogger(__name__)


SHARE_MIN_BYTES = 1 << 20
#: Niceness added to the child process (POSIX): background work yields the CPU to the interface.
CHILD_NICE = 5


class _Shared:
    """A numpy array in a shared-memory block (name, shape, dtype)."""

    def __init__(self, arr: np.ndarray):
        from multiprocessing import shared_memory

        arr = np.ascontiguousarray(arr)
        self.shape, self.dtype = arr.shape, arr.dtype.str
        self._shm = shared_memory.SharedMemory(create=True, size=max(1, arr.nbytes))
        self.name = self._shm.name
        np.copyto(np.ndarray(arr.shape, arr.dtype, buffer=self._shm.buf), arr)  # GIL released in the copy

    def __getstate__(self):
        return {"name": self.name, "shape": self.shape, "dtype": self.dtype}

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._shm = None

    def load(self) -> np.ndarray:
        """A private copy of the array (the block is closed afterwards)."""
        from multiprocessing import shared_memory

        # parent and child share one resource tracker (spawn passes it on); its set of names absorbs the
        # registration of an attach, and the single unlink() unregisters the block
        shm = shared_memory.SharedMemory(name=self.name)
        try:
            view = np.ndarray(self.shape, np.dtype(self.dtype), buffer=shm.buf)
            out = np.empty_like(view)
            np.copyto(out, view)
            del view
        finally:
            shm.close()
        return out

    def release(self) -> None:
        if self._shm is not None:
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None


class _SharedVolume:
    def __init__(self, volume, array: _Shared):
        self.array = array
        self.voxel_to_lps = np.asarray(volume.voxel_to_lps, float)
        self.metadata = dict(volume.metadata or {})
        self.warnings = list(volume.warnings or [])

    def load(self):
        from misen_app.core.volume import Volume

        return Volume(self.array.load(), self.voxel_to_lps, self.metadata, self.warnings)


def _big(a) -> bool:
    return isinstance(a, np.ndarray) and a.dtype != object and a.nbytes >= SHARE_MIN_BYTES


def _share(obj, blocks: list):
    """``obj`` with its big arrays (and a Volume's array) replaced by shared-memory handles."""
    from misen_app.core.volume import Volume

    if isinstance(obj, Volume) and _big(obj.array):
        sh = _Shared(obj.array)
        blocks.append(sh)
        return _SharedVolume(obj, sh)
    if _big(obj):
        sh = _Shared(obj)
        blocks.append(sh)
        return sh
    return obj


def _unshare(obj):
    return obj.load() if isinstance(obj, (_Shared, _SharedVolume)) else obj


def _share_result(result, blocks: list):
    """Share the big arrays of a result: itself, the items of a tuple/list, the fields of a dataclass."""
    import dataclasses

    if isinstance(result, (tuple, list)):
        return type(result)(_share(v, blocks) for v in result)
    if dataclasses.is_dataclass(result) and not isinstance(result, type):
        changes = {f.name: _share(getattr(result, f.name), blocks) for f in dataclasses.fields(result)
                   if _big(getattr(result, f.name, None))}
        if changes:
            return ("__dataclass__", result, changes)
        return result
    return _share(result, blocks)


def _unshare_result(result):
    import dataclasses

    if isinstance(result, tuple) and len(result) == 3 and isinstance(result[0], str) and result[0] == "__dataclass__":
        _tag, obj, changes = result
        loaded = {}
        for k, v in changes.items():
            loaded[k] = v.load()
            _unlink(v)
        return dataclasses.replace(obj, **loaded) if not _has_init_false(obj, loaded) else _setattrs(obj, loaded)
    if isinstance(result, (tuple, list)):
        out = []
        for v in result:
            out.append(_unshare(v))
            _unlink(v)
        return type(result)(out)
    out = _unshare(result)
    _unlink(result)
    return out


def _has_init_false(obj, names) -> bool:
    import dataclasses

    return any(not f.init for f in dataclasses.fields(obj) if f.name in names)


def _setattrs(obj, values):
    for k, v in values.items():
        object.__setattr__(obj, k, v)
    return obj


def _unlink(handle) -> None:
    """Remove a block the child created (the parent owns it once it has the result)."""
    h = handle.array if isinstance(handle, _SharedVolume) else handle
    if isinstance(h, _Shared):
        from multiprocessing import shared_memory

        try:
            shm = shared_memory.SharedMemory(name=h.name)
            shm.close()
            shm.unlink()
        except FileNotFoundError:
            pass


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
    try:  # below the GUI's priority: on a busy machine the interface keeps its share of the CPU
        os.nice(CHILD_NICE)
    except (AttributeError, OSError):
        pass
    try:
        args = [_unshare(a) for a in args]
        kwargs = {k: _unshare(v) for k, v in kwargs.items()}
        if pass_progress:
            kwargs = dict(kwargs, progress=_ChildProgress(q), cancel=None)
        result = fn(*args, **kwargs)
        blocks: list = []
        shared = _share_result(result, blocks)
        for b in blocks:  # the parent unlinks them after loading; this process only closes its handles
            b._shm.close()
            b._shm = None
        q.put(("done", shared))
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
    blocks: list = []
    args = tuple(_share(a, blocks) for a in args)
    kwargs = {k: _share(v, blocks) for k, v in kwargs.items()}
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
                return _unshare_result(msg[1])
            elif kind == "error":
                log.debug("isolated %s failed:\n%s", getattr(fn, "__name__", fn), msg[2])
                raise msg[1]
    finally:
        for b in blocks:
            b.release()
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)
        q.close()
