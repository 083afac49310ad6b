"""Presets plan from validated landmarks only, check the side against the head's own mid-plane, and say so
in their output, the plan file and ``misen plan check`` (issue 13, finding 2); plans keep each landmark's
status, who and when, and the registration used (finding 3)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from misen_app.cli import main
from misen_app.core.planning import presets
from misen_app.core.planning.plan_file import Plan, PlanLandmark, load_plan, save_plan
from misen_app.core.planning.patient_space import PlanRegistration

_spec = importlib.util.spec_from_file_location("_synth_head_rules", Path(__file__).with_name("test_planning_presets.py"))
synth = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(synth)


@pytest.fixture(scope="module")
def head():
    return synth.build_head(spacing=2.0, yaw_deg=0.0)


def _entries(lm, status="validated", flagged=()):
    return [PlanLandmark(k, np.asarray(v, float), status, "dr_a", "2026-01-01T10:00:00+00:00",
                         0.1 if k in flagged else 0.9, k in flagged) for k, v in lm.items()]


def test_presets_refuse_unvalidated_and_flagged_landmarks(head):
    _, lm, _ = head
    with pytest.raises(presets.UnvalidatedLandmarksError) as exc:
        presets.check_planning_landmarks(_entries(lm, "auto", flagged=("left_tragus",)))
    assert set(exc.value.problems) == set(presets.LANDMARK_NAMES)
    assert "flagged low confidence" in exc.value.problems["left_tragus"]
    assert "flagged" not in exc.value.problems["right_tragus"]
    mixed = _entries(lm)
    mixed[0] = PlanLandmark(mixed[0].name, mixed[0].position_lps, "corrected")
    with pytest.raises(presets.UnvalidatedLandmarksError, match="moved by hand but not validated"):
        presets.check_planning_landmarks(mixed)
    ok = presets.check_planning_landmarks(_entries(lm))
    assert ok.warnings == () and ok.unvalidated == ()
    forced = presets.check_planning_landmarks(_entries(lm, "auto", flagged=("left_tragus",)), allow_unvalidated=True)
    assert "UNVALIDATED" in forced.warnings[0] and "left_tragus" in forced.warnings[0]
    assert set(forced.unvalidated) == set(presets.LANDMARK_NAMES)
    with pytest.raises(presets.PresetError, match="missing: left_tragus"):
        presets.check_planning_landmarks([e for e in _entries(lm) if e.name != "left_tragus"])


def test_kocher_side_check_refuses_swapped_landmarks(head):
    vol, lm, _ = head
    swapped = {"right_tragus": lm["left_tragus"], "left_tragus": lm["right_tragus"],
               "right_medial_canthus": lm["left_medial_canthus"], "left_medial_canthus": lm["right_medial_canthus"]}
    with pytest.raises(presets.PresetError, match="side check failed: the right Kocher entry lies .* patient's left"):
        presets.propose_kocher(vol, swapped, side="right")


def test_kocher_uses_the_heads_own_midplane_when_the_landmark_plane_is_tilted(head):
    vol, lm, truth = head
    # Roll the landmarks 30 deg about the anterior-posterior axis through the head centre (the ~30 deg
    # tilt seen with bad landmarks on the GE trauma CT).
    t = np.radians(30.0)
    rot = np.array([[np.cos(t), 0, -np.sin(t)], [0, 1, 0], [np.sin(t), 0, np.cos(t)]])
    tilted = {k: rot @ np.asarray(v, float) for k, v in lm.items()}
    prop = presets.propose_kocher(vol, tilted, side="right")
    fc = prop.evidence["frame_check"]
    assert fc["source"].startswith("head symmetry") and 25 < fc["tilt_from_head_deg"] < 35
    assert any("implausible" in w for w in prop.warnings)
    assert prop.entry_lps[0] < fc["head_centre_lps"][0] - 15  # right of the mid-sagittal plane (LPS x)
    assert abs(prop.midsagittal_normal @ [1.0, 0.0, 0.0]) > 0.99
    # with the good landmarks the frame is trusted as it is
    good = presets.propose_kocher(vol, lm, side="right")
    assert good.evidence["frame_check"]["source"] == "landmarks" and good.evidence["frame_check"]["tilt_from_head_deg"] < 5


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_kocher_refuses_automatic_landmarks_and_insisting_is_recorded(head, capsys, tmp_path, write_mha):
    vol, lm, _ = head
    ct = write_mha(vol, tmp_path / "head.mha")
    # the form ``misen landmarks --json`` writes: automatic, two flagged
    lm_file = tmp_path / "lm.json"
    lm_file.write_text(json.dumps({"landmarks": {
        k: {"position": list(map(float, v)), "status": "auto", "confidence": 0.1,
            "evidence": {"flagged": k.endswith("canthus")}} for k, v in lm.items()}}))
    code, out, err = _run(capsys, "plan", "kocher", str(ct), "--side", "right", "--landmarks", str(lm_file), "--json")
    r = json.loads(out)
    assert code == 3 and r["refused"] is True and "refused" in err
    assert set(r["unvalidated"]) == set(presets.LANDMARK_NAMES)
    assert "flagged" in r["unvalidated"]["left_medial_canthus"] and r["warnings"]
    plan_path = tmp_path / "k.json"
    code, out, _ = _run(capsys, "plan", "kocher", str(ct), "--side", "right", "--landmarks", str(lm_file),
                        "--allow-unvalidated", "--json", "--out", str(plan_path))
    r = json.loads(out)
    assert code == 0 and r["refused"] is False
    assert any("UNVALIDATED" in w and "left_medial_canthus" in w for w in r["warnings"])
    assert r["entry"][0] < -15  # right side (LPS x < 0 for this head centred on x = 0)
    saved = json.loads(plan_path.read_text())
    assert any("UNVALIDATED" in w for w in saved["warnings"])
    assert {lm["name"]: lm["status"] for lm in saved["landmarks"]} == dict.fromkeys(presets.LANDMARK_NAMES, "auto")
    assert {lm["name"] for lm in saved["landmarks"] if lm["flagged"]} == {"left_medial_canthus", "right_medial_canthus"}
    code, out, _ = _run(capsys, "plan", "check", str(plan_path), "--volume", str(ct), "--json")
    chk = json.loads(out)
    assert code == 0 and any("UNVALIDATED" in w for w in chk["warnings"])
    code, out, _ = _run(capsys, "plan", "check", str(plan_path), "--volume", str(ct))
    assert "PLAN WARNING: PLANNED FROM UNVALIDATED LANDMARKS" in out


def test_plan_round_trip_keeps_status_who_when_and_registration(tmp_path):
    plan = Plan(volume={"study_uid": "1.2", "series_uid": "1.2.3", "shape": [2, 3, 4], "spacing_mm": [1.0, 1.0, 1.0],
                        "voxel_to_lps": np.eye(4).tolist(), "sha256": "ab" * 32})  # a complete identity (issue 15)
    plan.landmarks = [PlanLandmark("right_tragus", np.array([-70.0, 1, 2]), "validated", "dr_a",
                                   "2026-12-17T06:10:00+00:00", 0.81, False),
                      PlanLandmark("left_tragus", np.array([70.0, 1, 2]), "corrected", "dr_b",
                                   "2026-12-17T06:11:00+00:00", 0.12, True)]
    m = np.eye(4)
    m[:3, 3] = [10, 20, 30]
    plan.registration = PlanRegistration(m, np.array([[0.0, 0, 0], [50, 0, 0], [0, 50, 0]]), 1.5, 0.9,
                                         "registration panel (SIMULATED patient points)")
    plan.registration_info = {"fiducial_ids": ["1", "3", "4"], "simulated": True,
                              "simulation": {"fle_mm": 2.0, "seed": 7}}
    plan.add_warning("PLANNED FROM UNVALIDATED LANDMARKS: left_tragus")
    back = load_plan(save_plan(plan, tmp_path / "p.json"))
    assert [(l.name, l.status, l.by, l.at, l.confidence, l.flagged) for l in back.landmarks] == \
        [(l.name, l.status, l.by, l.at, l.confidence, l.flagged) for l in plan.landmarks]
    assert np.allclose(back.registration.ct_to_patient, m) and back.registration.fle_mm == 1.5
    assert "SIMULATED" in back.registration.source
    assert back.registration_info == plan.registration_info and back.warnings == plan.warnings


@pytest.mark.shared_data
@pytest.mark.slow
def test_ge_trauma_ct_kocher_with_automatic_landmarks(shared_data, capsys, tmp_path):
    """The done-when of issue 13 on the real gantry-tilted GE head CT: the finder flags every landmark;
    ``plan kocher`` refuses them, and with ``--allow-unvalidated`` names them and keeps the right entry
    on the patient's right of the head (the landmark mid-plane is tilted ~30 deg: the head's own is used)."""
    ct = shared_data / "dicom" / "ge_trauma_head_gantry_tilt"
    if not ct.is_dir():
        pytest.skip("GE trauma CT not in shared data")
    code, out, _ = _run(capsys, "plan", "kocher", str(ct), "--side", "right", "--allow-unvalidated", "--json")
    r = json.loads(out)
    assert code == 0
    flagged = [k for k, v in r["landmark_status"].items() if v["flagged"]]
    assert flagged, "the finder flags the GE landmarks (slices up to 7 mm apart)"
    head_x = r["evidence"]["frame_check"]["head_centre_lps"][0]
    assert r["entry"][0] < head_x - 10
    assert any("UNVALIDATED" in w and all(n in w for n in flagged) for w in r["warnings"])
    # the same automatic landmarks without insisting: refused with the reason
    lm_file = tmp_path / "ge_lm.json"
    lm_file.write_text(json.dumps({"landmarks": r["landmark_status"] | {
        k: {"position": r["landmarks"][k], **v} for k, v in r["landmark_status"].items()}}))
    code, out, _ = _run(capsys, "plan", "kocher", str(ct), "--side", "right", "--landmarks", str(lm_file), "--json")
    ref = json.loads(out)
    assert code == 3 and ref["refused"] and set(flagged) <= set(ref["unvalidated"])


def test_cli_haematoma_landmarks_follow_the_kocher_rules(head, capsys, tmp_path, write_mha):
    """Before: `plan haematoma --landmarks` used automatic, flagged landmarks silently (exit 0, no warning)."""
    vol, lm, _ = head
    ct = write_mha(vol, tmp_path / "head.mha")
    lm_file = tmp_path / "lm.json"
    lm_file.write_text(json.dumps({"landmarks": {
        k: {"position": list(map(float, v)), "status": "auto", "confidence": 0.1,
            "evidence": {"flagged": k == "left_tragus"}} for k, v in lm.items()}}))
    seed = "--seed=-40,20,25"  # the synthetic head's haematoma
    code, out, err = _run(capsys, "plan", "haematoma", str(ct), seed, "--landmarks", str(lm_file), "--json")
    r = json.loads(out)
    assert code == 3 and r["refused"] is True and "refused" in err
    assert set(r["unvalidated"]) == set(presets.LANDMARK_NAMES) and "flagged" in r["unvalidated"]["left_tragus"]
    plan_path = tmp_path / "h.json"
    code, out, _ = _run(capsys, "plan", "haematoma", str(ct), seed, "--landmarks", str(lm_file),
                        "--allow-unvalidated", "--json", "--out", str(plan_path))
    r = json.loads(out)
    assert code == 0 and r["refused"] is False and r["haematoma_volume_ml"] > 3
    assert any("UNVALIDATED" in w and "left_tragus" in w for w in r["warnings"])
    saved = json.loads(plan_path.read_text())
    assert any("UNVALIDATED" in w for w in saved["warnings"])
    assert {x["name"]: x["status"] for x in saved["landmarks"]} == dict.fromkeys(presets.LANDMARK_NAMES, "auto")
    # validated landmarks: no refusal, no warning about them
    lm_file.write_text(json.dumps({"landmarks": {
        k: {"position": list(map(float, v)), "status": "validated", "by": "dr_a"} for k, v in lm.items()}}))
    code, out, _ = _run(capsys, "plan", "haematoma", str(ct), seed, "--landmarks", str(lm_file), "--json")
    r = json.loads(out)
    assert code == 0 and not any("UNVALIDATED" in w for w in r["warnings"]) and r["unvalidated_landmarks"] == []
