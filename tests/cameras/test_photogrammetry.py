"""Photogrammetry core against ground truth: calibration file contract, triangulation with covariance,
anisotropic registration, movement alarm, calibration from rendered ChArUco views (low resolution)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.core.photogrammetry.calibration_file import (CalibrationFileError, calibration_to_dict,
                                                            read_calibration, write_calibration)
from misen_app.core.photogrammetry.camera_model import SessionMismatch, session_identity
from misen_app.core.photogrammetry.movement import MovementMonitor
from misen_app.core.photogrammetry.patient_registration import register_ct_to_patient, reproject
from misen_app.core.photogrammetry.triangulation import triangulate
from misen_app.phantoms.camera_rig import arc_cameras


@pytest.fixture(scope="module")
def cams():
    return arc_cameras(5, size=(640, 360), seed=3)


def test_calibration_file_round_trip_and_identity(tmp_path, cams):
    p = write_calibration(tmp_path / "cal.json", cams)
    doc = json.loads(p.read_text())
    assert doc["format"] == "misen-calibration" and doc["version"] == 1
    c0 = doc["cameras"][0]
    assert set(c0) >= {"id", "image_size", "K", "dist", "R", "t", "rms_px"}
    back = read_calibration(p)
    assert [c.id for c in back] == [c.id for c in cams]
    for a, b in zip(back, cams):
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.project([[10.0, -50.0, 20.0]]), b.project([[10.0, -50.0, 20.0]]))
    assert session_identity(back) == session_identity(cams)


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d.update(format="other"), "format"),
    (lambda d: d.update(version=2), "version"),
    (lambda d: d["cameras"][0].pop("K"), "missing key 'K'"),
    (lambda d: d["cameras"][1].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "cameras[1].R"),
    (lambda d: d["cameras"][0].update(dist=[0.1, 0.2, 0.3]), "cameras[0].dist"),
    (lambda d: d["cameras"][0].update(image_size=[640]), "image_size"),
    (lambda d: d["cameras"][2].update(id="cam0"), "duplicate"),
    (lambda d: d["cameras"][0]["K"].__setitem__(0, [0, 0, 320]), "focal"),
])
def test_calibration_file_errors_name_the_problem(tmp_path, cams, mutate, needle):
    doc = json.loads(json.dumps(calibration_to_dict(cams), default=float))
    mutate(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError) as ei:
        read_calibration(p)
    assert needle in str(ei.value) and "bad.json" in str(ei.value)


def test_calibration_file_fuzz(tmp_path_factory, cams):
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    base = json.loads(json.dumps(calibration_to_dict(cams[:2]), default=float))
    folder = tmp_path_factory.mktemp("fuzz")
    values = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                       st.text(max_size=3), st.lists(st.floats(-2, 2), max_size=4))

    @hypothesis.settings(max_examples=15, deadline=None, database=None)
    @hypothesis.given(key=st.sampled_from(["id", "image_size", "K", "dist", "R", "t", "rms_px"]), value=values,
                      cam=st.integers(0, 1))
    def run(key, value, cam):
        doc = json.loads(json.dumps(base))
        doc["cameras"][cam][key] = value
        p = folder / "f.json"
        p.write_text(json.dumps(doc))
        try:
            read_calibration(p)
        except CalibrationFileError as exc:
            assert "f.json" in str(exc)

    run()
    (folder / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not valid JSON"):
        read_calibration(folder / "junk.json")


def test_opencv_yaml_import(tmp_path, cams):
    import cv2

    c = cams[1]
    p = tmp_path / "cam.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 360)
    fs.write("camera_matrix", c.K)
    fs.write("distortion_coefficients", c.dist.reshape(1, -1))
    fs.release()
    (cam,) = read_calibration(p)
    np.testing.assert_allclose(cam.K, c.K)
    np.testing.assert_allclose(cam.dist, c.dist)
    assert cam.image_size == (640, 360)


def _truth_points(rng, n=6):
    return np.array([0.0, -20.0, 15.0]) + rng.uniform(-60, 60, (n, 3))


def test_triangulation_recovers_points_and_covariance_matches_scatter(cams):
    rng = np.random.default_rng(0)
    X = _truth_points(rng, 3)
    sigma = 0.5
    errs = {i: [] for i in range(len(X))}
    covs = {}
    for _trial in range(150):
        obs = {f"p{i}": {c.id: list(c.project(x)[0] + rng.normal(0, sigma, 2)) for c in cams[1:4]}
               for i, x in enumerate(X)}
        res = triangulate(cams, obs, sigma_px=sigma)
        for i, x in enumerate(X):
            p = res.points[f"p{i}"]
            errs[i].append(p.position - x)
            covs[i] = p.covariance
    for i in range(len(X)):
        e = np.array(errs[i])
        assert np.all(np.abs(e.mean(0)) < 4 * e.std(0) / np.sqrt(len(e)))      # unbiased
        emp = np.cov(e.T)
        # predicted and empirical 3D variance agree within 25 %
        assert 0.75 < np.trace(emp) / np.trace(covs[i]) < 1.33


def test_triangulation_reports_single_view_and_rejects_a_wrong_pick(cams):
    x = np.array([5.0, -60.0, 20.0])
    obs = {"one": {"cam2": list(cams[2].project(x)[0])},
           "bad": {c.id: list(c.project(x)[0]) for c in cams[1:4]}}
    obs["bad"]["cam3"] = [obs["bad"]["cam3"][0] + 40.0, obs["bad"]["cam3"][1]]
    res = triangulate(cams, obs, sigma_px=0.5)
    assert not res.points["one"].ok and res.points["one"].status == "too_few_views"
    assert res.points["one"].to_dict()["position"] is None
    b = res.points["bad"]
    assert b.ok and b.rejected_views == ["cam3"] and np.linalg.norm(b.position - x) < 1e-3


def test_epipolar_curve_passes_through_the_true_projection(cams):
    x = np.array([20.0, -70.0, 10.0])
    a, b = cams[1], cams[3]
    curve = a.epipolar_curve(b, a.project(x)[0], depths=np.linspace(300, 700, 2001))
    assert np.min(np.linalg.norm(curve - b.project(x)[0], axis=1)) < 0.3


def test_registration_recovers_transform_with_expected_tre(cams):
    from misen_app.phantoms.camera_rig import rotation_about

    rng = np.random.default_rng(5)
    ct = {"a": [70.0, -5, 0], "b": [-70.0, -5, 0], "c": [16.0, -68, 17], "d": [-16.0, -68, 17]}
    T = np.eye(4)
    T[:3, :3] = rotation_about([0.2, 1, 0.1], 12)
    T[:3, 3] = [5, -30, 12]
    sigma = 0.5
    targets = np.array([[4.0, -14, 41], [-4.0, -14, 41], [0, -2, 31]])
    tre = []
    pred = None
    sess = session_identity(cams)
    for _ in range(120):
        obs = {k: {c.id: list(c.project(T[:3, :3] @ np.array(v) + T[:3, 3])[0] + rng.normal(0, sigma, 2))
                   for c in cams[1:4]} for k, v in ct.items()}
        tri = triangulate(cams, obs, sigma_px=sigma)
        reg = register_ct_to_patient(ct, tri.positions(), tri.covariances(), sess, {"ct": "x"})
        tre.append(np.linalg.norm(reg.apply(targets) - (targets @ T[:3, :3].T + T[:3, 3]), axis=1))
        pred = reg.predicted_tre_mm(targets)
    rms = np.sqrt(np.mean(np.array(tre) ** 2, axis=0))
    # the 2011 first-order model with the triangulation covariances predicts the measured TRE
    np.testing.assert_allclose(rms, pred, rtol=0.3)
    with pytest.raises(SessionMismatch):
        reg.check_applicable({"calibration_sha256": "other", "camera_ids": sess["camera_ids"]}, {"ct": "x"})
    with pytest.raises(SessionMismatch):
        reg.check_applicable(sess, {"ct": "y"})
    reg.check_applicable(sess, {"ct": "x"})
    rep = reproject(cams, reg, {"a": ct["a"]})
    assert set(rep) == {c.id for c in cams}


def test_movement_alarm_debounced_and_not_fired_by_noise():
    rng = np.random.default_rng(2)
    ref = {"a": np.zeros(3), "b": np.array([100.0, 0, 0])}
    cov = {k: np.eye(3) * 0.15 ** 2 for k in ref}
    mon = MovementMonitor(ref, threshold_mm=2.0, debounce_s=0.5)
    fired = []
    mon.listeners.append(lambda st: fired.append(st.time_s))
    t = 0.0
    for _ in range(600):                          # 60 s at 10 Hz of noise (and one 2.5 mm glitch)
        pos = {k: v + rng.normal(0, 0.15, 3) for k, v in ref.items()}
        if abs(t - 30.0) < 1e-9:
            pos["a"] = pos["a"] + [2.5, 0, 0]
        assert not mon.update(t, pos, cov).alarm
        t = round(t + 0.1, 6)
    shift = np.array([0.0, 3.0, 0.0])
    t0 = t
    while not mon.alarm:
        mon.update(t, {k: v + shift + rng.normal(0, 0.15, 3) for k, v in ref.items()}, cov)
        t = round(t + 0.1, 6)
        assert t - t0 < 1.0
    assert fired and 0.5 <= fired[0] - t0 < 1.0
