"""CLI commands of the gui area: ``misen gui [PATH] [--series UID] [--screenshot FILE] [--quit-after SECONDS]``.

With no PATH the built-in demo case opens. With ``--screenshot`` the window opens, waits for loading and
rendering to finish, saves a PNG of the whole window (3D view included) and exits 0 (1 if loading failed).
"""

from __future__ import annotations

import argparse
import logging
import sys

log = logging.getLogger(__name__)


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
    p = sub.add_parser("gui", help="the MISEN Planner window (demo case without PATH)")
    p.add_argument("path", nargs="?", default=None, help="DICOM folder, DICOMDIR, DICOM/NIfTI/NRRD/MHA file")
    p.add_argument("--series", default=None, help="SeriesInstanceUID (or stack id) to open")
    p.add_argument("--screenshot", default=None, metavar="FILE", help="save a PNG of the window and exit")
    p.add_argument("--quit-after", type=float, default=None, metavar="SECONDS", help="close after SECONDS")
    p.add_argument("--width", type=int, default=1600, help="window width (px)")
    p.add_argument("--height", type=int, default=1000, help="window height (px)")
    p.add_argument("--no-panels", action="store_true", help="do not load the other areas' panels")
    p.add_argument("--json", action="store_true", help="print a JSON summary on exit (screenshot path, errors)")
    p.set_defaults(func=run_gui)


def run_gui(args: argparse.Namespace) -> int:
    """Open the main window (the demo case without ``args.path``); run until closed, or save
    ``args.screenshot`` and exit. Returns the exit code."""
    import time

    from PySide6 import QtCore

    from misen_app.gui.app import ensure_app
    from misen_app.gui.main_window import MainWindow

    app = ensure_app()
    window = MainWindow(load_panels=not getattr(args, "no_panels", False))
    window.resize(getattr(args, "width", 1600) or 1600, getattr(args, "height", 1000) or 1000)
    screenshot = getattr(args, "screenshot", None)
    if screenshot:
        window._quiet = True  # no message boxes in a scripted screenshot
    window.show()
    path = getattr(args, "path", None)
    job = window.load_path(path, getattr(args, "series", None)) if path else window.open_demo()
    quit_after = getattr(args, "quit_after", None)
    if quit_after is not None:
        QtCore.QTimer.singleShot(int(max(0.0, float(quit_after)) * 1000), window.close)

    if not screenshot:
        code = app.exec()
        return int(code)

    ok = window.wait_for_jobs(timeout_s=600)
    # let the views paint and any follow-up jobs (isosurface) finish, then render the 3D view
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        app.processEvents()
        time.sleep(0.01)
    window.wait_for_jobs(timeout_s=120)
    window.view3d.flush()
    app.processEvents()
    failed = job.status != "done" or not ok
    out = window.save_screenshot(screenshot)
    errors = [m for lvl, m in window.notifications if lvl == "error"]
    if getattr(args, "json", False):
        from misen_app.cli._output import emit

        emit(args, {"screenshot": str(out), "loaded": not failed, "errors": errors,
                    "panel_errors": window.panel_errors})
    else:
        sys.stdout.write(f"screenshot saved to {out}\n")
    for e in errors:
        sys.stderr.write(f"misen: error: {e}\n")
    window.close()
    app.processEvents()
    return 1 if failed else 0
