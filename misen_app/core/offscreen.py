"""A pyvista plotter's picture, guarded against a lost OpenGL context (no Qt).

``pyvista.Plotter.screenshot`` makes the plotter's context current and then refuses to read the pixels
unless it still is ("Render window is not current"). One CI run (session 5) failed 8 render tests that
way, in the GUI and in plain off-screen plotters; those tests alone, and the GUI and camera tests together,
then passed. The likely way a context is lost between those two calls on one thread is a VTK render window
being destroyed there: its finalizer makes its own context current and then releases it, and Python's
cyclic collector can run that finalizer at any allocation. ``plotter_rgb`` therefore holds the cyclic
collector off for the render and the read, and retries the read once after a fresh render. The cause of
that CI run is not proven.

The collector is process-wide, so :func:`no_cyclic_gc` is depth-counted under a lock: two threads (or nested
calls) rendering at once share one "off" period, which ends when the last of them leaves; the collector is
then turned back on only if it was on when the first one entered. (A plain save/disable/restore would let
the first thread to leave turn it back on while the other still renders, or leave it off for good when they
leave in the other order.)
"""

from __future__ import annotations

import gc
import threading
from contextlib import contextmanager

import numpy as np


_gc_lock = threading.Lock()
_gc_depth = 0           # how many no_cyclic_gc blocks are open, in all threads
_gc_was_on = False      # was the collector on when the first of them entered?


@contextmanager
def no_cyclic_gc():
    """Hold Python's cyclic garbage collector off while any thread is inside (it is re-enabled when the last
    one leaves, if it was on when the first one entered)."""
    global _gc_depth, _gc_was_on
    with _gc_lock:
        if _gc_depth == 0:
            _gc_was_on = gc.isenabled()
        _gc_depth += 1
        gc.disable()
    try:
        yield
    finally:
        with _gc_lock:
            _gc_depth -= 1
            if _gc_depth == 0 and _gc_was_on:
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
