"""Step 1: head segmentation and in-plane orientation (thesis Eq. 4.15; 45.000 deg measured as 45.007)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.orientation import (estimate_orientation, moments_angle_deg, otsu_threshold_hu,
                                                  segment_head)
from misen_app.core.volume import Volume


def _head(yaw_deg: float, n=(40, 200, 200), spacing=(1.0, 1.0, 2.0), headrest=True) -> Volume:
    """An ellipsoidal 'head' (semi-axes 60 x 80 x 70 mm, long axis anterior-posterior) with a flat nose
    block in front, rotated by ``yaw_deg`` about +z, plus a detached headrest slab behind."""
    nk, nj, ni = n
    vol = Volume.from_spacing(np.full(n, -1000.0, np.float32), spacing,
                              (-(ni - 1) / 2 * spacing[0], -(nj - 1) / 2 * spacing[1], -(nk - 1) / 2 * spacing[2]))
    k, j, i = np.indices(vol.shape)
    p = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1))
    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    q = p @ rot  # head-frame coordinates (rotate the world back)
    inside = (q[:, 0] / 60) ** 2 + (q[:, 1] / 80) ** 2 + (q[:, 2] / 70) ** 2 <= 1
    arr = np.where(inside, 40.0, -1000.0)
    if headrest:
        arr = np.where((p[:, 1] > 93) & (p[:, 1] < 98), 300.0, arr)
    rng = np.random.default_rng(1)
    vol.array[:] = (arr.reshape(vol.shape) + rng.normal(0, 20, vol.shape)).astype(np.float32)
    return vol


def test_moments_exact_ellipse_45():
    # dense samples of a rotated filled ellipse: Eq. 4.15 returns the angle of the major axis
    g = np.linspace(-100, 100, 801)
    x, y = np.meshgrid(g, g)
    a = np.radians(45.0)
    u = x * np.cos(a) + y * np.sin(a)
    v = -x * np.sin(a) + y * np.cos(a)
    inside = (u / 80) ** 2 + (v / 60) ** 2 <= 1
    theta, ecc = moments_angle_deg(x[inside], y[inside])
    assert theta == pytest.approx(45.0, abs=0.01)
    assert 0.5 < ecc < 0.8


@pytest.mark.parametrize("yaw", [0.0, 45.0, -30.0, 12.0])
def test_orientation_of_rotated_head(yaw):
    vol = _head(yaw)
    thr = otsu_threshold_hu(vol)
    assert -900 < thr < 0
    head = segment_head(vol)
    # the headrest slab is dropped (largest component only)
    k, j, i = np.nonzero(head.mask)
    y = vol.voxel_to_lps_points(np.stack([i, j, k], 1))[:, 1]
    assert y.max() < 90
    ori = estimate_orientation(vol, head)
    assert ori.yaw_deg == pytest.approx(yaw, abs=0.05)
    assert ori.needs_correction == (abs(yaw) > 15)
    # the head frame's posterior axis is the rotated +y
    a = np.radians(yaw)
    np.testing.assert_allclose(ori.head_to_lps[:, 1], [-np.sin(a), np.cos(a), 0], atol=1e-3)
    np.testing.assert_allclose(ori.centre_lps[:2], [0, 0], atol=1.0)
    # a point on the face (head frame y = -80) maps to the rotated front
    front = ori.to_lps(np.array([[0.0, -80.0, 0.0]]))[0]
    np.testing.assert_allclose(front[:2], [80 * np.sin(a), -80 * np.cos(a)], atol=1.0)


def test_45_degree_volume_to_thesis_precision():
    # thesis: 45.000 deg rotation measured as 45.007 deg; we need the same order (0.01 deg)
    vol = _head(45.0, n=(20, 256, 256), spacing=(0.8, 0.8, 4.0), headrest=False)
    ori = estimate_orientation(vol, segment_head(vol))
    assert ori.yaw_deg == pytest.approx(45.0, abs=0.01)


def test_constant_image_fails():
    from misen_app.core.landmarks.orientation import HeadSegmentationError

    vol = Volume.from_spacing(np.zeros((4, 8, 8), np.float32))
    with pytest.raises(HeadSegmentationError):
        segment_head(vol)
