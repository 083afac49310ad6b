"""A head cut by the field of view: its axial moments are biased, so the ear-canal line may run up to
CANAL_AXIS_MAX_DEG_FOV_CUT off the moments' lateral axis and still set the head frame (held-out seeds
1181 and 1192: the back of the head cut, moments 31 deg off, canthi 60-69 mm off and flagged before)."""

from __future__ import annotations

import numpy as np

from misen_app.core.landmarks.orientation import HeadOrientation
from misen_app.core.landmarks.pipeline import CANAL_AXIS_MAX_DEG, CANAL_AXIS_MAX_DEG_FOV_CUT, _refined_frame, fov_cut_voxels
from misen_app.core.landmarks.tragus import EarCanal


def _orientation(lateral_deg: float) -> HeadOrientation:
    a = np.radians(lateral_deg)
    lat = np.array([np.cos(a), np.sin(a), 0.0])
    post = np.array([-np.sin(a), np.cos(a), 0.0])
    r = np.stack([lat, post, [0.0, 0.0, 1.0]], axis=1)
    return HeadOrientation(yaw_deg=lateral_deg, theta_eq415_deg=0.0, needs_correction=False, head_to_lps=r,
                           centre_lps=np.array([0.0, 10.0, 0.0]), eccentricity=0.5)


def _canal(side: str, opening) -> EarCanal:
    return EarCanal(side=side, found=True, opening_lps=np.asarray(opening, float), deepest_lps=None, depth_mm=15.0,
                    volume_mm3=300.0, sagittal_euler=0, reason="")


def test_cut_voxels_count_the_head_on_the_in_plane_border():
    m = np.zeros((10, 40, 40), bool)
    m[2:8, 5:30, 5:35] = True
    assert fov_cut_voxels(m) == 0
    m[2:8, 5:40, 5:35] = True  # the back of the head leaves the field: rows j = 39 cut
    assert fov_cut_voxels(m) == 6 * 30
    m[:, :, :] = False
    m[0, 5:30, 5:35] = True    # the first or last slice is the scan range, not the field of view
    assert fov_cut_voxels(m) == 0


def test_canal_line_sets_the_frame_of_a_cut_head_within_the_wider_gate():
    canals = {"right": _canal("right", [-65.0, 0.0, 0.0]), "left": _canal("left", [65.0, 0.0, 0.0])}
    off = 0.5 * (CANAL_AXIS_MAX_DEG + CANAL_AXIS_MAX_DEG_FOV_CUT)   # the moments' lateral axis this far off
    orient = _orientation(off)
    assert _refined_frame(orient, canals, fov_cut=False)[1].startswith("axial moments")
    frame, source = _refined_frame(orient, canals, fov_cut=True)
    assert source == "ear canals"
    np.testing.assert_allclose(frame.r[:, 0], [1.0, 0.0, 0.0], atol=1e-9)   # lateral along the canal line
    np.testing.assert_allclose(frame.centre[0], 0.0, atol=1e-9)            # midway between the canals
    # beyond the wider gate (a nostril or the mouth taken for a canal, ~40-50 deg): still refused
    assert _refined_frame(_orientation(CANAL_AXIS_MAX_DEG_FOV_CUT + 5.0), canals, fov_cut=True)[1].startswith("axial")
