"""Weighted rigid registration (thesis Eq. 3.8-3.14), validation, leave-one-out, CLI and the skull demo."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from misen_app.core.registration import (RegistrationError, analyse, leave_one_out, register_by_id,
                                         register_points)
from misen_app.core.registration.analysis import load_skull_table, read_points_csv, write_points_csv


def _random_rigid(seed):
    rng = np.random.default_rng(seed)
    r = Rotation.random(random_state=seed).as_matrix()
    t = rng.uniform(-100, 100, 3)
    return r, t


def test_exact_recovery_of_known_transform():
    rng = np.random.default_rng(0)
    x = rng.uniform(-80, 80, (6, 3))
    r, t = _random_rigid(1)
    res = register_points(x, x @ r.T + t)
    np.testing.assert_allclose(res.rotation, r, atol=1e-10)
    np.testing.assert_allclose(res.translation, t, atol=1e-9)
    np.testing.assert_allclose(res.fre_mm, 0.0, atol=1e-9)
    np.testing.assert_allclose(res.matrix[:3, :3], r, atol=1e-10)
    np.testing.assert_allclose(res.apply(x[0]), x[0] @ r.T + t, atol=1e-9)


def test_reflection_fix_on_coplanar_points():
    # Four coplanar points: the unconstrained SVD solution can be a reflection; Eq. 3.13's det term fixes it.
    x = np.array([[0, 0, 0], [50, 0, 0], [0, 40, 0], [50, 40, 0.0]])
    r, t = _random_rigid(5)
    y = x @ r.T + t + np.random.default_rng(2).normal(0, 0.5, x.shape)
    res = register_points(x, y)
    assert np.linalg.det(res.rotation) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(res.rotation, r, atol=0.03)


def test_mirrored_input_gives_rotation_not_reflection():
    x = np.array([[0, 0, 0], [60, 0, 0], [0, 40, 0], [10, 10, 30.0]])
    y = x * np.array([-1, 1, 1])  # mirror image: no rotation fits
    res = register_points(x, y)
    assert np.linalg.det(res.rotation) == pytest.approx(1.0, abs=1e-12)
    assert res.fre_rms_mm > 1.0


def test_weights_follow_eq_3_8():
    # With one fiducial at weight 0 its disturbance has no effect on the transform.
    rng = np.random.default_rng(3)
    x = rng.uniform(-50, 50, (5, 3))
    r, t = _random_rigid(4)
    y = x @ r.T + t
    y_bad = y.copy()
    y_bad[2] += [10.0, -5.0, 3.0]
    res = register_points(x, y_bad, weights=[1, 1, 0, 1, 1])
    np.testing.assert_allclose(res.rotation, r, atol=1e-10)
    assert res.fre_mm[2] == pytest.approx(np.linalg.norm([10, -5, 3]), abs=1e-8)
    # Weighted FRE (Eq. 3.8) counts omega^2.
    res2 = register_points(x, y_bad, weights=[1, 1, 2, 1, 1])
    expected = np.sqrt(np.sum(np.array([1, 1, 4, 1, 1]) * res2.fre_mm ** 2) / 5)
    assert res2.fre_weighted_mm == pytest.approx(expected, abs=1e-12)
    # Doubling all weights changes nothing.
    res3 = register_points(x, y_bad, weights=[2, 2, 4, 2, 2])
    np.testing.assert_allclose(res3.matrix, res2.matrix, atol=1e-10)


def test_heavier_weight_pulls_fit_towards_fiducial():
    rng = np.random.default_rng(7)
    x = rng.uniform(-50, 50, (5, 3))
    y = x + rng.normal(0, 1.0, x.shape)
    light = register_points(x, y, weights=[1, 1, 1, 1, 1])
    heavy = register_points(x, y, weights=[1, 1, 5, 1, 1])
    assert heavy.fre_mm[2] < light.fre_mm[2]


@pytest.mark.parametrize("moving, fixed, msg", [
    (np.zeros((2, 3)), np.zeros((2, 3)), "at least 3"),
    (np.zeros((4, 3)), np.zeros((3, 3)), "unequal"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), np.zeros((3, 3)), "non-finite"),
    (np.zeros((3, 2)), np.zeros((3, 2)), "shape"),
    (np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0.1, 0]]), np.zeros((4, 3)), "collinear"),
    (np.ones((3, 3)), np.ones((3, 3)), "coincide"),
])
def test_invalid_inputs_raise(moving, fixed, msg):
    with pytest.raises(RegistrationError, match=msg):
        register_points(moving, fixed)
    assert issubclass(RegistrationError, ValueError)


def test_patient_points_that_coincide_or_line_up_are_refused():
    """Session 6: only the CT side was checked; three patient points read as 0,0,0 (a digitiser writing zeros)
    registered (exit 0) with a rotation nobody measured."""
    x = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]])
    with pytest.raises(RegistrationError, match="patient side.*coincide"):
        register_points(x, np.zeros((4, 3)))
    with pytest.raises(RegistrationError, match="patient side.*collinear"):
        register_points(x, np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0.0]]))
    assert register_points(x, x + 1.0).fre_rms_mm < 1e-9


def test_nearly_collinear_warns():
    x = np.array([[0, 0, 0], [40, 0, 0], [80, 0, 0], [40, 4, 0.0]])
    res = register_points(x, x)
    assert any("nearly collinear" in w for w in res.warnings)
    res_ok = register_points(x * [1, 10, 1], x * [1, 10, 1])
    assert not any("collinear" in w for w in res_ok.warnings)


def test_too_few_positive_weights():
    x = np.random.default_rng(0).uniform(size=(4, 3)) * 50
    with pytest.raises(RegistrationError, match="positive weight"):
        register_points(x, x, weights=[1, 1, 0, 0])
    with pytest.raises(RegistrationError, match="non-negative"):
        register_points(x, x, weights=[1, 1, -1, 1])


def test_match_by_id_and_missing_ids():
    rng = np.random.default_rng(1)
    pts = {f"p{i}": rng.uniform(-50, 50, 3) for i in range(5)}
    r, t = _random_rigid(2)
    fixed = {k: v @ r.T + t for k, v in reversed(list(pts.items()))}  # other order
    res = register_by_id(pts, fixed, ["p0", "p2", "p4", "p1"])
    np.testing.assert_allclose(res.rotation, r, atol=1e-10)
    assert res.ids == ("p0", "p2", "p4", "p1")
    with pytest.raises(RegistrationError, match="p9"):
        register_by_id(pts, fixed, ["p0", "p1", "p9"])
    with pytest.raises(RegistrationError, match="non-fiducial"):
        register_by_id(pts, fixed, ["p0", "p1", "p2"], weights={"p4": 2.0})


def test_fle_estimate_from_fre():
    x = np.array([[0, 0, 0], [60, 0, 0], [0, 50, 0], [10, 10, 40.0]])
    y = x + np.array([[0.5, 0, 0], [0, -0.4, 0], [0, 0, 0.3], [-0.2, 0.2, 0]])
    res = register_points(x, y)
    assert res.fle_estimate_mm == pytest.approx(res.fre_rms_mm / np.sqrt(1 - 2 / 4), abs=1e-12)


def test_published_skull_table_matches_thesis():
    """Thesis Section 3.6.8: FRE mean 0.18 mm (0.10-0.26), TRE mean 0.28 mm (sd 0.11, 0.09-0.46)."""
    _roles, ct, cmm = load_skull_table()
    an = analyse(ct, cmm, ["1", "3", "4", "7"])
    fre = an.result.fre_mm
    assert fre.mean() == pytest.approx(0.18, abs=0.005)
    assert fre.min() == pytest.approx(0.10, abs=0.015)
    assert fre.max() == pytest.approx(0.26, abs=0.005)
    s = an.tre_stats()
    assert len(an.tre_mm) == 12
    assert s["mean"] == pytest.approx(0.28, abs=0.005)
    assert s["sd"] == pytest.approx(0.11, abs=0.005)
    assert s["min"] == pytest.approx(0.09, abs=0.005)
    assert s["max"] == pytest.approx(0.46, abs=0.005)
    assert np.linalg.det(an.result.rotation) == pytest.approx(1.0, abs=1e-12)


def test_leave_one_out_flags_displaced_fiducial():
    rng = np.random.default_rng(11)
    x = rng.uniform(-70, 70, (7, 3))
    y = x + rng.normal(0, 0.3, x.shape)
    y[4] += [6.0, 0.0, -4.0]
    loo = leave_one_out(x, y)
    assert loo.outliers == ("5",)
    assert loo.residual_mm[4] > 5.0
    assert np.all(loo.residual_mm[np.arange(7) != 4] < 5.0)
    # Known answer: the residual of an exactly-consistent point left out is zero.
    loo0 = leave_one_out(x, x)
    np.testing.assert_allclose(loo0.residual_mm, 0.0, atol=1e-9)
    assert loo0.outliers == ()


def _write_csvs(tmp_path):
    roles, ct, cmm = load_skull_table()
    write_points_csv(tmp_path / "ct.csv", ct, comment="CT, LPS mm")
    # patient file without header, with a comment and a blank line
    lines = ["# CMM measured", ""] + [f"{k},{v[0]},{v[1]},{v[2]}" for k, v in cmm.items()]
    (tmp_path / "patient.csv").write_text("\n".join(lines) + "\n")
    return ct, cmm


def test_read_points_csv_formats(tmp_path):
    ct, cmm = _write_csvs(tmp_path)
    a = read_points_csv(tmp_path / "ct.csv")
    b = read_points_csv(tmp_path / "patient.csv")
    assert list(a) == list(ct) and list(b) == list(cmm)
    np.testing.assert_allclose(b["7"], cmm["7"], atol=1e-9)
    (tmp_path / "bad.csv").write_text("id,x,y,z\n1,0,0,0\n2,a,0,0\n")
    with pytest.raises(ValueError, match="bad.csv:3"):
        read_points_csv(tmp_path / "bad.csv")


def test_cli_register_json(tmp_path, capsys):
    from misen_app.cli import main

    _write_csvs(tmp_path)
    rc = main(["register", "--moving", str(tmp_path / "ct.csv"), "--fixed", str(tmp_path / "patient.csv"),
               "--fiducials", "1,3,4,7", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("matrix", "rotation", "translation", "fre", "fle_estimate", "tre", "predicted_tre",
                "leave_one_out", "warnings"):
        assert key in out
    assert set(out["fre"]["per_fiducial"]) == {"1", "3", "4", "7"}
    assert out["fre"]["mean"] == pytest.approx(0.181, abs=0.001)
    assert out["tre"]["mean"] == pytest.approx(0.275, abs=0.001)
    assert len(out["tre"]["per_target"]) == 12 and len(out["predicted_tre"]["per_target"]) == 12
    assert set(out["leave_one_out"]) == {"1", "3", "4", "7"}
    assert np.asarray(out["matrix"]).shape == (4, 4)
    for k in ("mean", "sd", "min", "max"):
        assert k in out["tre"]


def test_cli_register_all_common_and_weights(tmp_path, capsys):
    from misen_app.cli import main

    _write_csvs(tmp_path)
    rc = main(["register", "--moving", str(tmp_path / "ct.csv"), "--fixed", str(tmp_path / "patient.csv"),
               "--weights", "1=2,3=0.5", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["fre"]["per_fiducial"]) == 16 and out["tre"]["per_target"] == {}
    assert out["weights"]["1"] == 2.0 and out["weights"]["3"] == 0.5


def test_cli_register_error_is_one_line(tmp_path, capsys):
    from misen_app.cli import main

    _write_csvs(tmp_path)
    rc = main(["register", "--moving", str(tmp_path / "ct.csv"), "--fixed", str(tmp_path / "patient.csv"),
               "--fiducials", "1,3,99", "--json"])
    assert rc == 1
    out = json.loads(capsys.readouterr().out)
    assert "99" in out["error"]


def test_cli_tre(tmp_path, capsys):
    from misen_app.cli import main
    from misen_app.core.registration import tre_fitzpatrick_1998

    fid = np.array([[0, 0, 0], [80, 0, 0], [0, 60, 0], [20, 20, 50.0]])
    write_points_csv(tmp_path / "f.csv", {str(i): p for i, p in enumerate(fid)})
    rc = main(["tre", "--fiducials", str(tmp_path / "f.csv"), "--fle", "2", "--points=10,10,10;-50,80,20", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    expected = tre_fitzpatrick_1998(fid, 2.0, np.array([[10, 10, 10], [-50, 80, 20.0]]))
    np.testing.assert_allclose(out["tre"], expected, atol=1e-9)


def test_cli_demo_skull_json(capsys, monkeypatch):
    from misen_app.cli import main

    rc = main(["demo", "skull", "--trials", "300", "--seed", "1", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for part in ("published", "detected", "fle_experiment"):
        assert part in out
    pub = out["published"]
    assert pub["fre_mean"] == pytest.approx(0.18, abs=0.005)
    assert pub["tre_mean"] == pytest.approx(0.28, abs=0.005)
    assert len(pub["fre"]) == 4 and len(pub["tre"]) == 12
    c = out["fle_experiment"]
    assert c["trials"] == 300 and len(c["fre"]) == 4 and len(c["tre"]) == 12
    # FRE RMS against (1 - 2/N) FLE^2 and TRE RMS against the 1998 prediction, within Monte Carlo noise.
    assert c["fre_rms"] == pytest.approx(c["analytic"]["fre_rms"], rel=0.06)
    assert c["tre_rms"] == pytest.approx(c["analytic"]["tre_rms"], rel=0.08)
    # The thesis's single trial (FRE 3.4, TRE 3.4) lies within the central 90% of trial means.
    assert c["distributions"]["fre_trial_mean"]["p5"] < 3.4 < c["distributions"]["fre_trial_mean"]["p95"]
    assert c["distributions"]["tre_trial_mean"]["p5"] < 3.4 < c["distributions"]["tre_trial_mean"]["p95"]
    d = out["detected"]
    import importlib.util

    if importlib.util.find_spec("misen_app.phantoms.skull") is not None:
        assert "error" not in d, d.get("error")
        assert d["n_detected"] == 16 and d["tre_mean"] < 0.6
        assert len(d["fre"]) == 4 and len(d["tre"]) == 12
    else:
        assert "error" in d and d["fre"] == {}


def test_fle_experiment_is_seeded():
    from misen_app.core.registration.skull_demo import fle_experiment

    a = fle_experiment(5.0, 50, seed=3)
    b = fle_experiment(5.0, 50, seed=3)
    c = fle_experiment(5.0, 50, seed=4)
    assert a["tre_mean"] == b["tre_mean"]
    assert a["tre_mean"] != c["tre_mean"]


def test_session_recomputes_live_and_colours():
    from misen_app.core.registration.session import RegistrationSession

    _roles, ct, cmm = load_skull_table()
    s = RegistrationSession()
    events = []
    s.changed.connect(lambda: events.append(1))
    with s.batch():
        s.set_moving_points(ct, source="table")
        s.set_fixed_points(cmm)
        for k in ct:
            if k not in ("1", "3", "4", "7"):
                s.set_role(k, "target")
    assert len(events) == 1
    assert s.fiducial_ids() == ["1", "3", "4", "7"]
    assert s.analysis.result.fre_mean_mm == pytest.approx(0.181, abs=0.001)
    assert s.analysis.tre_stats()["mean"] == pytest.approx(0.275, abs=0.001)
    assert all(s.colour_of(k) == "green" for k in s.fiducial_ids())
    s.set_fixed("3", cmm["3"] + [3.0, 0, 0])        # one edit, one recompute
    assert len(events) == 2 and s.colour_of("3") in ("amber", "red")
    s.set_included("3", False)
    assert s.fiducial_ids() == ["1", "4", "7"] and "3" in s.target_ids()
    s.set_included("4", False)
    assert s.analysis is None and "at least 3" in s.error
    s2 = RegistrationSession.from_dict(s.to_dict())
    assert s2.fiducial_ids() == s.fiducial_ids() and s2.error == s.error


def test_session_simulated_measurement_recovers_transform():
    from misen_app.core.registration.session import RegistrationSession

    _roles, ct, _cmm = load_skull_table()
    s = RegistrationSession()
    s.set_moving_points({k: ct[k] for k in ("1", "3", "4", "7", "11")})
    s.set_role("11", "target")
    m = s.simulate_patient_measurement(0.0, seed=1)
    np.testing.assert_allclose(s.ct_to_patient, m, atol=1e-9)
    s.simulate_patient_measurement(5.0, seed=1)
    assert 0.5 < s.analysis.result.fre_rms_mm < 8.0
    model = s.tre_model()
    assert model.tre_rms_mm(ct["11"], 5.0) == pytest.approx(
        float(np.asarray(__import__("misen_app.core.registration", fromlist=["x"]).tre_fitzpatrick_1998(
            np.array([ct[k] for k in ("1", "3", "4", "7")]), 5.0, ct["11"]))), rel=1e-9)


def test_html_report(tmp_path):
    from misen_app.core.registration.report import write_registration_report, write_skull_report
    from misen_app.core.registration.skull_demo import fle_experiment, published

    _roles, ct, cmm = load_skull_table()
    path = write_registration_report(tmp_path / "r.html", analyse(ct, cmm, ["1", "3", "4", "7"]))
    text = path.read_text()
    assert text.count("data:image/png;base64,") == 2
    assert "0.110" in text and "0.287" in text  # FRE of marker 1, TRE of target 2
    demo = {"published": published(), "detected": {"error": "no phantom"}, "fle_experiment": fle_experiment(5, 50, 0)}
    text2 = write_skull_report(tmp_path / "s.html", demo).read_text()
    assert text2.count("data:image/png;base64,") == 5 and "no phantom" in text2
