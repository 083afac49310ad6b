"""Plan file: schema round trip, atomic save, volume matching, autosave and recovery."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from misen_app.core.planning import plan_file as pf
from misen_app.core.planning.patient_space import PlanRegistration, registration_from_mapping
from misen_app.core.planning.trajectory import Trajectory, TrajectoryError
from misen_app.core.volume import Volume


@pytest.fixture()
def volume():
    rng = np.random.default_rng(1)
    v = Volume.from_spacing(rng.normal(0, 10, (8, 10, 12)).astype(np.float32), (0.5, 0.5, 2.0), (-3, -2, 1))
    v.metadata.update(series_instance_uid="1.2.3.4", study_instance_uid="1.2.3")
    return v


def _plan(volume):
    plan = pf.Plan.for_volume(volume)
    plan.add(Trajectory("a", [0, 0, 0], [0, 0, 50], diameter_mm=2.5))
    plan.add(Trajectory("b", [1, 2, 3], [4, 5, 60], kind="kocher", notes=["x"]))
    plan.landmarks = [pf.PlanLandmark("left_tragus", np.array([70.0, 0, 0]), "validated", "u", "t")]
    plan.registration = PlanRegistration(np.eye(4), np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0.0]]), 1.0)
    plan.coronal_suture_lps = [np.array([0.0, 10, 90])]
    return plan


def test_round_trip_and_schema(volume, tmp_path):
    plan = _plan(volume)
    path = pf.save_plan(plan, tmp_path / "p.json")
    d = json.loads(path.read_text())
    assert d["schema"] == "misen-plan" and d["version"] == 1
    assert d["volume"]["series_uid"] == "1.2.3.4" and d["volume"]["sha256"] == volume.content_sha256()
    assert d["author"] and d["created"] and d["modified"]
    back = pf.load_plan(path, volume=volume)
    assert back.names() == ["a", "b"] and back.get("b").kind == "kocher"
    np.testing.assert_allclose(back.get("b").target_lps, [4, 5, 60], atol=0)
    assert back.landmarks[0].status == "validated"
    assert back.registration.fle_mm == 1.0 and back.registration.fiducials_ct.shape == (3, 3)
    np.testing.assert_allclose(back.coronal_suture_lps[0], [0, 10, 90], atol=0)
    assert not list(tmp_path.glob(".p.json.*"))  # no temp file left behind


def test_duplicate_name_refused(volume):
    plan = _plan(volume)
    with pytest.raises(TrajectoryError, match="already exists"):
        plan.add(Trajectory("a", [0, 0, 0], [0, 0, 1]))
    assert plan.unique_name("a") == "a 2"


@pytest.mark.parametrize("change,what", [
    (lambda v: Volume(v.array[:, :, :-1].copy(), v.voxel_to_lps, dict(v.metadata)), "shape"),
    (lambda v: Volume.from_spacing(v.array, (0.6, 0.5, 2.0), (-3, -2, 1), metadata=dict(v.metadata)), "spacing"),
    (lambda v: Volume.from_spacing(v.array, (0.5, 0.5, 2.0), (-3, -2, 5), metadata=dict(v.metadata)), "geometry"),
    (lambda v: Volume(v.array + 1, v.voxel_to_lps, dict(v.metadata)), "voxel values"),
    (lambda v: Volume(v.array, v.voxel_to_lps, {**v.metadata, "series_instance_uid": "9.9"}), "series UID"),
])
def test_mismatch_names_what_differs(volume, tmp_path, change, what):
    path = pf.save_plan(_plan(volume), tmp_path / "p.json")
    other = change(volume)
    with pytest.raises(pf.PlanMismatchError, match=what) as info:
        pf.load_plan(path, volume=other)
    assert info.value.differences


def test_bad_files(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(pf.PlanFileError, match="not valid JSON"):
        pf.read_plan(p)
    p.write_text(json.dumps({"schema": "misen-plan", "version": 99}))
    with pytest.raises(pf.PlanFileError, match="newer"):
        pf.read_plan(p)
    p.write_text(json.dumps({"schema": "other"}))
    with pytest.raises(pf.PlanFileError, match="not a MISEN plan"):
        pf.read_plan(p)


def test_atomic_save_keeps_old_file_on_failure(volume, tmp_path, monkeypatch):
    path = pf.save_plan(_plan(volume), tmp_path / "p.json")
    before = path.read_text()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    plan = _plan(volume)
    plan.notes = "changed"
    with pytest.raises(OSError, match="disk full"):
        pf.save_plan(plan, path)
    assert path.read_text() == before
    assert not list(tmp_path.glob(".p.json.*"))


def test_autosave_and_recovery(volume, tmp_path):
    plan = _plan(volume)
    saved = pf.save_plan(plan, tmp_path / "p.json")
    assert pf.find_recovery(saved) == []
    time.sleep(0.02)
    plan.add(Trajectory("c", [0, 0, 0], [1, 1, 1]))
    auto = pf.autosave(plan)
    os.utime(auto, (time.time() + 5, time.time() + 5))  # clearly newer than the saved file
    rec = pf.find_recovery(saved)
    assert len(rec) == 1 and rec[0].plan.names() == ["a", "b", "c"]
    assert pf.find_recovery(volume=volume)[0].autosave_path == auto
    other = Volume(volume.array + 1, volume.voxel_to_lps, dict(volume.metadata))
    assert all(r.autosave_path != auto for r in pf.find_recovery(volume=other))
    pf.save_plan(plan, saved)  # saving removes the autosave
    assert not auto.exists() and pf.find_recovery(saved) == []


def test_registration_json_forms():
    own = registration_from_mapping({"ct_to_patient": np.eye(4).tolist(), "fiducials_ct": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                                     "fle_mm": 0.5})
    assert own.can_predict_tre
    eng4 = registration_from_mapping({"matrix": np.eye(4).tolist(), "fiducials": ["a", "b", "c"], "fle_estimate": 0.7})
    assert not eng4.can_predict_tre and eng4.fle_mm == 0.7
    with pytest.raises(ValueError, match="rigid"):
        registration_from_mapping({"ct_to_patient": np.diag([2.0, 2.0, 2.0, 1.0]).tolist()})


def test_predicted_tre_matches_fitzpatrick():
    from misen_app.core.planning.patient_space import trajectory_in_patient_space

    # four fiducials on a square of half-side 50 in z=0, FLE 1 mm; target on the axis at depth 0 (centroid):
    # TRE^2 = FLE^2/N (1 + 1/3 sum d_k^2/f_k^2) = 1/4 at the centroid -> 0.5 mm
    fid = np.array([[50, 50, 0], [-50, 50, 0], [-50, -50, 0], [50, -50, 0.0]])
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = [10, 20, 30]
    reg = PlanRegistration(m, fid, 1.0)
    t = Trajectory("t", [0, 0, 80], [0, 0, 0])
    ps = trajectory_in_patient_space(t, reg)
    assert ps.predicted_tre_at_target_mm == pytest.approx(0.5, abs=1e-9)
    np.testing.assert_allclose(ps.target_patient, [10, 20, 30], atol=1e-12)
    np.testing.assert_allclose(ps.direction_patient, [0, 0, -1], atol=1e-12)
    # at the entry (0, 0, 80): d_k^2 = 80^2 for the two in-plane axes (f^2 = 2500 each), 0 for the normal axis
    expected = np.sqrt(0.25 * (1 + (6400 / 2500 * 2) / 3))
    assert ps.predicted_tre_at_entry_mm == pytest.approx(expected, abs=1e-9)
