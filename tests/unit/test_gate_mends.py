"""Review debts of the gating (session 7), each failing on the code before: one image reader that hashes;
one next-step lookup; the CT binding owned by the state machine (`misen gate --volume`); the image time, not
the verdict time, checked against the robot's 'done'; a step running at a crash taken up as interrupted;
the directional-light images hashed; the cyclic-GC guard safe for two threads."""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time

import numpy as np
import pytest

from misen_app.model.gating import GatingError, GatingMachine, StepState


def _incision_args(d, row, *extra):
    return ("inspect", "incision", d / row["before"], d / row["image"], f"--start={row['start_x']},{row['start_y']}",
            f"--end={row['end_x']},{row['end_y']}", *extra)


# ------------------------------------------------------------------------------------------ 1. one reader
def test_one_image_reader_hashes_the_bytes_it_decoded(tmp_path):
    import cv2

    from misen_app.cli import inspection_cmds
    from misen_app.core.inspection.dataset import read_image

    p = tmp_path / "a.png"
    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    cv2.imwrite(str(p), img)
    got, digest = read_image(p, with_sha256=True)
    assert np.array_equal(got, img) and np.array_equal(read_image(p), img)
    assert digest == hashlib.sha256(p.read_bytes()).hexdigest()
    assert not hasattr(inspection_cmds, "read_image_hashed")        # the copy is gone
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="bad.png: not a readable image"):
        read_image(tmp_path / "bad.png", with_sha256=True)


# ------------------------------------------------------------------------------------------ 2. one lookup
def test_revocable_and_revoke_share_one_next_step_lookup(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision",))
    m.start("incision")
    m.finish("incision")
    m.override("incision", "seen", "dr a")
    m.start("retraction")
    assert m.revocable()[0] is None
    asked = []
    real = GatingMachine.step_after

    def spy(self, name):
        asked.append(name)
        return None if name == "incision" else real(self, name)   # as if incision were the last step

    monkeypatch.setattr(GatingMachine, "step_after", spy)
    assert m.revocable() == ("incision", "")                       # the rule asks the one lookup ...
    m.revoke_override(None, "second look", "dr a")
    assert m.step("retraction").state is StepState.RUNNING          # ... and so does the revocation
    assert asked.count("incision") >= 2


# ------------------------------------------------------------------------------------------ 4. the CT
def _ct(path, value):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(np.full((4, 5, 6), value, np.int16))
    img.SetSpacing((1.0, 1.0, 2.0))
    sitk.WriteImage(img, str(path))
    return path


def test_the_machine_binds_the_procedure_to_its_ct_cli_too(misen_json, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    a, b = _ct(tmp_path / "a.nii.gz", 10), _ct(tmp_path / "b.nii.gz", 20)
    st = tmp_path / "g.json"
    assert misen_json("gate", "new", st, "--sensors", "vision")[0] == 0
    rc, out = misen_json("gate", "start", st, "--volume", a)        # the first start binds it
    assert rc == 0 and out["case"]["sha256"]
    rc, out = misen_json("gate", "finish", st, "--volume", b)
    assert rc == 1 and "the open CT is" in out["error"] and "started on" in out["error"]
    rc, out = misen_json("gate", "finish", st)                      # bound: no CT given is refused too
    assert rc == 1 and "no CT is open" in out["error"]
    assert json.loads(st.read_text())["machine"]["steps"][0]["state"] == "running"
    rc, out = misen_json("gate", "abort", st, "--reason", "wrong patient")   # stopping is never refused
    assert rc == 0 and out["steps"][0]["aborted"]
    assert misen_json("gate", "retry", st, "--volume", a)[0] == 0
    # `gate new --volume` binds at once
    st2 = tmp_path / "g2.json"
    assert misen_json("gate", "new", st2, "--sensors", "vision", "--volume", b)[0] == 0
    assert misen_json("gate", "start", st2, "--volume", a)[0] == 1
    # the machine alone: the same rule, the pane's too
    m = GatingMachine(("vision",))
    m.set_open_case({"sha256": "aa", "series_uid": None, "description": "A"})
    m.start("incision")
    assert m.case["sha256"] == "aa"
    m.set_open_case({"sha256": "bb", "series_uid": None, "description": "B"})
    with pytest.raises(GatingError, match="the open CT is 'B'"):
        m.finish("incision")
    m.abort("incision", "wrong CT")


def test_a_procedure_begun_with_no_ct_is_not_bound_to_a_ct_given_later():
    """Before (lead's review): the first start *with a CT* bound the procedure, so an incision run with no
    CT open was later claimed for CT B by ``misen gate start --volume B`` of the retraction."""
    m = GatingMachine(("vision",))
    m.start("incision")                    # no CT open: the procedure stays unbound
    m.finish("incision")
    m.override("incision", "checked by eye on the monitor", "dr test")
    m.set_open_case({"sha256": "bb", "series_uid": None, "description": "B"})
    m.start("retraction")
    assert m.case is None and m.history[-2]["event"] == "case_not_bound"
    fresh = GatingMachine(("vision",))      # a fresh one binds at its first start, as before
    fresh.set_open_case({"sha256": "bb", "series_uid": None, "description": "B"})
    fresh.start("incision")
    assert fresh.case["sha256"] == "bb"


# ------------------------------------------------------------------------------------------ 5. image time
def test_the_image_time_is_checked_not_the_verdict_time(misen_json, touch_now, tmp_path, monkeypatch,
                                                        incisions_seed7):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    d, (row, _) = incisions_seed7
    m = GatingMachine(("vision",))
    m.start("incision")
    m.finish("incision", now=100.0)
    v = {"action": "incision", "complete": True, "segments_with_line": 6}
    # made after 'done', of an image taken before it: refused (before: accepted, only inspected_at was checked)
    with pytest.raises(GatingError, match="taken 10.0 s before the robot reported"):
        m.report_verdict("incision", {**v, "source": {"file": "a.png", "inspected_at": 120.0, "taken_at": 90.0}})
    with pytest.raises(GatingError, match="does not say when its image was taken"):
        m.report_verdict("incision", {**v, "source": {"file": "a.png", "inspected_at": 120.0}})
    m.report_verdict("incision", {**v, "source": {"file": "a.png", "inspected_at": 120.0, "taken_at": 101.0}})
    assert m.step("incision").state is StepState.CONFIRMED
    # a live frame: its monotonic grab time as wall-clock time
    from misen_app.core.inspection.verdict import frame_source
    from misen_app.io.cameras import Frame

    f = Frame("cam0", 3, 50.0, np.zeros((2, 2, 3), np.uint8))
    assert frame_source(f, now=(1000.0, 52.5))["taken_at"] == pytest.approx(997.5)
    # the CLI: a file older than 'finish' is refused; the file's time is named as such
    st = tmp_path / "g.json"
    for args in (("new", st, "--sensors", "vision"), ("start", st)):
        assert misen_json("gate", *args)[0] == 0
    old = time.time() - 600
    for key in ("image", "lit_top", "lit_bottom"):
        os.utime(d / row[key], (old, old))
    assert misen_json("gate", "finish", st)[0] == 0
    rc, out = misen_json(*_incision_args(d, row))
    assert out["source"]["taken_at"] == pytest.approx(old) and out["source"]["taken_at_from"] == "file_mtime"
    (tmp_path / "v.json").write_text(json.dumps(out))
    rc, res = misen_json("gate", "verdict", st, tmp_path / "v.json")
    assert rc == 1 and "file last modified" in res["error"] and "before the robot reported" in res["error"]
    # the capture time given: it decides (an ISO time before 'finish' is refused, a later one accepted)
    rc, out = misen_json(*_incision_args(d, row, "--taken-at", "2020-01-01T00:00:00Z"))
    assert out["source"]["taken_at"] == 1577836800.0 and out["source"]["taken_at_from"] == "given"
    rc, out = misen_json(*_incision_args(d, row, "--taken-at", str(time.time() + 1)))
    (tmp_path / "v.json").write_text(json.dumps(out))
    rc, res = misen_json("gate", "verdict", st, tmp_path / "v.json")
    assert rc == 0 and res["steps"][0]["reports"]["vision"]["outcome"] == "complete"
    # a fresh file: accepted, with the warning that a file's time is weaker evidence
    st2 = tmp_path / "g2.json"
    for args in (("new", st2, "--sensors", "vision"), ("start", st2), ("finish", st2)):
        assert misen_json("gate", *args)[0] == 0
    for key in ("image", "lit_top", "lit_bottom"):
        touch_now(d / row[key])
    rc, out = misen_json(*_incision_args(d, row))
    (tmp_path / "v.json").write_text(json.dumps(out))
    rc, res = misen_json("gate", "verdict", st2, tmp_path / "v.json")
    assert rc == 0 and any("modification time" in w for w in res["warnings"])
    # --frame against --last-frame: the frame index decides, whatever the file's time
    st3 = tmp_path / "g3.json"
    for args in (("new", st3, "--sensors", "vision", "--camera", "cam0", "--session", "S1"), ("start", st3),
                 ("finish", st3, "--last-frame", 10)):
        assert misen_json("gate", *args)[0] == 0
    os.utime(d / row["image"], (old, old))
    rc, out = misen_json(*_incision_args(d, row, "--camera", "cam0", "--frame", 11, "--session", "S1"))
    (tmp_path / "v.json").write_text(json.dumps(out))
    assert misen_json("gate", "verdict", st3, tmp_path / "v.json")[0] == 0


# ------------------------------------------------------------------------------------------ 6. interrupted
def test_a_step_running_at_a_crash_is_taken_up_interrupted(misen_json, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision", "encoder"))
    for name in ("incision",):
        m.start(name)
        m.finish(name)
        m.override(name, "seen", "dr a")
    m.start("retraction")
    st = tmp_path / "procedure.json"
    st.write_text(json.dumps({"format": "misen-gating-1", "machine": m.to_dict()}))   # then the app crashed
    rc, out = misen_json("gate", "resume", st)
    step = out["steps"][1]
    assert rc == 0 and step["state"] == "running" and step["interrupted"] and out["interrupted"] == ["retraction"]
    assert "interrupted" in out["next_action"] and "Robot: done" in out["next_action"]
    rc, out = misen_json("gate", "status", st)
    assert out["interrupted"] == ["retraction"] and out["steps"][1]["interrupted"]
    # nothing goes on silently: a sensor report is refused until a person confirms or aborts
    rc, out = misen_json("gate", "report", st, "encoder", "complete")
    assert rc == 1 and "interrupted" in out["error"]
    rc, out = misen_json("gate", "finish", st, "--user", "dr b")
    assert rc == 0 and out["interrupted"] == [] and out["steps"][1]["state"] == "awaiting confirmation"
    from misen_app.model import audit as shared

    rec = json.loads(shared.log_path().read_text().splitlines()[-1])
    assert rec["event"] == "inspection.interrupted_confirmed" and rec["fields"]["step"] == "retraction"
    assert rec["fields"]["user"] == "dr b"
    # or aborted
    r = GatingMachine.from_dict(m.to_dict())
    r.resume()
    assert r.step("retraction").interrupted
    r.abort("retraction", "robot state unknown")
    assert not r.step("retraction").interrupted and r.step("retraction").aborted


# ------------------------------------------------------------------------------------------ 7. lit images
def test_directional_light_images_are_hashed_into_the_verdict(misen_json, tmp_path, monkeypatch, incisions_seed7):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    d, (row, _) = incisions_seed7
    rc, out = misen_json(*_incision_args(d, row, "--lit-top", d / row["lit_top"], "--lit-bottom",
                                           d / row["lit_bottom"]))
    assert rc == 0
    src = out["source"]
    for key in ("lit_top", "lit_bottom", "after", "before"):
        col = "image" if key == "after" else key
        assert src[f"{key}_sha256"] == hashlib.sha256((d / row[col]).read_bytes()).hexdigest(), key
    from misen_app.model.gating import audit_source

    audited = audit_source(src)
    assert {"lit_top_sha256", "lit_bottom_sha256"} <= set(audited) and str(d) not in json.dumps(audited)


# ------------------------------------------------------------------------------------------ 8. GC guard
def test_no_cyclic_gc_is_shared_by_two_threads():
    import gc

    from misen_app.core.offscreen import no_cyclic_gc

    assert gc.isenabled()
    a_in, b_in, a_out, b_may_leave = (threading.Event() for _ in range(4))
    seen = {}

    def a():
        with no_cyclic_gc():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def b():
        a_in.wait(5)
        with no_cyclic_gc():
            b_in.set()
            a_out.wait(5)
            seen["after_a_left"] = gc.isenabled()     # before: A's exit turned the collector back on
            b_may_leave.wait(5)

    ta, tb = threading.Thread(target=a), threading.Thread(target=b)
    ta.start()
    tb.start()
    a_out.wait(5)
    b_may_leave.set()
    ta.join(5)
    tb.join(5)
    assert seen["after_a_left"] is False
    assert gc.isenabled()                              # on again once the last one left
