"""Error routing for the GUI: uncaught exceptions (GUI and worker threads) go to one notifier, and VTK's
output window goes to logging instead of stderr or a pop-up (as napari and pyvista do)."""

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
    (the traceback goes to the log). Calling again replaces the notifier (the last window wins)."""
    bridge = _state.get("bridge")
    if bridge is None:
        bridge = _Bridge()
        _state["bridge"] = bridge
        _state["previous_sys"] = sys.excepthook
        _state["previous_threading"] = threading.excepthook
    _state["notify"] = notify
    if not _state.get("connected"):
        bridge.message.connect(_deliver, QtCore.Qt.ConnectionType.QueuedConnection)
        _state["connected"] = True

    def sys_hook(exc_type, exc, tb):
        if issubclass(exc_type, KeyboardInterrupt):
            _state["previous_sys"](exc_type, exc, tb)
            return
        log.error("uncaught exception:\n%s", "".join(traceback.format_exception(exc_type, exc, tb)))
        bridge.message.emit(f"Unexpected error: {exc_type.__name__}: {exc}", "error")

    def thread_hook(args):
        if args.exc_type is SystemExit:
            return
        log.error("uncaught exception in thread %s:\n%s", getattr(args.thread, "name", "?"),
                  "".join(traceback.format_exception(args.exc_type, args.exc_value, args.exc_traceback)))
        bridge.message.emit(f"Unexpected error in a background thread: {args.exc_type.__name__}: "
                            f"{args.exc_value}", "error")

    sys.excepthook = sys_hook
    threading.excepthook = thread_hook


def _deliver(message: str, level: str) -> None:
    notify = _state.get("notify")
    if notify is None:
        return
    try:
        notify(message, level)
    except RuntimeError:  # the window that installed the hook is gone
        log.error("%s", message)


def uninstall_excepthooks() -> None:
    """Restore the hooks that were there before :func:`install_excepthooks`."""
    if "previous_sys" in _state:
        sys.excepthook = _state["previous_sys"]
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
