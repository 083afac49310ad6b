"""Head phantom truths: landmarks on the skin isosurface, pose, HU per tissue, anatomical ranges, scan range."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.phantoms.anatomy import HeadModel, sample_anatomy
from misen_app.phantoms.head import (LABELS, LANDMARK_NAMES, HeadPhantomParams, _landmarks_head,
                                     generate_head_phantom, head_rotation)


@pytest.fixture(scope="session")
def head():
    return generate_head_phantom(HeadPhantomParams(spacing_mm=1.0, rows=256, columns=256, noise_hu=0.0))


@pytest.fixture(scope="session")
def posed_head():
    return generate_head_phantom(HeadPhantomParams(spacing_mm=1.0, rows=256, columns=256, noise_hu=0.0,
                                                   yaw_deg=30.0, pitch_deg=-20.0, roll_deg=12.0, headrest=False,
                                                   vessels=False))


def _iso_distance(volume, p, normal, level=-400.0):
    """Distance from p to the level crossing of the CT along the line p + t normal (|t| <= 3 mm)."""
    t = np.arange(-3.0, 3.0001, 0.02)
    vals = volume.sample(p[None] + t[:, None] * normal[None], order=1)
    s = vals - level
    idx = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
    assert len(idx), "no isosurface crossing near the landmark"
    roots = t[idx] - s[idx] * (t[idx + 1] - t[idx]) / (s[idx + 1] - s[idx])
    return float(np.min(np.abs(roots)))


def _normal(ph, p, h=0.05):
    g = np.array([(ph.skin_sdf_lps(p + d)[0] - ph.skin_sdf_lps(p - d)[0]) / (2 * h) for d in np.eye(3) * h])
    return g / np.linalg.norm(g)


@pytest.fixture(scope="session")
def fine_posed_closed():
    """Default 0.5 mm voxels, eyes closed, oblique pose; a slab around the landmarks keeps it small."""
    return generate_head_phantom(HeadPhantomParams(spacing_mm=0.5, rows=336, columns=336, noise_hu=0.0,
                                                   eyes="closed", yaw_deg=-30.0, roll_deg=-15.0, pitch_deg=8.0,
                                                   scan_range=(-22.0, 38.0), headrest=False, vessels=False))


@pytest.mark.parametrize("fixture", ["head", "posed_head", "fine_posed_closed"])
def test_landmarks_on_skin_isosurface(fixture, request):
    ph = request.getfixturevalue(fixture)
    for name in LANDMARK_NAMES:
        p = np.asarray(ph.ground_truth["landmarks"][name])
        assert abs(ph.skin_sdf_lps(p)[0]) < 1e-3, name          # on the implicit skin surface
        d = _iso_distance(ph.volume, p, _normal(ph, p))
        assert d < 0.3, f"{name}: {d:.3f} mm from the -400 HU isosurface"


def test_pose_moves_truth_exactly(head, posed_head):
    R = head_rotation(30.0, -20.0, 12.0)
    c = np.array([0.0, -8.0, 20.0])
    for group in ("landmarks", "points"):
        for name, p in head.ground_truth[group].items():
            if name in ("ventricle_centroid", "haematoma_centroid"):
                continue
            want = R @ (np.asarray(p) - c) + c
            np.testing.assert_allclose(posed_head.ground_truth[group][name], want, atol=1e-6, err_msg=name)
    # the image moved with the truth: the eyeball label sits at the posed eye centre
    eye_head = np.array(head.model.eye_c)
    eye_lps = R @ (eye_head - c) + c
    ijk = np.round(posed_head.volume.lps_to_voxel_points(eye_lps)[0]).astype(int)
    assert posed_head.labels[ijk[2], ijk[1], ijk[0]] == LABELS["eyeball"]
    # ventricle centroid (from the labels) moves with the pose within a voxel
    vc = R @ (np.asarray(head.ground_truth["points"]["ventricle_centroid"]) - c) + c
    np.testing.assert_allclose(posed_head.ground_truth["points"]["ventricle_centroid"], vc, atol=1.0)


def test_pose_conventions():
    R = head_rotation(30.0, 0.0, 0.0)
    assert (R @ [0, -1, 0])[0] > 0.4           # + yaw: nose toward the patient's left (+x)
    R = head_rotation(0.0, 20.0, 0.0)
    assert (R @ [0, -1, 0])[2] < -0.3          # + pitch: nose down
    R = head_rotation(0.0, 0.0, 20.0)
    assert (R @ [0, 0, 1])[0] > 0.3            # + roll: vertex toward the patient's left


@pytest.mark.parametrize("label,lo,hi", [
    ("air", -1001, -999), ("skin", 10, 50), ("fat", -110, -80), ("soft_tissue", 35, 55),
    ("bone_cortical", 1000, 1800), ("bone_cancellous", 200, 900), ("grey_matter", 30, 45),
    ("white_matter", 20, 35), ("ventricle", 0, 12), ("eyeball", 5, 15),
    ("vessel", 150, 300), ("lens", 60, 110), ("headrest", -200, 0)])
def test_hu_per_label(head, label, lo, hi):
    from scipy import ndimage

    sel = ndimage.binary_erosion(head.labels == LABELS[label])    # away from partial-volume edges
    assert sel.sum() > 20, label
    med = float(np.median(head.volume.array[sel]))
    assert lo <= med <= hi, f"{label}: median {med:.0f} HU"


def test_noise_level_in_soft_tissue():
    ph = generate_head_phantom(HeadPhantomParams(spacing_mm=2.0, rows=128, columns=128, noise_hu=10.0))
    from scipy import ndimage

    core = ndimage.binary_erosion(ph.labels == LABELS["white_matter"], iterations=2)
    sd = float(np.std(ph.volume.array[core]))
    assert 8.0 < sd < 12.0


def test_anatomy_ranges_over_seeds():
    for seed in range(20):
        lm = _landmarks_head(HeadModel(sample_anatomy(seed)))
        ic = np.linalg.norm(lm["left_medial_canthus"] - lm["right_medial_canthus"])
        bt = np.linalg.norm(lm["left_tragus"] - lm["right_tragus"])
        assert 28.0 <= ic <= 38.0, (seed, ic)
        assert 130.0 <= bt <= 160.0, (seed, bt)


def test_scan_range_cuts_the_ears_and_flags_them():
    ph = generate_head_phantom(HeadPhantomParams(spacing_mm=2.0, rows=128, columns=128, noise_hu=0.0,
                                                 scan_range=(8.0, 140.0)))
    vis = ph.ground_truth["landmark_visibility"]
    assert not vis["left_tragus"] and not vis["right_tragus"]
    assert vis["left_medial_canthus"] and vis["right_medial_canthus"]
    assert "scan range" in ph.ground_truth["landmark_notes"]["left_tragus"]
    assert ph.volume.bounds_lps()[0, 2] == pytest.approx(8.0)


def test_eye_states_and_haematoma():
    for eyes in ("closed", "partial"):
        ph = generate_head_phantom(HeadPhantomParams(spacing_mm=2.0, rows=128, columns=128, noise_hu=0.0,
                                                     eyes=eyes, haematoma=((30.0, 0.0, 60.0), 15.0)))
        assert ph.ground_truth["parameters"]["eyes"] == eyes
        hc = np.asarray(ph.ground_truth["points"]["haematoma_centroid"])
        np.testing.assert_allclose(hc, [30.0, 0.0, 60.0], atol=1.5)
        vol = (ph.labels == LABELS["haematoma"]).sum() * 8.0
        assert vol == pytest.approx(4 / 3 * np.pi * 15.0 ** 3, rel=0.1)


def test_planning_truths(head):
    pts = head.ground_truth["points"]
    for side in ("left", "right"):
        k = np.asarray(pts[f"kocher_point_{side}"])
        assert abs(head.skin_sdf_lps(k)[0]) < 0.05                        # on the skin
        mid = np.asarray(pts["kocher_midline_point"])
        assert 27.0 < np.linalg.norm(k - mid) < 30.0                       # 30 mm along the curved skin
        assert (k[0] > 0) == (side == "left")
        m = np.asarray(pts[f"foramen_of_monro_{side}"])
        ijk = np.round(head.volume.lps_to_voxel_points(m)[0]).astype(int)
        assert head.labels[ijk[2], ijk[1], ijk[0]] == LABELS["ventricle"]   # inside the foramen
    n = np.asarray(pts["nasion"])
    assert abs(head.skin_sdf_lps(n)[0]) < 0.05 and n[1] < -70
    assert np.any(head.labels == LABELS["vessel"])


def test_invalid_parameters():
    from misen_app.phantoms.head import PhantomError

    with pytest.raises(PhantomError):
        generate_head_phantom(HeadPhantomParams(yaw_deg=60.0))
    with pytest.raises(PhantomError):
        generate_head_phantom(HeadPhantomParams(eyes="winking"))


def test_landmark_surface_shapes():
    """Thesis 4.3.6: the tragus apex is a convex cap (high Gaussian curvature; negative mean in the thesis's
    sign), the medial canthus lies in a concave valley (large mean curvature of the other sign)."""
    from misen_app.phantoms.head import surface_curvature

    for eyes in ("open", "partial", "closed"):
        m = HeadModel(sample_anatomy(3, eyes))
        lm = _landmarks_head(m)
        tr = surface_curvature(m.skin, lm["left_tragus"])
        assert tr["k1"] > 0.05 and tr["k2"] > 0.05 and tr["gaussian"] > 0.005, tr
        mc = surface_curvature(m.skin, lm["left_medial_canthus"])
        assert mc["mean"] < -0.1, mc
        assert abs(mc["k1"]) > 2.0 * abs(mc["k2"]), mc       # a valley: one dominant bend


def test_rolled_head_loses_one_ear_to_the_scan_range():
    ph = generate_head_phantom(HeadPhantomParams(spacing_mm=2.0, rows=128, columns=128, noise_hu=0.0,
                                                 roll_deg=10.0, scan_range=(3.0, 140.0)))
    vis = ph.ground_truth["landmark_visibility"]
    assert ph.ground_truth["landmarks"]["left_tragus"][2] < 0 < ph.ground_truth["landmarks"]["right_tragus"][2]
    assert vis == {"right_tragus": True, "right_medial_canthus": True, "left_medial_canthus": True,
                   "left_tragus": False}


def _midline_profile_y(model, zs):
    """y of the midline (x = 0) skin at heights ``zs`` (head coordinates), by rays from the front."""
    from misen_app.phantoms.head import ray_first_hit

    origins = np.stack([np.zeros_like(zs), np.full_like(zs, -160.0), zs], axis=1)
    return ray_first_hit(model.skin, origins, np.tile([0.0, 1.0, 0.0], (len(zs), 1)), 120.0, 0.2)[:, 1]


@pytest.mark.parametrize("seed", [0, 3, 6, 9])
def test_soft_tissue_nasion_is_a_clear_concavity(seed):
    """The nasion is the deepest midline point between a glabella 3-6 mm in front of it (above) and the
    nasal dorsum (below), ~10-14 mm above the medial canthi (Farkas 1994), and a clear minimum: the
    profile lies >= 0.5 mm in front of it 6 mm above and below (a flat forehead made it wander ~20 mm)."""
    from misen_app.phantoms.head import _nasion_head

    m = HeadModel(sample_anatomy(seed))
    n = _nasion_head(m)
    mc = _landmarks_head(m)["left_medial_canthus"]
    assert 9.0 < n[2] - mc[2] < 15.0
    assert abs(n[2] - m.nasion_z) < 2.0                                # the groove (the nose lifts it a little)
    y = _midline_profile_y(m, np.array([n[2] - 6.0, n[2] + 6.0]))
    assert np.all(y < n[1] - 0.5), (y, n)
    above = _midline_profile_y(m, np.arange(n[2], n[2] + 25.0, 0.5))
    glabella_depth = n[1] - above.min()
    assert 3.0 < glabella_depth < 6.0, glabella_depth
    below = _midline_profile_y(m, np.arange(n[2] - 12.0, n[2], 0.5))
    assert below.min() < n[1] - 3.0                                     # the nasal dorsum rises in front


def test_no_air_between_forehead_skin_and_bone(head):
    """Along y at x = 0 through the forehead (nasion to 45 mm above the canthi), the tissue between the
    skin and the frontal bone is soft tissue or fat, never air (the frontal sinus stays in the bone)."""
    from misen_app.phantoms.head import _apply

    m = head.model
    ez = m.eye_c[2]
    ys = np.arange(-110.0, -60.0, 0.5)
    for z in np.arange(ez + 8.0, ez + 45.0, 1.5):
        pts = np.stack([np.zeros_like(ys), ys, np.full_like(ys, z)], axis=1)
        hu = head.volume.sample(_apply(head.head_to_lps, pts), order=1)
        skin = int(np.argmax(hu > -400.0))
        bone = skin + int(np.argmax(hu[skin:] > 600.0))
        assert bone > skin + 4, f"z={z:.1f}: bone {0.5 * (bone - skin):.1f} mm under the skin"
        assert np.all(hu[skin + 2:bone - 1] > -300.0), f"z={z:.1f}: air between skin and bone"
    labels = head.labels
    assert np.any(labels == LABELS["air_cavity"])


def test_opt_in_ear_asymmetry_keeps_truth_exact():
    """``asymmetry_mm`` moves the right ear (by seed) off the mirror image of the left; the left side and
    the canthi stay those of the symmetric head, and the right tragus truth follows the ear onto the skin."""
    sym = _landmarks_head(HeadModel(sample_anatomy(5)))
    m = HeadModel(sample_anatomy(5, asymmetry_mm=2.0))
    lm = _landmarks_head(m)
    dy, dz = m.a.right_ear_offset
    assert 1.0 <= np.hypot(dy, dz) <= 2.0
    for name in ("left_tragus", "left_medial_canthus", "right_medial_canthus"):
        np.testing.assert_allclose(lm[name], sym[name], atol=1e-9)
    shift = lm["right_tragus"] - sym["right_tragus"]
    np.testing.assert_allclose(shift[1:], [dy, dz], atol=0.3)
    assert abs(shift[0]) < 1.0
    ph = generate_head_phantom(HeadPhantomParams(seed=5, asymmetry_mm=2.0, spacing_mm=1.0, rows=256, columns=256,
                                                 noise_hu=0.0, scan_range=(-15.0, 25.0), headrest=False,
                                                 vessels=False))
    p = np.asarray(ph.ground_truth["landmarks"]["right_tragus"])
    assert abs(ph.skin_sdf_lps(p)[0]) < 1e-3
    assert _iso_distance(ph.volume, p, _normal(ph, p)) < 0.3
    assert ph.ground_truth["parameters"]["asymmetry_mm"] == 2.0
