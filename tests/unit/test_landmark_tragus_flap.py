"""The tragus search in the canal's own frame (``tragus.find_ear_canals``, ``tragus.pick_tragus``) and its
flagged fallbacks, with known answers: the analytic head (``core.landmarks.synthetic``) in a rolled and
yawed pose, and synthetic ear patches."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.clustering import Cluster
from misen_app.core.landmarks.orientation import estimate_orientation, otsu_threshold_hu, segment_head
from misen_app.core.landmarks.synthetic import EAR_Y, EAR_Z, make_synthetic_head, rotation_matrix
from misen_app.core.landmarks.tragus import EarCanal, find_ear_canals, pick_tragus

POSE = dict(yaw_deg=20.0, pitch_deg=6.0, roll_deg=12.0)


def _head_coords(vol, rot):
    k, j, i = np.indices(vol.shape)
    ijk = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1).astype(float)
    return (vol.voxel_to_lps_points(ijk) @ rot).reshape(vol.shape + (3,))


def _canals(vol):
    thr = otsu_threshold_hu(vol)
    head = segment_head(vol, threshold_hu=thr)
    return find_ear_canals(vol, head.mask, estimate_orientation(vol, head), grid_mm=2.0)


def test_canal_is_the_tube_not_a_deeper_pocket():
    """A dressing-like pocket (a 4 mm slit, 30 x 35 mm, cut in above the left ear) reaches deeper into the
    closed head than the canal: the deepest cavity is not the canal. The canal is found by its shape."""
    head = make_synthetic_head(2.0, z_range_mm=(-45.0, 40.0), **POSE)
    vol = head.volume
    h = _head_coords(vol, head.head_to_lps)
    slit = (h[..., 0] > 38.0) & (np.abs(h[..., 1] - 25.0) < 15.0) & (np.abs(h[..., 2] - 22.0) < 2.0)
    vol.array[slit] = -1000.0
    canals = _canals(vol)
    for side, sx in (("right", -1.0), ("left", 1.0)):
        c = canals[side]
        assert c.found, c.reason
        # the canal (radius 3.5 mm, y = EAR_Y, z = EAR_Z, from |x| = 55 mm out to the skin at |x| ~ 75)
        deep_h = c.deepest_lps @ head.head_to_lps
        assert abs(deep_h[1] - EAR_Y) < 4.0 and abs(deep_h[2] - EAR_Z) < 4.0, deep_h
        open_h = c.opening_lps @ head.head_to_lps
        assert abs(open_h[1] - EAR_Y) < 4.0 and abs(open_h[2] - EAR_Z) < 4.0 and sx * open_h[0] > 64.0, open_h
        # the axis runs along the canal (head x), not along the pocket
        assert abs(float(c.axis_lps @ head.head_to_lps[:, 0])) > np.cos(np.radians(20.0))
    # the pocket is deeper than the canal (what the old "deepest component" rule took)
    assert canals["left"].depth_mm < 30.0


def _ear_patch(rot, bumps, x0=70.0, step=0.5):
    """A skin patch of the left ear region (head frame x = x0 + sum of Gaussian bumps over y, z), mapped to
    LPS by ``rot``; one candidate cluster per bump (vertices where it rises > 1 mm)."""
    y, z = np.meshgrid(np.arange(-24.0, 16.01, step), np.arange(-28.0, 14.01, step), indexing="ij")
    y, z = y.ravel(), z.ravel()
    x = np.full_like(y, x0)
    parts = []
    for (cy, cz, amp, sig) in bumps:
        b = amp * np.exp(-((y - cy) ** 2 + (z - cz) ** 2) / (2 * sig * sig))
        x = x + b
        parts.append(b)
    ph = np.stack([x, y, z], axis=1)
    pts = ph @ rot.T
    gauss = np.zeros(len(pts))
    clusters = []
    for b in parts:
        ids = np.flatnonzero(b > 1.0)
        gauss[ids] = np.maximum(gauss[ids], b[ids] / 100.0)
        c = pts[ids].mean(axis=0)
        clusters.append(Cluster(ids, c, c @ rot, "left_ear", ids.size, 10.0))
    return pts, ph, gauss, clusters


@pytest.mark.parametrize("pose", [dict(), POSE, dict(yaw_deg=-28.0, pitch_deg=-12.0, roll_deg=-15.0)])
def test_tragus_is_the_flap_in_front_not_the_lobule_or_the_rim(pose):
    """Left ear: a 4 mm tragus 6 mm in front of the canal opening, a larger lobule 14 mm below it and a
    taller concha rim 7 mm behind it (both larger clusters, the lobule "in front" by its centroid and
    within 15 mm of the opening: the old rule's largest front cluster). The tragus apex (its most lateral
    point) is found within 0.5 mm in any pose."""
    rot = rotation_matrix(**pose)
    tragus, lobule, rim = (-6.0, 0.0, 4.0, 1.6), (-4.0, -14.0, 6.0, 3.2), (7.0, 0.0, 7.0, 2.5)
    pts, ph, gauss, clusters = _ear_patch(rot, [lobule, rim, tragus])
    assert clusters[0].size > clusters[2].size and clusters[1].size > clusters[2].size
    canal = EarCanal("left", True, rot @ np.array([66.0, 0.0, 0.0]), rot @ np.array([45.0, 0.0, 0.0]), 20.0, 800.0,
                     0, "ear canal found", axis_lps=rot[:, 0].copy(), axis_source="canal")
    to_head = lambda p: np.asarray(p, float) @ rot  # noqa: E731
    pick = pick_tragus(pts, gauss, clusters, canal, to_head, rot[:, 0], mean=np.ones(len(pts)))
    assert pick.found and not pick.weak, pick
    truth_h = np.array([74.0, -6.0, 0.0])     # the tragus bump's top (the other bumps add < 0.01 mm there)
    err = np.linalg.norm(pick.position_lps @ rot - truth_h)
    assert err < 0.5, (pick.position_lps @ rot, err)


def test_no_cluster_near_the_canal_is_flagged_not_missing():
    """No convex-peak cluster on the flap region (curvature too weak): the most lateral convex skin point
    in front of the canal, flagged with the reason."""
    rot = rotation_matrix(**POSE)
    pts, ph, gauss, clusters = _ear_patch(rot, [(-6.0, 0.0, 4.0, 1.6)])
    canal = EarCanal("left", True, rot @ np.array([66.0, 0.0, 0.0]), rot @ np.array([45.0, 0.0, 0.0]), 20.0, 800.0,
                     0, "ear canal found", axis_lps=rot[:, 0].copy(), axis_source="canal")
    pick = pick_tragus(pts, gauss, [], canal, lambda p: np.asarray(p, float) @ rot, rot[:, 0], mean=np.ones(len(pts)))
    assert pick.found and pick.rule == "flap_skin" and "no convex-peak cluster" in pick.weak
    assert np.linalg.norm(pick.position_lps @ rot - np.array([74.0, -6.0, 0.0])) < 0.5


def test_plugged_canal_flags_the_tragus_with_the_reason():
    """The analytic head, rolled and yawed, with its left canal filled with tissue: the left tragus is
    still placed (searched near the mirror image of the right canal), flagged with the reason, and on the
    tragus; the right one is unaffected."""
    from misen_app.core.landmarks import localize_landmarks

    head = make_synthetic_head(1.5, noise_hu=5.0, seed=2, z_range_mm=(-30.0, 22.0), **POSE)
    vol = head.volume
    h = _head_coords(vol, head.head_to_lps)
    plug = (np.hypot(h[..., 1] - EAR_Y, h[..., 2] - EAR_Z) < 4.5) & (h[..., 0] > 50.0) & (h[..., 0] < 74.0)
    vol.array[plug] = 40.0
    res = localize_landmarks(vol, keep_mesh=False)
    assert "left_tragus" not in res.missing, res.missing
    lt, rt = res.landmarks["left_tragus"], res.landmarks["right_tragus"]
    assert lt.flagged and "mirror" in lt.evidence["flag_reason"] and "canal" in lt.evidence["flag_reason"], lt.evidence
    assert np.linalg.norm(lt.position_lps - head.landmarks["left_tragus"]) < 1.5
    assert np.linalg.norm(rt.position_lps - head.landmarks["right_tragus"]) < 1.5


def test_no_canal_on_either_side_flags_the_ear_cluster_or_reports_missing():
    """Without any canal: the largest convex-peak cluster of the ear region, flagged with the reason;
    without clusters either: missing with the canal's reason (nothing invented)."""
    rot = rotation_matrix(**POSE)
    pts, ph, gauss, clusters = _ear_patch(rot, [(-6.0, 0.0, 4.0, 1.6)])
    none = EarCanal("left", False, None, None, 0.0, 0.0, None, "no ear canal found on this side")
    to_head = lambda p: np.asarray(p, float) @ rot  # noqa: E731
    pick = pick_tragus(pts, gauss, clusters, none, to_head, rot[:, 0], mean=np.ones(len(pts)))
    assert pick.found and pick.rule == "ear_cluster" and "no ear canal" in pick.weak
    assert np.linalg.norm(pick.position_lps @ rot - np.array([74.0, -6.0, 0.0])) < 0.5
    pick = pick_tragus(pts, gauss, [], none, to_head, rot[:, 0], mean=np.ones(len(pts)))
    assert not pick.found and "no ear canal" in pick.reason
