"""A pyvista plotter's picture that a garbage collection cannot break (no Qt).

``pyvista.Plotter.screenshot`` renders and then refuses to read the pixels unless the plotter's OpenGL
context is current on the calling thread. A render window that is never closed (the simulated rig's
cameras keep theirs: closing one from another thread crashes VTK) is finalized by Python's cyclic
garbage collector on whatever thread happens to run it; VTK's finalizer makes *its* context current and
then releases it, so a collection that falls between the render and the read leaves no context current on
that thread. The screenshot then fails with "Render window is not current" (CI saw it in 8 render tests of
one run, none in the next). Holding the cyclic collector off for the few milliseconds of render + read
makes the read deterministic; a failed read is retried once after a fresh render.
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
