"""Signed-distance primitives and smooth CSG operators (negative inside, mm), vectorised over float32 arrays.

Points are passed as three 1-D arrays ``x, y, z`` (head coordinates). The smooth minimum is the
polynomial one of Quilez ("smooth minimum", iquilezles.org/articles/smin): it keeps the result a
distance *bound* (Lipschitz <= 1), which the block rasteriser relies on to skip empty or full blocks.
The ellipsoid distance is the usual first-order bound ``k0 (k0 - 1) / k1`` (Quilez, "ellipsoid SDF").
Written here because no library offers vectorised implicit-surface CSG on numpy arrays.
"""

from __future__ import annotations

import numpy as np

F32 = np.float32


def smin(a, b, k: float):
    """Smooth union of two distance fields with blend radius ``k`` mm (``k <= 0`` -> hard min)."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def smax(a, b, k: float):
    """Smooth intersection (``smax(a, -b, k)`` subtracts ``b`` from ``a``)."""
    return -smin(-a, -b, k)


def ellipsoid(x, y, z, c, r):
    """Axis-aligned ellipsoid, centre ``c``, semi-axes ``r`` (approximate distance, exact on the surface)."""
    px, py, pz = (x - F32(c[0])) / F32(r[0]), (y - F32(c[1])) / F32(r[1]), (z - F32(c[2])) / F32(r[2])
    k0 = np.sqrt(px * px + py * py + pz * pz)
    k1 = np.sqrt((px / F32(r[0])) ** 2 + (py / F32(r[1])) ** 2 + (pz / F32(r[2])) ** 2)
    return (k0 * (k0 - 1.0) / np.maximum(k1, F32(1e-6))).astype(np.float32, copy=False)


def rotated_ellipsoid(x, y, z, c, r, rot):
    """Ellipsoid whose semi-axes ``r`` lie along the columns of the 3x3 rotation ``rot``."""
    u, v, w = local(x, y, z, c, rot)
    return ellipsoid(u, v, w, (0.0, 0.0, 0.0), r)


def local(x, y, z, c, rot):
    """Coordinates of the points in the frame with origin ``c`` and axes = columns of ``rot``."""
    dx, dy, dz = x - F32(c[0]), y - F32(c[1]), z - F32(c[2])
    R = np.asarray(rot, dtype=np.float32)
    u = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
    v = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
    w = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
    return u, v, w


def sphere(x, y, z, c, r: float):
    """Sphere of radius ``r`` (exact distance)."""
    return np.sqrt((x - F32(c[0])) ** 2 + (y - F32(c[1])) ** 2 + (z - F32(c[2])) ** 2) - F32(r)


def capsule(x, y, z, a, b, ra: float, rb: float | None = None):
    """Segment ``a``-``b`` swept by a radius varying linearly from ``ra`` to ``rb`` (a rounded cone bound)."""
    rb = ra if rb is None else rb
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    ab = b - a
    L2 = float(ab @ ab)
    px, py, pz = x - a[0], y - a[1], z - a[2]
    t = np.clip((px * ab[0] + py * ab[1] + pz * ab[2]) / F32(L2), 0.0, 1.0)
    qx, qy, qz = px - t * ab[0], py - t * ab[1], pz - t * ab[2]
    return np.sqrt(qx * qx + qy * qy + qz * qz) - (F32(ra) + F32(rb - ra) * t)


def polyline_tube(x, y, z, pts, radius):
    """Tube of (per-vertex, linearly interpolated) ``radius`` around a polyline ``pts`` (N, 3)."""
    pts = np.asarray(pts, dtype=np.float32)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float32), (len(pts),))
    d = None
    for i in range(len(pts) - 1):
        di = capsule(x, y, z, pts[i], pts[i + 1], float(rad[i]), float(rad[i + 1]))
        d = di if d is None else np.minimum(d, di)
    return d


def box(x, y, z, c, half):
    """Axis-aligned box (exact distance)."""
    qx = np.abs(x - F32(c[0])) - F32(half[0])
    qy = np.abs(y - F32(c[1])) - F32(half[1])
    qz = np.abs(z - F32(c[2])) - F32(half[2])
    outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
    inside = np.minimum(np.maximum(qx, np.maximum(qy, qz)), 0)
    return outside + inside


def rot_x(deg: float) -> np.ndarray:
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(deg: float) -> np.ndarray:
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def smoothstep(e0: float, e1: float, x):
    t = np.clip((x - F32(e0)) / F32(e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
