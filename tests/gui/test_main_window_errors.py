"""Uncaught exceptions: the main window's hooks notify the user and still pass every exception on to the
hooks installed before them (pytest-qt's capture, pytest's thread-exception plugin), so an exception
raised in a Qt slot still fails a test."""

from __future__ import annotations

import sys
import threading

import pytest
from PySide6 import QtCore

pytestmark = pytest.mark.gui


class _Emitter(QtCore.QObject):
    fired = QtCore.Signal()


def test_exception_in_qt_slot_reaches_pytest_qt_and_the_user(qtbot):
    from misen_app.gui.main_window import MainWindow

    emitter = _Emitter()

    def broken_slot():
        raise RuntimeError("boom in a slot")

    emitter.fired.connect(broken_slot)
    with qtbot.captureExceptions() as exceptions:
        # the window installs its hooks while pytest-qt's capture hook is the current one
        w = MainWindow(load_panels=False)
        w._quiet = True
        qtbot.addWidget(w)
        assert sys.excepthook is not None and getattr(sys.excepthook, "_misen_hook", False)
        emitter.fired.emit()
        qtbot.waitUntil(lambda: any("boom in a slot" in m for _, m in w.notifications), timeout=2000)
    assert len(exceptions) == 1
    exc_type, exc, _ = exceptions[0]
    assert exc_type is RuntimeError and str(exc) == "boom in a slot"
    assert ("error", "Unexpected error: RuntimeError: boom in a slot") in w.notifications

    # worker threads: the previous threading hook (here a recorder) is called too
    seen = []
    previous = threading.excepthook
    try:
        threading.excepthook = lambda args: seen.append(args.exc_value)
        from misen_app.gui.errors import install_excepthooks

        install_excepthooks(w.notify)
        t = threading.Thread(target=lambda: (_ for _ in ()).throw(ValueError("boom in a thread")))
        t.start()
        t.join()
        qtbot.waitUntil(lambda: any("boom in a thread" in m for _, m in w.notifications), timeout=2000)
    finally:
        threading.excepthook = previous
    assert len(seen) == 1 and isinstance(seen[0], ValueError)
    w.close()
