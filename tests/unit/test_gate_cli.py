"""`misen gate ...`: the inspection pane's state machine driven headless with --json, a state file between
commands, real `misen inspect` verdicts of generated images with known labels."""

from __future__ import annotations

import json


def _inspect(run, touch, d, row, out):
    touch(d / row["image"])   # a new picture of the cut (a file older than 'finish' shows it before its end)
    rc, v = run("inspect", "incision", d / row["before"], d / row["image"],
                 f"--start={row['start_x']},{row['start_y']}", f"--end={row['end_x']},{row['end_y']}")
    assert rc == 0
    out.write_text(json.dumps(v))
    return v


def test_gate_sequence_headless(misen_json, touch_now, tmp_path, monkeypatch, incisions_seed7):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    d, rows = incisions_seed7
    st = tmp_path / "run.json"
    rc, out = misen_json("gate", "new", st, "--sensors", "vision,encoder")
    assert rc == 0 and out["current"] == "incision" and out["steps"][0]["state"] == "ready"
    assert misen_json("gate", "new", st)[1]["error"].endswith("(use --force to start a new procedure over it)")
    rc, out = misen_json("gate", "start", st, "--step", "retraction")
    assert rc == 1 and "incision is not confirmed" in out["error"]
    assert misen_json("gate", "start", st)[0] == 0
    assert misen_json("gate", "finish", st)[1]["steps"][0]["state"] == "awaiting confirmation"
    # the incomplete cut: vision says incomplete -> failed; retraction may not start
    v = _inspect(misen_json, touch_now, d, rows[1], tmp_path / "v_bad.json")
    assert not v["complete"]
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_bad.json")
    assert rc == 0 and out["steps"][0]["state"] == "failed"
    assert "retry" in out["next_action"]
    # a refused transition leaves the file unchanged
    before = st.read_bytes()
    rc, out = misen_json("gate", "override", st, "--reason", "  ")
    assert rc == 1 and "needs a reason" in out["error"] and st.read_bytes() == before
    # retry, the complete cut, the encoder: confirmed, retraction ready
    for args in (("retry",), ("finish",)):
        assert misen_json("gate", *args, st)[0] == 0
    _inspect(misen_json, touch_now, d, rows[0], tmp_path / "v_ok.json")
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_ok.json")
    assert rc == 0 and out["steps"][0]["reports"]["vision"]["outcome"] == "complete"
    assert out["steps"][0]["state"] == "awaiting confirmation"        # the encoder is missing
    rc, out = misen_json("gate", "report", st, "encoder", "complete")
    assert out["steps"][0]["state"] == "confirmed" and out["current"] == "retraction"
    # the incision verdict is not a retraction verdict
    assert misen_json("gate", "start", st)[0] == 0 and misen_json("gate", "finish", st)[0] == 0
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_ok.json")
    assert rc == 1 and "not for retraction" in out["error"]
    # an uncertain verdict (retraction without scale) never confirms; an override with a reason does
    (tmp_path / "v_unc.json").write_text(json.dumps({"complete": True, "uncertain": True, "inscribed_circle": None,
                                                     "source": {"file": str(d / rows[0]["image"]), "taken_at": 4e9}}))
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_unc.json")
    assert out["steps"][1]["reports"]["vision"] == {**out["steps"][1]["reports"]["vision"], "complete": False,
                                                    "outcome": "uncertain"}
    assert misen_json("gate", "report", st, "encoder", "complete")[1]["steps"][1]["state"] == "failed"
    rc, out = misen_json("gate", "override", st, "--reason", "opening measured with a ruler", "--user", "dr t")
    assert rc == 0 and out["steps"][1]["state"] == "overridden" and out["current"] == "drilling"
    rc, out = misen_json("gate", "revoke", st, "--reason", "ruler was on the wrong side", "--user", "dr t")
    assert rc == 0 and out["steps"][1]["state"] == "failed" and out["steps"][2]["state"] == "locked"
    log = (tmp_path / "data" / "audit" / "audit.jsonl").read_text()
    assert [json.loads(x)["event"] for x in log.splitlines()] == ["inspection.override", "inspection.override_revoked"]
    assert str(d) not in log and str(tmp_path) not in log           # image paths stay out of the audit log
    rc, out = misen_json("gate", "status", st)
    assert rc == 0 and out["current"] == "retraction"


def test_gate_bad_files_and_camera_sessions(misen_json, touch_now, tmp_path, monkeypatch, incisions_seed7):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    d, rows = incisions_seed7
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    rc, out = misen_json("gate", "status", bad)
    assert rc == 1 and "broken.json: not a gating state file" in out["error"]
    st = tmp_path / "cam.json"
    assert misen_json("gate", "new", st, "--camera", "cam0", "--session", "S1")[0] == 0
    for args in (("start",), ("finish",)):
        assert misen_json("gate", *args, st)[0] == 0
    _inspect(misen_json, touch_now, d, rows[0], tmp_path / "v_ok.json")
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_ok.json")   # an image file, not camera cam0
    assert rc == 1 and "image file" in out["error"]
    rc, out = misen_json("gate", "verdict", st, bad)
    assert rc == 1 and "broken.json: not a verdict" in out["error"]
    v = {"action": "incision", "complete": True, "details": {"status": "complete"},
         "source": {"camera_id": "cam0", "frame_index": 4, "session": "S0", "taken_at": 4e9}}
    (tmp_path / "v_old.json").write_text(json.dumps(v))
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_old.json")
    assert rc == 1 and "another camera session" in out["error"]
    v["source"]["session"] = "S1"
    (tmp_path / "v_s1.json").write_text(json.dumps(v))
    rc, out = misen_json("gate", "verdict", st, tmp_path / "v_s1.json")
    assert rc == 0 and out["steps"][0]["state"] == "awaiting confirmation"   # the encoder is still missing
