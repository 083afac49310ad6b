"""A small analytic head CT with known medial canthi and tragi, for the landmark steps' own tests.

Not anatomy: just enough geometry to exercise every step with exact answers, independent of the full
head phantom (``misen_app.phantoms.head``). Signed-distance primitives in a head frame (x lateral toward
the patient's left, y posterior, z superior, mm), smooth unions:

- the head: an ellipsoid (semi-axes 75, 95, 95 mm) with a nose ridge in front;
- each closed eye: a 1.8-mm-radius groove (the palpebral fissure) following the face surface from
  x = +-16 mm to x = +-42 mm; the medial canthus is the groove's floor at its medial end;
- each ear: a canal (radius 3.5 mm) entering the head medially, and the tragus, a semi-ellipsoid bump
  (semi-axes 4 x 3 x 5 mm) just in front of the canal; its apex (most lateral point) is the truth.

The head frame is rotated by yaw/pitch/roll and voxelised with partial-volume HU (air -1000, tissue 40).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from misen_app.core.volume import Volume

_AX = np.array([75.0, 95.0, 95.0])
EYE_Z = 5.0
EAR_Y, EAR_Z = 5.0, -5.0
TRAGUS_Y = -4.5


@dataclass(frozen=True)
class SyntheticHead:
    volume: Volume
    landmarks: dict[str, np.ndarray]   # LPS mm
    head_to_lps: np.ndarray            # 3x3 rotation (columns: head axes in LPS)


def _ellipsoid_sdf(p, c, a):
    q = (p - c) / a
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / a, axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)   # negative inside


def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _segment_dist(p, a, b):
    pa, ba = p - a, b - a
    h = np.clip((pa @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1)


def _face_y(x, z):
    return -_AX[1] * np.sqrt(np.maximum(1e-6, 1 - (x / _AX[0]) ** 2 - (z / _AX[2]) ** 2))


def _groove_points(side):
    xs = np.linspace(16.0, 42.0, 14) * side
    return np.stack([xs, _face_y(xs, EYE_Z), np.full_like(xs, EYE_Z)], axis=1)


def head_sdf(p: np.ndarray, ears: bool = True, eyes: bool = True) -> np.ndarray:
    """Signed distance (negative inside) in the head frame, points (..., 3)."""
    d = _ellipsoid_sdf(p, np.zeros(3), _AX)
    d = _smin(d, _ellipsoid_sdf(p, np.array([0.0, -90.0, -20.0]), np.array([9.0, 16.0, 26.0])), 4.0)
    if eyes:
        near = (np.abs(p[..., 2] - EYE_Z) < 4.0) & (p[..., 1] < -60.0) & (np.abs(p[..., 0]) < 46.0)
        sub = p[near]
        for side in (-1, 1):
            g = _groove_points(side)
            dist = np.full(sub.shape[:-1], np.inf)
            for a, b in zip(g[:-1], g[1:]):
                dist = np.minimum(dist, _segment_dist(sub, a, b))
            d[near] = np.maximum(d[near], 1.8 - dist)
    if ears:
        for side in (-1, 1):
            xs = 75.0 * side
            tragus = _ellipsoid_sdf(p, np.array([xs, TRAGUS_Y, EAR_Z]), np.array([5.0, 3.0, 5.0]))
            d = _smin(d, tragus, 1.0)
            canal = np.hypot(p[..., 1] - EAR_Y, p[..., 2] - EAR_Z) - 3.5
            canal = np.maximum(canal, 55.0 - np.abs(p[..., 0]))
            d = np.maximum(d, -canal)
    return d


def truth_head_frame() -> dict[str, np.ndarray]:
    out = {}
    for name, side in (("right", -1), ("left", 1)):
        g = _groove_points(side)
        # the valley floor at the groove's medial end: 1.8 mm below the face along the inward normal
        normal_out = g[0] / _AX ** 2
        normal_out /= np.linalg.norm(normal_out)
        out[f"{name}_medial_canthus"] = g[0] - 1.8 * normal_out
        out[f"{name}_tragus"] = np.array([80.0 * side, TRAGUS_Y, EAR_Z])
    return out


def rotation_matrix(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0) -> np.ndarray:
    """R = Rz(yaw) Rx(pitch) Ry(roll): head-frame directions -> LPS."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(r), 0, np.sin(r)], [0, 1, 0], [-np.sin(r), 0, np.cos(r)]])
    return rz @ rx @ ry


def make_synthetic_head(spacing_mm: float = 1.0, yaw_deg: float = 0.0, pitch_deg: float = 0.0,
                        roll_deg: float = 0.0, noise_hu: float = 0.0, ears: bool = True, eyes: bool = True,
                        z_range_mm: tuple[float, float] = (-45.0, 40.0), seed: int = 0) -> SyntheticHead:
    """Voxelise the analytic head (a slab of ``z_range_mm`` around the eyes/ears) at ``spacing_mm``."""
    rot = rotation_matrix(yaw_deg, pitch_deg, roll_deg)
    half = 110.0
    n_xy = int(round(2 * half / spacing_mm)) + 1
    z0, z1 = z_range_mm
    n_z = int(round((z1 - z0) / spacing_mm)) + 1
    origin = np.array([-half, -half, z0])
    vol = Volume.from_spacing(np.zeros((n_z, n_xy, n_xy), np.float32), (spacing_mm,) * 3, origin)
    rng = np.random.default_rng(seed)
    ax = np.arange(n_xy) * spacing_mm - half
    yy, xx = np.meshgrid(ax, ax, indexing="ij")
    for k in range(n_z):
        lps = np.stack([xx, yy, np.full_like(xx, z0 + k * spacing_mm)], axis=-1)
        d = head_sdf(lps @ rot, ears=ears, eyes=eyes)
        frac = np.clip(0.5 - d / spacing_mm, 0.0, 1.0)
        vol.array[k] = (-1000.0 + 1040.0 * frac).astype(np.float32)
    if noise_hu > 0:
        vol.array += rng.normal(0.0, noise_hu, vol.shape).astype(np.float32)
    lm = {k: rot @ v for k, v in truth_head_frame().items()}
    if not ears:
        lm = {k: v for k, v in lm.items() if "tragus" not in k}
    if not eyes:
        lm = {k: v for k, v in lm.items() if "canthus" not in k}
    return SyntheticHead(volume=vol, landmarks=lm, head_to_lps=rot)
