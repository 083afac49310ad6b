"""Reslicing on planes with known geometry, and the radiological display convention."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.reslice import (
    STANDARD_AXES,
    direction_label,
    edge_labels,
    plane_grid_for_volume,
    plane_points,
    reslice_plane,
    standard_plane,
)
from misen_app.core.volume import Volume


def _linear_volume(direction=None, origin=(-20.0, -30.0, 10.0), spacing=(1.0, 1.5, 2.0)):
    """A volume whose value is an affine function of LPS position: f = x + 10 y + 100 z."""
    shape = (20, 24, 30)  # k, j, i
    vol = Volume.from_spacing(np.zeros(shape, np.float32), spacing_ijk=spacing, origin_lps=origin,
                              direction=direction)
    k, j, i = np.indices(shape)
    lps = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1))
    vol.array[...] = (lps[:, 0] + 10 * lps[:, 1] + 100 * lps[:, 2]).reshape(shape)
    return vol


def _f(p):
    p = np.asarray(p)
    return p[..., 0] + 10 * p[..., 1] + 100 * p[..., 2]


def test_reslice_axis_aligned_reproduces_affine_field():
    vol = _linear_volume()
    c = vol.center_lps()
    img = reslice_plane(vol, c, (1, 0, 0), (0, 1, 0), (11, 9), 1.0)
    pts = plane_points(c, (1, 0, 0), (0, 1, 0), (11, 9), 1.0)
    np.testing.assert_allclose(img, _f(pts), atol=1e-2)
    # The image centre is the origin; columns go along +x (patient left), rows along +y (posterior).
    assert img[5, 4] == pytest.approx(_f(c), abs=1e-2)
    assert img[5, 5] - img[5, 4] == pytest.approx(1.0, abs=1e-3)
    assert img[6, 4] - img[5, 4] == pytest.approx(10.0, abs=1e-3)


def test_reslice_oblique_volume_and_oblique_plane():
    th = np.deg2rad(25)
    d = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    vol = _linear_volume(direction=d)
    c = vol.center_lps()
    u = np.array([1.0, 1.0, 0.3])
    v = np.array([-1.0, 1.0, 0.5])
    img = reslice_plane(vol, c, u, v, (7, 7), 0.8)
    pts = plane_points(c, u, v, (7, 7), 0.8)
    ok = np.isfinite(img)
    assert ok.sum() > 40
    np.testing.assert_allclose(img[ok], _f(pts)[ok], atol=1e-2)


def test_outside_is_nan_or_given_value():
    vol = _linear_volume()
    far = vol.bounds_lps()[1] + 50
    img = reslice_plane(vol, far, (1, 0, 0), (0, 1, 0), (4, 4), 1.0)
    assert np.all(np.isnan(img))
    img = reslice_plane(vol, far, (1, 0, 0), (0, 1, 0), (4, 4), 1.0, outside=-1000)
    np.testing.assert_allclose(img, -1000, atol=0)


def test_bright_sphere_appears_at_its_lps_position_in_each_standard_view():
    shape = (40, 50, 60)
    vol = Volume.from_spacing(np.full(shape, -1000, np.int16), spacing_ijk=(1, 1, 1), origin_lps=(-30, -25, -20))
    centre = np.array([10.0, -5.0, 4.0])  # LPS
    k, j, i = np.indices(shape)
    lps = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1)).reshape(shape + (3,))
    vol.array[np.linalg.norm(lps - centre, axis=-1) <= 4] = 1000
    for name in ("axial", "coronal", "sagittal"):
        plane = standard_plane(vol, name, centre)
        (h, w), pix = plane_grid_for_volume(vol, plane)
        img = reslice_plane(vol, plane.origin_lps, plane.u_lps, plane.v_lps, (h, w), pix)
        r, c = np.unravel_index(np.nanargmax(img), img.shape)
        found = plane.origin_lps + (c - (w - 1) / 2) * pix * plane.u_lps + (r - (h - 1) / 2) * pix * plane.v_lps
        # the brightest pixel is inside the sphere (radius 4 mm)
        assert np.linalg.norm(found - centre) <= 4.0
        # the plane passes through the point
        assert abs(np.dot(plane.origin_lps - centre, plane.normal_lps)) < 1e-9


def test_radiological_convention_labels():
    assert edge_labels(*STANDARD_AXES["axial"]) == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
    assert edge_labels(*STANDARD_AXES["coronal"]) == {"left": "R", "right": "L", "top": "S", "bottom": "I"}
    assert edge_labels(*STANDARD_AXES["sagittal"]) == {"left": "A", "right": "P", "top": "S", "bottom": "I"}
    assert direction_label([0.7, -0.7, 0.05]) in ("LA", "AL")
    assert direction_label([0, 0, -1]) == "I"


def test_invalid_inputs_raise():
    vol = _linear_volume()
    with pytest.raises(ValueError):
        reslice_plane(vol, (0, 0, 0), (1, 0, 0), (2, 0, 0), (4, 4), 1.0)
    with pytest.raises(ValueError):
        reslice_plane(vol, (0, 0, 0), (1, 0, 0), (0, 1, 0), (4, 4), 0.0)
    with pytest.raises(ValueError):
        standard_plane(vol, "transverse", (0, 0, 0))


@pytest.mark.parametrize("orientation", ["axial", "coronal", "sagittal"])
@pytest.mark.parametrize("pixel_mm", [1.0, 0.7])
def test_axis_aligned_fast_path_matches_trilinear_sampling(orientation, pixel_mm):
    rng = np.random.default_rng(3)
    vol = Volume.from_spacing(rng.normal(size=(12, 15, 18)).astype(np.float32), spacing_ijk=(1.0, 1.0, 2.5),
                              origin_lps=(-5.0, 3.0, 7.0))
    point = vol.center_lps() + np.array([0.3, -1.2, 1.7])  # between voxel centres along every axis
    plane = standard_plane(vol, orientation, point)
    (h, w), _ = plane_grid_for_volume(vol, plane)
    img = reslice_plane(vol, plane.origin_lps, plane.u_lps, plane.v_lps, (h, w), pixel_mm)
    ref = vol.sample(plane_points(plane.origin_lps, plane.u_lps, plane.v_lps, (h, w), pixel_mm).reshape(-1, 3))
    ref = ref.reshape(h, w)
    np.testing.assert_array_equal(np.isnan(img), np.isnan(ref))
    ok = np.isfinite(ref)
    assert ok.sum() > 50
    np.testing.assert_allclose(img[ok], ref[ok], atol=1e-4)
