"""The block-sparse rasteriser: analytic partial volume agrees with supersampling, volumes are right,
block skipping changes nothing, oblique grids and outside-layers compose correctly."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.phantoms import sdf as S
from misen_app.phantoms.raster import Layer, rasterize


def _grid(n=40, h=1.0, rot=None):
    m = np.eye(4)
    R = np.eye(3) if rot is None else rot
    m[:3, :3] = R * h
    m[:3, 3] = -R @ np.full(3, (n - 1) / 2.0 * h)
    return m, (n, n, n)


def _sphere(r, c=(0.3, -0.2, 0.1)):
    return lambda x, y, z: S.sphere(x, y, z, c, r)


@pytest.mark.parametrize("rot", [None, S.rot_z(30) @ S.rot_x(20)])
def test_sphere_volume_and_supersampling(rot):
    m, shape = _grid(rot=rot)
    fields = {"s": _sphere(12.0)}
    layers = [Layer("s", 1, 1000.0, "s")]
    a, lab, st = rasterize(fields, layers, m, shape, background_hu=0.0, block=4)
    occ = a / 1000.0
    assert occ.sum() == pytest.approx(4 / 3 * np.pi * 12.0 ** 3, rel=0.01)
    assert lab.sum() == pytest.approx(4 / 3 * np.pi * 12.0 ** 3, rel=0.02)
    assert st.n_mixed_blocks < 0.5 * st.n_blocks
    ss, _, _ = rasterize(fields, layers, m, shape, background_hu=0.0, block=4, supersampling=4, ramp=1.0)
    an, _, _ = rasterize(fields, layers, m, shape, background_hu=0.0, block=4, ramp=1.0)
    edge = (ss > 1) & (ss < 999)
    assert np.mean(np.abs(an[edge] - ss[edge])) < 60.0        # HU, on edge voxels only (6 % of the contrast)


def test_block_skipping_is_exact():
    """Same result as evaluating every voxel (block = whole grid has no skipping)."""
    m, shape = _grid(n=32)
    fields = {"a": _sphere(9.0), "b": lambda x, y, z: S.box(x, y, z, (4, 0, 0), (6, 5, 4))}
    layers = [Layer("a", 1, 100.0, "a"), Layer("b", 2, 500.0, "b"), Layer("in", 3, -50.0, "a", 3.0)]
    a1, l1, _ = rasterize(fields, layers, m, shape, block=4, normalise_gradient=False)
    a2, l2, _ = rasterize(fields, layers, m, shape, block=32, lipschitz=1e6, normalise_gradient=False)
    np.testing.assert_allclose(a1, a2, atol=1e-3)
    np.testing.assert_array_equal(l1, l2)
    # with the per-block gradient estimate (one-sided at block faces) smooth fields still agree closely
    smooth = {"a": _sphere(9.0), "b": _sphere(6.0, c=(5.0, 2.0, -1.0))}
    a1, _, _ = rasterize(smooth, layers, m, shape, block=4)
    a2, _, _ = rasterize(smooth, layers, m, shape, block=32, lipschitz=1e6)
    assert np.max(np.abs(a1 - a2)) < 25.0 and np.mean(np.abs(a1 - a2)) < 0.5


def test_solid_then_outside_blends_once():
    """A solid layer followed by its outside (sign -1) layer gives the same edge as a plain layer."""
    m, shape = _grid(n=32)
    f = {"s": _sphere(10.0)}
    plain, _, _ = rasterize(f, [Layer("s", 1, 40.0, "s")], m, shape, background_hu=-1000.0, block=4)
    solid, _, _ = rasterize(f, [Layer("s", 1, 40.0, "s", solid=True), Layer("out", 0, -1000.0, "s", sign=-1.0)],
                            m, shape, background_hu=-1000.0, block=4)
    np.testing.assert_allclose(solid, plain, atol=1e-2)


def test_gradient_normalisation_of_bounds():
    """A field scaled by 0.3 (a valid bound with |grad f| = 0.3) rasterises like the true distance."""
    m, shape = _grid(n=32)
    ref, _, _ = rasterize({"s": _sphere(10.0)}, [Layer("s", 1, 1000.0, "s")], m, shape, background_hu=0.0, block=4)
    f3 = _sphere(10.0)
    scaled, _, _ = rasterize({"s": lambda x, y, z: 0.3 * f3(x, y, z)}, [Layer("s", 1, 1000.0, "s")], m, shape,
                             background_hu=0.0, block=4)
    assert np.max(np.abs(scaled - ref)) < 30.0
