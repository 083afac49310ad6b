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
    assert panel.report_vision()
    _robot(panel)
    assert m.step("retraction").state is StepState.CONFIRMED
    # drilling: vision (burr hole) + force
    assert panel.start_current() and panel.finish_current()
    v = _inspect(qtbot, panel, "burrhole", True)
    assert v.complete and panel.view.overlay["burrhole_circle"]["radius_px"] > 20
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
    assert m.step("dura").state is StepState.LOCKED
    assert not m.can_start("dura")[0]
