"""FRE/FLE/TRE theory against Monte Carlo (Fitzpatrick 1998; Danilchenko & Fitzpatrick 2011)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.registration import (FleModel, RegistrationError, TreField, fle_from_fre, fre_from_fle,
                                         simulate, tre_fitzpatrick_1998, tre_model)
from misen_app.core.registration.analysis import load_skull_table

N_TRIALS = 20000  # ~0.2 s each; MC relative SE of an RMS ~ 1/sqrt(2 n) ~ 0.5 %


@pytest.fixture(scope="module")
def skull():
    _roles, ct, _cmm = load_skull_table()
    fid = np.array([ct[k] for k in ("1", "3", "4", "7")])
    targets = np.array([ct[k] for k in ct if k not in ("1", "3", "4", "7")])
    return fid, targets


def test_1998_known_answer_centred_axis_aligned():
    # Fiducials at +-a on x and +-b on y (centred, axes = coordinate axes). f_k^2: mean squared
    # distance from axis k: f_x^2 = b^2/2, f_y^2 = a^2/2, f_z^2 = (a^2+b^2)/2.
    a, b = 40.0, 20.0
    fid = np.array([[a, 0, 0], [-a, 0, 0], [0, b, 0], [0, -b, 0]])
    r = np.array([10.0, 30.0, 50.0])
    d2 = np.array([30 ** 2 + 50 ** 2, 10 ** 2 + 50 ** 2, 10 ** 2 + 30 ** 2])
    f2 = np.array([b ** 2 / 2, a ** 2 / 2, (a ** 2 + b ** 2) / 2])
    expected = np.sqrt(4.0 / 4 * (1 + np.sum(d2 / f2) / 3))
    assert tre_fitzpatrick_1998(fid, 2.0, r) == pytest.approx(expected, abs=1e-12)
    # Translated and rotated copies give the same answer (the scikit-surgerycore bug would not).
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix()
    t = np.array([120.0, -40.0, 300.0])
    assert tre_fitzpatrick_1998(fid @ rot.T + t, 2.0, rot @ r + t) == pytest.approx(expected, abs=1e-10)


def test_fre_fle_relation():
    assert fre_from_fle(5.0, 4) == pytest.approx(5.0 * np.sqrt(0.5), abs=1e-12)
    assert fle_from_fre(fre_from_fle(3.0, 7), 7) == pytest.approx(3.0, abs=1e-12)
    with pytest.raises(RegistrationError):
        fre_from_fle(1.0, 2)


def test_danilchenko_equals_1998_isotropic(skull):
    fid, targets = skull
    rng = np.random.default_rng(0)
    pts = np.vstack([targets, rng.uniform(-50, 250, (500, 3))])
    np.testing.assert_allclose(tre_model(fid, 3.0).tre_rms_mm(pts), tre_fitzpatrick_1998(fid, 3.0, pts),
                               rtol=1e-10, atol=1e-12)
    m = tre_model(fid, 3.0)
    assert np.sqrt(np.mean(m.fre_expected_mm ** 2)) == pytest.approx(fre_from_fle(3.0, 4), abs=1e-10)


def test_tre_scales_linearly_with_fle_and_cached_field(skull):
    fid, targets = skull
    m1 = tre_model(fid, 1.0)
    np.testing.assert_allclose(m1.tre_rms_mm(targets, 4.0), tre_model(fid, 4.0).tre_rms_mm(targets), rtol=1e-12)
    f = TreField(m1, 2.0)
    a = f(targets)
    f.fle_scale = 6.0
    np.testing.assert_allclose(f(targets), 3.0 * a, rtol=1e-12)
    assert f.geometry_factor(targets) is f.geometry_factor(targets)
    assert f.geometry_factor(targets.copy()) is f.geometry_factor(targets)      # same values, new array
    moved = targets.copy()
    moved[3, 1] += 1.0
    assert f.geometry_factor(moved) is not f.geometry_factor(targets)
    np.testing.assert_allclose(f(moved), m1.tre_rms_mm(moved, 6.0), rtol=1e-12)


@pytest.mark.parametrize("kind", ["gaussian", "fixed_magnitude"])
def test_monte_carlo_matches_1998_isotropic(skull, kind):
    fid, targets = skull
    res = simulate(fid, FleModel(kind, 5.0), N_TRIALS, np.random.default_rng(42), targets_moving=targets)
    predicted = tre_fitzpatrick_1998(fid, 5.0, targets)
    np.testing.assert_allclose(res.tre_rms_per_target(), predicted, rtol=0.03)
    assert np.sqrt(np.mean(res.fre_rms_mm ** 2)) == pytest.approx(fre_from_fle(5.0, 4), rel=0.02)
    np.testing.assert_allclose(res.fre_rms_per_fiducial(), tre_model(fid, 5.0).fre_expected_mm, rtol=0.03)


def test_monte_carlo_matches_danilchenko_anisotropic_weighted(skull):
    fid, targets = skull
    rng = np.random.default_rng(7)
    covs = []
    for s in ([3.0, 1.0, 0.5], [1.0, 2.5, 1.0], [0.5, 0.5, 4.0], [2.0, 2.0, 2.0]):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        covs.append(q @ np.diag(np.square(s)) @ q.T)
    covs = np.array(covs)
    weights = np.array([1.0, 2.0, 0.7, 1.3])
    res = simulate(fid, FleModel("anisotropic", covariances=covs), N_TRIALS, rng, targets_moving=targets,
                   weights=weights)
    model = tre_model(fid, covs, weights=weights)
    np.testing.assert_allclose(res.tre_rms_per_target(), model.tre_rms_mm(targets), rtol=0.03)
    np.testing.assert_allclose(res.fre_rms_per_fiducial(), model.fre_expected_mm, rtol=0.03)
    # And the anisotropic prediction genuinely differs from the isotropic one with the same RMS.
    iso = tre_fitzpatrick_1998(fid, float(np.sqrt(np.trace(covs, axis1=1, axis2=2).mean())), targets)
    assert np.max(np.abs(model.tre_rms_mm(targets) / iso - 1)) > 0.1


def test_per_landmark_isotropic_fle(skull):
    fid, targets = skull
    fle = np.array([1.0, 4.0, 4.0, 1.0])
    res = simulate(fid, FleModel("gaussian", tuple(fle)), N_TRIALS, np.random.default_rng(5), targets_moving=targets)
    np.testing.assert_allclose(res.tre_rms_per_target(), tre_model(fid, fle).tre_rms_mm(targets), rtol=0.03)


def test_fle_in_both_spaces(skull):
    fid, targets = skull
    res = simulate(fid, FleModel("gaussian", 3.0, space="both"), N_TRIALS, np.random.default_rng(9),
                   targets_moving=targets)
    np.testing.assert_allclose(res.tre_rms_per_target(), tre_fitzpatrick_1998(fid, 3.0, targets), rtol=0.03)


def test_tre_covariance_trace_matches(skull):
    fid, targets = skull
    m = tre_model(fid, 2.0)
    for t in targets[:3]:
        assert np.sqrt(np.trace(m.tre_covariance(t))) == pytest.approx(m.tre_rms_mm(t), abs=1e-10)


def test_simulate_validates():
    fid = np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0.0]])
    with pytest.raises(TypeError):
        simulate(fid, FleModel(), 10, 42)
    with pytest.raises(RegistrationError):
        FleModel("uniform")
    with pytest.raises(RegistrationError):
        simulate(fid[:2], FleModel(), 10, np.random.default_rng(0))


def test_principal_planes_match_standard_orientations():
    from misen_app.core.registration.overlay import principal_planes, tre_plane_figure

    fid = np.array([[-70, 0, 0], [70, 0, 2], [-15, -60, 15], [15, -60, 15.0]])  # tragi and canthi-like
    planes = principal_planes(fid)
    assert [p.name for p in planes] == ["axial", "coronal", "sagittal"]
    ax, co, sa = planes
    np.testing.assert_allclose(ax.origin_lps, fid.mean(0), atol=1e-12)
    assert ax.u_lps @ [1, 0, 0] > 0.95 and ax.v_lps @ [0, 1, 0] > 0.9
    assert co.u_lps @ [1, 0, 0] > 0.95 and co.v_lps @ [0, 0, -1] > 0.9
    assert sa.u_lps @ [0, 1, 0] > 0.9 and sa.v_lps @ [0, 0, -1] > 0.9
    for p in planes:
        assert abs(p.u_lps @ p.v_lps) < 1e-12
    fig = tre_plane_figure(tre_model(fid, 1.0), 5.0, fid, extent_mm=100.0, pixel_mm=2.0)
    assert len(fig.axes) == 3
