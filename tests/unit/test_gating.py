"""The supervisory state machine (no Qt): AND of all sensors, refusals, overrides in the audit log."""

from __future__ import annotations

import json

import pytest

from misen_app.model.gating import GatingError, GatingMachine, StepState

SRC = {"camera_id": "cam0", "frame_index": 7, "timestamp_s": 1.0}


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
