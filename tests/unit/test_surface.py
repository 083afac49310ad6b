"""Iso-surface extraction: LPS geometry, outward winding, options."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.surface import SurfaceError, extract_isosurface, signed_volume_mm3
from misen_app.core.volume import Volume


def _ball_volume(radius_mm=20.0, spacing=(1.0, 1.0, 1.0), centre=(5.0, -3.0, 12.0), direction=None, n=56):
    d = np.eye(3) if direction is None else np.asarray(direction, float)
    sp = np.asarray(spacing, float)
    dims = np.array([n, n, n])
    # origin chosen so the grid centre is at `centre`
    origin = np.asarray(centre) - d @ (sp * (dims - 1) / 2.0)
    vol = Volume.from_spacing(np.zeros((n, n, n), np.float32), sp, origin, d)
    k, j, i = np.indices(vol.shape)
    p = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1))
    r = np.linalg.norm(p - centre, axis=1).reshape(vol.shape)
    # a smooth edge: HU 1000 inside, -1000 outside, 2-mm ramp
    vol.array[:] = np.clip((radius_mm - r) * 1000.0, -1000, 1000).astype(np.float32)
    return vol


@pytest.mark.parametrize("direction", [None, np.diag([1.0, -1.0, 1.0]), np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1.0]])])
def test_sphere_lps_and_outward(direction):
    centre = np.array([5.0, -3.0, 12.0])
    vol = _ball_volume(direction=direction, centre=centre)
    mesh = extract_isosurface(vol, 0.0)
    r = np.linalg.norm(mesh.points - centre, axis=1)
    np.testing.assert_allclose(r, 20.0, atol=0.05)
    assert signed_volume_mm3(mesh) > 0
    np.testing.assert_allclose(signed_volume_mm3(mesh), 4 / 3 * np.pi * 20.0**3, rtol=0.01)
    # vertex normals point away from the centre
    radial = (mesh.points - centre) / r[:, None]
    cos = np.einsum("ij,ij->i", mesh.point_data["Normals"], radial)
    assert np.min(cos) > 0.95


def test_mask_step_smooth_decimate():
    vol = _ball_volume()
    mask = np.zeros(vol.shape, bool)
    mask[:, :, :28] = True  # half the ball
    half = extract_isosurface(vol, 0.0, mask=mask)
    full = extract_isosurface(vol, 0.0)
    assert half.n_points < 0.7 * full.n_points
    coarse = extract_isosurface(vol, 0.0, step=2, smooth=10, decimate=0.5)
    assert coarse.n_points < 0.2 * full.n_points
    r = np.linalg.norm(coarse.points - np.array([5.0, -3.0, 12.0]), axis=1)
    np.testing.assert_allclose(np.median(r), 20.0, atol=0.3)
    assert signed_volume_mm3(coarse) > 0


def test_errors():
    vol = _ball_volume(n=20, radius_mm=5)
    with pytest.raises(SurfaceError):
        extract_isosurface(vol, 5000.0)
    with pytest.raises(SurfaceError):
        extract_isosurface(vol, 0.0, mask=np.zeros(vol.shape, bool))
    with pytest.raises(ValueError):
        extract_isosurface(vol, 0.0, step=0)


def test_largest_keeps_the_big_ball_and_matches_pyvista_connectivity():
    import pyvista as pv

    from misen_app.core.surface import _largest_region

    vol = _ball_volume(radius_mm=14.0, centre=(0.0, 0.0, 0.0), n=64)
    k, j, i = np.indices(vol.shape)
    p = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1))
    r2 = np.linalg.norm(p - np.array([22.0, 22.0, 22.0]), axis=1).reshape(vol.shape)
    vol.array[:] = np.maximum(vol.array, np.clip((6.0 - r2) * 1000.0, -1000, 1000)).astype(np.float32)
    both = extract_isosurface(vol, 0.0)
    big = extract_isosurface(vol, 0.0, largest=True)
    assert big.n_points < both.n_points
    np.testing.assert_allclose(np.linalg.norm(big.points, axis=1), 14.0, atol=0.05)   # only the big ball
    # the same mesh as pyvista's connectivity("largest"), once cleaned (vertex order included)
    raw = vol.to_pyvista().contour([0.0], scalars="HU", method="flying_edges").triangulate()

    def cleaned(m):
        return pv.PolyData(np.asarray(m.points, float), faces=m.faces).clean()

    ours, ref = cleaned(_largest_region(raw)), cleaned(raw.connectivity("largest"))
    np.testing.assert_array_equal(np.asarray(ours.points), np.asarray(ref.points))
    np.testing.assert_array_equal(ours.faces, ref.faces)
