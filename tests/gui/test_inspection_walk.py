"""What a hurried operator met in the inspection pane (walked under Xvfb): 'Next:' pointing at a disabled
button after an abort, a verdict of the wrong action shown without a word, an override of a step still
running, the revocable-override rule asked of the state machine, and a restart that lost the procedure."""

from __future__ import annotations

import json

import pytest

from misen_app.core.inspection.verdict import Verdict
from misen_app.model.gating import GatingError, GatingMachine, StepState


@pytest.fixture
def pane(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from misen_app.gui.panels.inspection_panel import InspectionPanel

    made = []

    def make():
        p = InspectionPanel(None)
        qtbot.addWidget(p)
        p.show()
        made.append(p)
        return p

    yield make
    for p in made:
        p.shutdown()


def _verdict(action, complete=True, frame=50):
    return Verdict(action, complete, 1.0, 1.0, {"camera_id": "cam0", "frame_index": frame, "taken_at": 4e9},
                   {"reason": "test", "status": "complete" if complete else "incomplete"})


def _shown(p, v):
    p.last_verdict = v
    p._refresh_steps()


def test_next_after_abort_and_for_a_verdict_of_another_action(pane):
    p = pane()
    m = p.machine
    assert p.start_current() and p.finish_current()
    _shown(p, _verdict("burrhole"))                 # the operator left 'Burr hole' selected
    assert "burr hole inspection" in p.next_label.text() and "'Skin incision'" in p.next_label.text()
    assert not p.report_vision() and "not for incision" in p.gating_label.text()
    _shown(p, _verdict("incision"))
    p._show_verdict_text("Skin incision: COMPLETE  (confidence 1.00)", "Why: test", "#1a7f37")   # as _on_verdict
    assert "press 'Use verdict'" in p.next_label.text() and p.vision_button.isEnabled()
    assert p.abort_current("hand in the field")
    # aborted: 'Use verdict' is disabled, and Next no longer tells the operator to press it
    assert not p.vision_button.isEnabled()
    assert "Use verdict" not in p.next_label.text() and "aborted" in p.next_label.text()
    assert m.step("incision").state is StepState.FAILED and p.steps_table.item(0, 1).text() == "failed (aborted)"
    # the COMPLETE shown before the abort is gone (it sat green beside the red 'failed (aborted)' row)
    assert p.last_verdict is None and "COMPLETE" not in p.verdict_label.text()
    assert "aborted (hand in the field)" in p.reason_label.text()


def test_no_override_of_a_step_not_reported_done(pane):
    p = pane()
    m = p.machine
    with pytest.raises(GatingError, match="has not been started"):
        m.override("incision", "in a hurry", "dr a")
    assert p.start_current()
    assert not p.override_button.isEnabled()
    assert not p.override_current("looks fine", user="dr a")
    assert "while it runs" in p.gating_label.text() and m.step("incision").state is StepState.RUNNING
    assert p.finish_current() and p.override_button.isEnabled()
    assert p.override_current("cut checked by eye", user="dr a")
    assert m.step("incision").state is StepState.OVERRIDDEN


def test_undo_override_asks_the_state_machine(pane, monkeypatch):
    p = pane()
    assert p.start_current() and p.finish_current() and p.override_current("seen", user="dr a")
    assert p.revoke_button.isEnabled()
    monkeypatch.setattr(GatingMachine, "revocable", lambda self, name=None: (None, "the rule says no"))
    p._refresh_steps()
    assert not p.revoke_button.isEnabled()
    assert not p.revoke_override("r", user="dr a") and "the rule says no" in p.gating_label.text()
    monkeypatch.undo()
    p._refresh_steps()
    assert p.revoke_button.isEnabled() and p.revoke_override("second look", user="dr a")


def test_a_restart_takes_the_procedure_up_again(pane, tmp_path):
    p = pane()
    m = p.machine
    assert p.start_current() and p.finish_current()
    m.report_verdict("incision", _verdict("incision"))
    p.encoder_check.setChecked(True)
    assert p.report_robot_sensors() and m.step("incision").state is StepState.CONFIRMED
    assert p.start_current() and p.finish_current()
    m.report_verdict("retraction", Verdict("retraction", True, 20.0, 1.0, {"camera_id": "cam0", "frame_index": 60,
                                                                           "taken_at": 4e9},
                                           {"reason": "wide", "inscribed_circle": None}))
    p._refresh_steps()
    saved = json.loads(p.procedure_path().read_text())
    assert saved["format"] == "misen-gating-1"          # the `misen gate` state format
    p.shutdown()
    # the app restarts: the incision stays confirmed, the retraction's verdict must be made again
    q = pane()
    st = {s.name: s for s in q.machine.steps}
    assert st["incision"].state is StepState.CONFIRMED and st["retraction"].state is StepState.AWAITING
    assert "vision" not in st["retraction"].reports
    assert q.machine.session_id is None and "taken up" in q.gating_label.text()
    assert "retraction vision verdict" in q.gating_label.text()
    assert not q.start_button.isEnabled()               # not 'Start incision' again
    assert q.current_action() == "retraction"            # the inspection the step taken up needs
    assert "No camera: choose one" in q.next_label.text()
    cam = q.use_simulated_camera()
    assert "No camera" not in q.next_label.text()
    cam.stop()
    # starting over while under way needs a reason and is audited
    assert not q.new_procedure("  ", user="dr a") and "needs a reason" in q.gating_label.text()
    assert q.new_procedure("next patient", user="dr a")
    assert q.machine.step("incision").state is StepState.READY and q.start_button.isEnabled()
    from misen_app.model import audit as shared

    rec = json.loads(shared.log_path().read_text().splitlines()[-1])
    assert rec["event"] == "inspection.procedure_new" and rec["fields"]["previous"]["incision"] == "confirmed"
    # an unreadable saved state: said, and a new procedure starts
    q.shutdown()
    (tmp_path / "inspection" / "procedure.json").write_text("{broken")
    r = pane()
    assert r.machine.step("incision").state is StepState.READY and "could not be read" in r.gating_label.text()


def test_a_verdict_inspected_before_robot_done_is_not_shown(qtbot, pane):
    p = pane()
    cam = p.use_simulated_camera()
    try:
        p.live_check.setChecked(False)
        qtbot.waitUntil(lambda: not p._busy, timeout=20000)
        idx = cam.read_latest().index if cam.read_latest() else -1
        qtbot.waitUntil(lambda: cam.read_latest() is not None and cam.read_latest().index > idx + 1, timeout=5000)
        assert p.start_current()
        assert p.inspect_latest(force=True)     # the job runs on a frame of the running step ...
        assert p.finish_current()               # ... when the robot reports done
        assert p.wait_idle(20000)
        qtbot.waitUntil(lambda: "taken before the robot reported" in p.reason_label.text(), timeout=5000)
        assert p.last_verdict is None and "Inspect now" in p.reason_label.text()
    finally:
        cam.stop()


def test_the_procedure_is_bound_to_its_ct(qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from types import SimpleNamespace

    import numpy as np

    from misen_app.core.volume import Volume
    from misen_app.gui.panels.inspection_panel import InspectionPanel
    from misen_app.model.case import CaseModel

    case = CaseModel()
    case.set_volume(Volume(np.zeros((4, 5, 6), np.int16), np.eye(4), {"description": "patient A"}))
    p = InspectionPanel(SimpleNamespace(case=case, panels={}, notify=lambda *a: None))
    qtbot.addWidget(p)
    try:
        assert p.start_current() and p.machine.case["description"] == "patient A"
        # another CT is opened mid-step: the procedure does not go on with it
        case.set_volume(Volume(np.ones((4, 5, 6), np.int16), np.eye(4), {"description": "patient B"}))
        qtbot.waitUntil(lambda: "started on 'patient A'" in p.gating_label.text(), timeout=3000)
        assert not p.finish_current() and p.machine.step("incision").state is StepState.RUNNING
        assert p.abort_current("wrong patient open")        # stopping the robot is never refused
        assert p.new_procedure("CT of patient B opened", user="dr a")
        assert p.start_current() and p.machine.case["description"] == "patient B"
        saved = json.loads(p.procedure_path().read_text())
        assert saved["machine"]["case"]["description"] == "patient B"
        # the CT closed (or not open yet after a restart): the procedure of patient B does not go on with none
        p.window.case = CaseModel()   # a window with no CT open
        assert not p.finish_current() and "no CT is open" in p.gating_label.text()
        assert p.machine.step("incision").state is StepState.RUNNING
    finally:
        p.shutdown()


def test_an_unreadable_saved_procedure_is_kept_aside_not_overwritten(pane, tmp_path):
    """Before: a procedure.json that could not be read was overwritten by the new blank procedure's first
    save (the pane saved at every refresh), and what it held was lost."""
    from misen_app.gui.panels.inspection_panel import InspectionPanel

    path = InspectionPanel.procedure_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('{"format": "misen-gating-1", "machine": {"steps": [truncated', encoding="utf-8")
    p = pane()
    kept = list(path.parent.glob("procedure.unreadable-*.json"))
    assert len(kept) == 1 and "truncated" in kept[0].read_text()
    assert "kept as procedure.unreadable-" in p.gating_label.text() + p.next_label.text() + p.reason_label.text()


# ------------------------------------------------------------------------------------------ session 7 walk
def test_the_pane_asks_the_machine_whether_a_frame_is_before_robot_done(pane, monkeypatch):
    """Before: the pane had its own copy of the frame-index check (without the image-time part): a verdict
    the machine refuses -- here an image taken before the robot's 'done' of a step taken up after a restart,
    whose frame mark is gone -- was shown, and 'Use verdict' then refused it."""
    from misen_app.core.inspection.live import InspectionContext

    p = pane()
    assert p.start_current() and p.finish_current()
    done = p.machine.step("incision").finished_mark["time_s"]
    p.session_id = "S9"
    early = Verdict("incision", True, 1.0, 1.0, {"camera_id": "cam0", "frame_index": 5, "session": "S9",
                                                  "taken_at": done - 3.0}, {"reason": "test", "status": "complete"})
    p._on_verdict((early, InspectionContext()))
    assert p.last_verdict is None and "before the robot reported incision done" in p.reason_label.text()
    monkeypatch.setattr(GatingMachine, "taken_before_finish", lambda self, name, src: "the machine says no")
    late = Verdict("incision", True, 1.0, 1.0, {**early.source, "taken_at": done + 3.0}, early.details)
    p._on_verdict((late, InspectionContext()))
    assert p.last_verdict is None and "the machine says no" in p.reason_label.text()
    monkeypatch.undo()
    p._on_verdict((late, InspectionContext()))
    assert p.last_verdict is late and p.vision_button.isEnabled()


def test_restart_mid_step_shows_it_interrupted_in_the_pane_and_the_cli(pane, capsys):
    """Before: a step running when the app stopped stayed 'running' after the restart, as if nothing had
    happened; the robot's sensors could be reported for it."""
    from misen_app.cli import main

    p = pane()
    assert p.start_current()
    p.shutdown()                                       # the app stops while the incision runs
    q = pane()
    st = q.machine.step("incision")
    assert st.state is StepState.RUNNING and st.interrupted
    assert q.steps_table.item(0, 1).text() == "running (interrupted)"
    assert "INTERRUPTED: incision was running" in q.gating_label.text()
    assert "interrupted" in q.next_label.text() and "'Robot: done'" in q.next_label.text()
    assert q.finish_button.text() == "Robot: done" and q.finish_button.isEnabled() and q.abort_button.isEnabled()
    assert not q.sensor_button.isEnabled() and not q.override_button.isEnabled()
    assert not q.report_robot_sensors() and "interrupted" in q.gating_label.text()
    # the state file says it too (`misen gate status --json`)
    assert main(["gate", "status", str(q.procedure_path()), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["interrupted"] == ["incision"] and out["steps"][0]["interrupted"]
    assert q.finish_current() and not st.interrupted and st.state is StepState.AWAITING
    assert q.steps_table.item(0, 1).text() == "awaiting confirmation"


def test_a_refusal_stays_readable_while_live_verdicts_arrive(pane):
    """Before: the next live verdict (several a second) wiped a refusal before anyone could read it."""
    from misen_app.core.inspection.live import InspectionContext

    p = pane()
    assert p.start_current()
    p.session_id = "S1"
    v = Verdict("incision", True, 1.0, 1.0, {"camera_id": "cam0", "frame_index": 5, "session": "S1",
                                              "taken_at": 4e9}, {"reason": "test", "status": "complete"})
    p._on_verdict((v, InspectionContext()))
    assert not p.vision_button.isEnabled()            # the step still runs: nothing to use the verdict for
    assert not p.report_vision() and "has not reported incision done" in p.gating_label.text()
    p._on_verdict((Verdict("incision", True, 1.0, 1.0, {**v.source, "frame_index": 6}, v.details),
                   InspectionContext()))
    assert p.gating_label.text().startswith("Refused:")


def test_use_verdict_needs_a_verdict_and_a_new_camera_clears_the_old_picture(qtbot, pane):
    """Before: 'Use verdict' was enabled with no verdict at all (a hurried click was refused), and after a
    switch to another camera (here a folder that cannot be opened) the previous camera's last frame stayed
    on screen under the new camera's name."""
    p = pane()
    cam = p.use_simulated_camera()
    try:
        qtbot.waitUntil(lambda: p.view.image is not None, timeout=5000)
        assert p.start_current() and p.finish_current()
        p._clear_verdict()
        p._refresh_steps()
        assert not p.vision_button.isEnabled()
        p.use_folder("/nonexistent-folder-of-the-walk")
        assert p.view.image is None and "Waiting for the first frame" in p.view.text()
        qtbot.waitUntil(lambda: "lost" in p.source_label.text(), timeout=5000)
        assert p.view.image is None and not p.vision_button.isEnabled()
    finally:
        cam.stop()
