"""Weighted point-based rigid registration (thesis Eq. 3.8-3.14; Arun, Huang & Blostein 1987).

The least-squares rigid transform ``moving_to_fixed`` minimising (thesis Eq. 3.8)

    FRE^2 = 1/N sum_i w_i^2 |R x_i + t - y_i|^2

is found in closed form: weighted centroids (Eq. 3.9), centred coordinates (Eq. 3.10), the weighted
covariance H = sum w_i^2 x~_i y~_i^T (Eq. 3.11), its SVD H = U S V^T (Eq. 3.12),
R = V diag(1, 1, det(V U^T)) U^T (Eq. 3.13, the diagonal term is the reflection fix of Umeyama 1991)
and t = y_bar - R x_bar (Eq. 3.14). ``weights`` are the thesis's omega_i; the least-squares weight of
fiducial i is omega_i^2.

Written here (about 30 lines of numpy) rather than taken from scikit-surgerycore because that
implementation is unweighted and has no degenerate-configuration checks; scipy's
``Rotation.align_vectors`` solves the uncentred problem (no translation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

# Degeneracy thresholds on the ratio of the 2nd to the 1st principal spread (sqrt of eigenvalues of
# the fiducial scatter matrix). Below COLLINEAR_RATIO the rotation about the line is undetermined.
COLLINEAR_RATIO = 0.02
NEAR_COLLINEAR_RATIO = 0.10


class RegistrationError(ValueError):
    """Registration inputs are invalid or degenerate (too few, unequal, non-finite, collinear)."""


@dataclass(frozen=True)
class RegistrationResult:
    """A rigid registration of ``moving`` (image/CT, LPS mm) to ``fixed`` (patient space, mm).

    ``matrix`` is the 4x4 ``moving_to_fixed`` transform: ``fixed ~ matrix @ (moving, 1)``.
    ``fre_mm`` holds per-fiducial residual distances |R x_i + t - y_i| (unweighted, mm), in the
    order of ``ids``. ``fre_rms_mm`` / ``fre_mean_mm`` summarise them; ``fre_weighted_mm`` is the
    thesis's Eq. 3.8 value. ``fle_estimate_mm`` is the RMS FLE implied by the FRE
    (<FRE^2> = (1 - 2/N) <FLE^2>, Fitzpatrick, West & Maurer 1998, Eq. 10), NaN for N = 3 unweighted
    degenerate cases where it is undefined.
    """

    matrix: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    ids: tuple[str, ...]
    weights: np.ndarray
    moving_points: np.ndarray
    fixed_points: np.ndarray
    fre_mm: np.ndarray
    fre_rms_mm: float
    fre_mean_mm: float
    fre_weighted_mm: float
    fle_estimate_mm: float
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def n_fiducials(self) -> int:
        return len(self.ids)

    def fre_by_id(self) -> dict[str, float]:
        return {i: float(v) for i, v in zip(self.ids, self.fre_mm)}

    def apply(self, points_moving: np.ndarray) -> np.ndarray:
        """Map moving-space points (N, 3) or (3,) into fixed space."""
        return apply_transform(self.matrix, points_moving)


def apply_transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid/affine ``matrix`` to points (N, 3) or (3,)."""
    m = np.asarray(matrix, dtype=float)
    p = np.asarray(points, dtype=float)
    single = p.ndim == 1
    p2 = np.atleast_2d(p)
    out = p2 @ m[:3, :3].T + m[:3, 3]
    return out[0] if single else out


def _as_points(a, name: str) -> np.ndarray:
    try:
        p = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise RegistrationError(f"{name} points must be numbers") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise RegistrationError(f"{name} points must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise RegistrationError(f"{name} points contain non-finite values")
    return p


def _as_weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (n,):
        raise RegistrationError(f"expected {n} weights, got {w.size}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise RegistrationError("weights must be finite and non-negative")
    return w


def configuration_spread(points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Principal RMS spreads (mm, descending) of a weighted point set about its weighted centroid."""
    p = np.asarray(points, dtype=float)
    w2 = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=float) ** 2
    c = (w2[:, None] * p).sum(0) / w2.sum()
    d = p - c
    scatter = (w2[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w2.sum()
    ev = np.clip(np.linalg.eigvalsh(scatter)[::-1], 0.0, None)
    return np.sqrt(ev)


def check_configuration(points: np.ndarray, weights: np.ndarray | None = None) -> list[str]:
    """Raise :class:`RegistrationError` for coincident/collinear fiducials, return warnings for
    nearly collinear ones. The measure is s2/s1, the ratio of the two largest principal spreads."""
    s = configuration_spread(points, weights)
    if s[0] < 1e-6:
        raise RegistrationError("fiducials coincide: the configuration has no extent")
    ratio = s[1] / s[0]
    if ratio < COLLINEAR_RATIO:
        raise RegistrationError(
            f"fiducials are collinear (spread ratio {ratio:.3f} < {COLLINEAR_RATIO}): the rotation about "
            "their line is undetermined; add a fiducial off the line")
    warnings = []
    if ratio < NEAR_COLLINEAR_RATIO:
        warnings.append(
            f"fiducials are nearly collinear (spread ratio {ratio:.3f}): rotation about their line is poorly "
            "constrained and TRE grows quickly away from it")
    return warnings


def fle_estimate_range(n: int, level: float = 0.95) -> tuple[float, float]:
    """(low, high) factors of the FRE-based FLE estimate that bracket the true FLE with probability ``level``
    for ``n`` equally weighted fiducials with isotropic independent errors: the sum of squared FRE is
    FLE^2/3 * chi^2 with 3n - 6 degrees of freedom (Fitzpatrick, West & Maurer 1998), so
    FLE_est^2 / FLE^2 ~ chi^2(nu) / nu."""
    from scipy.stats import chi2

    nu = 3 * int(n) - 6
    a = (1.0 - level) / 2.0
    return float(np.sqrt(nu / chi2.ppf(1.0 - a, nu))), float(np.sqrt(nu / chi2.ppf(a, nu)))


def register_points(moving, fixed, weights=None, ids: Sequence[str] | None = None) -> RegistrationResult:
    """Weighted rigid registration of ``moving`` (N, 3) onto ``fixed`` (N, 3), thesis Eq. 3.8-3.14.

    ``weights`` are the thesis's omega_i (least-squares weight omega_i^2); default all 1. At least three
    fiducials with positive weight are needed and they must not be collinear.
    """
    x = _as_points(moving, "moving")
    y = _as_points(fixed, "fixed")
    if len(x) != len(y):
        raise RegistrationError(f"unequal point counts: {len(x)} moving vs {len(y)} fixed")
    n = len(x)
    if n < 3:
        raise RegistrationError(f"at least 3 fiducials are needed, got {n}")
    w = _as_weights(weights, n)
    active = w > 0
    if active.sum() < 3:
        raise RegistrationError(f"at least 3 fiducials need a positive weight, got {int(active.sum())}")
    ids_t = tuple(str(i) for i in ids) if ids is not None else tuple(str(i + 1) for i in range(n))
    if len(ids_t) != n:
        raise RegistrationError("ids and points differ in length")
    warnings = check_configuration(x[active], w[active])
    # the other side too: patient points that coincide or lie on a line (a digitiser that wrote zeros, one
    # point measured three times) would give a rotation nobody measured; before, only the CT side was checked
    try:
        check_configuration(y[active], w[active])
    except RegistrationError as exc:
        raise RegistrationError(f"the points registered onto (patient side): {exc}") from None
    w2 = w ** 2
    x_bar = (w2[:, None] * x).sum(0) / w2.sum()                       # Eq. 3.9
    y_bar = (w2[:, None] * y).sum(0) / w2.sum()
    xt, yt = x - x_bar, y - y_bar                                      # Eq. 3.10
    h = (w2[:, None, None] * xt[:, :, None] * yt[:, None, :]).sum(0)   # Eq. 3.11
    u, _s, vt = np.linalg.svd(h)                                       # Eq. 3.12
    v = vt.T
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(v @ u.T)) or 1.0])
    r = v @ d @ u.T                                                    # Eq. 3.13 (reflection fix)
    t = y_bar - r @ x_bar                                              # Eq. 3.14
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    resid = x @ r.T + t - y
    fre = np.linalg.norm(resid, axis=1)
    fre_rms = float(np.sqrt(np.mean(fre ** 2)))
    fre_w = float(np.sqrt(np.sum(w2 * fre ** 2) / n))                  # Eq. 3.8
    n_act = int(active.sum())
    fle = float(np.sqrt(np.mean(fre[active] ** 2) / (1 - 2 / n_act))) if n_act > 2 else float("nan")
    if n_act == 3:
        warnings.append("only 3 fiducials: FRE is a weak estimate of FLE and says little about TRE")
    elif 4 <= n_act <= 6 and np.isfinite(fle):
        lo, hi = fle_estimate_range(n_act)
        warnings.append(f"FLE estimated from the FRE of only {n_act} fiducials ({3 * n_act - 6} degrees of "
                        f"freedom): the true FLE may be {lo:.2f}-{hi:.2f} x the estimate "
                        f"({lo * fle:.2f}-{hi * fle:.2f} mm, 95 %), and an error common to every fiducial does "
                        "not show in the FRE at all: a TRE predicted from it is no surer than that")
    if not np.allclose(w[active], w[active][0]):
        warnings.append("fiducials are weighted: the FLE estimate assumes equal weights")
    return RegistrationResult(
        matrix=m, rotation=r, translation=t, ids=ids_t, weights=w, moving_points=x, fixed_points=y,
        fre_mm=fre, fre_rms_mm=fre_rms, fre_mean_mm=float(fre.mean()), fre_weighted_mm=fre_w,
        fle_estimate_mm=fle, warnings=tuple(warnings))


def match_by_id(moving: Mapping[str, Sequence[float]], fixed: Mapping[str, Sequence[float]],
                ids: Sequence[str] | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Pair two ``{id: (x, y, z)}`` maps by id/name (order of ``ids`` or of ``moving``).

    Raises :class:`RegistrationError` if a requested id is missing from either side."""
    mov = {str(k): v for k, v in moving.items()}
    fix = {str(k): v for k, v in fixed.items()}
    if ids is None:
        chosen = [k for k in mov if k in fix]
    else:
        chosen = [str(i) for i in ids]
        missing = [i for i in chosen if i not in mov or i not in fix]
        if missing:
            raise RegistrationError(f"fiducial(s) {', '.join(missing)} not present in both point sets")
    if len(set(chosen)) != len(chosen):
        raise RegistrationError("duplicate fiducial ids")
    return chosen, np.array([mov[i] for i in chosen], dtype=float).reshape(-1, 3), \
        np.array([fix[i] for i in chosen], dtype=float).reshape(-1, 3)


def register_by_id(moving: Mapping[str, Sequence[float]], fixed: Mapping[str, Sequence[float]],
                   fiducials: Sequence[str] | None = None,
                   weights: Mapping[str, float] | None = None) -> RegistrationResult:
    """Register ``{id: point}`` maps, pairing by id. ``fiducials`` default: all common ids.
    ``weights`` maps id -> omega (default 1)."""
    chosen, x, y = match_by_id(moving, fixed, fiducials)
    wmap = {str(k): float(v) for k, v in (weights or {}).items()}
    unknown = [k for k in wmap if k not in chosen]
    if unknown:
        raise RegistrationError(f"weights given for non-fiducial id(s): {', '.join(unknown)}")
    w = np.array([wmap.get(i, 1.0) for i in chosen])
    return register_points(x, y, w, ids=chosen)
