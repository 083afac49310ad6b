"""Radiopaque marker detection (sub-voxel centroids) and order-free pairing with a measured set."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from misen_app.core.registration import MarkerPairingError, detect_markers, pair_markers
from misen_app.core.registration.analysis import load_skull_table
from misen_app.core.volume import Volume


def _ball_volume(centres, spacing=(0.8, 0.8, 1.25), radius=2.0, hu=3000.0, shape=None, origin=(40, 60, 20),
                 noise=20.0, extra=None, seed=0):
    """CT-like volume (HU) with partial-volume balls at ``centres`` (LPS mm), by 4x supersampling."""
    sp = np.asarray(spacing, dtype=float)
    vox = np.eye(4)
    vox[:3, :3] = np.diag(sp)
    vox[:3, 3] = origin
    c = np.asarray(centres, dtype=float)
    if shape is None:
        hi = (c.max(0) + 10 - origin) / sp
        shape = tuple(int(v) for v in np.ceil(hi[::-1]))
    arr = np.zeros(shape, np.float32)
    ss = 4
    o = (np.arange(ss) + 0.5) / ss - 0.5
    for p in c:
        ijk = (p - np.asarray(origin)) / sp
        lo = np.floor(ijk - radius / sp - 2).astype(int)
        n = np.ceil(2 * radius / sp + 4).astype(int)
        acc = np.zeros((n[2], n[1], n[0]))
        for a in o:
            for b in o:
                for d in o:
                    kk, jj, ii = np.meshgrid(np.arange(n[2]) + lo[2] + d, np.arange(n[1]) + lo[1] + b,
                                             np.arange(n[0]) + lo[0] + a, indexing="ij")
                    q = np.stack([ii, jj, kk], -1) * sp + origin
                    acc += np.linalg.norm(q - p, axis=-1) < radius
        arr[lo[2]:lo[2] + n[2], lo[1]:lo[1] + n[1], lo[0]:lo[0] + n[0]] += acc / ss ** 3 * hu
    if extra is not None:
        extra(arr)
    arr += np.random.default_rng(seed).normal(0, noise, shape).astype(np.float32)
    return Volume(arr, vox)


@pytest.fixture(scope="module")
def skull_markers():
    _roles, ct, cmm = load_skull_table()
    return ct, cmm


@pytest.fixture(scope="module")
def skull_volume(skull_markers):
    ct, _ = skull_markers

    def rod_and_slab(arr):
        arr[50:54, 100:104, 40:120] = 3000.0   # a rod (not spherical)
        arr[10:40, 200:240, 150:200] = 3000.0  # a big dense block

    return _ball_volume(list(ct.values()), extra=rod_and_slab)


def test_detects_all_markers_subvoxel(skull_volume, skull_markers):
    ct, _ = skull_markers
    det = detect_markers(skull_volume, threshold_hu=1500, diameter_mm=4.0)
    assert len(det) == 16
    truth = np.array(list(ct.values()))
    d = np.linalg.norm(det.points_lps[:, None] - truth[None], axis=2)
    nearest = d.min(axis=1)
    assert np.all(nearest < 0.1), nearest          # voxels are 0.8 x 0.8 x 1.25 mm
    assert len(set(d.argmin(axis=1))) == 16
    reasons = " ".join(r for _c, r in det.rejected)
    assert "spherical" in reasons or "volume" in reasons
    assert len(det.rejected) == 2
    np.testing.assert_allclose(det.volume_mm3, 4 / 3 * np.pi * 8, rtol=0.35)


def test_marker_touching_bone_symmetric_centroid():
    """A 2 mm marker (2600 HU) resting on a 1400 HU bone plate, 0.5 mm voxels: the plain intensity
    centroid is pulled toward the plate; the point-symmetry refinement is not."""
    centre = np.array([60.0, 80.0, 30.0])
    radius = 1.0

    def plate(arr):
        # bone below the marker: z < centre_z - radius (tangent), partial voxels left as they are
        k0 = int(np.floor((centre[2] - radius - 20.0) / 0.5))
        sub = arr[:k0 + 1]
        sub[sub < 1.0] = 1400.0

    vol = _ball_volume([centre], spacing=(0.5, 0.5, 0.5), radius=radius, hu=2600.0, origin=(50, 70, 20),
                       shape=(40, 40, 40), noise=8.0, extra=plate)
    arr = vol.array
    arr[arr < -500] = -1000.0
    plain = detect_markers(vol, diameter_mm=2.0, symmetric=False)
    sym = detect_markers(vol, diameter_mm=2.0)
    assert len(plain) == 1 and len(sym) == 1
    err_plain = np.linalg.norm(plain.points_lps[0] - centre)
    err_sym = np.linalg.norm(sym.points_lps[0] - centre)
    assert err_sym < 0.06, (err_sym, err_plain)
    assert err_sym < err_plain, (err_sym, err_plain)


def test_detects_nothing_below_threshold(skull_volume):
    det = detect_markers(skull_volume, threshold_hu=5000)
    assert len(det) == 0 and det.warnings


def test_pairing_unknown_order_other_frame(skull_markers):
    ct, cmm = skull_markers
    ids = list(ct)
    perm = np.random.default_rng(1).permutation(16)
    detected = np.array([ct[ids[i]] for i in perm]) + np.random.default_rng(2).normal(0, 0.2, (16, 3))
    pairing = pair_markers(detected, cmm)
    for q, k in enumerate(perm):
        assert pairing.detected_index[ids[k]] == q
    assert pairing.rms_mm < 0.6
    assert pairing.alternative_max_residual_mm > 2.0


def test_pairing_count_mismatch(skull_markers):
    ct, cmm = skull_markers
    pts = np.array(list(ct.values()))
    with pytest.raises(MarkerPairingError, match="15 markers detected but 16"):
        pair_markers(pts[:15], cmm)
    extra = np.vstack([pts, [[300.0, 300.0, 300.0]]])
    pairing = pair_markers(extra, cmm, allow_extra_detected=True)
    assert pairing.unmatched_detected == (16,)


def test_pairing_symmetric_configuration_is_ambiguous():
    # A rectangle and its centre-offset apex: a 2-fold symmetric configuration (rotation by 180 deg).
    square = np.array([[0, 0, 0], [60, 0, 0], [60, 40, 0], [0, 40, 0], [30, 20, 25.0]])
    rot = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    measured = {f"m{i}": p @ rot.T + [5, 6, 7] for i, p in enumerate(square)}
    with pytest.raises(MarkerPairingError, match="ambiguous"):
        pair_markers(square, measured)
    # Breaking the symmetry by more than the tolerance makes it unique.
    broken = square.copy()
    broken[1] += [8.0, 0, 0]
    measured_b = {f"m{i}": p @ rot.T for i, p in enumerate(broken)}
    pairing = pair_markers(broken[::-1], measured_b)
    assert pairing.detected_index["m0"] == 4


def test_pairing_wrong_set_fails(skull_markers):
    ct, cmm = skull_markers
    rng = np.random.default_rng(3)
    with pytest.raises(MarkerPairingError, match="no rigid pairing"):
        pair_markers(rng.uniform(0, 200, (16, 3)), cmm)


@pytest.mark.slow
def test_detected_route_on_phantom_skull():
    """Thesis 3.6.7 with detected markers: the phantom skull CT (0.5 mm voxels, 2 mm markers at the Table 2
    CT positions), markers detected and paired with the CMM set without order; TRE mean below 0.6 mm."""
    demo = pytest.importorskip("misen_app.phantoms.demo")
    from misen_app.core.registration.skull_demo import detected

    volume, extras = demo.load_skull_case()   # generated once per test session (cached in the data dir)
    d = detected(volume=volume, extras=extras)
    assert d["n_detected"] == 16
    assert d["tre_mean"] < 0.6, d["tre"]
    assert d["fre_mean"] < 0.4, d["fre"]
    # Sub-voxel localisation against the phantom's truth (voxels are 0.5 mm).
    assert d["localisation_error_mean"] < 0.1, d["localisation_error"]
    assert max(d["localisation_error"].values()) < 0.2, d["localisation_error"]
