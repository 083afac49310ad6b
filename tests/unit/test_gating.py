"""The supervisory state machine (no Qt): AND of all sensors, refusals, overrides in the audit log."""

from __future__ import annotations

import json

import pytest

from misen_app.model.gating import GatingError, GatingMachine, StepState

#: a frame taken (``taken_at``, epoch s) long after any finish in these tests
LATER = 4e9
SRC = {"camera_id": "cam0", "frame_index": 7, "timestamp_s": 1.0, "taken_at": LATER}


def test_every_sensor_must_confirm(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision", "encoder"), camera_ids=("cam0",))
    with pytest.raises(GatingError, match="not confirmed"):
        m.start("retraction")
    m.start("incision")
    m.finish("incision")
    m.report("incision", "vision", True, source=SRC)
    assert m.step("incision").state is StepState.AWAITING and m.step("retraction").state is StepState.LOCKED
    m.report("incision", "encoder", False)
    assert m.step("incision").state is StepState.FAILED
    ok, why = m.can_start("retraction")
    assert not ok and "encoder reported incomplete" in why
    m.retry("incision")
    m.finish("incision")
    m.report("incision", "vision", True, source=SRC)
    m.report("incision", "encoder", True)
    assert m.step("incision").state is StepState.CONFIRMED and m.can_start("retraction")[0]
    with pytest.raises(GatingError, match="no sensor report expected"):
        m.report("retraction", "vision", True, source=SRC)
    m.start("retraction")
    with pytest.raises(GatingError, match="must name the camera"):
        m.report("retraction", "vision", True)
    with pytest.raises(GatingError, match="refused"):
        m.report("retraction", "vision", True, source={**SRC, "camera_id": "cam9"})
    with pytest.raises(GatingError, match="not used"):
        m.report("retraction", "force", True)  # this rig has no force sensor


def test_override_needs_reason_and_is_audited(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision",))
    m.start("incision")
    m.finish("incision")
    m.report("incision", "vision", False, source=SRC)
    with pytest.raises(GatingError, match="reason"):
        m.override("incision", "", "dr a")
    with pytest.raises(GatingError, match="name"):
        m.override("incision", "seen by eye", "")
    m.override("incision", "seen by eye", "dr a")
    assert m.step("incision").state is StepState.OVERRIDDEN and m.can_start("retraction")[0]
    from misen_app.model import audit as shared

    rec = json.loads(shared.log_path().read_text().splitlines()[-1])   # the app's hash-chained audit log
    assert rec["event"] == "inspection.override" and rec["fields"]["reason"] == "seen by eye"
    assert rec["fields"]["user"] == "dr a"
    assert rec["fields"]["sensors"]["vision"]["complete"] is False
    assert rec["fields"]["sensors"]["vision"]["source"]["camera_id"] == "cam0"
    assert shared.verify().ok
    # a step without any present sensor (instrument insertion: encoder) can only be confirmed by a person
    assert m.step("instrument_insertion").sensors == ("manual",)


def _verdict(action="incision", complete=True, outcome=None, **src):
    from misen_app.core.inspection.verdict import Verdict

    details = {"reason": "test", **({"status": outcome} if outcome else {})}
    return Verdict(action, complete, 1.0, 0.9, {"camera_id": "cam0", "frame_index": 10, "session": "S1", **src},
                   details)


def _awaiting(m, step="incision", mark=None):
    m.start(step)
    m.finish(step, mark)


def test_verdicts_of_another_session_file_or_older_frame_are_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision",), camera_ids=("cam0",), session_id="S1")
    _awaiting(m, mark={"session": "S1", "camera_id": "cam0", "frame_index": 10})
    # the same camera id in a new session (e.g. the camera restarted): refused
    with pytest.raises(GatingError, match="another camera session"):
        m.report_verdict("incision", _verdict(session="S0", frame_index=50))
    # an image file while cameras watch the procedure: refused
    with pytest.raises(GatingError, match="image file"):
        m.report("incision", "vision", True, source={"file": "/x/after.png"})
    # frame 10 was the newest when the robot said done: it shows the action before the end
    with pytest.raises(GatingError, match="before the robot reported"):
        m.report_verdict("incision", _verdict(frame_index=10))
    # a verdict of another action
    with pytest.raises(GatingError, match="not for incision"):
        m.report_verdict("incision", _verdict("burrhole", frame_index=11))
    assert m.step("incision").state is StepState.AWAITING and not m.step("incision").reports
    m.report_verdict("incision", _verdict(frame_index=11))
    assert m.step("incision").state is StepState.CONFIRMED
    # after re-binding to a new session the old session's verdicts are refused for the next step
    m.bind_session("S2", ("cam0",))
    _awaiting(m, "retraction")
    with pytest.raises(GatingError, match="another camera session"):
        m.report_verdict("retraction", _verdict("retraction", frame_index=99))


def test_uncertain_never_confirms(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    from misen_app.core.inspection.verdict import Verdict

    with pytest.raises(ValueError, match="cannot be complete"):
        Verdict("incision", True, 1.0, 0.5, {"camera_id": "cam0"}, {"status": "uncertain"})
    m = GatingMachine(("vision",))
    _awaiting(m)
    # a dict claiming complete with an uncertain outcome (e.g. edited JSON) counts as not complete
    m.report_verdict("incision", {"complete": True, "status": "uncertain", "segments_with_line": 6,
                                  "source": {"file": "a.png", "taken_at": LATER}})
    st = m.step("incision")
    assert st.state is StepState.FAILED and st.reports["vision"].outcome == "uncertain"
    ok, why = m.can_start("retraction")
    assert not ok and "vision reported uncertain" in why
    with pytest.raises(GatingError, match="never complete"):
        m.report("incision", "vision", True, source={"file": "a.png", "taken_at": LATER}, outcome="uncertain")
    assert "override with a reason" in m.next_action()


def test_revoke_override_and_state_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    img = tmp_path / "Doe_John_after.png"
    img.write_bytes(b"image bytes")
    m = GatingMachine(("vision",))
    _awaiting(m)
    m.report_verdict("incision", {"complete": False, "segments_with_line": 2, "source": {"file": str(img), "taken_at": LATER}})
    m.override("incision", "cut seen to bone", "dr a")
    assert m.step("retraction").state is StepState.READY
    from misen_app.model import audit as shared

    text = shared.log_path().read_text()
    assert "Doe_John" not in text and str(tmp_path) not in text     # the image path is not in the audit log
    import hashlib

    rec = json.loads(text.splitlines()[-1])
    assert rec["fields"]["sensors"]["vision"]["source"]["file_sha256"] == hashlib.sha256(b"image bytes").hexdigest()
    # the state survives a save/load (misen gate keeps it in a file)
    m2 = GatingMachine.from_dict(json.loads(json.dumps(m.to_dict())))
    assert m2.to_dict() == m.to_dict()
    with pytest.raises(GatingError, match="needs a reason"):
        m2.revoke_override("incision", " ", "dr a")
    m2.revoke_override("incision", "second look", "dr a")
    assert m2.step("incision").state is StepState.FAILED and m2.step("retraction").state is StepState.LOCKED
    assert json.loads(shared.log_path().read_text().splitlines()[-1])["event"] == "inspection.override_revoked"
    # once the next step has started, the override stands
    m.start("retraction")
    with pytest.raises(GatingError, match="already started"):
        m.revoke_override("incision", "too late", "dr a")
    with pytest.raises(GatingError, match="not a gating state"):
        GatingMachine.from_dict({"steps": []})


def test_aborted_or_running_steps_take_no_vision_verdict(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision",))
    m.start("incision")
    # a frame taken while the robot still cuts says nothing about the end of the cut
    with pytest.raises(GatingError, match="has not reported incision done"):
        m.report("incision", "vision", True, source=SRC)
    m.abort("incision", "blade stalled")
    with pytest.raises(GatingError, match="was aborted"):
        m.report("incision", "vision", True, source=SRC)
    assert not m.can_start("retraction")[0] and "aborted" in m.can_start("retraction")[1]
    assert "aborted" in m.next_action()
    m.retry("incision")
    m.finish("incision")
    m.report("incision", "vision", True, source=SRC)
    assert m.step("incision").state is StepState.CONFIRMED


def test_next_action_after_an_incomplete_verdict_offers_a_second_look(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision", "encoder"), camera_ids=("cam0",))
    m.start("incision")
    m.finish("incision")
    m.report("incision", "vision", False, "gap", source=SRC, outcome="incomplete")
    assert m.step("incision").state is StepState.FAILED
    assert "second look" in m.next_action()
    m.report("incision", "vision", True, "line all along", source={**SRC, "frame_index": 9}, outcome="complete")
    assert m.step("incision").state is StepState.AWAITING   # the second look counts; the encoder is still due
    m.abort("incision", "hand in the field")
    assert "second look" not in m.next_action() and "aborted" in m.next_action()
