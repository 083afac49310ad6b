"""A small synthetic CT-like head, used as the demo case only while ``misen_app.phantoms.demo`` is absent.

Ellipsoids in LPS mm: skin/soft tissue (40 HU), skull shell (1000 HU), brain (35 HU), lateral ventricles
(5 HU), a nose, ears and eyes; air -1000 HU; Gaussian noise. 2 mm voxels, so it is made in well under a second.
"""

from __future__ import annotations

import numpy as np

from misen_app.core.volume import Volume
from misen_app.pipelines.progress import check_cancel, report


def _ellipsoid(x, y, z, c, r):
    return ((x - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + ((z - c[2]) / r[2]) ** 2


def synthetic_head(progress=None, cancel=None, spacing_mm: float = 2.0, seed: int = 0):
    """(Volume, extras) of a synthetic head centred at the LPS origin, face toward anterior (-y)."""
    report(progress, 0.05, "building synthetic head")
    n = np.array([100, 120, 100]) * 2.0 / spacing_mm  # i (x), j (y), k (z)
    ni, nj, nk = (int(v) for v in n)
    origin = np.array([-(ni - 1) / 2, -(nj - 1) / 2, -(nk - 1) / 2]) * spacing_mm
    xs = origin[0] + spacing_mm * np.arange(ni)
    ys = origin[1] + spacing_mm * np.arange(nj)
    zs = origin[2] + spacing_mm * np.arange(nk)
    z, y, x = np.meshgrid(zs, ys, xs, indexing="ij")
    check_cancel(cancel)
    hu = np.full(z.shape, -1000.0, dtype=np.float32)
    head = _ellipsoid(x, y, z, (0, 5, 10), (75, 95, 85)) <= 1
    neck = (_ellipsoid(x, y, z, (0, 15, -80), (50, 55, 60)) <= 1) & (z < -20)
    nose = (_ellipsoid(x, y, z, (0, -92, -15), (12, 18, 22)) <= 1)
    ears = (_ellipsoid(np.abs(x), y, z, (75, 10, -5), (7, 14, 22)) <= 1)
    soft = head | neck | nose | ears
    hu[soft] = 40.0
    report(progress, 0.4, "skull and brain")
    check_cancel(cancel)
    outer = _ellipsoid(x, y, z, (0, 5, 15), (68, 87, 77)) <= 1
    inner = _ellipsoid(x, y, z, (0, 5, 17), (62, 81, 71)) <= 1
    hu[outer & ~inner & (z > -40)] = 1000.0
    hu[inner & (z > -40)] = 35.0
    for side in (-1, 1):
        vent = _ellipsoid(x, y, z, (side * 10, 0, 25), (6, 30, 12)) <= 1
        hu[vent] = 5.0
        eye = _ellipsoid(x, y, z, (side * 32, -70, 0), (12, 12, 12)) <= 1
        hu[eye] = 15.0
    check_cancel(cancel)
    rng = np.random.default_rng(seed)
    hu += rng.normal(0.0, 8.0, size=hu.shape).astype(np.float32)
    report(progress, 0.95, "synthetic head ready")
    vol = Volume.from_spacing(hu, spacing_ijk=(spacing_mm,) * 3, origin_lps=origin,
                              metadata={"description": "Synthetic head (built-in demo)", "modality": "CT"})
    report(progress, 1.0, "done")
    return vol, {"source": "synthetic head"}
