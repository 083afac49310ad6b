"""Curvature tensor (Eq. 4.17) on analytic shapes: sphere 1/R, cylinder 1/(2R), signs with outward normals."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.curvature import compute_curvature
from misen_app.core.surface import extract_isosurface
from misen_app.core.volume import Volume


def _vol(sdf, n=64, spacing=1.0):
    ax = (np.arange(n) - (n - 1) / 2) * spacing
    z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")
    a = np.clip(sdf(x, y, z) * 1000, -1000, 1000).astype(np.float32)
    return Volume.from_spacing(a, (spacing,) * 3, (ax[0],) * 3)


@pytest.mark.parametrize("radius,spacing", [(20.0, 1.0), (10.0, 0.5)])
def test_sphere(radius, spacing):
    n = int(2 * radius / spacing) + 12
    mesh = extract_isosurface(_vol(lambda x, y, z: radius - np.sqrt(x * x + y * y + z * z), n, spacing), 0.0)
    c = compute_curvature(mesh)
    np.testing.assert_allclose(np.median(c.mean), 1 / radius, rtol=0.04)
    np.testing.assert_allclose(np.median(c.gaussian), 1 / radius**2, rtol=0.08)
    assert np.percentile(np.abs(c.mean - 1 / radius), 99) < 0.1 / radius
    # normals point outward
    r = mesh.points / np.linalg.norm(mesh.points, axis=1)[:, None]
    assert np.min(np.einsum("ij,ij->i", r, c.normals)) > 0.95
    assert c.smoothing_rings == 10


def test_cylinder_and_direction():
    R = 10.0
    mesh = extract_isosurface(_vol(lambda x, y, z: np.minimum(R - np.sqrt(x * x + y * y), 28 - np.abs(z)), 72), 0.0)
    c = compute_curvature(mesh, radius_mm=1.5)
    side = np.abs(mesh.points[:, 2]) < 18
    np.testing.assert_allclose(np.median(c.mean[side]), 1 / (2 * R), rtol=0.04)
    np.testing.assert_allclose(np.median(c.k_max[side]), 1 / R, rtol=0.04)
    assert np.percentile(np.abs(c.gaussian[side]), 95) < 0.05 / R**2
    # maximum curvature runs around the cylinder, perpendicular to its axis (z)
    assert np.median(np.abs(c.dir_max[side][:, 2])) < 0.05


def test_concave_sign():
    # the inside of a spherical cavity seen from the air side: concave, C_mean < 0, C_gauss > 0
    R = 15.0
    mesh = extract_isosurface(_vol(lambda x, y, z: np.sqrt(x * x + y * y + z * z) - R, 48), 0.0)
    c = compute_curvature(mesh)
    inner = np.linalg.norm(mesh.points, axis=1) < R + 1
    np.testing.assert_allclose(np.median(c.mean[inner]), -1 / R, rtol=0.05)
    np.testing.assert_allclose(np.median(c.gaussian[inner]), 1 / R**2, rtol=0.1)
