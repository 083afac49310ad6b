"""A pyvista plotter's picture, guarded against a lost OpenGL context (no Qt).

``pyvista.Plotter.screenshot`` makes the plotter's context current and then refuses to read the pixels
unless it still is ("Render window is not current"). One CI run (session 5) failed 8 render tests that
way, in the GUI and in plain off-screen plotters; those tests alone, and the GUI and camera tests together,
then passed. The likely way a context is lost between those two calls on one thread is a VTK render window
being destroyed there: its finalizer makes its own context current and then releases it, and Python's
cyclic collector can run that finalizer at any allocation. ``plotter_rgb`` therefore holds the cyclic
collector off for the render and the read, and retries the read once after a fresh render. The cause of
that CI run is not proven.
"""

from __future__ import annotations

import gc
from contextlib import contextmanager

import numpy as np


@contextmanager
def no_cyclic_gc():
    """Hold Python's cyclic garbage collector off (it is re-enabled afterwards if it was on)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def plotter_rgb(plotter) -> np.ndarray:
    """Render ``plotter`` and return its picture (H x W x 3 uint8 RGB)."""
    from pyvista.plotting.errors import RenderWindowUnavailable

    with no_cyclic_gc():
        try:
            plotter.render()
            return np.asarray(plotter.screenshot(return_img=True))
        except RenderWindowUnavailable:
            plotter.render()            # makes the context current again
            return np.asarray(plotter.screenshot(return_img=True))
