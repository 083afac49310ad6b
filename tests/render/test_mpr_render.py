"""Rendering checks of the views' pixels (no X needed: MprView is pure QPainter, the 3D check renders
off screen). Known geometry in, expected pixels out, with explicit tolerances."""

from __future__ import annotations

import os

if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import numpy as np
import pytest

from misen_app.core.offscreen import plotter_rgb
from misen_app.core.volume import Volume


def _quadrant_volume() -> Volume:
    """Patient left half (x > 0) 200 HU, right half -200 HU; anterior (y < -20) 600 HU; air outside."""
    shape = (30, 100, 100)
    vol = Volume.from_spacing(np.zeros(shape, np.float32), spacing_ijk=(1.0, 1.0, 2.0),
                              origin_lps=(-49.5, -49.5, -29.0))
    k, j, i = np.indices(shape)
    lps = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1)).reshape(shape + (3,))
    arr = np.where(lps[..., 0] > 0, 200.0, -200.0).astype(np.float32)
    arr[lps[..., 1] < -20] = 600.0
    vol.array = arr
    return vol


def _gray(img, x, y) -> int:
    from PySide6 import QtGui

    return QtGui.qGray(img.pixel(int(round(x)), int(round(y))))


def test_axial_rendering_puts_patient_left_on_screen_right_and_anterior_up(qtbot):
    from misen_app.gui.mpr_view import MprView
    from misen_app.model.case import CaseModel

    case = CaseModel()
    case.set_volume(_quadrant_volume())
    case.set_window_level(1000.0, 100.0)  # -400 .. 600 HU -> 0 .. 255
    view = MprView(case, "axial")
    qtbot.addWidget(view)
    view.resize(400, 400)
    img = view.grab().toImage()
    expect = {200.0: 153, -200.0: 51, 600.0: 255}
    c = case.cursor_lps
    for dx, dy, hu in ((25, 10, 200.0), (-25, 10, -200.0), (25, -35, 600.0), (-25, -35, 600.0)):
        q = view.lps_to_widget(c + [dx, dy, 0.0])
        assert _gray(img, q.x(), q.y()) == pytest.approx(expect[hu], abs=2)
    # screen right of the centre is brighter (patient left = 200 HU), the top is anterior (600 HU)
    w, h = img.width(), img.height()
    assert _gray(img, 0.8 * w, 0.6 * h) > _gray(img, 0.2 * w, 0.6 * h)
    assert _gray(img, 0.6 * w, 0.2 * h) == 255
    # outside the volume is black
    q = view.lps_to_widget(c + [0.0, 70.0, 0.0])
    if 0 <= q.y() < h:
        assert _gray(img, q.x() + 30, q.y()) <= 2
    view.detach()


def test_isosurface_renders_a_sphere_of_the_right_size():
    import pyvista as pv

    from misen_app.gui.view3d import downsample_volume, isosurface

    shape = (48, 64, 64)
    vol = Volume.from_spacing(np.full(shape, -1000.0, np.float32), spacing_ijk=(1.0, 1.0, 1.0),
                              origin_lps=(-31.5, -31.5, -23.5))
    k, j, i = np.indices(shape)
    lps = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1)).reshape(shape + (3,))
    r_mm = 15.0
    vol.array[np.linalg.norm(lps, axis=-1) <= r_mm] = 1000.0
    surf = isosurface(downsample_volume(vol).to_pyvista("HU"), 0.0)
    radii = np.linalg.norm(surf.points, axis=1)
    assert radii.mean() == pytest.approx(r_mm, abs=0.6)
    pl = pv.Plotter(off_screen=True, window_size=(300, 300))
    pl.set_background("black")
    pl.add_mesh(surf, color="white", lighting=False)
    pl.enable_parallel_projection()
    pl.view_vector((0, -1, 0), viewup=(0, 0, 1))
    pl.camera.focal_point = (0, 0, 0)
    pl.camera.position = (0, -200, 0)
    pl.camera.parallel_scale = 30.0  # half the view height in mm: 300 px = 60 mm
    img = plotter_rgb(pl)
    pl.close()
    px_per_mm = 300 / 60.0
    area_px = int((img[..., :3].max(axis=-1) > 128).sum())
    assert area_px == pytest.approx(np.pi * (r_mm * px_per_mm) ** 2, rel=0.08)
