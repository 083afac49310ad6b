"""A result file made on one CT is refused on another by the CLI (the robotics engineer's chain of
``--json`` documents): ``misen landmarks --json`` and ``misen register --json`` name the CT they were
made on (``volume``, a plan's volume block) and ``misen plan kocher|haematoma|check --landmarks``,
``plan check|send --registration`` refuse them on another CT, naming the file (exit 1).

Before: landmarks found on one head planned a Kocher trajectory on another head with exit 0 and no word
about it; a registration of another CT predicted the TRE of a plan."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from misen_app.cli import main
from misen_app.core.planning.plan_file import volume_identity
from misen_app.core.volume import Volume

_spec = importlib.util.spec_from_file_location("_synth_head_resvol", Path(__file__).with_name("test_planning_presets.py"))
synth = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(synth)


@pytest.fixture(scope="module")
def two_heads(tmp_path_factory, write_mha):
    """The synthetic head and a second CT of it that differs (another patient's scan, as far as a
    result is concerned), written as MHA; their identities as the loader sees them."""
    from misen_app.io.loader import load_volume

    d = tmp_path_factory.mktemp("heads")
    vol, lm, _ = synth.build_head(spacing=2.0, yaw_deg=0.0)
    a = write_mha(vol, d / "a.mha")
    other = Volume(array=vol.array.copy(), voxel_to_lps=vol.voxel_to_lps.copy())
    other.array[2, 3, 4] += 100.0
    b = write_mha(other, d / "b.mha")
    return a, b, lm, volume_identity(load_volume(a)), volume_identity(load_volume(b))


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _landmarks_doc(lm, volume_block=None, status="validated"):
    doc = {"landmarks": {k: {"position": list(map(float, v)), "status": status, "by": "dr_a"} for k, v in lm.items()}}
    if volume_block is not None:
        doc["volume"] = volume_block
    return doc


def test_landmarks_of_another_ct_are_refused_by_the_presets_and_plan_check(two_heads, capsys, tmp_path):
    a, b, lm, ident_a, ident_b = two_heads
    foreign = tmp_path / "lm_b.json"
    foreign.write_text(json.dumps(_landmarks_doc(lm, ident_b)))
    code, out, err = _run(capsys, "plan", "kocher", a, "--side", "right", "--landmarks", foreign, "--json")
    r = json.loads(out)
    assert code == 1 and "lm_b.json" in r["error"] and "another CT" in r["error"] and "voxel values differ" in r["error"]
    assert r["error_type"] == "ForeignResultError" and "lm_b.json" in err
    code, out, _ = _run(capsys, "plan", "haematoma", a, "--seed=-40,20,25", "--landmarks", foreign, "--json")
    assert code == 1 and "another CT" in json.loads(out)["error"]
    # the same landmarks stamped with this CT's identity plan as before
    own = tmp_path / "lm_a.json"
    own.write_text(json.dumps(_landmarks_doc(lm, ident_a)))
    plan = tmp_path / "k.json"
    code, out, _ = _run(capsys, "plan", "kocher", a, "--side", "right", "--landmarks", own, "--json", "--out", plan)
    r = json.loads(out)
    assert code == 0 and r["refused"] is False and not any("names no CT" in w for w in r["warnings"])
    # plan check with the other CT's landmarks (for the mid-sagittal plane): refused
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", a, "--landmarks", foreign, "--json")
    assert code == 1 and "lm_b.json" in json.loads(out)["error"]
    # a file that names no CT still plans, and says it could not be checked
    bare = tmp_path / "lm_bare.json"
    bare.write_text(json.dumps(_landmarks_doc(lm)))
    code, out, _ = _run(capsys, "plan", "kocher", a, "--side", "right", "--landmarks", bare, "--json")
    assert code == 0 and any("lm_bare.json names no CT" in w for w in json.loads(out)["warnings"])


def test_registration_carries_its_ct_and_is_refused_on_another(two_heads, capsys, tmp_path, monkeypatch):
    a, b, lm, ident_a, ident_b = two_heads
    theta = np.deg2rad(15)
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    pat = {k: rot @ np.asarray(v, float) + [5.0, -3.0, 2.0] for k, v in lm.items()}
    (tmp_path / "pat.csv").write_text("id,x,y,z\n" + "".join(f"{k},{v[0]},{v[1]},{v[2]}\n" for k, v in pat.items()))
    # the landmarks JSON as moving points: its CT goes into the registration
    (tmp_path / "lm_b.json").write_text(json.dumps(_landmarks_doc(lm, ident_b, status="auto")))
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "lm_b.json", "--fixed", tmp_path / "pat.csv", "--json")
    reg_b = json.loads(out)
    assert code == 0 and reg_b["volume"]["sha256"] == ident_b["sha256"]
    assert reg_b["fre"]["rms"] < 1e-6
    assert any("not validated" in w and "right_tragus" in w for w in reg_b["warnings"])
    (tmp_path / "reg_b.json").write_text(json.dumps(reg_b))
    # --volume names the CT of CSV points; it must agree with a JSON's own
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "lm_b.json", "--fixed", tmp_path / "pat.csv",
                        "--volume", a, "--json")
    assert code == 1 and "another CT" in json.loads(out)["error"]
    (tmp_path / "ct.csv").write_text("id,x,y,z\n" + "".join(f"{k},{v[0]},{v[1]},{v[2]}\n" for k, v in lm.items()))
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "ct.csv", "--fixed", tmp_path / "pat.csv",
                        "--volume", a, "--json")
    reg_a = json.loads(out)
    assert code == 0 and reg_a["volume"]["sha256"] == ident_a["sha256"]
    (tmp_path / "reg_a.json").write_text(json.dumps(reg_a))
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "ct.csv", "--fixed", tmp_path / "pat.csv", "--json")
    assert code == 0 and json.loads(out)["volume"] is None  # CSV points alone name no CT
    (tmp_path / "reg_none.json").write_text(out)

    plan = tmp_path / "p.json"
    assert _run(capsys, "plan", "new", "--volume", a, "--name", "A", "--entry=-60,0,40", "--target=-10,0,10",
                "--out", plan)[0] == 0
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", a, "--registration", tmp_path / "reg_b.json", "--json")
    r = json.loads(out)
    assert code == 1 and "reg_b.json" in r["error"] and "another CT" in r["error"]
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", a, "--registration", tmp_path / "reg_a.json", "--json")
    r = json.loads(out)
    assert code == 0 and r["trajectories"][0]["predicted_tre_at_target_mm"] is not None
    # plan send refuses before connecting (nothing listens on this port)
    code, out, _ = _run(capsys, "plan", "send", plan, "--registration", tmp_path / "reg_b.json", "--port", "1", "--json")
    assert code == 1 and "reg_b.json" in json.loads(out)["error"] and "plan p.json" in json.loads(out)["error"]
    # a registration that names no CT is sent, and says it was not checked, as plan check does (before: silent)
    from misen_app.core.planning import igtl

    monkeypatch.setattr(igtl, "send_plan", lambda p, host, port, **kw: igtl.SendReport(
        host, port, ("STRING:PlanInfo",), 2, kw.get("frame", "ct"), "LPS", tuple(igtl.plan_cautions(p))))
    code, out, _ = _run(capsys, "plan", "send", plan, "--registration", tmp_path / "reg_none.json", "--json")
    assert code == 0 and any("reg_none.json names no CT" in w for w in json.loads(out)["warnings"]), out


def test_misen_landmarks_json_names_its_ct(two_heads, capsys):
    a, _b, _lm, ident_a, _ident_b = two_heads
    code, out, _ = _run(capsys, "landmarks", a, "--json")
    assert code == 0
    doc = json.loads(out)
    assert doc["volume"]["sha256"] == ident_a["sha256"] and doc["volume"]["shape"] == ident_a["shape"]


def test_register_ct_landmarks_onto_triangulated_points_carries_the_camera_session(two_heads, capsys, tmp_path):
    """The camera panel's Register from the command line: `misen triangulate --json` as --fixed (before: a
    CSV only, so the chain landmarks -> triangulate -> register needed hand conversion and lost the camera
    session); a point seen by one camera is left out and named, never guessed."""
    a, _b, lm, ident_a, _ident_b = two_heads
    shift = np.array([3.0, -2.0, 400.0])
    tri = {"points": {k: {"position": list(np.asarray(v, float) + shift), "covariance": np.diag([0.04, 0.04, 0.5]).tolist(),
                          "status": "ok", "views": 2} for k, v in lm.items() if k != "left_tragus"},
           "session": {"calibration_sha256": "c" * 64, "camera_ids": ["cam0", "cam1"]}}
    tri["points"]["left_tragus"] = {"position": None, "covariance": None, "status": "too_few_views",
                                    "message": "seen by 1 camera(s); at least 2 are needed", "views": 1}
    (tmp_path / "tri.json").write_text(json.dumps(tri))
    (tmp_path / "lm_a.json").write_text(json.dumps(_landmarks_doc(lm, ident_a)))
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "lm_a.json", "--fixed", tmp_path / "tri.json", "--json")
    r = json.loads(out)
    assert code == 0 and sorted(r["fiducials"]) == sorted(k for k in lm if k != "left_tragus")
    np.testing.assert_allclose(np.asarray(r["matrix"])[:3, 3], shift, atol=1e-6)
    assert r["camera_session"] == tri["session"] and r["volume"]["sha256"] == ident_a["sha256"]
    assert np.isclose(r["fle_per_fiducial_mm"]["right_tragus"], np.sqrt(0.58))
    assert any("not triangulated" in w and "left_tragus" in w for w in r["warnings"])
    del tri["session"]                    # points that name no session: no camera_session (before: {})
    (tmp_path / "tri_nosession.json").write_text(json.dumps(tri))
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "lm_a.json", "--fixed", tmp_path / "tri_nosession.json",
                        "--json")
    r = json.loads(out)
    assert code == 0 and "camera_session" not in r and any("name no camera session" in w for w in r["warnings"])
    (tmp_path / "bad.json").write_text(json.dumps({"points": [1, 2]}))
    code, out, _ = _run(capsys, "register", "--moving", tmp_path / "lm_a.json", "--fixed", tmp_path / "bad.json", "--json")
    assert code == 1 and "bad.json" in json.loads(out)["error"]


def test_a_registration_file_that_is_not_one_is_named(tmp_path):
    """Before: 'registration JSON has no ct_to_patient...' without the file (a landmarks file given by mistake)."""
    from misen_app.core.planning.patient_space import PlanRegistrationError, registration_from_json

    (tmp_path / "lm.json").write_text(json.dumps({"right_tragus": [1.0, 2.0, 3.0]}))
    with pytest.raises(PlanRegistrationError, match=r"^registration lm\.json: .*no 'ct_to_patient'"):
        registration_from_json(tmp_path / "lm.json")


def test_plan_commands_choose_the_series_of_a_folder_with_two(two_heads, capsys, tmp_path):
    """A trauma head CT folder holds a bone and a soft-tissue reconstruction. Before: the plan commands had
    no --series (misen landmarks/info/gui do) and loaded the largest series, so a plan made on the other
    was refused by `plan check` with no way to choose, and `plan new`/`kocher` could not plan on it."""
    from misen_app.io.dicom_writer import write_ct_series
    from misen_app.io.loader import load_volume

    a, *_ = two_heads
    vol = load_volume(a)
    folder = tmp_path / "study"
    small = Volume(array=vol.array[10:90].copy(), voxel_to_lps=vol.voxel_to_lps.copy())
    write_ct_series(vol, folder / "soft", series_description="soft", series_instance_uid="1.2.826.0.1.3680043.8.498.1")
    write_ct_series(small, folder / "bone", series_description="bone", series_instance_uid="1.2.826.0.1.3680043.8.498.2",
                    study_instance_uid=None)
    plan = tmp_path / "bone_plan.json"
    code, out, _ = _run(capsys, "plan", "new", "--volume", folder, "--series", "1.2.826.0.1.3680043.8.498.2",
                        "--name", "A", "--entry=-60,0,40", "--target=-10,0,10", "--out", plan, "--json")
    assert code == 0 and json.loads(out)["volume"]["series_uid"] == "1.2.826.0.1.3680043.8.498.2"
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", folder, "--json")
    r = json.loads(out)
    assert code == 0 and r["volume_matches"] is True and r["trajectories"][0]["name"] == "A"
    # naming the other series is still refused, naming what differs
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", folder, "--series", "1.2.826.0.1.3680043.8.498.1",
                        "--json")
    assert code == 1 and "series UID differs" in json.loads(out)["error"]


def test_critical_labels_of_another_grid_are_refused(two_heads, capsys, tmp_path):
    """Before: only the shape was compared; labels of another scan of the same size (512 x 512 x N is common)
    set the critical structures of this CT's plan check."""
    import SimpleITK as sitk

    from misen_app.io.loader import load_volume

    a, *_ = two_heads
    vol = load_volume(a)
    labels = np.zeros(vol.shape, np.uint8)
    labels[40:60, 40:60, 40:60] = 11
    for name, shift in (("own.nii.gz", 0.0), ("other.nii.gz", 12.5)):
        img = sitk.GetImageFromArray(labels)
        img.SetSpacing(tuple(float(v) for v in vol.spacing))
        img.SetOrigin(tuple(float(v) + shift for v in vol.origin_lps))
        img.SetDirection(tuple(float(v) for v in vol.direction.ravel()))
        sitk.WriteImage(img, str(tmp_path / name))
    plan = tmp_path / "p.json"
    assert _run(capsys, "plan", "new", "--volume", a, "--name", "A", "--entry=-60,0,40", "--target=-10,0,10",
                "--out", plan)[0] == 0
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", a, "--critical-labels", tmp_path / "other.nii.gz",
                        "--critical-label-values", "11", "--json")
    assert code == 1 and "other.nii.gz is not on the CT's grid" in json.loads(out)["error"]
    code, out, _ = _run(capsys, "plan", "check", plan, "--volume", a, "--critical-labels", tmp_path / "own.nii.gz",
                        "--critical-label-values", "11", "--json")
    assert code == 0 and json.loads(out)["trajectories"][0]["min_distance_to_critical_mm"] is not None
