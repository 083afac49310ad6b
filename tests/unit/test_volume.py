"""Volume geometry: voxel<->LPS mapping, sampling, hashing, pyvista conversion."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.volume import GeometryError, Volume


def _oblique_volume():
    rng = np.random.default_rng(0)
    arr = rng.normal(size=(6, 7, 8)).astype(np.float32)
    theta = np.deg2rad(30)
    d = np.array([[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]])
    return Volume.from_spacing(arr, spacing_ijk=(0.5, 0.7, 2.0), origin_lps=(-10, 20, 30), direction=d)


def test_round_trip_voxel_lps():
    v = _oblique_volume()
    ijk = np.array([[0, 0, 0], [7, 6, 5], [3.5, 2.25, 1.0]])
    lps = v.voxel_to_lps_points(ijk)
    np.testing.assert_allclose(v.lps_to_voxel_points(lps), ijk, atol=1e-9)
    np.testing.assert_allclose(lps[0], [-10, 20, 30], atol=1e-12)
    np.testing.assert_allclose(v.spacing, [0.5, 0.7, 2.0], atol=1e-12)


def test_sample_at_voxel_centres_equals_array_and_outside_is_nan():
    v = _oblique_volume()
    ijk = np.array([[1, 2, 3], [7, 6, 5]])
    vals = v.sample(v.voxel_to_lps_points(ijk))
    np.testing.assert_allclose(vals, [v.array[3, 2, 1], v.array[5, 6, 7]], atol=1e-6)
    assert np.isnan(v.sample(v.voxel_to_lps_points([[-2, 0, 0]]))[0])


def test_trilinear_on_linear_field_is_exact():
    k, j, i = np.meshgrid(np.arange(5), np.arange(6), np.arange(7), indexing="ij")
    arr = (2 * i + 3 * j - k).astype(np.float32)
    v = Volume.from_spacing(arr, spacing_ijk=(1, 1, 1))
    p = np.array([[1.25, 2.5, 3.75]])
    assert v.sample(p)[0] == pytest.approx(2 * 1.25 + 3 * 2.5 - 3.75, abs=1e-5)


def test_bad_geometry_rejected():
    with pytest.raises(GeometryError):
        Volume(np.zeros((2, 2)), np.eye(4))
    with pytest.raises(GeometryError):
        Volume(np.zeros((2, 2, 2)), np.zeros((4, 4)))


def test_hash_depends_on_voxels_and_geometry():
    v = _oblique_volume()
    h = v.content_sha256()
    w = Volume(v.array.copy(), v.voxel_to_lps.copy())
    assert w.content_sha256() == h
    w.array[0, 0, 0] += 1
    assert w.content_sha256() != h
    m = v.voxel_to_lps.copy()
    m[0, 3] += 0.01
    assert Volume(v.array, m).content_sha256() != h


def test_to_pyvista_keeps_geometry():
    v = _oblique_volume()
    img = v.to_pyvista()
    np.testing.assert_allclose(np.asarray(img.index_to_physical_matrix), v.voxel_to_lps, atol=1e-9)
    assert img.point_data["HU"][0] == pytest.approx(float(v.array[0, 0, 0]))
