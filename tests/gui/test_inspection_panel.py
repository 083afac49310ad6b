"""Live inspection pane: the supervisory state machine driven through a complete and an interrupted
burr-hole sequence on a simulated camera (generated scenes with live noise), verdicts computed off the
GUI thread and bound to the camera/frame, overrides audited."""

from __future__ import annotations

import json

import pytest

from misen_app.model.gating import StepState


@pytest.fixture
def panel(qtbot, tmp_path, monkeypatch):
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
    # a frame of the new scene must arrive before we inspect it
    idx = panel.source.read_latest().index if panel.source.read_latest() else -1
    qtbot.waitUntil(lambda: panel.source.read_latest() is not None and panel.source.read_latest().index > idx + 1,
                    timeout=5000)
    assert panel.inspect_latest(force=True)
    qtbot.waitUntil(lambda: not panel._busy, timeout=20000)
    v = panel.last_verdict
    assert v is not None and v.action == action, panel.last_error
    assert v.source["camera_id"] == "sim-surgical" and v.source["frame_index"] >= 0
    return v


def _robot(panel, encoder=True, force=True):
    panel.encoder_check.setChecked(encoder)
    panel.force_check.setChecked(force)
    assert panel.report_robot_sensors()


def test_complete_sequence(qtbot, panel, tmp_path):
    m = panel.machine
    assert m.step("incision").state is StepState.READY
    assert not panel.start_button.isEnabled() or m.current.name == "incision"
    # incision: vision + encoder
    assert panel.start_current() and panel.finish_current()
    v = _inspect(qtbot, panel, "incision", True)
    assert v.complete, v.details.get("reason")
    assert panel.view.overlay["line_points"], "incision line points are drawn"
    assert panel.report_vision()
    assert m.step("incision").state is StepState.AWAITING   # encoder still missing
    assert m.step("retraction").state is StepState.LOCKED
    _robot(panel)
    assert m.step("incision").state is StepState.CONFIRMED
    assert m.step("retraction").state is StepState.READY
    # retraction: vision + encoder + force
    assert panel.start_current() and panel.finish_current()
    v = _inspect(qtbot, panel, "retraction", True, seed=5)
    assert v.complete, v.details.get("reason")
    assert panel.view.overlay["inscribed_circle"]["radius_px"] > 20
    assert not panel.start_edit.isEnabled() and not panel.before_button.isEnabled()   # incision-only inputs
    assert panel.report_vision()
    _robot(panel)
    assert m.step("retraction").state is StepState.CONFIRMED
    # drilling: vision (burr hole) + force
    assert panel.start_current() and panel.finish_current()
    v = _inspect(qtbot, panel, "burrhole", True)
    assert v.complete and panel.view.overlay["burrhole_circle"]["radius_px"] > 20
    # the simulated robot's plan gives the expected hole: drawn, and the circle agrees with it
    assert v.details["prior"]["agrees"] and panel.view.overlay["expected_circle"]["radius_px"] > 20
    assert panel.report_vision()
    _robot(panel)
    assert m.step("drilling").state is StepState.CONFIRMED
    # dura and instrument insertion: encoder
    for step in ("dura", "instrument_insertion"):
        assert panel.start_current() and panel.finish_current()
        _robot(panel)
        assert m.step(step).state is StepState.CONFIRMED
    assert m.current is None and panel.gating_label.text() == "All steps done."
    pix = panel.grab()
    pix.save(str(tmp_path / "inspection_panel.png"))


def test_interrupted_sequence_and_override(qtbot, panel, tmp_path):
    m = panel.machine
    assert panel.start_current() and panel.finish_current()
    v = _inspect(qtbot, panel, "incision", True)
    assert panel.report_vision()
    _robot(panel)
    assert m.step("retraction").state is StepState.READY
    # retraction: the retractors extended (encoder OK) but the incision is not opened enough
    assert panel.start_current() and panel.finish_current()
    v = _inspect(qtbot, panel, "retraction", False, seed=5)
    assert not v.complete
    assert panel.report_vision()
    _robot(panel, encoder=True, force=True)
    assert m.step("retraction").state is StepState.FAILED
    # drilling may not start: refused, with the reason shown
    assert not panel.start_button.isEnabled()
    ok, why = m.can_start("drilling")
    assert not ok and "vision reported incomplete" in why
    # a verdict from another camera is refused
    from misen_app.model.gating import GatingError

    with pytest.raises(GatingError, match="refused"):
        m.report("retraction", "vision", True, source={"camera_id": "other-cam", "frame_index": 1})
    # an override needs a reason
    assert not panel.override_current("   ")
    assert m.step("retraction").state is StepState.FAILED
    assert panel.override_current("retraction checked by eye: 16 mm free", user="dr test")
    assert m.step("retraction").state is StepState.OVERRIDDEN
    assert m.step("drilling").state is StepState.READY
    from misen_app.model import audit as shared

    recs = [json.loads(l) for l in shared.log_path().read_text().splitlines()]
    assert recs[-1]["event"] == "inspection.override" and recs[-1]["fields"]["user"] == "dr test"
    assert recs[-1]["fields"]["sensors"]["vision"]["source"]["camera_id"] == "sim-surgical"
    # drilling interrupted: aborted while running, nothing after it unlocks
    assert panel.start_current()
    assert panel.abort_current("drill stalled")
    assert m.step("drilling").state is StepState.FAILED
    assert not panel.vision_button.isEnabled() and not panel.sensor_button.isEnabled() and panel.retry_button.isEnabled()
    assert "aborted" in panel.next_label.text()
    assert m.step("dura").state is StepState.LOCKED
    assert not m.can_start("dura")[0]


def test_no_source_then_bad_folder_names_the_file(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from misen_app.gui.panels.inspection_panel import InspectionPanel

    p = InspectionPanel(None)
    qtbot.addWidget(p)
    p.inspect_button.click()                        # in a hurry: no camera chosen yet
    assert "choose a camera first" in p.reason_label.text() and p.last_verdict is None
    folder = tmp_path / "Doe_John"                  # a folder name may name the patient
    folder.mkdir()
    (folder / "img_001.png").write_bytes(b"not a png at all")
    p.use_folder(str(folder))
    assert "Doe_John" not in p.source.camera_id
    qtbot.waitUntil(lambda: "img_001.png" in p.source_label.text(), timeout=5000)
    p.inspect_button.click()
    assert "no frame" in p.reason_label.text() and "img_001.png" in p.reason_label.text()
    assert "lost" in p.source_label.text()          # the folder source gave up instead of spinning
    p.shutdown()


def test_camera_switch_discards_verdict_and_old_frames_are_refused(qtbot, panel):
    m = panel.machine
    panel.live_check.setChecked(False)
    assert panel.start_current()
    v = _inspect(qtbot, panel, "incision", True)
    assert v.source["session"] == panel.session_id
    # a verdict taken while the robot was still cutting does not count once it says done
    assert panel.finish_current() and panel.last_verdict is None
    mark = m.step("incision").finished_mark
    assert mark["session"] == panel.session_id and mark["frame_index"] >= v.source["frame_index"]
    with pytest.raises(Exception, match="before the robot reported"):
        m.report_verdict("incision", v)
    # the camera is switched (same camera id, new session) while a frame is being inspected
    assert panel.inspect_latest(force=True)
    old_session = panel.session_id
    panel.use_simulated_camera()
    assert panel.session_id != old_session
    assert panel.wait_idle(20000)
    qtbot.waitUntil(lambda: "discarded" in panel.reason_label.text(), timeout=5000)
    assert panel.last_verdict is None and not panel.report_vision()
    with pytest.raises(Exception, match="another camera session"):
        m.report_verdict("incision", v)
    assert m.step("incision").state is StepState.AWAITING and "vision" not in m.step("incision").reports


def test_uncertain_verdict_needs_an_override_with_reason(qtbot, panel, monkeypatch):
    m = panel.machine
    assert panel.start_current() and panel.finish_current()
    panel.live_check.setChecked(False)
    qtbot.waitUntil(lambda: not panel._busy, timeout=20000)
    panel.show_scene("incision", True, level=0, seed=7)
    panel.context.before = None                     # no before-image: a superficial cut cannot be ruled out
    idx = panel.source.read_latest().index if panel.source.read_latest() else -1
    qtbot.waitUntil(lambda: panel.source.read_latest() is not None and panel.source.read_latest().index > idx + 1,
                    timeout=5000)
    old = panel.last_verdict
    assert panel.inspect_latest(force=True)
    qtbot.waitUntil(lambda: panel.last_verdict is not old, timeout=20000)
    v = panel.last_verdict
    assert v.outcome == "uncertain" and not v.complete, v.details.get("reason")
    assert "UNCERTAIN" in panel.verdict_label.text() and "Why:" in panel.reason_label.text()
    assert "never counts as complete" in panel.next_label.text()
    assert panel.report_vision()
    _robot(panel)
    assert m.step("incision").state is StepState.FAILED and m.step("retraction").state is StepState.LOCKED
    assert "vision ?" in panel.steps_table.item(0, 2).text() and "vision ? uncertain" in panel.steps_table.item(0, 2).toolTip()
    # the override dialog answered with an empty reason: refused and said so
    monkeypatch.setattr(panel, "_ask_reason", lambda *a: "  ")
    panel.override_button.click()
    assert m.step("incision").state is StepState.FAILED and "needs a reason" in panel.gating_label.text()
    monkeypatch.setattr(panel, "_ask_reason", lambda *a: "cut checked to bone by eye")
    panel.override_button.click()
    assert m.step("incision").state is StepState.OVERRIDDEN and "audit" in panel.gating_label.text()
    # ... and taken back before the retraction starts
    assert panel.revoke_button.isEnabled()
    monkeypatch.setattr(panel, "_ask_reason", lambda *a: "second look")
    panel.revoke_button.click()
    assert m.step("incision").state is StepState.FAILED and m.step("retraction").state is StepState.LOCKED
    assert not panel.revoke_button.isEnabled() and panel.retry_button.isEnabled()


def test_cameras_panel_source_is_read_not_stopped_and_hidden_pane_pauses(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from types import SimpleNamespace

    from misen_app.gui.panels.inspection_panel import InspectionPanel
    from misen_app.io.cameras.base import CameraState
    from misen_app.io.cameras.fake import FakeDeviceSource

    rig_cam = FakeDeviceSource("cam3", fps=20.0)
    rig_cam.start()
    window = SimpleNamespace(panels={"camera_panel": SimpleNamespace(sources=[rig_cam])}, notify=lambda *a: None)
    p = InspectionPanel(window)
    qtbot.addWidget(p)
    p.show()
    qtbot.waitExposed(p)
    assert [p.camera_combo.itemData(i) for i in range(p.camera_combo.count())] == [None, "cam3"]
    assert p.use_panel_camera("cam3") and p.machine.camera_ids == ("cam3",)
    qtbot.waitUntil(lambda: p.view.image is not None, timeout=5000)
    p.hide()
    assert not p._timer.isActive()                  # dock closed: no live inspection nobody sees
    p.show()
    assert p._timer.isActive()
    p.use_simulated_camera()
    assert rig_cam.state is CameraState.RUNNING     # the Cameras panel's camera keeps running
    p.shutdown()
    assert rig_cam.state is CameraState.RUNNING
    rig_cam.stop()


def test_closing_the_pane_mid_inspection_drops_the_result(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from misen_app.gui.panels.inspection_panel import InspectionPanel

    p = InspectionPanel(None)
    qtbot.addWidget(p)
    p.show()
    cam = p.use_simulated_camera()
    p.live_check.setChecked(False)
    qtbot.waitUntil(lambda: cam.read_latest() is not None, timeout=5000)
    qtbot.waitUntil(lambda: not p._busy, timeout=20000)
    p.last_verdict = None
    assert p.inspect_latest(force=True)
    thread = p._thread
    p.close()                                  # the job keeps running on its daemon thread
    assert not p._timer.isActive() and not cam._thread.is_alive()
    thread.join(20)
    from PySide6 import QtCore

    QtCore.QCoreApplication.processEvents()    # the result was queued before the thread ended: delivered, dropped
    assert not thread.is_alive() and p.last_verdict is None


def test_a_camera_restarted_in_the_cameras_panel_is_dropped_not_read_for_ever(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from types import SimpleNamespace

    from misen_app.gui.panels.inspection_panel import InspectionPanel
    from misen_app.io.cameras.fake import FakeDeviceSource

    old = FakeDeviceSource("cam3", fps=20.0)
    old.start()
    cp = SimpleNamespace(sources=[old])
    p = InspectionPanel(SimpleNamespace(panels={"camera_panel": cp}, notify=lambda *a: None))
    qtbot.addWidget(p)
    p.show()
    qtbot.waitExposed(p)
    assert p.use_panel_camera("cam3")
    qtbot.waitUntil(lambda: p.view.image is not None, timeout=5000)
    old.stop()
    new = FakeDeviceSource("cam3", fps=20.0)      # stop + start in the Cameras panel: same id, a new object
    cp.sources = [new]
    qtbot.waitUntil(lambda: p.source is None, timeout=5000)
    assert p.session_id is None and p.last_verdict is None
    assert "stopped in the Cameras panel" in p.gating_label.text()
    assert not p.inspect_latest(force=True)         # nothing to inspect until a camera is chosen again
    p.shutdown()


def test_a_verdict_of_the_previous_simulated_scene_is_discarded(qtbot, panel):
    panel.live_check.setChecked(False)
    qtbot.waitUntil(lambda: not panel._busy, timeout=20000)
    panel.show_scene("burrhole", False, level=0, seed=3)
    first = panel._scene_first_index
    qtbot.waitUntil(lambda: panel.source.read_latest() is not None and panel.source.read_latest().index >= first,
                    timeout=5000)
    assert panel.inspect_latest(force=True)          # a frame of the incomplete scene is being inspected ...
    panel.show_scene("burrhole", True, level=0, seed=3)   # ... when the scene changes
    qtbot.waitUntil(lambda: not panel._busy, timeout=20000)
    assert panel.last_verdict is None and "previous scene" in panel.reason_label.text()


def test_retraction_doubt_is_shown_not_a_misleading_number(qtbot, panel):
    # seed 103 image 70 of the tuning set: the image scale is ambiguous (a pitch 4.2x too large); the pane's
    # headline says the diameter is unknown with its range, and the circle is drawn dashed
    import numpy as np

    from misen_app.core.inspection.live import InspectionContext, inspect_image
    from misen_app.gui.panels.inspection_panel import retraction_diameter_text
    from misen_app.phantoms.surgical_images import ACTIONS, generate_retraction

    s = generate_retraction(np.random.default_rng([103, ACTIONS.index("retraction"), 70]), complete=True, level=2)
    ctx = InspectionContext(incision_angle_deg=s.incision_angle_deg)
    v = inspect_image("retraction", s.image, ctx, {"session": panel.session_id})
    assert v.outcome == "uncertain" and v.details["diameter_mm"] is None and v.details["overlay"]["doubt"]
    panel._on_verdict((v, ctx))
    head = panel.verdict_label.text()
    assert "Free diameter unknown" in head and "scale ambiguous" in head, head
    lo, hi = v.details["diameter_range_mm"]
    assert f"{lo:.1f}–{hi:.1f} mm" in head
    assert panel.view.overlay.get("doubt")
    # a trusted and a doubtful reading
    assert retraction_diameter_text({"diameter_mm": 15.24, "diameter_trust": "measured"}) == "Free diameter 15.2 mm"
    txt = retraction_diameter_text({"diameter_mm": 9.1, "diameter_trust": "weak", "diameter_range_mm": [5.2, 9.1]})
    assert "9.1 mm?" in txt and "doubtful" in txt and "5.2" in txt
