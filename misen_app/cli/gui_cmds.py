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

    b = bench.add_parser("mpr-overlay", help="FLE slider step on three slice views (512x512): cached overlay path vs full redraw")
    b.add_argument("--repeats", type=int, default=30, help="slider steps per path (interleaved in rounds of 5)")
    b.add_argument("--slices", type=int, default=120, help="slices of the 512x512 test volume")
    b.add_argument("--views-only", action="store_true", help="three MprViews without the main window")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=bench_mpr_overlay)


def run_gui(args: argparse.Namespace) -> int:
    """Open the main window (the demo case without ``args.path``); run until closed, or save
    ``args.screenshot`` and exit. Returns the exit code."""
    import time

    from PySide6 import QtCore

    from misen_app.gui.app import ensure_app
    from misen_app.gui.main_window import MainWindow

    from misen_app.logs import setup as setup_logs

    setup_logs(file=True)  # <data folder>/logs/misen.log, scrubbed of paths and patient data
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
    """End-to-end cost of one FLE slider step on the three slice views of a 512x512 (axial) volume: the
    TRE FieldLayer is updated and the event loop runs until all three views have painted (so paint and
    the window flush are included). Compared in the same run, interleaved, against the previous
    full-redraw path (``MprView.paint_cache = False``: the slice image is rescaled, the mesh
    intersections and all labels are drawn again on every paint), and against evaluating and contouring
    the field at full slice resolution. Under X (``DISPLAY``) the real main window is used (3D view
    included); otherwise three views in a plain widget on the offscreen platform."""
    import os
    import time

    import numpy as np

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # MprView is pure QPainter
    import pyvista as pv
    from PySide6 import QtTest, QtWidgets
    from skimage import measure

    from misen_app.cli._output import emit
    from misen_app.core.registration.errors import TreField, tre_model
    from misen_app.core.reslice import plane_points
    from misen_app.core.volume import Volume
    from misen_app.gui.app import ensure_app
    from misen_app.gui.mpr_view import MprView
    from misen_app.model.case import CaseModel, FieldLayer, MeshLayer

    app = ensure_app()
    rng = np.random.default_rng(0)
    vol = Volume.from_spacing(rng.normal(0, 20, size=(args.slices, 512, 512)).astype(np.int16),
                              spacing_ijk=(0.5, 0.5, 1.0), origin_lps=(-128.0, -128.0, -args.slices / 2.0))
    window = None
    if os.environ.get("DISPLAY") and not args.views_only:
        from misen_app.gui.main_window import MainWindow

        window = MainWindow(load_panels=False)
        window.resize(1600, 1000)
        window.show()
        case, views = window.case, list(window.mpr_views.values())
        window.load_volume(vol, {})
        host = window
    else:
        case = CaseModel()
        case.set_volume(vol)
        host = QtWidgets.QWidget()
        grid = QtWidgets.QGridLayout(host)
        views = [MprView(case, o) for o in ("axial", "coronal", "sagittal")]
        for i, v in enumerate(views):
            grid.addWidget(v, i // 2, i % 2)
        host.resize(1400, 920)
        host.show()
    QtTest.QTest.qWaitForWindowExposed(host)
    case.set_layer(MeshLayer("skin", mesh=pv.Sphere(radius=95.0, theta_resolution=180, phi_resolution=180),
                             color=(0.95, 0.75, 0.55)))
    fiducials = np.array([[-60.0, -80.0, 0.0], [60.0, -80.0, 0.0], [-90.0, 10.0, -10.0], [90.0, 10.0, -10.0]])
    field = TreField(tre_model(fiducials, 1.0), 1.0)
    layer = FieldLayer("TRE", func=field, levels=(1, 2, 3, 5, 10), cmap="RdYlGn_r", iso_surfaces_3d=False,
                       show_in_3d=False)
    case.set_layer(layer)
    if window is not None:
        window.wait_for_jobs(120)

    def paints() -> int:
        return sum(v.stats["paints"] for v in views)

    paint_times: dict[bool, list[float]] = {True: [], False: []}

    def slider_step(r: int, cached: bool | None = None) -> float:
        field.fle_scale = 1.0 + 0.25 * (r % 16)   # what the FLE slider does
        n0 = paints()
        p0 = sum(v.stats["paint_s"] for v in views)
        t0 = time.perf_counter()
        case.update_layer("TRE")
        deadline = t0 + 5.0
        while paints() < n0 + len(views) and time.perf_counter() < deadline:
            app.processEvents()
        dt = time.perf_counter() - t0
        if cached is not None:
            paint_times[cached].append(sum(v.stats["paint_s"] for v in views) - p0)
        return dt

    timings: dict[bool, list[float]] = {True: [], False: []}
    previous = MprView.paint_cache
    base_renders = reslices = 0
    try:
        for rnd in range(max(1, args.repeats // 5)):
            for cached in (True, False):
                MprView.paint_cache = cached
                slider_step(0)  # warm-up after switching
                if cached:
                    b0 = sum(v.stats["base_renders"] for v in views)
                    s0 = sum(v.stats["reslices"] for v in views)
                timings[cached].extend(slider_step(r + 1, cached) for r in range(5))
                if cached:
                    base_renders += sum(v.stats["base_renders"] for v in views) - b0
                    reslices += sum(v.stats["reslices"] for v in views) - s0
    finally:
        MprView.paint_cache = previous
    p = views[0].plane
    (h, w), pix = views[0]._grid
    full = []
    for r in range(3):
        t0 = time.perf_counter()
        vals = field(plane_points(p.origin_lps, p.u_lps, p.v_lps, (h, w), pix).reshape(-1, 3))
        for lv in layer.levels:
            measure.find_contours(vals.reshape(h, w), lv)
        full.append(time.perf_counter() - t0)
    ours, old = float(np.median(timings[True])), float(np.median(timings[False]))
    alt = float(np.median(full))
    pc, po = float(np.median(paint_times[True])), float(np.median(paint_times[False]))
    payload = {"slice_shape": [h, w], "views": len(views), "main_window": window is not None,
               "redraw_ms_median": 1000 * ours, "redraw_ms_max": 1000 * max(timings[True]),
               "full_redraw_ms_median": 1000 * old, "speedup_vs_full_redraw": old / ours,
               "paint_ms_median": 1000 * pc, "full_redraw_paint_ms_median": 1000 * po,
               "paint_speedup_vs_full_redraw": po / pc,
               "base_renders_during_cached_steps": base_renders, "reslices_during_cached_steps": reslices,
               "full_resolution_contour_ms_median": 1000 * alt, "speedup_vs_full_resolution": alt * len(views) / ours,
               "target_ms": 100.0}
    emit(args, payload, lambda: (
        f"FLE slider step, {len(views)} slice views ({h}x{w} axial), paint + flush included"
        f"{' (main window)' if window is not None else ''}:\n"
        f"  cached overlay path: median {1000 * ours:.1f} ms (max {1000 * max(timings[True]):.1f} ms; target < 100 ms;"
        f" {base_renders} base re-renders, {reslices} reslices)\n"
        f"  previous full-redraw path: median {1000 * old:.1f} ms ({old / ours:.2f}x the cached path)\n"
        f"  of which painting the three views: {1000 * pc:.1f} ms cached vs {1000 * po:.1f} ms full redraw "
        f"({po / pc:.2f}x); the rest is event handling and the window flush\n"
        f"  full-resolution evaluate+contour alone, one view: {1000 * alt:.1f} ms"))
    if window is not None:
        window.close()   # detaches its views
    else:
        for v in views:
            v.detach()
    return 0
