"""The gate's contract with the inspectors: verdicts name their action (checked against their keys), one
rule for revocable overrides, overrides audit the image hash taken when the verdict was made, and the
whole procedure incision -> retraction -> drilling -> dura -> instrument insertion driven from the CLI
with real `misen inspect ... --json | misen gate verdict STATE -` pipes on generated images of a camera
session (frames saved as files), the 'Robot: done' frame boundary included."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from misen_app.model.gating import HASHED_AT_OVERRIDE, HASHED_AT_VERDICT, GatingError, GatingMachine, StepState

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Generated frames (complete) of the three inspected actions, as PNG files, and their context."""
    from misen_app.phantoms.surgical_images import make_scene

    d = tmp_path_factory.mktemp("frames")
    out = {}
    for action in ("incision", "retraction", "burrhole"):
        img, info = make_scene(action, True, 0, 3)
        cv2.imwrite(str(d / f"{action}.png"), img)
        if action == "incision":
            cv2.imwrite(str(d / "before.png"), info["before"])
        out[action] = info
    return d, out


def _awaiting(m, name, **finish):
    m.start(name)
    m.finish(name, **finish)


def test_verdict_action_explicit_checked_or_guessed(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    src = {"file": "x.png", "taken_at": 4e9}
    m = GatingMachine(("vision",))
    _awaiting(m, "incision")
    # a verdict that says incision but carries the keys of a retraction verdict: refused
    with pytest.raises(GatingError, match="keys are those of a retraction verdict"):
        m.report_verdict("incision", {"action": "incision", "complete": True, "inscribed_circle": None,
                                      "diameter_mm": 20.0, "source": src})
    with pytest.raises(GatingError, match="details say"):
        m.report_verdict("incision", {"action": "incision", "complete": True, "source": src,
                                      "details": {"action": "burrhole", "circle": None}})
    with pytest.raises(GatingError, match="unknown action"):
        m.report_verdict("incision", {"action": "dura", "complete": True, "source": src})
    assert m.step("incision").reports == {}
    # older JSON without the key: guessed from its keys, and the report says so
    m.report_verdict("incision", {"complete": True, "segments_with_line": 6, "residual": 0.0, "source": src})
    rep = m.step("incision").reports["vision"]
    assert rep.outcome == "complete" and "guessed" in rep.note and "no 'action' key" in rep.note
    assert m.step("incision").state is StepState.CONFIRMED
    _awaiting(m, "retraction")
    m.report_verdict("retraction", {"action": "retraction", "complete": False, "inscribed_circle": None,
                                    "source": src})
    assert m.step("retraction").reports["vision"].note == ""      # explicit: nothing guessed
    assert GatingMachine.from_dict(m.to_dict()).step("incision").reports["vision"].note == rep.note


def test_inspect_json_names_its_action_and_hashes_what_it_read(misen_json, touch_now, tmp_path, monkeypatch, scenes):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    d, info = scenes
    rc, v = misen_json("inspect", "retraction", d / "retraction.png", "--angle", info["retraction"]["incision_angle_deg"])
    assert rc == 0 and v["action"] == "retraction" and {"complete", "inscribed_circle", "diameter_mm"} <= set(v)
    assert v["source"]["file_sha256"] == hashlib.sha256((d / "retraction.png").read_bytes()).hexdigest()
    rc, b = misen_json("inspect", "burrhole", d / "burrhole.png")
    assert rc == 0 and b["action"] == "burrhole" and {"complete", "score", "circle", "features"} <= set(b)
    st = tmp_path / "g.json"
    for args in (("new", st, "--sensors", "vision"), ("start", st), ("finish", st)):
        assert misen_json("gate", *args)[0] == 0
    s, e = info["incision"]["incision_start"], info["incision"]["incision_end"]
    touch_now(d / "incision.png")    # a picture taken after 'finish'
    rc, i = misen_json("inspect", "incision", d / "before.png", d / "incision.png", "--start=%s,%s" % s,
                 "--end=%s,%s" % e)
    assert rc == 0 and i["action"] == "incision" and {"complete", "segments_with_line", "residual"} <= set(i)
    assert set(i["source"]) >= {"before", "after", "before_sha256", "after_sha256", "inspected_at"}
    # the gate warns when it has to guess (older JSON without "action")
    old = {k: v for k, v in i.items() if k != "action"}
    (tmp_path / "old.json").write_text(json.dumps(old))
    rc, out = misen_json("gate", "verdict", st, tmp_path / "old.json")
    assert rc == 0 and "guessed" in out["warnings"][0] and "guessed" in out["steps"][0]["reports"]["vision"]["note"]


def test_override_audits_the_hash_taken_with_the_verdict(misen_json, touch_now, tmp_path, monkeypatch, scenes):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    d, _info = scenes
    img = tmp_path / "burrhole.png"
    img.write_bytes((d / "burrhole.png").read_bytes())
    original = hashlib.sha256(img.read_bytes()).hexdigest()
    st = tmp_path / "g.json"
    m = GatingMachine(("vision",))
    for name in ("incision", "retraction"):
        _awaiting(m, name)
        m.override(name, "seen", "dr a")
    (tmp_path / "g.json").write_text(json.dumps({"format": "misen-gating-1", "machine": m.to_dict()}))
    for args in (("start", st), ("finish", st)):
        assert misen_json("gate", *args)[0] == 0
    touch_now(img)                   # the picture is taken after 'finish'
    rc, v = misen_json("inspect", "burrhole", img)
    (tmp_path / "v.json").write_text(json.dumps({**v, "complete": False, "outcome": "incomplete"}))
    assert misen_json("gate", "verdict", st, tmp_path / "v.json")[0] == 0
    # the image on disk changes before the override: the audit names the one the verdict came from
    cv2.imwrite(str(img), np.zeros((30, 40, 3), np.uint8))
    assert misen_json("gate", "override", st, "--reason", "dura seen by eye", "--user", "dr a")[0] == 0
    rec = json.loads((tmp_path / "data" / "audit" / "audit.jsonl").read_text().splitlines()[-1])
    src = rec["fields"]["sensors"]["vision"]["source"]
    assert src["file_sha256"] == original and src["hashed"] == HASHED_AT_VERDICT
    assert str(tmp_path) not in json.dumps(rec)
    # a live frame's verdict carries the hash of its pixels
    from misen_app.core.inspection.verdict import frame_source, image_sha256
    from misen_app.io.cameras import Frame

    frame = Frame(camera_id="cam0", index=3, timestamp_s=0.5, image=np.ones((4, 5, 3), np.uint8))
    assert frame_source(frame)["image_sha256"] == image_sha256(np.ones((4, 5, 3), np.uint8))
    assert image_sha256(np.ones((5, 4, 3), np.uint8)) != image_sha256(np.ones((4, 5, 3), np.uint8))
    # older verdict JSON without a hash: the file is hashed at the override, and the record says so
    from misen_app.model.gating import audit_source

    late = audit_source({"file": str(d / "burrhole.png")})
    assert late["file_sha256"] == original and late["hashed"] == HASHED_AT_OVERRIDE


def test_revocable_is_one_rule(misen_json, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision",))
    assert m.revocable() == (None, "no step was overridden")
    _awaiting(m, "incision")
    m.override("incision", "seen", "dr a")
    assert m.revocable() == ("incision", "")
    m.start("retraction")
    name, why = m.revocable()
    assert name is None and "retraction has already started" in why
    with pytest.raises(GatingError, match="already started"):
        m.revoke_override(None, "oops", "dr a")
    # the CLI asks the machine: what the rule says is what `misen gate revoke` does
    st = tmp_path / "g.json"
    m2 = GatingMachine(("vision",))
    _awaiting(m2, "incision")
    m2.override("incision", "seen", "dr a")
    st.write_text(json.dumps({"format": "misen-gating-1", "machine": m2.to_dict()}))
    monkeypatch.setattr(GatingMachine, "revocable", lambda self, name=None: (None, "the rule says no"))
    rc, out = misen_json("gate", "revoke", st, "--reason", "r", "--user", "u")
    assert rc == 1 and "the rule says no" in out["error"]
    monkeypatch.undo()
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    rc, out = misen_json("gate", "revoke", st, "--reason", "r", "--user", "u")
    assert rc == 0 and out["steps"][0]["state"] == "failed"


def test_resume_after_a_restart(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    m = GatingMachine(("vision",), camera_ids=("cam0",), session_id="S1")
    assert not m.underway
    _awaiting(m, "incision", last_frame={"session": "S1", "camera_id": "cam0", "frame_index": 3})
    m.report("incision", "vision", False, source={"session": "S1", "camera_id": "cam0", "frame_index": 4})
    assert m.underway and m.step("incision").state is StepState.FAILED
    r = GatingMachine.from_dict(m.to_dict())
    assert r.resume() == ["the incision vision verdict (incomplete)"]
    # the verdict of the lost session no longer blocks, nor counts: inspect again on the new session
    assert r.session_id is None and r.step("incision").state is StepState.AWAITING
    # the frame mark of the lost session is gone; the time of the robot's 'done' stays (older images refused)
    assert r.step("incision").finished_mark == {"time_s": m.step("incision").finished_mark["time_s"]}
    for name in ("incision", "retraction", "drilling", "dura", "instrument_insertion"):
        if r.step(name).state is StepState.READY:
            r.start(name)
            r.finish(name)
        r.override(name, "by eye", "dr a")
    assert not r.underway                       # all done: nothing to take up after a restart


def _sh(script: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", "set -o pipefail\n" + script], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=120)


def test_whole_procedure_from_the_cli_with_pipes(misen_json, tmp_path, monkeypatch, scenes):
    """A procedure bound to camera cam0, session S1; frames are files; `finish --last-frame N` is the
    pane's 'Robot: done'. Each vision step: the frame at the boundary is refused, a newer one confirms."""
    d, info = scenes
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    env = {**os.environ, "PYTHONPATH": str(REPO), "MISEN_DATA_DIR": str(tmp_path / "data")}
    misen = f"'{sys.executable}' -m misen_app"
    st = tmp_path / "run.json"
    assert misen_json("gate", "new", st, "--sensors", "vision,encoder", "--camera", "cam0", "--session", "S1")[0] == 0
    s, e = info["incision"]["incision_start"], info["incision"]["incision_end"]
    r = info["retraction"]
    inspect = {
        "incision": f"inspect incision before.png incision.png --start={s[0]},{s[1]} --end={e[0]},{e[1]}",
        "retraction": (f"inspect retraction retraction.png --angle {r['incision_angle_deg']} "
                       f"--prong-spacing {r['prong_spacing_mm']} --planned-diameter {r['planned_diameter_mm']}"),
        "drilling": "inspect burrhole burrhole.png",
    }
    frame = 10
    for step in ("incision", "retraction", "drilling"):
        assert misen_json("gate", "start", st)[0] == 0
        rc, out = misen_json("gate", "finish", st, "--last-frame", frame)
        assert rc == 0 and out["steps"][[x["name"] for x in out["steps"]].index(step)]["finished_mark"]["frame_index"] == frame
        if step == "incision":   # the frame the robot's 'done' was marked at: refused
            res = _sh(f"{misen} {inspect[step]} --camera cam0 --frame {frame} --session S1 --json "
                      f"| {misen} gate verdict '{st}' - --json", d, env)
            assert res.returncode == 1, res.stdout + res.stderr
            assert "taken before the robot reported" in json.loads(res.stdout)["error"]
        # a newer frame, piped into the gate
        res = _sh(f"{misen} {inspect[step]} --camera cam0 --frame {frame + 1} --session S1 --json "
                  f"| {misen} gate verdict '{st}' - --json", d, env)
        assert res.returncode == 0, res.stdout + res.stderr
        out = json.loads(res.stdout)
        row = out["steps"][[x["name"] for x in out["steps"]].index(step)]
        assert row["reports"]["vision"]["outcome"] == "complete", row
        assert row["reports"]["vision"]["source"]["frame_index"] == frame + 1
        if step == "retraction":   # a verdict of another action is refused (burr-hole frame for drilling later)
            res = _sh(f"{misen} inspect burrhole burrhole.png --camera cam0 --frame {frame + 2} --session S1 --json"
                      f" | {misen} gate verdict '{st}' - --json", d, env)
            assert res.returncode == 1 and "not for retraction" in json.loads(res.stdout)["error"]
        if "encoder" in row["sensors"]:
            assert misen_json("gate", "report", st, "encoder", "complete")[0] == 0
        frame += 10
    for step in ("dura", "instrument_insertion"):
        for args in (("start", st), ("finish", st, "--last-frame", frame), ("report", st, "encoder", "complete")):
            assert misen_json("gate", *args)[0] == 0
        frame += 10
    rc, out = misen_json("gate", "status", st)
    assert rc == 0 and out["current"] is None and out["next_action"] == "All steps are done."
    assert [x["state"] for x in out["steps"]] == ["confirmed"] * 5
    # a verdict made before the robot reported done is refused even without a camera frame
    m = GatingMachine(("vision",))
    m.start("incision")
    m.finish("incision", now=100.0)
    with pytest.raises(GatingError, match="made before the robot reported"):
        m.report_verdict("incision", {"action": "incision", "complete": True, "segments_with_line": 6,
                                      "source": {"file": "a.png", "inspected_at": 99.0}})
