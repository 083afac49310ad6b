"""Main window: linked views, window/level, presets, read-out, jobs (progress, cancel, errors), loading."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest
from PySide6 import QtCore, QtGui, QtWidgets

from misen_app.model.case import WINDOW_PRESETS
from misen_app.pipelines.progress import check_cancel

from .conftest import SPHERE_CENTER_LPS, SPHERE_HU

pytestmark = pytest.mark.gui


def _click(qtbot, view, point_lps, button=QtCore.Qt.MouseButton.LeftButton):
    q = view.lps_to_widget(point_lps)
    qtbot.mouseClick(view, button, pos=QtCore.QPoint(round(q.x()), round(q.y())))


def _pixel_gray(view, point_lps) -> int:
    img = view.grab().toImage()
    q = view.lps_to_widget(point_lps)
    return QtGui.qGray(img.pixel(round(q.x()), round(q.y())))


def test_window_has_the_panel_api(window):
    assert set(window.mpr_views) == {"axial", "coronal", "sagittal"}
    assert window.view3d.plotter is not None
    for name in ("run_job", "add_menu_action", "notify", "load_path", "load_volume"):
        assert callable(getattr(window, name))
    fired = []
    act = window.add_menu_action("Tools", "Do it", lambda: fired.append(1))
    act.trigger()
    assert fired == [1]
    assert "Tools" in [a.text().replace("&", "") for a in window.menuBar().actions()]


def test_click_moves_cursor_and_the_other_views_follow(qtbot, window):
    axial = window.mpr_views["axial"]
    target = SPHERE_CENTER_LPS.copy()
    target[2] = window.case.cursor_lps[2]  # a point in the current axial plane
    _click(qtbot, axial, target)
    # the click lands on a pixel: within half a screen pixel (in mm) of the target
    tol = 1.0 / axial._scale() + 1e-6
    np.testing.assert_allclose(window.case.cursor_lps[:2], target[:2], atol=tol)
    cor, sag = window.mpr_views["coronal"], window.mpr_views["sagittal"]
    assert cor.plane.origin_lps[1] == pytest.approx(window.case.cursor_lps[1], abs=1e-9)
    assert sag.plane.origin_lps[0] == pytest.approx(window.case.cursor_lps[0], abs=1e-9)
    # the coronal view now cuts the sphere (its plane passes within 1 mm of the centre)
    assert abs(np.dot(cor.plane.origin_lps - SPHERE_CENTER_LPS, cor.plane.normal_lps)) <= tol
    # clicking in the coronal view at the sphere centre moves the axial slice to the sphere's z
    _click(qtbot, cor, SPHERE_CENTER_LPS)
    assert window.case.cursor_lps[2] == pytest.approx(SPHERE_CENTER_LPS[2], abs=1.0 / cor._scale() + 1e-6)
    assert np.nanmax(axial.slice_image()) == pytest.approx(SPHERE_HU, abs=1.0)


def test_wheel_scrolls_one_voxel_and_stops_at_the_edge(qtbot, window):
    axial = window.mpr_views["axial"]
    z0 = window.case.cursor_lps[2]
    axial.scroll(1)
    assert window.case.cursor_lps[2] == pytest.approx(z0 + 1.5, abs=1e-9)  # slice spacing 1.5 mm, up = S
    axial.scroll(-3)
    assert window.case.cursor_lps[2] == pytest.approx(z0 - 3.0, abs=1e-9)
    axial.scroll(1000)
    top = window.case.volume.bounds_lps()[1][2]
    assert window.case.cursor_lps[2] == pytest.approx(top, abs=1e-9)
    # a real wheel event goes through the same path
    before = window.case.cursor_lps.copy()
    ev = QtGui.QWheelEvent(QtCore.QPointF(50, 50), axial.mapToGlobal(QtCore.QPointF(50, 50)), QtCore.QPoint(),
                           QtCore.QPoint(0, -120), QtCore.Qt.MouseButton.NoButton, QtCore.Qt.KeyboardModifier.NoModifier,
                           QtCore.Qt.ScrollPhase.NoScrollPhase, False)
    QtWidgets.QApplication.sendEvent(axial, ev)
    assert window.case.cursor_lps[2] == pytest.approx(before[2] - 1.5, abs=1e-9)
    sag = window.mpr_views["sagittal"]
    x0 = window.case.cursor_lps[0]
    sag.scroll(2)
    assert window.case.cursor_lps[0] == pytest.approx(x0 + 2.0, abs=1e-9)  # sagittal wheel up = to the left


def test_window_level_presets_change_rendered_pixels(qtbot, window):
    window.case.set_cursor(SPHERE_CENTER_LPS)
    axial = window.mpr_views["axial"]
    water = SPHERE_CENTER_LPS + np.array([-20.0, 15.0, 0.0])  # off the crosshair lines
    window.preset_actions["brain"].trigger()
    assert (window.case.window, window.case.level) == WINDOW_PRESETS["brain"]
    assert window.preset_actions["brain"].isChecked()
    assert _pixel_gray(axial, SPHERE_CENTER_LPS) == 255     # 1000 HU above W80/L40
    assert _pixel_gray(axial, water) <= 2                   # 0 HU at the window's bottom (0)
    window.preset_actions["bone"].trigger()
    w, l = WINDOW_PRESETS["bone"]
    expect_sphere = (SPHERE_HU - (l - w / 2)) / w * 255
    expect_water = (0.0 - (l - w / 2)) / w * 255
    assert _pixel_gray(axial, SPHERE_CENTER_LPS) == pytest.approx(expect_sphere, abs=3)
    assert _pixel_gray(axial, water) == pytest.approx(expect_water, abs=3)
    assert not window.preset_actions["brain"].isChecked()


def test_right_drag_adjusts_window_and_level(qtbot, window):
    axial = window.mpr_views["axial"]
    window.case.set_window_level(400, 40)
    start = QtCore.QPointF(100, 100)
    B, M = QtCore.Qt.MouseButton, QtCore.Qt.KeyboardModifier
    T = QtCore.QEvent.Type

    def send(kind, pos, button, buttons):
        ev = QtGui.QMouseEvent(kind, pos, axial.mapToGlobal(pos), button, buttons, M.NoModifier)
        QtWidgets.QApplication.sendEvent(axial, ev)

    send(T.MouseButtonPress, start, B.RightButton, B.RightButton)
    send(T.MouseMove, start + QtCore.QPointF(50, -20), B.NoButton, B.RightButton)
    send(T.MouseButtonRelease, start + QtCore.QPointF(50, -20), B.RightButton, B.NoButton)
    assert window.case.window > 400    # drag right widens
    assert window.case.level > 40      # drag up raises the level
    assert not any(a.isChecked() for a in window.preset_actions.values())


def test_hu_readout_at_a_known_point(qtbot, window):
    axial = window.mpr_views["axial"]
    window.case.set_cursor(SPHERE_CENTER_LPS)
    info = axial.readout(SPHERE_CENTER_LPS)
    assert info["hu"] == pytest.approx(SPHERE_HU, abs=1e-3)
    assert "HU 1000" in info["text"]
    assert "LPS (12.0, -8.0, 6.0)" in info["text"]
    # hovering updates the status bar read-out
    q = axial.lps_to_widget(SPHERE_CENTER_LPS)
    qtbot.mouseMove(axial, QtCore.QPoint(round(q.x()), round(q.y())))
    qtbot.waitUntil(lambda: "HU 1000" in window.readout.text(), timeout=2000)
    outside = axial.readout(window.case.volume.bounds_lps()[1] + 30)
    assert np.isnan(outside["hu"]) and "HU —" in outside["text"]


def test_orientation_labels_follow_radiological_convention(window):
    assert window.mpr_views["axial"].edge_labels() == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
    assert window.mpr_views["coronal"].edge_labels() == {"left": "R", "right": "L", "top": "S", "bottom": "I"}
    assert window.mpr_views["sagittal"].edge_labels() == {"left": "A", "right": "P", "top": "S", "bottom": "I"}
    # patient left (+x) is on the screen's right in axial; anterior (-y) is up
    axial = window.mpr_views["axial"]
    c = window.case.cursor_lps
    assert axial.lps_to_widget(c + [10, 0, 0]).x() > axial.lps_to_widget(c).x()
    assert axial.lps_to_widget(c + [0, -10, 0]).y() < axial.lps_to_widget(c).y()
    # head up in coronal and sagittal; face to the left in sagittal
    for name in ("coronal", "sagittal"):
        v = window.mpr_views[name]
        assert v.lps_to_widget(c + [0, 0, 10]).y() < v.lps_to_widget(c).y()
    sag = window.mpr_views["sagittal"]
    assert sag.lps_to_widget(c + [0, -10, 0]).x() < sag.lps_to_widget(c).x()


def test_run_job_progress_done_and_error_on_gui_thread(qtbot, window):
    seen = {}
    gui_thread = threading.current_thread()

    def fn(progress, cancel):
        for i in range(5):
            progress(i / 5, f"step {i}")
            time.sleep(0.01)
        return 42

    def done(result):
        seen["result"] = result
        seen["thread"] = threading.current_thread()

    # a loaded 2-core machine: wait for conditions (generously), never for a fixed time; other jobs of the
    # shared window (the 3D isosurface) may share the pool and the notification list meanwhile
    job = window.run_job("counting", fn, done)
    assert window.progress_bar.isVisible() or job.status == "done"
    qtbot.waitUntil(lambda: not job.running, timeout=60000)
    assert job.status == "done" and seen == {"result": 42, "thread": gui_thread}
    assert window.wait_for_jobs(60)
    qtbot.waitUntil(lambda: not window.progress_bar.isVisible(), timeout=10000)

    def boom(progress, cancel):
        raise RuntimeError("exploded on purpose")

    failing = window.run_job("failing job", boom, lambda r: None)
    qtbot.waitUntil(lambda: not failing.running, timeout=60000)
    assert failing.status == "failed"
    errors = [m for lvl, m in window.notifications if lvl == "error"]
    assert errors and "exploded on purpose" in errors[-1]


def test_cancel_button_cancels_a_job(qtbot, window):
    started = threading.Event()

    def slow(progress, cancel):
        started.set()
        for _ in range(2000):
            check_cancel(cancel)
            time.sleep(0.005)
        return "finished"

    job = window.run_job("slow job", slow, lambda r: None)
    assert started.wait(5)
    qtbot.waitUntil(window.cancel_button.isVisible, timeout=2000)
    qtbot.mouseClick(window.cancel_button, QtCore.Qt.MouseButton.LeftButton)
    assert window.wait_for_jobs(10)
    assert job.status == "cancelled"
    assert ("info", "slow job: cancelled") in window.notifications
    assert not window.cancel_button.isVisible()


def test_cancel_a_load(qtbot, window, monkeypatch, tmp_path):
    from misen_app.io import loader

    real_scan = loader.scan_path

    def slow_scan(path, progress=None, cancel=None):
        for _ in range(1000):  # a long scan that honours cancel
            check_cancel(cancel)
            time.sleep(0.005)
        return real_scan(path, progress, cancel)

    monkeypatch.setattr(loader, "scan_path", slow_scan)
    old_volume = window.case.volume
    job = window.load_path(tmp_path)
    qtbot.wait(50)
    window.cancel_jobs()
    assert window.wait_for_jobs(10)
    assert job.status == "cancelled"
    assert window.case.volume is old_volume


def test_loading_a_bad_file_names_the_file(qtbot, window, tmp_path):
    bad = tmp_path / "broken_scan.dcm"
    bad.write_bytes(b"this is not DICOM at all" * 10)
    old_volume = window.case.volume
    job = window.load_path(bad)
    assert window.wait_for_jobs(30)
    assert job.status == "failed"
    level, message = window.notifications[-1]
    assert level == "error"
    assert "broken_scan.dcm" in message
    assert window.case.volume is old_volume
    missing = tmp_path / "no_such_folder"
    window.load_path(missing)
    assert window.wait_for_jobs(30)
    assert "no_such_folder" in window.notifications[-1][1]


def test_load_a_dicom_series_off_the_gui_thread(qtbot, window, sphere_volume, tmp_path):
    from misen_app.io.dicom_writer import write_ct_series

    write_ct_series(sphere_volume, tmp_path / "series", series_description="sphere series",
                    patient_name="TEST^SPHERE")
    job = window.load_path(tmp_path / "series")
    assert window.wait_for_jobs(60)
    assert job.status == "done", window.notifications
    vol = window.case.volume
    assert vol is not sphere_volume
    # the loaded volume has the same LPS geometry: the sphere centre reads 1000 HU
    axial = window.mpr_views["axial"]
    assert axial.hu_at(SPHERE_CENTER_LPS) == pytest.approx(SPHERE_HU, abs=2)
    assert window.study_browser.series.count() >= 1
    # the study browser lists the imported series from the study index, with a thumbnail
    items = [window.study_browser.studies.item(i) for i in range(window.study_browser.studies.count())]
    mine = [it for it in items if "sphere series" in it.text()]
    assert mine and "40 slices" in mine[0].text() and not mine[0].icon().isNull()


def test_excepthook_goes_to_the_notifier(qtbot, window, monkeypatch):
    from misen_app.gui import errors

    # the hooks chain to the previous ones (pytest-qt's capture here): the exception is captured, not lost
    with qtbot.captureExceptions() as captured:
        errors.install_excepthooks(window.notify)
        try:
            raise ValueError("stray error for the hook")
        except ValueError:
            sys.excepthook(*sys.exc_info())
    assert [str(e[1]) for e in captured] == ["stray error for the hook"]
    qtbot.waitUntil(lambda: any("stray error for the hook" in m for _, m in window.notifications), timeout=2000)

    seen = []
    monkeypatch.setitem(errors._state, "previous_threading", lambda args: seen.append(args.exc_value))
    t = threading.Thread(target=lambda: (_ for _ in ()).throw(KeyError("thread trouble")))
    t.start()
    t.join()
    qtbot.waitUntil(lambda: any("thread trouble" in m for _, m in window.notifications), timeout=2000)
    assert len(seen) == 1 and isinstance(seen[0], KeyError)


def test_panel_failures_are_reported_not_fatal(qtbot, monkeypatch, tmp_path):
    import misen_app.gui.panels as panels
    from misen_app.gui.main_window import MainWindow

    mod = tmp_path / "misen_test_broken_panel.py"
    mod.write_text("def create_panel(window):\n    raise RuntimeError('panel is broken')\n")
    good = tmp_path / "misen_test_good_panel.py"
    good.write_text("from PySide6 import QtWidgets\n"
                    "def create_panel(window):\n"
                    "    w = QtWidgets.QLabel('hello')\n"
                    "    w.panel_title = 'Good panel'\n"
                    "    return w\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(panels, "PANEL_MODULES", ["misen_test_good_panel", "misen_test_broken_panel",
                                                  "misen_app.gui.panels.no_such_panel"])
    w = MainWindow(load_panels=True)
    qtbot.addWidget(w)
    assert "misen_test_good_panel" in w.panels
    assert "panel is broken" in w.panel_errors["misen_test_broken_panel"]
    assert w.panel_errors["no_such_panel"] == "not installed"
    assert "panel is broken" in w.statusBar().currentMessage()
    docks = [d.windowTitle() for d in w.findChildren(QtWidgets.QDockWidget)]
    assert "Good panel" in docks
    w.close()


def test_screenshot_command_writes_the_whole_window(qtbot, sphere_volume, tmp_path):
    import argparse

    from misen_app.cli.gui_cmds import run_gui
    from misen_app.io.dicom_writer import write_ct_series

    write_ct_series(sphere_volume, tmp_path / "series")
    out = tmp_path / "gui.png"
    code = run_gui(argparse.Namespace(path=str(tmp_path / "series"), screenshot=str(out), quit_after=None,
                                      series=None, width=1000, height=700, no_panels=True, json=False))
    assert code == 0
    img = QtGui.QImage(str(out))
    assert (img.width(), img.height()) == (1000, 700)
    # the 3D view (top right quadrant) is not blank: the phantom's surface is rendered there
    colours = {img.pixel(x, y) for x in range(620, 980, 5) for y in range(80, 330, 5)}
    assert len(colours) > 20
    # the axial view (top left) shows the image: grey levels of the CT
    grays = {QtGui.qGray(img.pixel(x, y)) for x in range(80, 400, 4) for y in range(80, 330, 4)}
    assert len(grays) > 5


def test_series_picker_lists_every_series_and_loads_the_chosen_one(qtbot, window, sphere_volume, tmp_path):
    from misen_app.core.volume import Volume
    from misen_app.io.dicom_writer import write_ct_series

    small = Volume(sphere_volume.array[::2].copy(), sphere_volume.voxel_to_lps @ np.diag([1, 1, 2, 1]))
    write_ct_series(sphere_volume, tmp_path / "study" / "a", series_description="thin", series_number=1)
    write_ct_series(small, tmp_path / "study" / "b", series_description="thick", series_number=2)
    window.load_path(tmp_path / "study")
    assert window.wait_for_jobs(60)
    assert window.case.volume.shape[0] == 40  # the largest series first
    picker = window.study_browser.series
    texts = [picker.item(i).text() for i in range(picker.count())]
    assert any("thin" in t and "40 slices" in t for t in texts)
    assert any("thick" in t and "20 slices" in t for t in texts)
    thick = next(picker.item(i) for i in range(picker.count()) if "thick" in picker.item(i).text())
    picker.setCurrentItem(thick)
    qtbot.mouseClick(window.study_browser.load_series_button, QtCore.Qt.MouseButton.LeftButton)
    assert window.wait_for_jobs(60)
    assert window.case.volume.shape[0] == 20
    assert window.mpr_views["axial"].hu_at(SPHERE_CENTER_LPS) > 500


def test_vtk_output_goes_to_logging(window, caplog):
    import logging

    import vtk

    with caplog.at_level(logging.WARNING):
        vtk.vtkOutputWindow.GetInstance().DisplayErrorText("synthetic VTK error for the log")
    assert any("synthetic VTK error for the log" in r.getMessage() and r.levelno >= logging.WARNING
               for r in caplog.records)


def test_load_a_nifti_file(qtbot, window, sphere_volume, tmp_path):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(sphere_volume.array)
    img.SetSpacing(tuple(float(s) for s in sphere_volume.spacing))
    img.SetOrigin(tuple(float(o) for o in sphere_volume.origin_lps))
    img.SetDirection(tuple(float(d) for d in sphere_volume.direction.ravel()))
    path = tmp_path / "sphere.nii.gz"
    sitk.WriteImage(img, str(path))
    job = window.load_path(path)
    assert window.wait_for_jobs(30)
    assert job.status == "done", window.notifications
    assert window.case.volume is not sphere_volume
    assert window.mpr_views["axial"].hu_at(SPHERE_CENTER_LPS) == pytest.approx(SPHERE_HU, abs=1)
