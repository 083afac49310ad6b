"""Audit log: hash chain over JSON lines; `misen audit verify` detects an edited, removed or truncated line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.model import audit


def _log(tmp_path, n=5):
    path = tmp_path / "audit.jsonl"
    for i in range(n):
        assert audit.record("landmark_validated", path=path, landmark=f"lm{i}", position_lps=np.array([i, 0.5, 1.0]),
                            volume_sha256="ab" * 32) is not None
    return path


def test_chain_verifies_and_carries_who_when_what(tmp_path):
    path = _log(tmp_path)
    res = audit.verify(path)
    assert res.ok and res.lines == 5 and res.head_checked, res.problems
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert [e["seq"] for e in lines] == [1, 2, 3, 4, 5]
    assert lines[0]["prev_sha256"] == audit.GENESIS
    e = lines[2]
    assert e["who"] and e["at"] and e["event"] == "landmark_validated"
    assert e["fields"]["volume_sha256"] == "ab" * 32 and e["fields"]["position_lps"] == [2.0, 0.5, 1.0]


@pytest.mark.parametrize("tamper,line", [
    (lambda ls: ls.__setitem__(2, ls[2].replace("lm2", "lmX")), 3),                       # edited content
    (lambda ls: ls.pop(1), 2),                                                           # removed line
    (lambda ls: ls.__setitem__(2, ls[2].replace('"seq":3', '"seq":3 ')), 3),              # whitespace edit
    (lambda ls: ls.pop(), 4),                                                            # last line removed
    (lambda ls: ls.__setitem__(4, ls[4].replace("lm4", "lmY")), 5),                       # last line edited
])
def test_verify_detects_tampering(tmp_path, tamper, line):
    path = _log(tmp_path)
    lines = path.read_text().splitlines()
    tamper(lines)
    path.write_text("\n".join(lines) + "\n")
    res = audit.verify(path)
    assert not res.ok
    assert any(p["line"] == line for p in res.problems), res.problems


def test_edit_with_recomputed_hash_still_breaks_the_chain(tmp_path):
    path = _log(tmp_path)
    lines = path.read_text().splitlines()
    e = json.loads(lines[1])
    e["fields"]["landmark"] = "forged"
    body = {k: v for k, v in e.items() if k != "sha256"}
    e["sha256"] = __import__("hashlib").sha256(audit._canonical(body)).hexdigest()
    lines[1] = audit._canonical(e).decode()
    path.write_text("\n".join(lines) + "\n")
    res = audit.verify(path)
    assert not res.ok and [p["line"] for p in res.problems] == [3]


def test_cli_verify_exit_codes(tmp_path, capsys):
    from misen_app.cli import main

    path = _log(tmp_path)
    assert main(["audit", "verify", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["lines"] == 5
    lines = path.read_text().splitlines()
    lines[0] = lines[0].replace("lm0", "lmZ")
    path.write_text("\n".join(lines) + "\n")
    assert main(["audit", "verify", str(path), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert not out["ok"] and out["problems"][0]["line"] == 1


def test_no_patient_fields_and_torn_tail_recovered(tmp_path):
    path = _log(tmp_path, 2)
    with pytest.raises(ValueError, match="patient"):
        audit.record("x", path=path, patient_name="DOE^JOHN")
    with open(path, "ab") as fh:
        fh.write(b'{"seq": 3, "at": "2026')  # a crash in the middle of an append
    assert audit.record("plan_saved", path=path, file="p.json") is not None
    assert audit.verify(path).ok


def test_plan_save_and_case_edits_are_logged(tmp_path, monkeypatch):
    from misen_app.core.planning import plan_file as pf
    from misen_app.core.planning.trajectory import Trajectory
    from misen_app.core.volume import Volume
    from misen_app.model.case import CaseModel
    from misen_app.model.landmarks import LandmarkEntry, LandmarkSet

    log = tmp_path / "a.jsonl"
    monkeypatch.setenv("MISEN_AUDIT_LOG", str(log))
    vol = Volume.from_spacing(np.ones((3, 4, 5), np.float32), (1, 1, 1), (0, 0, 0))
    plan = pf.Plan.for_volume(vol)
    plan.add(Trajectory("a", [0, 0, 0], [0, 0, 3]))
    pf.save_plan(plan, tmp_path / "p.json")
    case = CaseModel()
    case.set_volume(vol)
    audit.watch_case(case)
    case.landmarks = LandmarkSet([LandmarkEntry("left_tragus", np.array([1.0, 2, 3]), "auto")])
    case.landmarks_changed.emit()
    case.landmarks.validate("left_tragus")
    case.landmarks.move("left_tragus", [1.5, 2, 3])
    from misen_app.core.planning.patient_space import PlanRegistration

    m = np.eye(4)
    m[:3, 3] = [10, 20, 30]
    case.registration = PlanRegistration(m, np.zeros((3, 3)), 1.0)
    case.registration_changed.emit()
    case.registration_changed.emit()  # unchanged transform: not logged twice
    events = [json.loads(x) for x in log.read_text().splitlines()]
    assert [e["event"] for e in events] == ["plan_saved", "landmark_validated", "landmark_corrected",
                                            "registration"]
    assert events[3]["fields"]["ct_to_patient"][0][3] == 10.0
    sha = vol.content_sha256()
    assert all(e["fields"]["volume_sha256"] == sha for e in events)
    assert events[0]["fields"]["file"] == "p.json" and events[2]["fields"]["position_lps"] == [1.5, 2.0, 3.0]
    assert audit.verify(log).ok


def _append_killed(path, at):
    """Run one ``record`` in a child process that is SIGKILLed at step ``at`` of the append."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, MISEN_AUDIT_CRASH_AT=at)
    code = ("import sys; from misen_app.model import audit; "
            "audit.record('plan_saved', path=sys.argv[1], file='p.json')")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], env=env, timeout=60)
    assert proc.returncode == -9  # killed where asked


@pytest.mark.parametrize("at,state,lines", [("appended", "written", 4), ("announced", "announced", 3)])
def test_crash_during_append_reads_as_interrupted_not_tampering(tmp_path, at, state, lines):
    path = _log(tmp_path, 3)
    _append_killed(path, at)
    res = audit.verify(path)
    assert res.ok, res.problems  # before: "the log has 4 lines but 3 were written ... added"
    assert res.interrupted is not None and res.interrupted["state"] == state and res.lines == lines
    # the next append settles it: a clean chain, no interruption reported
    assert audit.record("plan_saved", path=path, file="q.json") is not None
    res = audit.verify(path)
    assert res.ok and res.interrupted is None and res.lines == lines + 1, res.problems
    assert [json.loads(x)["seq"] for x in path.read_text().splitlines()] == list(range(1, lines + 2))


def test_torn_announced_line_is_interrupted_and_tampering_still_caught(tmp_path):
    path = _log(tmp_path, 3)
    _append_killed(path, "announced")
    pending = json.loads((tmp_path / "audit.jsonl.head").read_text())["pending"]["line"]
    good = path.read_bytes()
    with open(path, "ab") as fh:  # a crash in the middle of writing the announced line
        fh.write(pending[:40].encode())
    res = audit.verify(path)
    assert res.ok and res.interrupted["state"] == "torn", res.problems
    # bytes that are not the announced line: tampering, not a crash
    path.write_bytes(good + b'{"seq":4,"forged":')
    assert not audit.verify(path).ok
    # a whole extra line that is not the announced one
    forged = pending.replace("p.json", "x.json")
    path.write_bytes(good + forged.encode() + b"\n")
    res = audit.verify(path)
    assert not res.ok and res.interrupted is None
    # the announced line written, then the one before it edited
    lines = good.decode().splitlines()
    lines[2] = lines[2].replace("lm2", "lmQ")
    path.write_text("\n".join(lines + [pending]) + "\n")
    assert not audit.verify(path).ok
