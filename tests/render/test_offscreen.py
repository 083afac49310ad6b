"""``plotter_rgb``: a plotter's picture with the cyclic collector held off, retried once after a failed read."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from misen_app.core.offscreen import no_cyclic_gc, plotter_rgb

pv = pytest.importorskip("pyvista")


def _sphere_plotter():
    pl = pv.Plotter(off_screen=True, window_size=(80, 60))
    pl.set_background("black")
    pl.add_mesh(pv.Sphere(radius=1.0), color="white", lighting=False)
    pl.camera_position = [(0, 0, 5), (0, 0, 0), (0, 1, 0)]
    return pl


def test_picture_of_a_white_sphere_on_black():
    pl = _sphere_plotter()
    try:
        img = plotter_rgb(pl)
    finally:
        pl.close()
    assert img.shape == (60, 80, 3) and img.dtype == np.uint8
    assert img[30, 40].min() > 200 and img[2, 2].max() < 20      # sphere in the middle, background at the corner


def test_a_failed_read_is_retried_once_and_the_collector_comes_back(monkeypatch):
    from pyvista.plotting.errors import RenderWindowUnavailable

    pl = _sphere_plotter()
    real = pl.screenshot
    calls = []

    def flaky(*a, **kw):
        calls.append(gc.isenabled())
        if len(calls) == 1:
            raise RenderWindowUnavailable("Render window is not current.")
        return real(*a, **kw)

    monkeypatch.setattr(pl, "screenshot", flaky)
    assert gc.isenabled()
    try:
        img = plotter_rgb(pl)
    finally:
        pl.close()
    assert calls == [False, False]                   # both reads ran with the cyclic collector off
    assert gc.isenabled() and img[30, 40].min() > 200


def test_no_cyclic_gc_leaves_a_disabled_collector_disabled():
    gc.disable()
    try:
        with no_cyclic_gc():
            assert not gc.isenabled()
        assert not gc.isenabled()
    finally:
        gc.enable()
