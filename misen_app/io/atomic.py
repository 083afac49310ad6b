"""Atomic file replacement that survives SIGKILL and power cuts, keeps the file mode and cleans up after itself.

:func:`atomic_write_bytes` writes to a temporary file *in the destination folder* (same file system, so
the rename is atomic), flushes and ``fsync``\\ s it, gives it the destination's current mode (or the mode a
new file would get under the umask: ``mkstemp`` alone would make every save 0600), ``os.replace``\\ s the
destination and ``fsync``\\ s the folder (POSIX) so the rename itself is durable. A reader therefore sees
either the old complete file or the new complete file, never a mixture.

A process killed between ``mkstemp`` and ``os.replace`` leaves its temporary file behind. Temporary
names carry the writer's PID (``.NAME.<pid>.<random>.tmp``); :func:`clean_orphans` (called on every
save and by readers such as :func:`misen_app.core.planning.plan_file.read_plan`) removes those whose
writer is no longer running, and this process's own ones older than a minute. A temporary file of
another live process is never touched (it may be mid-save).

The standard library does the work (``tempfile``, ``os.replace``, ``os.fsync``); what is written here is
only the ordering, the mode and the orphan bookkeeping, which no well-kept library bundles (``atomicwrites``
is unmaintained and resets the mode).
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
import threading
import time
from pathlib import Path

_umask_lock = threading.Lock()
_ORPHAN_AGE_OWN_S = 60.0


def _tmp_prefix(name: str) -> str:
    return f".{name}."


def _current_umask() -> int:
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def clean_orphans(path) -> list[Path]:
    """Remove temporary files left next to ``path`` by interrupted saves (see the module docstring);
    returns what was removed. Never raises."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    removed: list[Path] = []
    pattern = re.compile(re.escape(_tmp_prefix(path.name)) + r"(\d+)\.[^/]*\.tmp$")
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    now = time.time()
    for p in entries:
        m = pattern.match(p.name)
        if not m:
            continue
        pid = int(m.group(1))
        try:
            if pid == os.getpid():
                if now - p.stat().st_mtime < _ORPHAN_AGE_OWN_S:
                    continue
            elif _pid_alive(pid):
                continue
            p.unlink()
            removed.append(p)
        except OSError:
            continue
    return removed


def fsync_dir(folder) -> None:
    if os.name != "posix":
        return
    dfd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def atomic_write_bytes(path, data: bytes, mode: int | None = None) -> Path:
    """Replace ``path`` by ``data`` atomically. The file keeps its current permission bits (a new file
    gets ``mode``, default 0o666 minus the umask)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # e.g. a file where the folder should be: name the file the user chose
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    clean_orphans(path)
    try:
        perm = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        perm = (0o666 if mode is None else mode) & ~_current_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f"{_tmp_prefix(path.name)}{os.getpid()}.", suffix=".tmp", dir=folder)
    except OSError as exc:  # name the file the user chose, not our temporary one
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, perm)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.errno is not None and getattr(exc, "filename", None) == tmp:
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    fsync_dir(folder)
    return path


def atomic_write_text(path, text: str, mode: int | None = None) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"), mode=mode)
