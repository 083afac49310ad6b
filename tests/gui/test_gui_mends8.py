"""Session 8 GUI mends: the plan file's registration is shown and confirmed before it goes to the robot, a
verdict is shown as current only while it can count, refusals in the GUI name buttons (not commands), and
every "at cursor" action needs a clicked point."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.model.gating import StepState


# ----------------------------------------------------------------------------------------------- helpers
@pytest.fixture
def planning(shared_window, head, qapp):
    from .helpers import close_panels, open_with_panels

    vol, lm, _ = head
    panels = open_with_panels(shared_window, qapp, vol, lm)
    yield shared_window, panels
    close_panels(shared_window, qapp, panels)


def _plan_file_with_registration(plan_panel, tmp_path, volume_block=None, simulated=True):
    """A plan of the open CT whose file carries a registration (none made in this session)."""
    from misen_app.core.planning.patient_space import PlanRegistration
    from misen_app.core.planning.plan_file import Plan, save_plan

    case = plan_panel.case
    plan = Plan.for_volume(case.volume)
    from misen_app.core.planning.trajectory import Trajectory

    plan.add(Trajectory("T", np.array([-60.0, 0.0, 40.0]), np.array([-10.0, 0.0, 10.0])))
    m = np.eye(4)
    m[:3, 3] = [100.0, 200.0, 300.0]
    plan.registration = PlanRegistration(m, np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0.0]]), 1.0, 0.8,
                                         source="registration panel" + (" (SIMULATED patient points)" if simulated
                                                                         else ""))
    plan.registration_info = {"simulated": simulated, "recorded_at": "2026-11-02T09:15:00+00:00",
                              "volume": volume_block or case.volume_identity.to_dict()}
    path = save_plan(plan, tmp_path / "with_reg.json")
    return path


def _fake_send(monkeypatch):
    from misen_app.core.planning import igtl

    sent = []

    def fake(p, *a, **kw):
        sent.append((p, kw))
        return igtl.SendReport("127.0.0.1", 18944, ("TRANSFORM:CTToPatient", "POINT:Plan", "STRING:PlanInfo"), 2,
                               kw.get("frame", "ct"), "LPS", tuple(igtl.plan_cautions(p)))

    monkeypatch.setattr(igtl, "send_plan", fake)
    return sent


# ----------------------------------------------------------------------------------------------- 1. send
def test_sending_with_no_registration_of_this_session_shows_the_plan_files_one_and_asks(planning, tmp_path,
                                                                                        monkeypatch):
    """Before: with no registration made in the Registration panel, 'Send to robot' sent the plan file's
    registration (its CTToPatient transform) without a word: nobody saw which one, of which CT, when, or
    that its patient points were simulated."""
    from .helpers import landmark_result

    w, (lmp, reg, plan) = planning
    assert reg.session.ct_to_patient is None   # nothing registered in this session
    plan.open_plan(_plan_file_with_registration(plan, tmp_path))
    sent = _fake_send(monkeypatch)
    plan.frame.setCurrentText("ct")
    before = len(w.notifications)
    assert plan.send_to_robot() is None and not sent   # a quiet window answers "no"
    (msg,) = [m for _l, m in w.notifications[before:]]
    assert msg.startswith("Not sent") and "stored in the plan file" in msg and "2026-11-02" in msg
    asked = []
    monkeypatch.setattr(plan, "confirm_send_file_registration", lambda text: asked.append(text) or True)
    job = plan.send_to_robot()
    assert job is not None and w.wait_for_jobs(30) and len(sent) == 1
    (text,) = asked
    sha = w.case.volume_identity.sha256[:10]
    assert f"voxel hash {sha}" in text and "2026-11-02T09:15" in text and "SIMULATED" in text
    assert "FRE 0.80 mm" in text
    # a registration made in this session is the one sent, without this question
    asked.clear()
    lmp.set_result(landmark_result({k: np.asarray(v, float)
                                    for k, v in w.case.extras["ground_truth"]["landmarks"].items()}))
    w.case.landmarks.validate_all()
    assert reg.simulate_measurement()
    assert plan.send_to_robot() is not None and w.wait_for_jobs(30)
    assert not asked and len(sent) == 2
    info = sent[-1][0].registration_info
    assert info["volume"]["sha256"] == w.case.volume_identity.sha256 and info["recorded_at"]


def test_a_plan_files_registration_of_another_ct_is_refused_even_if_confirmed(planning, tmp_path, monkeypatch):
    w, (_lmp, _reg, plan) = planning
    other = dict(w.case.volume_identity.to_dict(), sha256="ab" * 32, series_uid="1.2.3.999", description="other")
    plan.open_plan(_plan_file_with_registration(plan, tmp_path, volume_block=other, simulated=False))
    sent = _fake_send(monkeypatch)
    monkeypatch.setattr(plan, "confirm_send_file_registration", lambda text: True, raising=False)
    before = len(w.notifications)
    assert plan.send_to_robot() is None and not sent
    (level, msg), = w.notifications[before:]
    assert level == "error" and "another CT" in msg and "'other'" in msg


# ----------------------------------------------------------------------------------------------- 2, 3. inspection
@pytest.fixture
def pane(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from misen_app.gui.panels.inspection_panel import InspectionPanel

    p = InspectionPanel(None)
    qtbot.addWidget(p)
    p.resize(520, 900)
    p.show()
    cam = p.use_simulated_camera()
    yield p
    p.shutdown()
    cam.stop()


def _inspect(qtbot, panel, action, complete, seed=3):
    panel.live_check.setChecked(False)
    qtbot.waitUntil(lambda: not panel._busy, timeout=20000)
    panel.show_scene(action, complete, level=0, seed=seed)
    idx = panel.source.read_latest().index if panel.source.read_latest() else -1
    qtbot.waitUntil(lambda: panel.source.read_latest() is not None and panel.source.read_latest().index > idx + 1,
                    timeout=5000)
    assert panel.inspect_latest(force=True)
    qtbot.waitUntil(lambda: not panel._busy, timeout=20000)
    assert panel.last_verdict is not None and panel.last_verdict.action == action, panel.last_error
    return panel.last_verdict


def test_a_complete_verdict_is_shown_as_current_only_while_it_can_count(qtbot, pane, qapp):
    """Before: a COMPLETE verdict stood in green while its step still ran (it shows the action before the
    robot's end), and after its step was confirmed it stayed up while the next step ran, as if current."""
    m = pane.machine
    assert pane.start_current()
    v = _inspect(qtbot, pane, "incision", True)
    assert v.complete and pane.verdict_standing()[0] == "preview"
    assert pane.verdict_label.text().startswith("Preview (does not count)")
    assert "#808080" in pane.verdict_label.styleSheet() and "still running" in pane.reason_label.text()
    assert not pane.vision_button.isEnabled()
    assert pane.finish_current()
    # the preview's frame predates 'Robot: done': cleared, not turned into a current verdict
    assert pane.last_verdict is None and pane.verdict_label.text() == "Verdict: –"
    _inspect(qtbot, pane, "incision", True)
    assert pane.verdict_standing()[0] == "current" and pane.verdict_label.text().startswith("Skin incision: COMPLETE")
    assert pane.vision_button.isEnabled()
    assert pane.report_vision()
    pane.encoder_check.setChecked(True)
    assert pane.report_robot_sensors()
    qapp.processEvents()
    assert m.step("incision").state is StepState.CONFIRMED
    assert pane.last_verdict is None and "COMPLETE" not in pane.verdict_label.text()
    assert "incision is confirmed" in pane.reason_label.text()
    assert pane.start_current() and m.step("retraction").state is StepState.RUNNING
    assert "COMPLETE" not in pane.verdict_label.text()


def test_one_table_rebuild_per_transition_and_the_refusal_is_state_not_label_text(qtbot, pane, qapp):
    """Before: each transition rebuilt the steps table twice or more (in ``_guard``, then once per 'changed'
    record of the machine), and whether a refusal was shown was read back from the label's text."""
    calls = []
    real = pane.steps_table.setItem
    pane.steps_table.setItem = lambda *a: calls.append(a) or real(*a)
    qapp.processEvents()
    calls.clear()
    cells = pane.steps_table.rowCount() * pane.steps_table.columnCount()
    for step in (pane.start_current, pane.finish_current):
        assert step()
        for _ in range(3):
            qapp.processEvents()
        assert len(calls) == cells, (step.__name__, len(calls) // cells)
        calls.clear()
    # a refusal (drilling cannot start before incision and retraction are confirmed)
    assert pane.refusal is None
    assert not pane._guard(pane.machine.start, "drilling")
    assert pane.refusal and "cannot start drilling" in pane.refusal
    assert pane.gating_label.text() == f"Refused: {pane.refusal}"
    pane._say("incision inspected")
    assert pane.refusal is None


def test_refusals_in_the_gui_name_buttons_and_in_the_cli_commands(shared_window, sphere_volume, qapp, tmp_path,
                                                                  monkeypatch):
    """Before: the pane showed "(`misen gate ... --volume CT`)" and "`misen gate finish`" to a GUI user."""
    from misen_app.core.volume import Volume
    from misen_app.gui.panels.inspection_panel import InspectionPanel
    from misen_app.model.gating import GatingError, GatingMachine

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    w = shared_window
    w.load_volume(sphere_volume, {})
    p = InspectionPanel(w)
    try:
        assert p.start_current()   # binds the procedure to the sphere CT
        other = Volume(sphere_volume.array[::-1].copy(), sphere_volume.voxel_to_lps.copy(),
                       metadata={"description": "other CT"})
        w.load_volume(other, {})
        qapp.processEvents()
        why = p.case_mismatch()
        assert why and "'New procedure…'" in why and "misen" not in why and "`" not in why
        assert not p.finish_current()
        assert p.refusal and "misen" not in p.refusal and "'New procedure…'" in p.refusal
        cli = p.machine.case_refusal()
        assert "`misen gate new`" in cli and cli.gui_text == why
    finally:
        p.shutdown()
        p.deleteLater()
        w.load_volume(sphere_volume, {})
    # an interrupted step: the GUI says 'Robot: done', the CLI `misen gate finish`
    m = GatingMachine(("vision", "encoder"))
    m.start("incision")
    m.resume()
    with pytest.raises(GatingError) as err:
        m.report("incision", "encoder", True)
    assert "'Robot: done', or Abort" in err.value.gui_text and "misen" not in err.value.gui_text
    assert "`misen gate finish`" in str(err.value)


def test_kocher_refusal_in_the_panel_has_no_command_line_option(planning):
    from .helpers import landmark_result

    w, (lmp, _reg, plan) = planning
    lm = {k: np.asarray(v, float) for k, v in w.case.extras["ground_truth"]["landmarks"].items()}
    lmp.set_result(landmark_result(lm, flagged=("left_tragus",)))
    assert plan.run_kocher("right") is None
    note = plan.preset_note.text()
    assert "refused" in note and "left_tragus" in note
    assert "--allow-unvalidated" not in note and "Plan anyway" in note


# ----------------------------------------------------------------------------------------------- 4. cursor
def test_every_at_cursor_action_of_the_planning_panel_needs_a_clicked_point(planning, qtbot, qapp):
    """Before: Entry/Target = cursor, Suture point = cursor and Haematoma at cursor took the crosshair
    wherever the app had put it (the middle of the CT); only the landmarks panel's Place at cursor asked for a
    click. Now one rule (``CaseModel.take_picked_cursor``) serves all of them."""
    w, (_lmp, _reg, plan) = planning
    w.case.set_cursor(w.case.volume.center_lps())   # the app's doing: nobody clicked
    before = len(w.notifications)
    assert not plan.set_point_from_cursor("target") and plan.plan is None
    assert "click the spot of the target in a slice view first" in w.notifications[-1][1]
    assert not plan.add_suture_point() and plan.run_haematoma() is None
    assert len(w.notifications) - before == 3 and not any(j.title == "Haematoma trajectory" for j in w.jobs)
    view = w.mpr_views["axial"]
    view.show()
    qtbot.waitExposed(view)
    from PySide6 import QtCore

    at = QtCore.QPoint(view.width() // 2 + 12, view.height() // 2 - 8)
    qtbot.mouseClick(view, QtCore.Qt.MouseButton.LeftButton, pos=at)
    qapp.processEvents()
    clicked = w.case.cursor_lps.copy()
    assert plan.set_point_from_cursor("target")
    np.testing.assert_allclose(plan.current_trajectory().target_lps, clicked)
    # the click is used up: the entry needs its own (else entry = target, a slip)
    assert not plan.set_point_from_cursor("entry")
    assert "the last click placed one already" in w.notifications[-1][1]
    w.case.set_cursor(clicked + [0.0, 30.0, 40.0], picked=True)
    assert plan.set_point_from_cursor("entry")
    np.testing.assert_allclose(plan.current_trajectory().entry_lps, clicked + [0.0, 30.0, 40.0])
    w.case.set_cursor(clicked + [0.0, 0.0, 50.0], picked=True)
    assert plan.add_suture_point() and len(plan.plan.coronal_suture_lps) == 1


# ----------------------------------------------------------------------------------------------- 5. dock
def _drag_dock_edge(w, qapp, dx: int) -> None:
    """Drag the separator between the views and the panel dock by ``dx`` px, as a user does."""
    from PySide6 import QtCore, QtTest

    dock = w._dock_width.visible_dock()
    x = (w.centralWidget().geometry().right() + dock.geometry().left()) // 2
    y = dock.geometry().center().y()
    QtTest.QTest.mousePress(w, QtCore.Qt.MouseButton.LeftButton, QtCore.Qt.KeyboardModifier.NoModifier,
                            QtCore.QPoint(x, y))
    for i in range(1, 6):
        QtTest.QTest.mouseMove(w, QtCore.QPoint(x + dx * i // 5, y))
        qapp.processEvents()
    QtTest.QTest.mouseRelease(w, QtCore.Qt.MouseButton.LeftButton, QtCore.Qt.KeyboardModifier.NoModifier,
                              QtCore.QPoint(x + dx, y))
    for _ in range(5):
        qapp.processEvents()


def test_inspection_and_cameras_fit_the_narrow_dock_and_a_dragged_dock_width_is_kept(qapp, qtbot):
    """Before: at 1024 x 700 the Inspection (509 px) and Cameras (404 px) panels were wider than the 350 px
    dock and scrolled sideways; and any resize of the window widened the dock back to the app's width, so a
    width the user had dragged was lost."""
    from misen_app.gui.main_window import MainWindow

    w = MainWindow()
    w._quiet = True
    try:
        w.resize(1024, 700)
        w.show()
        for _ in range(20):
            qapp.processEvents()
        docks = {d.objectName(): d for d in w._dock_width.docks}
        for short in ("inspection_panel", "camera_panel"):
            dock = docks[f"panel_{short}"]
            dock.raise_()
            for _ in range(5):
                qapp.processEvents()
            scroll, panel = dock.widget(), w.panels[short]
            qtbot.waitUntil(lambda: dock.width() == 350, timeout=10000)
            assert panel.minimumSizeHint().width() <= scroll.viewport().width(), (short, panel.minimumSizeHint())
            assert not scroll.horizontalScrollBar().isVisible(), short
        cams = w.panels["camera_panel"]
        from misen_app.gui.panels.camera_panel import C_REPROJ, C_SIGMA

        assert cams.table.isColumnHidden(C_SIGMA) and cams.table.isColumnHidden(C_REPROJ)
        assert "σ" in cams.table.item(0, 0).toolTip() or cams.table.item(0, 0).toolTip() == "right_tragus"
        # the user narrows the dock (more room for the views); a resize of the window keeps that width
        _drag_dock_edge(w, qapp, 60)
        narrowed = w._dock_width.visible_dock().width()
        assert narrowed < 350 - 30 and w._dock_width.user_width == narrowed
        for size in ((1100, 720), (1024, 700), (1300, 800)):
            w.resize(*size)
            for _ in range(10):
                qapp.processEvents()
            assert abs(w._dock_width.visible_dock().width() - narrowed) <= 4, (size, w._dock_width.visible_dock().width())
    finally:
        w.close()


# ----------------------------------------------------------------------------------------------- 6. status bar
def test_a_long_status_message_is_elided_before_the_read_out_and_kept_whole(shared_window, qapp, qtbot):
    """Before: Qt painted a long message in the room left of the cursor read-out and cut it there (a refusal
    lost its end -- what to do -- behind 'Cursor LPS ...')."""
    w = shared_window
    w.resize(1024, 700)
    try:
        for _ in range(5):
            qapp.processEvents()
        long = ("Not sent: the registration in the plan was made on another CT ('other', series …000000000999, "
                "voxel hash abababab) than the open one: voxel values differ. Register on this CT first.")
        w.notify(long, "warning")
        qapp.processEvents()
        bar = w.statusBar()
        label = bar.message_label
        assert bar.currentMessage() == "Warning: " + long
        assert label.toolTip() == "Warning: " + long and label.is_elided() and label.text().endswith("…")
        right = label.mapTo(w, label.rect().topRight()).x()
        assert right < w.readout.mapTo(w, w.readout.rect().topLeft()).x()
        assert label.fontMetrics().horizontalAdvance(label.text()) <= label.width()
        dialog = bar.show_log()
        assert long in bar._log_view.toPlainText()
        dialog.close()
        bar.showMessage("short", 1000)   # long enough not to expire before the next line on a loaded machine
        qapp.processEvents()
        assert label.text() == "short" and not label.is_elided()
        qtbot.waitUntil(lambda: bar.currentMessage() == "", timeout=10000)   # an event, not a sleep
        assert bar.log[-1][1] == "short"
    finally:
        w.resize(1200, 900)


# ----------------------------------------------------------------------------------------------- 7. 3D labels
def test_a_3d_label_of_a_point_inside_the_surface_is_tied_to_where_it_is(shared_window, sphere_volume, qapp):
    """Before: the Kocher target (inside the head) was labelled twice ('Kocher right' and 'Kocher right
    target') on the skin with nothing under the labels: they floated away from a point nobody could see."""
    from misen_app.model.case import LinesLayer, PointsLayer

    w = shared_window
    w.load_volume(sphere_volume, {})
    qapp.processEvents()
    assert w.wait_for_jobs(60)
    w.view3d.reset_camera()
    inside = sphere_volume.center_lps()                       # inside the isosurface box
    d = np.array([0.55, -1.0, 0.25]) / np.linalg.norm([0.55, -1.0, 0.25])
    outside = inside + 80.0 * d                               # between the surface and the camera
    w.case.set_layer(PointsLayer(name="m8 points", points_lps={"t": inside, "o": outside},
                                 display_names={"t": "T target", "o": "O out"}))
    w.case.set_layer(LinesLayer(name="m8 lines", segments=[("T", inside + [0.0, 0.0, 40.0], inside)]))
    try:
        for _ in range(3):
            w.view3d.flush()
            qapp.processEvents()
        w.view3d._relayout_labels()
        texts = [t for t, _pl in w.view3d.label_layout]
        assert sorted(texts) == ["O out", "T target"]          # the trajectory's name is not said twice
        assert w.view3d.hidden_labels == ["T target"]           # inside: marked, not floating
        rings = [a for a in w.view3d._label_actors if a.GetClassName() == "vtkActor2D"]
        assert rings, "a ring and a leader line at the hidden point"
    finally:
        w.case.remove_layer("m8 points")
        w.case.remove_layer("m8 lines")
        qapp.processEvents()


def test_send_refuses_the_plan_record_of_a_session_registration_that_lost_its_transform(planning, tmp_path,
                                                                                         monkeypatch):
    """Review: the record saved with the plan was copied from this session's registration; re-triangulated
    with two landmarks after the patient moved, the session has no transform, and Send offered the old
    record as "the plan file's" (the pre-movement transform went to the robot once confirmed)."""
    from .helpers import landmark_result
    w, (lmp, reg, plan) = planning
    lmp.set_result(landmark_result({k: np.asarray(v, float)
                                    for k, v in w.case.extras["ground_truth"]["landmarks"].items()}))
    w.case.landmarks.validate_all()
    assert reg.simulate_measurement()
    sent = _fake_send(monkeypatch)
    monkeypatch.setattr(plan, "confirm_send_simulated", lambda: True, raising=False)
    plan.add_trajectory(entry=np.array([-60.0, 0.0, 40.0]), target=np.array([-10.0, 0.0, 10.0]))
    plan.save_plan_to(tmp_path / "p.json")
    assert plan.plan.registration is not None
    keys = list(reg.session.pairs)
    reg.session.set_fixed_points({k: reg.session.pairs[k].fixed + 5.0 for k in keys[:2]}, replace_all=True)
    assert reg.session.ct_to_patient is None
    asked = []
    monkeypatch.setattr(plan, "confirm_send_file_registration", lambda text: asked.append(text) or True)
    assert plan.send_to_robot() is None
    assert not sent and not asked
    assert "no longer valid" in w.notifications[-1][1]
