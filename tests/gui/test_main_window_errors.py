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
    assert any(lvl == "error" and m.startswith("Unexpected error: RuntimeError: boom in a slot")
               for lvl, m in w.notifications)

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


def test_crash_report_and_log_file_do_not_name_the_patient_folder(qtbot, tmp_path, monkeypatch):
    """A folder named after a patient: the message on screen names it, the crash report and the log file
    (what is persisted) carry only a hash of the path."""
    import logging

    from misen_app import logs
    from misen_app.gui.main_window import MainWindow

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    folder = tmp_path / "SMITH_JANE_1950" / "CT head"
    folder.mkdir(parents=True)
    root = logging.getLogger()
    before = list(root.handlers)
    logfile = logs.setup(file=True)
    emitter = _Emitter()

    def broken_slot():
        raise OSError(f"cannot read {folder / 'IM0001.dcm'}")

    emitter.fired.connect(broken_slot)
    try:
        with qtbot.captureExceptions() as exceptions:  # the window's hook sits on pytest-qt's capture
            w = MainWindow(load_panels=False)
            w._quiet = True
            qtbot.addWidget(w)
            job = w.load_path(folder)  # an empty folder: "Could not load <path>: ..."
            qtbot.waitUntil(lambda: not job.running, timeout=30000)
            qtbot.waitUntil(lambda: any(lvl == "error" for lvl, _ in w.notifications), timeout=5000)
            shown = [m for lvl, m in w.notifications if lvl == "error"]
            assert any("SMITH_JANE_1950" in m for m in shown), shown  # the user sees which folder failed
            emitter.fired.emit()
            qtbot.waitUntil(lambda: any("IM0001" in m for _, m in w.notifications), timeout=5000)
        assert len(exceptions) == 1
        w.close()
    finally:
        for h in root.handlers:
            if h not in before:
                h.close()
                root.removeHandler(h)
    reports = list((tmp_path / "data" / "crash").glob("crash-*.txt"))
    assert len(reports) == 1
    report = reports[0].read_text()
    assert "OSError" in report and "broken_slot" in report and "<path#" in report  # still useful
    text = logfile.read_text()
    assert "Could not load" in text and "uncaught exception" in text
    for persisted in (report, text):
        assert "SMITH" not in persisted.upper() and "JANE" not in persisted.upper()


def test_an_uncaught_oserror_naming_a_file_is_a_crash_with_a_report(qtbot, tmp_path, monkeypatch):
    """Before: the hook took any OSError with a file name for the user's error ("Could not write or read
    ...", no crash report), so a real bug -- our code opening a file it should not -- was hidden. The code
    that writes a file the user chose reports its own failures; what reaches the hook is a crash."""
    from misen_app.gui.main_window import MainWindow

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    emitter = _Emitter()

    target = tmp_path / ("SMITH JANE" + " 1950") / "settings.json"   # a folder named after a patient

    def buggy_slot():
        open(target)   # FileNotFoundError, with its file name set

    emitter.fired.connect(buggy_slot)
    with qtbot.captureExceptions() as exceptions:
        w = MainWindow(load_panels=False)
        w._quiet = True
        qtbot.addWidget(w)
        emitter.fired.emit()
        qtbot.waitUntil(lambda: any(lvl == "error" for lvl, _m in w.notifications), timeout=3000)
    assert len(exceptions) == 1 and exceptions[0][0] is FileNotFoundError
    (msg,) = [m for lvl, m in w.notifications if lvl == "error"]
    assert msg.startswith("Unexpected error: FileNotFoundError") and "report: crash-" in msg
    (report,) = (tmp_path / "data" / "crash").glob("crash-*.txt")
    text = report.read_text()
    assert "buggy_slot" in text and "FileNotFoundError" in text
    assert "SMITH" not in text and "JANE" not in text and "1950" not in text   # the path is redacted, whole
    w.close()
