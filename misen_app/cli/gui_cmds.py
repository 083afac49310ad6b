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

    b = bench.add_parser("mpr-overlay", help="redraw time of a FieldLayer (TRE-like) overlay on a 512x512 slice")
    b.add_argument("--repeats", type=int, default=20)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=bench_mpr_overlay)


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
    if failed and not errors:
        sys.stderr.write("misen: error: loading did not finish\n")
    window.close()
    app.processEvents()
    return 1 if failed else 0


def bench_mpr_overlay(args: argparse.Namespace) -> int:
    """Time one FieldLayer change + repaint of a 512x512 axial MprView (what the FLE slider costs), against
    the named alternative of evaluating and contouring the field at full slice resolution."""
    import os
    import time

    import numpy as np

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # MprView is pure QPainter
    from skimage import measure

    from misen_app.cli._output import emit
    from misen_app.core.reslice import plane_points
    from misen_app.core.volume import Volume
    from misen_app.gui.app import ensure_app
    from misen_app.gui.mpr_view import MprView
    from misen_app.model.case import CaseModel, FieldLayer

    ensure_app()
    rng = np.random.default_rng(0)
    vol = Volume.from_spacing(rng.normal(0, 20, size=(40, 512, 512)).astype(np.int16), spacing_ijk=(0.5, 0.5, 2.0),
                              origin_lps=(-128.0, -128.0, -40.0))
    case = CaseModel()
    case.set_volume(vol)
    view = MprView(case, "axial")
    view.resize(700, 700)
    fiducials = np.array([[-60.0, -80.0, 0.0], [60.0, -80.0, 0.0], [-90.0, 10.0, -10.0], [90.0, 10.0, -10.0]])
    centred = fiducials - fiducials.mean(axis=0)
    _, _, vt = np.linalg.svd(centred)
    f2 = np.array([np.mean(np.sum((centred - np.outer(centred @ a, a)) ** 2, axis=1)) for a in vt])

    def tre_field(fle):
        def func(points):  # Fitzpatrick, West & Maurer 1998, Eq. 46 (the TRE overlay's workload)
            d = (np.asarray(points) - fiducials.mean(axis=0)) @ vt.T
            dk2 = np.stack([np.sum(d ** 2, axis=1) - d[:, k] ** 2 for k in range(3)], axis=1)
            return np.sqrt(fle ** 2 / len(fiducials) * (1 + np.sum(dk2 / f2, axis=1) / 3))
        return func

    layer = FieldLayer("TRE", func=tre_field(1.0), levels=(1, 2, 3, 5, 10))
    case.set_layer(layer)
    view.grab()
    times = []
    for r in range(args.repeats):
        layer.func = tre_field(1.0 + 0.1 * r)
        t0 = time.perf_counter()
        case.update_layer("TRE")
        view.grab()
        times.append(time.perf_counter() - t0)
    p = view.plane
    (h, w), pix = view._grid
    full = []
    for r in range(max(3, args.repeats // 4)):
        t0 = time.perf_counter()
        vals = tre_field(1.0 + 0.1 * r)(plane_points(p.origin_lps, p.u_lps, p.v_lps, (h, w), pix).reshape(-1, 3))
        for lv in layer.levels:
            measure.find_contours(vals.reshape(h, w), lv)
        full.append(time.perf_counter() - t0)
    ours, alt = float(np.median(times)), float(np.median(full))
    payload = {"slice_shape": [h, w], "redraw_ms_median": 1000 * ours, "redraw_ms_max": 1000 * max(times),
               "full_resolution_contour_ms_median": 1000 * alt, "speedup_vs_full_resolution": alt / ours,
               "target_ms": 100.0}
    emit(args, payload, lambda: (f"FieldLayer redraw on a {h}x{w} slice: median {1000 * ours:.1f} ms "
                                 f"(max {1000 * max(times):.1f} ms; target < 100 ms)\n"
                                 f"full-resolution evaluate+contour alone: {1000 * alt:.1f} ms "
                                 f"({alt / ours:.1f}x slower)"))
    view.detach()
    return 0
