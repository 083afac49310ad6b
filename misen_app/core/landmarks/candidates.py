"""Step 4: candidate vertices from curvature thresholds (thesis §4.3.4), in mm^-1 with outward normals.

Sign convention. The thesis describes the medial canthus as a valley with "high" C_mean and the tragus
(a convex, cone-like peak) as C_mean < 0: its normals pointed into the head. With outward normals
(``core.surface``) a valley has C_mean < 0 and a convex peak C_mean > 0, so here

- medial canthus candidates: C_mean <= -t_mean and C_gaussian ~ 0,
- tragus candidates:         C_gaussian >= t_gauss and C_mean > 0.

Units. The thesis's thresholds (0.010 / 0.015 / 0.020 and 0.0005) come from a toolbox that does not
divide by area (docs/algorithms.md §1): its values are about 0.23 * (mean edge length) * H, so they are
dimensionless and resolution dependent. At the thesis's 0.5 mm CT that maps 0.010 / 0.015 / 0.020 to
about 0.09 / 0.13 / 0.17 mm^-1 and 0.0005 to about 0.04 mm^-2 *before* smoothing. Our curvature is
in mm^-1 after a 1/100-diagonal ball and 10-ring averaging on a mesh resampled to ~1 mm, which lowers
the peak values of small features. The thresholds below were calibrated in those units on analytic
shapes (tests: a 2 mm-radius groove, a 5 mm bump) and the landmark phantoms:

- ``CANTHUS_MEAN_STEPS_MM``: first try, then the thesis's "lower" and "higher" retries;
- ``GAUSS_ZERO_RATIO``: "C_gaussian = 0" made scale-free: the along-valley principal curvature is at
  most this fraction of the across-valley one, |k_max| <= ratio * |k_min| (0 on a cylinder, 1 on a
  sphere). C_gauss = k_min k_max is then small relative to C_mean^2; the thesis's literal equality is
  never met by a real mesh, and an absolute bound on C_gauss would depend on the valley's sharpness;
- ``TRAGUS_GAUSS_STEPS_MM2``: first try and retries.

Measured at these settings (1 mm mesh grid, 10 rings): a 5 mm-semi-axis bump peaks at C_gauss ~0.04
mm^-2, C_mean ~0.21 mm^-1; the head phantom's tragus 0.02-0.04 mm^-2; a 1.8 mm-radius groove and the
phantom's medial canthal valley reach C_mean -0.09 to -0.19 mm^-1; flat skin and the cranium stay
within +-0.02 mm^-1 (the phantom's skull radius ~70-95 mm). Sphere R: C_mean = 1/R, C_gauss = 1/R^2;
cylinder R: C_mean = 1/(2R), C_gauss = 0 (tests/unit/test_curvature.py).
"""

from __future__ import annotations

import numpy as np

from misen_app.core.landmarks.curvature import Curvature

CANTHUS_MEAN_STEPS_MM = (0.045, 0.035, 0.06)   # thesis 0.015, 0.010, 0.020 (toolbox units)
GAUSS_ZERO_RATIO = 0.3
TRAGUS_GAUSS_STEPS_MM2 = (0.012, 0.006, 0.02)  # thesis 0.0005 (toolbox units)


def canthus_candidates(curv: Curvature, t_mean_mm: float, gauss_zero_ratio: float = GAUSS_ZERO_RATIO) -> np.ndarray:
    """Boolean mask of valley vertices: C_mean <= -t and |k_max| <= ratio * |k_min| (C_gauss ~ 0)."""
    if t_mean_mm <= 0:
        raise ValueError("t_mean_mm must be positive")
    return (curv.mean <= -t_mean_mm) & (np.abs(curv.k_max) <= gauss_zero_ratio * np.abs(curv.k_min))


def tragus_candidates(curv: Curvature, t_gauss_mm2: float) -> np.ndarray:
    """Boolean mask of convex-peak vertices: C_gauss >= t and C_mean > 0."""
    if t_gauss_mm2 <= 0:
        raise ValueError("t_gauss_mm2 must be positive")
    return (curv.gaussian >= t_gauss_mm2) & (curv.mean > 0)
