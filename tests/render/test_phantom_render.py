"""Off-screen rendering of the head phantom's skin surface: a face (front) and a profile (side)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.offscreen import plotter_rgb

pv = pytest.importorskip("pyvista")


@pytest.fixture(scope="module")
def skin_surface():
    import vtk

    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom

    vtk.vtkSMPTools.SetBackend("STDThread")
    ph = generate_head_phantom(HeadPhantomParams(spacing_mm=1.5, rows=176, columns=176, noise_hu=0.0,
                                                 headrest=False))
    surf = ph.volume.to_pyvista().contour([-400.0], method="flying_edges")
    return ph, surf


def _render(surf, direction, focus):
    pl = pv.Plotter(off_screen=True, window_size=(300, 300))
    pl.set_background("black")
    pl.add_mesh(surf, color="white", smooth_shading=True)
    pl.camera.focal_point = tuple(focus)
    pl.camera.position = tuple(np.asarray(focus) + 600.0 * np.asarray(direction))
    pl.camera.up = (0.0, 0.0, 1.0)
    pl.camera.view_angle = 30.0
    img = plotter_rgb(pl)
    pl.close()
    return img.mean(axis=2)


def test_front_view_is_a_symmetric_face(skin_surface):
    ph, surf = skin_surface
    assert surf.n_points > 10000
    focus = np.array(ph.ground_truth["points"]["nasion"]) + [0.0, 0.0, -20.0]
    img = _render(surf, (0.0, -1.0, 0.0), focus)
    fg = img > 10
    assert 0.15 < fg.mean() < 0.8                       # a head fills a good part of the view
    # LPS x (patient left) appears on the image's right in a front view; compare with the mirror
    sym = np.mean(fg == fg[:, ::-1])
    assert sym > 0.95
    # the eyes and nose make the face non-uniform: shading varies across the central region
    centre = img[100:200, 100:200]
    assert centre.std() > 8.0


def test_side_view_shows_a_profile(skin_surface):
    ph, surf = skin_surface
    focus = np.array(ph.ground_truth["landmarks"]["left_tragus"])
    img = _render(surf, (1.0, 0.0, 0.0), focus)
    fg = img > 10
    assert 0.15 < fg.mean() < 0.8
    # anterior is on the image's left (camera at +x, up +z): the most anterior point of the silhouette
    # is the nose tip, a little below the tragus (image centre row) and well above the chin
    rows = np.flatnonzero(fg.any(axis=1))
    left = np.array([np.argmax(fg[r]) for r in rows])
    tip_row = rows[np.argmin(left)]
    assert 150 < tip_row < 200, tip_row
    # and the silhouette is concave at the nasion (the forehead and the nose both stick out more)
    nasion_rows = (rows > 110) & (rows < tip_row)
    assert left[nasion_rows].max() > left.min() + 8
    assert not np.allclose(fg, fg[::-1, :])
