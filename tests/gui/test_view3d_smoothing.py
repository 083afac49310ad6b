"""Display-only smoothing of the 3D isosurface: thick slices give a terraced skin; the smoothed render
volume gives a surface much closer to the true (tilted, planar) one, and the source image is untouched."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

SLOPE = 0.4      # the true surface: z = SLOPE * x + OFFSET (mm)
OFFSET = 2.0


def _thick_slice_image():
    import pyvista as pv

    ni, nj, nk = 60, 20, 16
    spacing = (1.0, 1.0, 4.0)                      # 4 mm slices: terraces 4 mm high
    x = (np.arange(ni) - ni / 2) * spacing[0]
    z = (np.arange(nk) - nk / 2) * spacing[2]
    zz, _, xx = np.meshgrid(z, np.arange(nj), x, indexing="ij")
    # tissue below the surface, air above, sampled at the slice centres: the worst case of thick slices
    hu = np.where(zz < SLOPE * xx + OFFSET, 1000.0, -1000.0).astype(np.float32)
    img = pv.ImageData(dimensions=(ni, nj, nk), spacing=spacing,
                       origin=(x[0], 0.0, z[0]))
    img.point_data["HU"] = hu.ravel()
    return img


def _rms_from_plane(mesh) -> float:
    p = np.asarray(mesh.points)
    inner = (np.abs(p[:, 0]) < 20) & (p[:, 1] > 3) & (p[:, 1] < 16)   # away from the volume's sides
    d = (p[inner, 2] - SLOPE * p[inner, 0] - OFFSET) / np.sqrt(1 + SLOPE ** 2)
    return float(np.sqrt(np.mean(d ** 2)))


def test_display_smoothing_reduces_terracing_and_keeps_the_source(monkeypatch):
    from misen_app.gui import view3d

    img = _thick_slice_image()
    before = np.asarray(img.point_data["HU"]).copy()
    smoothed = view3d.isosurface(img, 0.0)
    np.testing.assert_array_equal(np.asarray(img.point_data["HU"]), before)   # display only
    monkeypatch.setattr(view3d, "DISPLAY_SMOOTH_SIGMA", 0.0)
    raw = view3d.isosurface(img, 0.0)
    err_raw, err_smooth = _rms_from_plane(raw), _rms_from_plane(smoothed)
    assert err_raw > 0.7                 # the terraces are there without it (4 mm slices)
    assert err_smooth < 0.6 * err_raw    # and much smaller with it (0.42 vs 0.90 mm)
