"""Reslicing a volume on an arbitrary plane, and the standard radiological planes (pure numpy/scipy).

A plane is given by a point ``origin_lps`` (the centre of the output image), two orthonormal in-plane
directions ``u_lps`` (image columns, pointing to the screen's right) and ``v_lps`` (image rows,
pointing down the screen), all in LPS millimetres. Output pixel ``(r, c)`` of an image of shape
``(H, W)`` sits at::

    origin_lps + (c - (W - 1) / 2) * pixel_mm_col * u_lps + (r - (H - 1) / 2) * pixel_mm_row * v_lps

Display convention (radiological, as in every PACS; the DICOM standard's patient orientation rules):

- **axial**: viewed from the feet; screen right = patient left (+x), screen down = posterior (+y);
  nose up. Edge labels: left "R", right "L", top "A", bottom "P".
- **coronal**: viewed from the front; screen right = patient left (+x), screen down = inferior (-z);
  head up. Labels: left "R", right "L", top "S", bottom "I".
- **sagittal**: viewed from the patient's left; screen right = posterior (+y), screen down = inferior
  (-z); face to the left, head up. Labels: left "A", right "P", top "S", bottom "I".

Interpolation is ``scipy.ndimage.map_coordinates`` (no hand-written sampler); this module only builds
the sampling grid, which no library does in LPS for a :class:`~misen_app.core.volume.Volume`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from misen_app.core.volume import Volume

#: orientation -> (u = screen right, v = screen down) unit vectors in LPS.
STANDARD_AXES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "axial": (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])),
    "coronal": (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])),
    "sagittal": (np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0])),
}

# Letter for the positive direction of each LPS axis, and for the negative direction.
_POS = ("L", "P", "S")
_NEG = ("R", "A", "I")


@dataclass(frozen=True)
class Plane:
    """A display plane in LPS: centre ``origin_lps``, screen-right ``u_lps``, screen-down ``v_lps``.
    ``normal_lps`` = u x v (axial: superior, coronal: posterior, sagittal: right)."""

    origin_lps: np.ndarray
    u_lps: np.ndarray
    v_lps: np.ndarray

    @property
    def normal_lps(self) -> np.ndarray:
        return np.cross(self.u_lps, self.v_lps)


def orthonormal_axes(u_lps, v_lps) -> tuple[np.ndarray, np.ndarray]:
    """Normalise ``u`` and make ``v`` orthogonal to it (Gram-Schmidt). Raises ValueError when the two are
    (nearly) parallel or not finite."""
    u = np.asarray(u_lps, dtype=float).reshape(3)
    v = np.asarray(v_lps, dtype=float).reshape(3)
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
        raise ValueError("plane axes must be finite")
    nu = np.linalg.norm(u)
    if nu < 1e-12:
        raise ValueError("plane axis u has zero length")
    u = u / nu
    v = v - np.dot(v, u) * u
    nv = np.linalg.norm(v)
    if nv < 1e-6:
        raise ValueError("plane axes u and v are parallel")
    return u, v / nv


def plane_points(origin_lps, u_lps, v_lps, shape, pixel_mm) -> np.ndarray:
    """LPS positions (H, W, 3) of the pixel centres of a plane image (see the module docstring)."""
    h, w = int(shape[0]), int(shape[1])
    pr, pc = _pixel_pair(pixel_mm)
    o = np.asarray(origin_lps, dtype=float).reshape(3)
    u, v = orthonormal_axes(u_lps, v_lps)
    cs = (np.arange(w) - (w - 1) / 2.0) * pc
    rs = (np.arange(h) - (h - 1) / 2.0) * pr
    return o + rs[:, None, None] * v + cs[None, :, None] * u


def reslice_plane(volume: Volume, origin_lps, u_lps, v_lps, shape, pixel_mm, order: int = 1,
                  outside: float = np.nan) -> np.ndarray:
    """Sample ``volume`` on a plane: a float32 image of ``shape`` (H, W); ``outside`` (NaN by default)
    beyond the outermost voxel centres. ``pixel_mm`` is a scalar or (row, column) spacing in mm.
    ``order`` is the spline order (0 nearest, 1 linear)."""
    h, w = int(shape[0]), int(shape[1])
    if h < 1 or w < 1:
        raise ValueError(f"plane shape must be positive, got {shape}")
    pr, pc = _pixel_pair(pixel_mm)
    u, v = orthonormal_axes(u_lps, v_lps)
    o = np.asarray(origin_lps, dtype=float).reshape(3)
    if not np.all(np.isfinite(o)):
        raise ValueError("plane origin must be finite")
    inv = volume.lps_to_voxel
    # Continuous voxel index of pixel (r, c): base + r * dr + c * dc (affine, so build it separably).
    corner = o - (w - 1) / 2.0 * pc * u - (h - 1) / 2.0 * pr * v
    base = inv[:3, :3] @ corner + inv[:3, 3]
    dc = inv[:3, :3] @ (u * pc)
    dr = inv[:3, :3] @ (v * pr)
    fast = _reslice_axis_aligned(volume, base, dr, dc, h, w, order, outside)
    if fast is not None:
        return fast
    rr = np.arange(h, dtype=np.float32)[:, None]
    cc = np.arange(w, dtype=np.float32)[None, :]
    dims = np.array(volume.dims_ijk, dtype=float)
    tol = 1e-4
    coords = np.empty((3, h, w), dtype=np.float32)
    inside = np.ones((h, w), dtype=bool)
    # map_coordinates wants (k, j, i) order; the array is indexed array[k, j, i].
    for axis_out, axis_ijk in ((0, 2), (1, 1), (2, 0)):
        c = (base[axis_ijk] + rr * dr[axis_ijk] + cc * dc[axis_ijk]).astype(np.float32)
        inside &= (c >= -tol) & (c <= dims[axis_ijk] - 1 + tol)
        coords[axis_out] = c
    out = np.full((h, w), outside, dtype=np.float32)
    if not inside.any():
        return out
    pts = coords[:, inside]
    vals = ndimage.map_coordinates(volume.array, pts, order=order, mode="nearest", output=np.float32,
                                   prefilter=order > 1)
    out[inside] = vals
    return out


def _reslice_axis_aligned(volume: Volume, base, dr, dc, h, w, order, outside):
    """Fast path when image rows and columns run along voxel axes (the usual axial/coronal/sagittal views
    of an axial scan): interpolate once along the normal between two slices, then sample the 2D slice
    (direct indexing for whole-voxel steps). Returns None when the plane is not axis-aligned."""
    eps = 1e-9
    ar, ac = int(np.argmax(np.abs(dr))), int(np.argmax(np.abs(dc)))
    if ar == ac or np.abs(np.delete(dr, ar)).max() > eps or np.abs(np.delete(dc, ac)).max() > eps:
        return None
    an = 3 - ar - ac
    dims = volume.dims_ijk
    tol = 1e-4
    out = np.full((h, w), outside, dtype=np.float32)
    tn = float(base[an])
    if tn < -tol or tn > dims[an] - 1 + tol:
        return out
    tn = min(max(tn, 0.0), dims[an] - 1.0)
    arr = volume.array
    axis_n = 2 - an  # array axes are (k, j, i)
    if order == 0:
        two_d = np.take(arr, int(round(tn)), axis=axis_n).astype(np.float32)
    else:
        k0 = int(np.floor(tn))
        f = tn - k0
        two_d = np.take(arr, k0, axis=axis_n).astype(np.float32)
        if f > 1e-6 and k0 + 1 < dims[an]:
            two_d = (1.0 - f) * two_d + f * np.take(arr, k0 + 1, axis=axis_n).astype(np.float32)
    # remaining array axes in (k, j, i) order; put them as (row axis, column axis)
    remaining = [a for a in (2, 1, 0) if a != an]
    if remaining.index(ar) == 1:
        two_d = two_d.T
    r_idx = base[ar] + np.arange(h) * dr[ar]
    c_idx = base[ac] + np.arange(w) * dc[ac]
    r_ok = (r_idx >= -tol) & (r_idx <= dims[ar] - 1 + tol)
    c_ok = (c_idx >= -tol) & (c_idx <= dims[ac] - 1 + tol)
    if not (r_ok.any() and c_ok.any()):
        return out
    whole = all(abs(abs(d) - 1.0) < 1e-6 and abs(b - round(b)) < 1e-4
                for d, b in ((dr[ar], base[ar]), (dc[ac], base[ac])))
    if whole or order == 0:
        ri = np.clip(np.round(r_idx[r_ok]).astype(int), 0, dims[ar] - 1)
        ci = np.clip(np.round(c_idx[c_ok]).astype(int), 0, dims[ac] - 1)
        out[np.ix_(r_ok, c_ok)] = two_d[np.ix_(ri, ci)]
        return out
    rr, cc = np.meshgrid(np.clip(r_idx[r_ok], 0, dims[ar] - 1), np.clip(c_idx[c_ok], 0, dims[ac] - 1),
                         indexing="ij")
    vals = ndimage.map_coordinates(two_d, np.stack([rr, cc]).astype(np.float32), order=1, mode="nearest",
                                   output=np.float32, prefilter=False)
    out[np.ix_(r_ok, c_ok)] = vals
    return out


def standard_plane(volume: Volume, orientation: str, point_lps) -> Plane:
    """The axial/coronal/sagittal display plane through ``point_lps``, centred on the volume's centre
    projected into that plane (so the image does not move while the cursor moves in it)."""
    if orientation not in STANDARD_AXES:
        raise ValueError(f"unknown orientation {orientation!r}; expected one of {sorted(STANDARD_AXES)}")
    u, v = STANDARD_AXES[orientation]
    n = np.cross(u, v)
    c = volume.center_lps()
    p = np.asarray(point_lps, dtype=float).reshape(3)
    origin = c + np.dot(p - c, n) * n
    return Plane(origin, u.copy(), v.copy())


def plane_extent_mm(volume: Volume, plane: Plane) -> tuple[float, float]:
    """Width (along u) and height (along v) in mm a plane image needs, centred at ``plane.origin_lps``,
    to show every voxel of ``volume`` that the plane crosses."""
    rel = volume.corners_lps() - plane.origin_lps
    half = np.abs(rel @ np.stack([plane.u_lps, plane.v_lps]).T).max(axis=0)
    return float(2 * half[0]), float(2 * half[1])


def plane_grid_for_volume(volume: Volume, plane: Plane, max_pixels: int = 768) -> tuple[tuple[int, int], float]:
    """Image shape (H, W) and square pixel size (mm) to reslice ``plane`` over the whole volume: the
    finest in-plane voxel spacing, coarsened so that neither side exceeds ``max_pixels``."""
    width, height = plane_extent_mm(volume, plane)
    pix = float(volume.spacing.min())
    pix = max(pix, max(width, height) / max_pixels)
    w = max(1, int(np.ceil(width / pix)) + 1)
    h = max(1, int(np.ceil(height / pix)) + 1)
    return (h, w), pix


def direction_label(vec_lps, threshold: float = 0.35) -> str:
    """Orientation letters for a direction, strongest first, e.g. (1, 0, 0) -> "L", (0.7, -0.7, 0) -> "LA".
    Components below ``threshold`` (of the unit vector) are left out."""
    d = np.asarray(vec_lps, dtype=float).reshape(3)
    n = np.linalg.norm(d)
    if n < 1e-12:
        return ""
    d = d / n
    order = np.argsort(-np.abs(d))
    letters = [(_POS if d[a] > 0 else _NEG)[a] for a in order if abs(d[a]) >= threshold]
    return "".join(letters)


def edge_labels(u_lps, v_lps) -> dict[str, str]:
    """Labels for the four image edges: ``{"left", "right", "top", "bottom"}``."""
    u = np.asarray(u_lps, dtype=float)
    v = np.asarray(v_lps, dtype=float)
    return {"left": direction_label(-u), "right": direction_label(u), "top": direction_label(-v),
            "bottom": direction_label(v)}


def _pixel_pair(pixel_mm) -> tuple[float, float]:
    p = np.atleast_1d(np.asarray(pixel_mm, dtype=float)).ravel()
    if p.size == 1:
        pr = pc = float(p[0])
    elif p.size == 2:
        pr, pc = float(p[0]), float(p[1])
    else:
        raise ValueError("pixel_mm must be a scalar or a (row, column) pair")
    if not (pr > 0 and pc > 0 and np.isfinite(pr) and np.isfinite(pc)):
        raise ValueError(f"pixel size must be positive, got {pixel_mm}")
    return pr, pc
