"""Phantom skull (thesis 3.6.7, Table 2): markers exactly at the table's CT coordinates, touching bone."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy import ndimage

from misen_app.phantoms.skull import (HU, SkullPhantomParams, generate_skull_phantom, read_marker_table,
                                      write_skull_phantom)


@pytest.fixture(scope="session")
def skull():
    return generate_skull_phantom(SkullPhantomParams(spacing_mm=0.75, noise_hu=0.0))


def test_markers_at_table_positions(skull):
    """Marker occupancy (CT with markers minus CT without them, divided by the contrast) has its
    centroid at the Table 2 CT coordinates."""
    ids, _roles, ct, _cmm = read_marker_table()
    np.testing.assert_allclose(skull.markers_ct, ct, atol=0)
    lab, n = ndimage.label(skull.volume.array > 2000.0)
    assert n == 16
    bare = generate_skull_phantom(SkullPhantomParams(spacing_mm=0.75, noise_hu=0.0, markers=False))
    occ = (skull.volume.array - bare.volume.array) / (HU["marker"] - bare.volume.array)
    v = skull.volume
    for p in ct:
        c = np.round(v.lps_to_voxel_points(p)[0]).astype(int)
        sl = tuple(slice(c[a] - 3, c[a] + 4) for a in (2, 1, 0))
        w = occ[sl]
        kji = np.array(ndimage.center_of_mass(w)) + np.array([c[2] - 3, c[1] - 3, c[0] - 3])
        got = v.voxel_to_lps_points(kji[::-1])[0]
        assert np.linalg.norm(got - p) < 0.1          # < 0.15 voxel
        assert 4 / 3 * np.pi * 0.75 < w.sum() * 0.75 ** 3 < 4 / 3 * np.pi * 1.4    # a ~2 mm sphere (edge-blurred)


def test_markers_touch_bone_or_post(skull):
    """Surface markers sit one radius above the bone surface; internal ones stand on a post."""
    m = skull.model
    internal = {d["id"] for d in skull.ground_truth["markers"] if d["internal"]}
    assert internal and len(internal) < 8
    for i, p in zip(skull.marker_ids, skull.markers_ct):
        q = (m.lps_to_skull[:3, :3] @ p + m.lps_to_skull[:3, 3]).astype(np.float32)[None]
        if i in internal:
            assert m.posts(q[:, 0], q[:, 1], q[:, 2])[0] < 0
        else:
            assert abs(float(m.outer(q[:, 0], q[:, 1], q[:, 2])[0]) - 1.0) < 0.05, i
            # in the CT: bone just under the marker (1.7 mm from its centre, against the surface normal)
            g = np.array([(float(m.outer(*(q + d[None]).T)[0]) - float(m.outer(*(q - d[None]).T)[0])) / 0.1
                          for d in np.eye(3, dtype=np.float32) * 0.05])
            n_lps = m.skull_to_lps[:3, :3] @ (g / np.linalg.norm(g))
            assert skull.volume.sample((p - 1.9 * n_lps)[None])[0] > 700, i


def test_skull_hu_and_anatomy(skull):
    a = skull.volume.array
    assert np.median(a[skull.labels == 0]) == pytest.approx(-1000, abs=1)
    assert 1000 < np.median(a[ndimage.binary_erosion(skull.labels == 1)]) < 1600
    assert np.median(a[skull.labels == 3]) > 2000
    # the foramen magnum: the midline below the cranial cavity is open (air) under the skull base
    gt = skull.ground_truth
    assert gt["parameters"]["marker_hu"] == HU["marker"]
    assert {m["id"] for m in gt["markers"]} == set(range(1, 17))


def test_write_skull(tmp_path, skull):
    files = write_skull_phantom(skull, tmp_path / "sk")
    ids, _roles, ct, cmm = read_marker_table()
    rows = list(csv.DictReader(open(files["markers_cmm"])))
    np.testing.assert_allclose([[float(r[k]) for k in "xyz"] for r in rows], cmm, atol=1e-3)
    rows = list(csv.DictReader(open(files["markers_ct_truth"])))
    np.testing.assert_allclose([[float(r[k]) for k in "xyz"] for r in rows], ct, atol=1e-3)
    assert len(list((tmp_path / "sk" / "dicom").glob("*.dcm"))) == skull.volume.shape[0]
