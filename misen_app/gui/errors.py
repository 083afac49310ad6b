"""Error routing for the GUI: uncaught exceptions (GUI and worker threads) go to one notifier and to a
crash report in the data folder (scrubbed of paths and patient data: :mod:`misen_app.logs`), and VTK's
output window goes to logging instead of stderr or a pop-up (as napari and pyvista do).

An uncaught exception is always a crash (a report is written), whatever its type: the user's own errors
(a folder that cannot be written, a file that cannot be read) are caught where the file is written or
read and told with :func:`file_error_message` (the file the user chose and why), never left to the hook."""

from __future__ import annotations

import logging
import sys
import threading
import traceback
from typing import Callable

from PySide6 import QtCore

log = logging.getLogger(__name__)


class _Bridge(QtCore.QObject):
    """Carries notifications from any thread to the GUI thread."""

    message = QtCore.Signal(str, str)


_state: dict = {}


def install_excepthooks(notify: Callable[[str, str], None]) -> None:
    """Route ``sys.excepthook`` and ``threading.excepthook`` to ``notify(message, level)`` on the GUI thread
    (the traceback goes to the log), chaining to the hooks that were installed before: whoever else
    watches uncaught exceptions (pytest-qt's capture, which fails a test on an exception in a Qt slot;
    pytest's thread-exception plugin; a debugger) still sees every one. The interpreter's default hooks
    are not called (they would only print the traceback the log already has). Calling again replaces
    the notifier (the last window wins) and re-chains if someone installed a hook in between."""
    bridge = _state.get("bridge")
    if bridge is None:
        bridge = _Bridge()
        _state["bridge"] = bridge
    _state["notify"] = notify
    if not _state.get("connected"):
        bridge.message.connect(_deliver, QtCore.Qt.ConnectionType.QueuedConnection)
        _state["connected"] = True
    if not getattr(sys.excepthook, "_misen_hook", False):
        _state["previous_sys"] = sys.excepthook
    if not getattr(threading.excepthook, "_misen_hook", False):
        _state["previous_threading"] = threading.excepthook

    def sys_hook(exc_type, exc, tb):
        previous = _state.get("previous_sys", sys.__excepthook__)
        if issubclass(exc_type, KeyboardInterrupt):
            previous(exc_type, exc, tb)
            return
        log.error("uncaught exception:\n%s", "".join(traceback.format_exception(exc_type, exc, tb)))
        # every uncaught exception is a crash, an OSError with a file name too: the code that reads or
        # writes a file the user chose reports its own failures (file_error_message); one that got here
        # was not expected, and hiding it as a "user error" without a report would hide a real bug
        from misen_app.logs import write_crash_report

        report = write_crash_report(exc_type, exc, tb)  # scrubbed of paths and patient data
        bridge.message.emit(f"Unexpected error: {exc_type.__name__}: {exc}"
                            + (f" (report: {report.name} in the data folder)" if report else ""), "error")
        if previous is not sys.__excepthook__:
            previous(exc_type, exc, tb)

    def thread_hook(args):
        previous = _state.get("previous_threading", threading.__excepthook__)
        if args.exc_type is SystemExit:
            return
        log.error("uncaught exception in thread %s:\n%s", getattr(args.thread, "name", "?"),
                  "".join(traceback.format_exception(args.exc_type, args.exc_value, args.exc_traceback)))
        from misen_app.logs import write_crash_report

        report = write_crash_report(args.exc_type, args.exc_value, args.exc_traceback,
                                    thread=getattr(args.thread, "name", None))
        bridge.message.emit(f"Unexpected error in a background thread: {args.exc_type.__name__}: "
                            f"{args.exc_value}" + (f" (report: {report.name} in the data folder)" if report else ""),
                            "error")
        if previous is not threading.__excepthook__:
            previous(args)

    sys_hook._misen_hook = True  # type: ignore[attr-defined]
    thread_hook._misen_hook = True  # type: ignore[attr-defined]
    sys.excepthook = sys_hook
    threading.excepthook = thread_hook


def file_error_message(path, exc: BaseException, verb: str = "write") -> str:
    """What the user is told when a file they chose cannot be written or read: the file they chose (not a
    temporary file next to it) and the system's reason ("Permission denied", "No space left on device")."""
    reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return f"Could not {verb} {path}: {reason}"


def file_op(notify, path, fn, verb: str = "write", errors=(OSError,)) -> tuple[bool, object]:
    """``(True, fn())``, or ``(False, None)`` when ``fn`` -- writing or reading the file ``path`` the user
    chose -- raised one of ``errors``: then ``notify(file_error_message(path, exc, verb), "error")`` has said
    which file and why (a folder that cannot be written is the user's problem, not a crash)."""
    try:
        return True, fn()
    except errors as exc:
        notify(file_error_message(path, exc, verb), "error")
        return False, None


def _deliver(message: str, level: str) -> None:
    notify = _state.get("notify")
    if notify is None:
        return
    try:
        notify(message, level)
    except RuntimeError:  # the window that installed the hook is gone
        log.error("%s", message)


def uninstall_excepthooks() -> None:
    """Restore the hooks that were there before :func:`install_excepthooks` (only where ours is still the
    current one: a hook installed on top of ours stays)."""
    if "previous_sys" in _state and getattr(sys.excepthook, "_misen_hook", False):
        sys.excepthook = _state["previous_sys"]
    if "previous_threading" in _state and getattr(threading.excepthook, "_misen_hook", False):
        threading.excepthook = _state["previous_threading"]


def route_vtk_output_to_logging() -> None:
    """Send VTK errors and warnings to logging (never to stderr or a dialog): pyvista's output window
    observer (``pyvista.send_errors_to_logging``), which logs VTK errors as errors, the rest as warnings."""
    if _state.get("vtk_routed"):
        return
    try:
        import pyvista as pv
    except ImportError:
        return
    pv.send_errors_to_logging()
    _state["vtk_routed"] = True
