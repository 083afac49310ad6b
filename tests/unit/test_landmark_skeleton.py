"""Curve skeletons (Cao et al. 2010 contraction + MST): branch points and length on known shapes."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.skeleton import curve_skeleton, laplacian_contraction


def _strip(a, b, width=3.0, step=0.5, rng=None):
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    L = np.linalg.norm(d)
    u = d / L
    v = np.cross(u, [0, 0, 1.0])
    v /= np.linalg.norm(v)
    s, t = np.meshgrid(np.arange(0, L + 1e-9, step), np.arange(-width / 2, width / 2 + 1e-9, step))
    pts = a + s.ravel()[:, None] * u + t.ravel()[:, None] * v
    if rng is not None:
        pts = pts + rng.normal(0, 0.1, pts.shape)
    return pts


def test_strip_has_no_branch_points():
    rng = np.random.default_rng(0)
    sk = curve_skeleton(_strip([0, 0, 0], [26, 0, 0], rng=rng))
    assert sk.n_branch_points == 0
    assert sk.n_end_points == 2
    assert sk.length_mm == pytest.approx(26.0, abs=4.0)


def test_y_and_h_shapes():
    rng = np.random.default_rng(1)
    y = np.vstack([_strip([0, 0, 0], [15, 0, 0], rng=rng), _strip([15, 0, 0], [27, 10, 0], rng=rng),
                   _strip([15, 0, 0], [27, -10, 0], rng=rng)])
    assert curve_skeleton(y).n_branch_points == 1
    h = np.vstack([_strip([0, -10, 0], [0, 10, 0], rng=rng), _strip([20, -10, 0], [20, 10, 0], rng=rng),
                   _strip([0, 0, 0], [20, 0, 0], rng=rng)])
    sk = curve_skeleton(h)
    assert sk.n_branch_points == 2
    assert sk.n_end_points == 4


def test_contraction_thins_the_strip():
    pts = _strip([0, 0, 0], [20, 0, 0], width=4.0)
    q = laplacian_contraction(pts)
    mid = (pts[:, 0] > 5) & (pts[:, 0] < 15)
    assert np.std(q[mid, 1]) < 0.5 * np.std(pts[mid, 1])
