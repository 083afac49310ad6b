"""A hurried walk through the whole workflow (session 6): faults found by using the app out of order, each
with the test that failed before its fix."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_a_simulated_rig_registration_is_labelled_simulated_and_its_other_head_named(walk, tmp_path):
    """Before: Cameras > Register with the simulated rig on an open CT pushed the rig's generated points into
    the registration session as if measured: the registration panel showed no 'SIMULATED', a saved plan said
    ``"simulated": false``, and nothing said the rig films the demo head, not this CT (FRE 3.8 mm on the
    phantom of seed 3, a difference of heads, not a measurement)."""
    from misen_app.core.photogrammetry.rig_demo import patient_pose
    from misen_app.gui.panels.camera_panel import CameraPanel
    from misen_app.phantoms.camera_rig import SimulatedRig

    w, (_lmp, reg, plan) = walk
    cams = CameraPanel(w)
    try:
        cams.rig = SimulatedRig.arc(5, size=(480, 270), seed=0, mesh_mm=1.5)
        cams.rig.set_pose(patient_pose(0))
        cams.use_true_calibration()
        cams.auto_pick()
        assert cams.register() is not None
        sim = getattr(reg.session, "simulation", None)
        assert sim and sim["source"] == "simulated camera rig"
        assert "SIMULATED" in reg.summary.text()
        assert "SIMULATED" in cams.result_label.text() and "demo head phantom, not this CT" in cams.result_label.text()
        # two FREs of one measurement (covariance-weighted here, FLE-weighted in the registration panel): the
        # label says which one the plan and the robot get, with the registration panel's own figure
        assert reg.session.fre_rms_mm is not None
        assert "Sent on (plan, robot): the Registration panel's" in cams.result_label.text()
        assert f"FRE RMS {reg.session.fre_rms_mm:.2f} mm" in cams.result_label.text()
        assert any(lvl == "warning" and "not the open CT" in m for lvl, m in w.notifications)
        plan.add_trajectory("T", entry=[0.0, -20.0, 60.0], target=[0.0, 0.0, 10.0])
        saved = json.loads(plan.save_plan_to(tmp_path / "p.json").read_text())
        assert saved["registration_info"]["simulated"] is True
        assert "SIMULATED" in saved["registration"]["source"]
    finally:
        cams.detach()
        cams.deleteLater()


def _other(head, description="other CT"):
    from misen_app.core.volume import Volume

    vol = head[0]
    return Volume(vol.array[:, :, ::-1].copy(), vol.voxel_to_lps.copy(), metadata={"description": description})


def test_an_opened_or_returning_saved_plan_is_not_unsaved_and_leaves_no_recovery(walk, head, qapp, qtbot, tmp_path,
                                                                               monkeypatch):
    """Before: opening a saved plan (or coming back to its CT) counted as an edit: 1.5 s later an autosave
    newer than the file was written, Quit warned 'a plan ... not saved since the last change', and the next
    session offered 'An unsaved plan for this CT was found' for a plan nobody had changed."""
    from misen_app.core.planning import plan_file

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setattr("misen_app.gui.panels.planning_panel.AUTOSAVE_DELAY_MS", 50)
    w, (_lmp, _reg, plan) = walk
    vol = w.case.volume
    plan.add_trajectory("T1", entry=[20.0, -30.0, 75.0], target=[0.0, 0.0, 10.0])
    saved = plan.save_plan_to(tmp_path / "plan.json")
    assert plan.unsaved_plans() == []
    plan.open_plan(saved)
    qtbot.wait(300)
    assert plan.unsaved_plans() == [] and plan_file.find_recovery(volume=vol) == []
    w.load_volume(_other(head), {})
    w.load_volume(vol, {})
    qtbot.waitUntil(lambda: w.case.plan is not None, timeout=5000)
    qtbot.wait(300)
    assert w.case.plan.names() == ["T1"]
    assert plan.unsaved_plans() == [] and plan_file.find_recovery(volume=vol) == []
    # an edit still counts, and is autosaved
    plan.add_trajectory("T2", entry=[-20.0, -30.0, 75.0], target=[0.0, 0.0, 10.0])
    qtbot.waitUntil(lambda: plan_file.find_recovery(volume=vol) != [], timeout=3000)
    assert plan.unsaved_plans() == [w.case.plan]


def test_restoring_an_autosave_does_not_silently_replace_the_plan_being_made(walk, head, qapp, tmp_path,
                                                                             monkeypatch):
    """Before: the 'unsaved plan found, Restore?' strip stayed up while the user planned anew; Restore then
    replaced the new plan without a word."""
    from misen_app.core.planning import plan_file
    from misen_app.core.planning.plan_file import Plan
    from misen_app.core.planning.trajectory import Trajectory

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    w, (_lmp, _reg, plan) = walk
    vol = w.case.volume
    old = Plan.for_volume(vol)
    old.add(Trajectory("Old", np.array([20.0, -30.0, 75.0]), np.array([0.0, 0.0, 10.0])))
    plan_file.autosave(old)
    assert plan.check_recovery()
    plan.add_trajectory("New", entry=[-20.0, -30.0, 75.0], target=[0.0, 0.0, 10.0])
    plan.restore_recovery()  # a quiet window answers "no" to the question
    assert w.case.plan.names() == ["New"]
    assert any("Restore" in m and "New" in m for _l, m in w.notifications)
    plan.confirm_replace = lambda text: True
    plan.restore_recovery()
    assert w.case.plan.names() == ["Old"]
    assert plan.unsaved_plans()  # the replaced plan is still one Quit asks about (and its autosave stays)


def test_opening_a_ct_averages_the_3d_copy_in_the_loading_job_not_on_the_gui_thread(shared_window, tmp_path,
                                                                                    monkeypatch):
    """Before: the 3D view block-averaged every opened CT on the GUI thread (1.0 s for the 512 x 512 x 425
    demo head, 0.3 s for the GE CT; the window froze), and the first autosave check imported jsonschema
    there (0.4 s)."""
    import threading

    from misen_app.core.volume import Volume
    from misen_app.gui import view3d
    from misen_app.io.dicom_writer import write_ct_series

    arr = np.full((12, 30, 170), -1000.0, np.float32)  # i = 170 > MAX_RENDER_DIM: averaged by 2 along i
    arr[3:9, 8:22, 40:130] = 40.0
    write_ct_series(Volume.from_spacing(arr, spacing_ijk=(1.0, 1.0, 2.0)), tmp_path / "wide",
                    series_description="wide series")
    threads = []
    real = view3d.downsample_volume

    def spy(volume, *a, **k):
        threads.append(threading.current_thread() is threading.main_thread())
        return real(volume, *a, **k)

    monkeypatch.setattr(view3d, "downsample_volume", spy)
    w = shared_window
    job = w.load_path(tmp_path / "wide")
    assert w.wait_for_jobs(60) and job.status == "done", w.notifications
    assert threads == [False]  # once, in the worker
    assert w.view3d._small.dims_ijk == (85, 30, 12)


@pytest.mark.parametrize("size, views_share", [((1024, 700), 0.41), ((1280, 800), 0.45)])
def test_the_window_fits_a_1024x700_screen_and_keeps_full_tab_titles(qapp, size, views_share):
    """Before: the panel tabs' bar (six full titles, no scrolling) forced the window to 1100 px: on a
    1024 x 700 screen its right edge, with the panels, was off the screen. The views keep what
    ``MainWindow._size_docks`` promises: 45 % of the width where the panels' 350 px floor allows (1280 px;
    before, the study browser's real width -- 237 px, not the 215 assumed -- left them 42 %), and at
    1024 px what is left beside the docks' floors: 425 px, 41 % (the test asserted 40 % against a promise of
    45 %; a screenshot at 1024 x 700 shows 425 px)."""
    from PySide6 import QtCore, QtWidgets

    from misen_app.gui.main_window import MainWindow

    w = MainWindow()
    w._quiet = True
    try:
        w.resize(*size)
        w.show()
        for _ in range(20):
            qapp.processEvents()
        assert w.width() <= size[0] and w.minimumSizeHint().width() <= 1024
        bars = [b for b in w.findChildren(QtWidgets.QTabBar) if b.isVisible()]
        assert bars and all(b.elideMode() == QtCore.Qt.TextElideMode.ElideNone for b in bars)
        views = w.centralWidget().width()
        assert views >= views_share * w.width(), (views, w.width())   # the views keep most of the room
        if size[0] == 1024:   # the docks at their floors: the study browser's buttons, the panels' 350 px
            assert w._panel_dock.width() == 350 and w.study_dock.width() == w.study_dock.minimumSizeHint().width()
        # The landmarks panel fits the dock at its floor: its one row of five buttons put the table's
        # coordinates and Undo/Redo behind a horizontal scroll bar at 1024 px (the Cameras and Inspection
        # panels are still wider there, and scroll)
        scroll = w._panel_dock.widget()
        lm = w.panels["landmarks_panel"]
        assert lm.minimumSizeHint().width() <= scroll.viewport().width(), (lm.minimumSizeHint().width(),
                                                                           scroll.viewport().width())
        # ... and the names are not cut to 'R tr...': in the narrow dock Who/When go to the name's tooltip
        from misen_app.gui.panels.landmarks_panel import C_WHO

        fm = lm.table.fontMetrics()
        if size[0] == 1024:
            assert lm.table.isColumnHidden(C_WHO)
            assert lm.table.columnWidth(0) >= fm.horizontalAdvance("R med. canthus"), lm.table.columnWidth(0)
    finally:
        w.close()


def test_the_last_ct_asked_for_is_the_one_shown(shared_window, sphere_volume, tmp_path, monkeypatch):
    """Before: File > Open demo head, then (while it loaded) a folder: the folder opened, then the demo
    finished and replaced it -- the window showed the CT asked for first, without a word."""
    import time

    from misen_app.gui import main_window
    from misen_app.io.dicom_writer import write_ct_series

    write_ct_series(sphere_volume, tmp_path / "first", series_description="first series")
    write_ct_series(sphere_volume, tmp_path / "second", series_description="second series")
    real = main_window._load_job

    def slow_for_first(path, uid):
        fn = real(path, uid)
        if "first" not in str(path):
            return fn

        def slow(progress, cancel):
            out = fn(progress, None)  # finishes whatever the cancel says: its result must still not be shown
            time.sleep(1.0)
            return out

        return slow

    monkeypatch.setattr(main_window, "_load_job", slow_for_first)
    w = shared_window
    w.notifications.clear()
    first = w.load_path(tmp_path / "first")
    second = w.load_path(tmp_path / "second")
    assert w.wait_for_jobs(60)
    assert second.status == "done" and first.status in ("done", "cancelled")
    assert w.case.volume.metadata["source_path"] == str(tmp_path / "second")
    assert "second series" in w.banner.text()
    assert not [m for lvl, m in w.notifications if lvl != "info"]


def test_saving_a_plan_where_it_cannot_be_written_says_so_and_keeps_the_last_good_file(walk, tmp_path, monkeypatch):
    """Before: Save as... into a folder that cannot be written gave 'Unexpected error: FileNotFoundError ...
    /.q.json.1234.tmp' and a crash report, and the plan then pointed at the bad place: the next Save went
    there again (and failed again) instead of to the file saved before."""
    from PySide6 import QtWidgets

    w, (_lmp, _reg, plan) = walk
    plan.add_trajectory("T", entry=[0.0, -20.0, 60.0], target=[0.0, 0.0, 10.0])
    good = plan.save_plan_to(tmp_path / "good.json")
    (tmp_path / "afile").write_text("not a folder")
    bad = tmp_path / "afile" / "plan.json"
    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", lambda *a, **k: (str(bad), ""))
    w.notifications.clear()
    assert plan.save_plan_as_dialog() is None
    errors = [m for lvl, m in w.notifications if lvl == "error"]
    assert len(errors) == 1 and str(bad) in errors[0] and "not saved" in errors[0]
    assert "Unexpected" not in errors[0] and ".tmp" not in errors[0]
    assert plan.plan.saved_path == str(good)
    plan.delete_trajectory("T")
    plan.add_trajectory("U", entry=[0.0, -20.0, 60.0], target=[0.0, 0.0, 10.0])
    assert plan.save_plan() == good
    assert [t["name"] for t in json.loads(good.read_text())["trajectories"]] == ["U"]


def test_a_report_written_where_it_cannot_be_says_which_file_not_a_crash(walk, qtbot, tmp_path, monkeypatch):
    """Before: Export report... into a folder that cannot be written: 'Unexpected error: FileNotFoundError:
    ... /.registration_report.html.1234.x.tmp' and a crash report (the same for every file written from a
    dialog). Then the excepthook took every OSError with a file name for a user error (real bugs hidden);
    now the dialogs that write a file report their own failures, and nothing reaches the hook."""
    from PySide6 import QtCore, QtWidgets

    w, (_lmp, reg, _plan) = walk
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    assert reg.simulate_measurement()
    (tmp_path / "afile").write_text("not a folder")
    bad = tmp_path / "afile" / "report.html"
    shot = tmp_path / "afile" / "shot.png"
    answers = iter([str(bad), str(shot)])
    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", lambda *a, **k: (next(answers), ""))
    button = next(b for b in reg.findChildren(QtWidgets.QPushButton) if b.text().startswith("Export report"))
    before = len(w.notifications)
    with qtbot.captureExceptions() as caught:
        qtbot.mouseClick(button, QtCore.Qt.MouseButton.LeftButton)
        w._screenshot_dialog()
    assert caught == []   # reported where the file was written, not an uncaught exception
    errors = [m for lvl, m in w.notifications[before:] if lvl == "error"]
    assert len(errors) == 2, w.notifications[before:]
    for msg, path in zip(errors, (bad, shot)):
        assert msg.startswith(f"Could not write {path}: ") and ".tmp" not in msg and "Unexpected" not in msg
    assert not (tmp_path / "data" / "crash").exists()   # a user error is not a crash


@pytest.mark.parametrize("width", [180, 240, 500])
def test_slice_view_corner_read_outs_never_overlap_the_edge_letter_or_each_other(qtbot, sphere_volume, width):
    """Before: in the 1024 x 700 window's slice views (~210 px wide) the slice position, the bottom edge
    letter ('P') and 'W 80 L 40' were painted over one another."""
    from misen_app.gui.mpr_view import MprView
    from misen_app.model.case import CaseModel

    case = CaseModel()
    view = MprView(case, "axial")
    qtbot.addWidget(view)
    view.resize(width, 300)
    view.show()
    case.set_volume(sphere_volume)
    qtbot.waitExposed(view)
    view.grab()  # paints
    boxes = view.corner_text_boxes
    assert len(boxes) == 3

    def meet(a, b):
        return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]

    assert not any(meet(boxes[i], boxes[j]) for i in range(3) for j in range(i + 1, 3)), boxes
    assert all(b[1] >= 0 and b[1] + b[3] <= 300 for b in boxes)
    if width >= 500:  # room enough: all on the bottom line as before
        assert boxes[0][1] == pytest.approx(boxes[1][1])
    view.detach()


def test_a_skipped_file_of_the_opened_folder_is_named_with_its_reason(shared_window, sphere_volume, tmp_path):
    """Before: the study browser said '1 file(s) skipped (see log)', and the log names files only by hash."""
    from misen_app.io.dicom_writer import write_ct_series

    folder = tmp_path / "cut"
    write_ct_series(sphere_volume, folder, series_description="cut series")
    victim = sorted(folder.iterdir())[20]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    w = shared_window
    job = w.load_path(folder)
    assert w.wait_for_jobs(60) and job.status == "done", w.notifications
    texts = [w.study_browser.series.item(i).text() for i in range(w.study_browser.series.count())]
    skipped = [t for t in texts if "skipped" in t]
    assert skipped and victim.name in skipped[0] and "truncated" in skipped[0] and "see log" not in skipped[0]


def test_a_trajectory_name_in_3d_is_placed_with_the_marker_labels_not_over_them(shared_window, sphere_volume, qapp):
    """Before: the 3D view drew a trajectory's name as a pyvista point label of its own, outside the label
    layout: 'Kocher right' was written over 'L tragus' (1024 x 700) or 'Kocher right target' (HiDPI)."""
    from misen_app.model.case import LinesLayer, PointsLayer
    from misen_app.model.label_layout import _overlap

    w = shared_window
    w.load_volume(sphere_volume, {})
    end = np.array([12.0, -8.0, 13.0])  # the top of the sphere: marker and trajectory end meet
    w.case.set_layer(PointsLayer(name="walk points", points_lps={"target": end}, display_names={"target": "T target"}))
    w.case.set_layer(LinesLayer(name="walk lines", segments=[("Kocher right", end + [0.0, 0.0, 40.0], end)]))
    try:
        w.view3d.flush()
        w.view3d._relayout_labels()
        placed = dict(w.view3d.label_layout)
        assert set(placed) == {"T target", "Kocher right"}
        assert _overlap(placed["T target"].rect(), placed["Kocher right"].rect()) == 0
    finally:
        w.case.remove_layer("walk points")
        w.case.remove_layer("walk lines")
        qapp.processEvents()


def test_a_validated_landmark_named_by_the_registration_layer_too_keeps_its_status_colour_in_3d(
        shared_window, sphere_volume, qapp):
    """Before: a validated landmark (green) that the registration layer -- added first -- also names was
    labelled once in 3D, in the registration layer's grey: the status colour was lost. The marker's own
    (draggable) layer's label wins."""
    from misen_app.model.case import PointsLayer

    w = shared_window
    w.load_volume(sphere_volume, {})
    p = np.array([12.0, -8.0, 13.0])
    grey, green = (0.6, 0.6, 0.6), (0.1, 0.85, 0.2)
    w.case.set_layer(PointsLayer(name="walk registration", points_lps={"right_tragus": p}, colors={"right_tragus": grey},
                                 display_names={"right_tragus": "R tragus"}))
    w.view3d.flush()   # the registration layer drawn first, then the landmark is validated (its layer re-set)
    w.case.set_layer(PointsLayer(name="walk landmarks", points_lps={"right_tragus": p + 0.2},
                                 colors={"right_tragus": green}, draggable=True,
                                 display_names={"right_tragus": "R tragus"}))
    try:
        w.view3d.flush()
        w.view3d._relayout_labels()
        assert [t for t, _pl in w.view3d.label_layout] == ["R tragus"]   # once
        (actor,) = [a for a in w.view3d._label_actors if hasattr(a, "GetInput") and a.GetInput() == "R tragus"]
        assert actor.GetTextProperty().GetColor() == pytest.approx(green)
    finally:
        w.case.remove_layer("walk registration")
        w.case.remove_layer("walk landmarks")
        qapp.processEvents()
