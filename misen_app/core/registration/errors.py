"""Error theory of point-based rigid registration: FRE, FLE and predicted TRE.

- Fitzpatrick, West & Maurer, "Predicting error in rigid-body point-based registration",
  IEEE TMI 17(5):694-702, 1998 (doi:10.1109/42.736021):
  Eq. 10  <FRE^2> ~ (1 - 2/N) <FLE^2>
  Eq. 46  <TRE^2(r)> ~ <FLE^2>/N (1 + 1/3 sum_k d_k^2 / f_k^2)
  with k over the principal axes of the fiducial configuration (through its centroid), d_k the
  target's distance from axis k and f_k the RMS distance of the fiducials from axis k. FLE is the RMS
  of the 3D localisation error (both spaces summed), isotropic, independent and identical.
- Danilchenko & Fitzpatrick, "General approach to first-order error prediction in rigid point
  registration", IEEE TMI 30(3):679-693, 2011 (doi:10.1109/TMI.2010.2091513): for any weighting W_i
  and any per-fiducial FLE covariance Sigma_i, linearise R ~ I + [theta]x about the weighted centroid:
  rows A_i = [-[x~_i]x | I], Cov(theta, t) = (A^T W A)^-1 A^T W Sigma W A (A^T W A)^-1 and
  Cov_TRE(r) = B Cov B^T with B = [-[r~]x | I].

Written here because no maintained library implements the 2011 prediction, and scikit-surgerycore's
``compute_tre_from_fle`` is wrong for fiducials that are not centred and axis-aligned (it passes an
eigenvector as a second point of the axis). Both formulas are checked against Monte Carlo in the tests.

Vectorised evaluation: <TRE^2(r)> = r~^T M r~ + 2 v.r~ + c with M = tr(C_tt_theta) I - C_theta_theta,
v_a = eps_abc C_t_theta[b, c] and c = tr(C_tt), so predicted TRE isocontours are ellipsoids and a
512x512 plane costs a few milliseconds. All covariances scale with FLE^2, so :class:`TreModel` keeps
the geometry for unit FLE and scales by the FLE at evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from misen_app.core.registration.rigid import RegistrationError, check_configuration


def fre_from_fle(fle_rms_mm: float, n: int) -> float:
    """Expected RMS FRE for RMS FLE and N fiducials (Fitzpatrick 1998 Eq. 10)."""
    if n < 3:
        raise RegistrationError("at least 3 fiducials are needed")
    return float(fle_rms_mm) * np.sqrt(1.0 - 2.0 / n)


def fle_from_fre(fre_rms_mm: float, n: int) -> float:
    """RMS FLE implied by an observed RMS FRE with N fiducials (inverse of Eq. 10)."""
    if n < 3:
        raise RegistrationError("at least 3 fiducials are needed")
    return float(fre_rms_mm) / np.sqrt(1.0 - 2.0 / n)


def _fiducials(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise RegistrationError(f"fiducials must have shape (N>=3, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise RegistrationError("fiducials contain non-finite values")
    check_configuration(p)
    return p


def _targets(points) -> tuple[np.ndarray, bool]:
    r = np.asarray(points, dtype=float)
    single = r.ndim == 1
    r = np.atleast_2d(r)
    if r.shape[-1] != 3:
        raise RegistrationError(f"target points must have 3 coordinates, got shape {r.shape}")
    return r.reshape(-1, 3), single


def tre_fitzpatrick_1998(fiducials, fle_rms_mm: float, points) -> np.ndarray:
    """Predicted RMS TRE (mm) at ``points`` (M, 3) or (3,) for isotropic RMS FLE ``fle_rms_mm``
    (Fitzpatrick, West & Maurer 1998, Eq. 46). Fiducials and points in the same (moving) frame."""
    p = _fiducials(fiducials)
    r, single = _targets(points)
    n = len(p)
    c = p.mean(0)
    pc = p - c
    _, axes = np.linalg.eigh(pc.T @ pc)          # columns: principal axes through the centroid
    proj_f = pc @ axes                            # (N, 3) coordinates along the axes
    sq_f = (pc ** 2).sum(1)
    f2 = np.mean(sq_f[:, None] - proj_f ** 2, axis=0)   # mean squared distance from each axis
    rc = r - c
    proj_r = rc @ axes
    d2 = (rc ** 2).sum(1)[:, None] - proj_r ** 2       # squared distance from each axis
    tre2 = (fle_rms_mm ** 2 / n) * (1.0 + (d2 / f2).sum(1) / 3.0)
    out = np.sqrt(tre2)
    return out[0] if single else out


def fle_covariances(fle, n: int) -> np.ndarray:
    """Per-fiducial 3x3 FLE covariances (N, 3, 3) from: a scalar RMS (isotropic, same for all), N RMS
    values (isotropic per landmark), (N, 3) per-axis standard deviations, or (N, 3, 3) covariances.
    An isotropic RMS 3D error e has per-axis variance e^2/3."""
    a = np.asarray(fle, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape == (n,):
        if np.any(a < 0) or not np.all(np.isfinite(a)):
            raise RegistrationError("FLE values must be finite and non-negative")
        return (a ** 2 / 3.0)[:, None, None] * np.eye(3)[None]
    if a.shape == (n, 3):
        return a[:, :, None] ** 2 * np.eye(3)[None]
    if a.shape == (n, 3, 3):
        if not np.allclose(a, np.swapaxes(a, 1, 2), atol=1e-9):
            raise RegistrationError("FLE covariances must be symmetric")
        if np.any(np.linalg.eigvalsh(a) < -1e-9):
            raise RegistrationError("FLE covariances must be positive semi-definite")
        return a.copy()
    raise RegistrationError(f"FLE must be a scalar, ({n},), ({n}, 3) or ({n}, 3, 3); got shape {a.shape}")


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x for v (..., 3): the matrix with [v]x w = v x w."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


@dataclass(frozen=True)
class TreModel:
    """First-order TRE prediction for one fiducial configuration, weighting and FLE model.

    ``covariance`` is the 6x6 covariance of (theta, t) for ``fle_scale`` = 1, about ``centroid`` (the
    weighted fiducial centroid, moving frame). Evaluate with :meth:`tre_rms_mm`, giving ``fle_scale``
    to multiply every FLE by a factor (TRE scales linearly) without recomputing the geometry.
    """

    fiducials: np.ndarray
    centroid: np.ndarray
    covariance: np.ndarray
    quad: np.ndarray       # M (3x3)
    lin: np.ndarray        # v (3,)
    const: float           # tr(C_tt)
    fre_expected_mm: np.ndarray  # per fiducial RMS FRE (unit scale)

    def tre_squared(self, points, fle_scale: float = 1.0) -> np.ndarray:
        """<TRE^2> (mm^2) at points (M, 3) or (3,)."""
        r, single = _targets(points)
        # Expanded about the origin: r^T M r + b.r + k (one matrix product, no centring copy).
        c = self.centroid
        b = 2.0 * (self.lin - self.quad @ c)
        k = float(c @ self.quad @ c - 2.0 * self.lin @ c + self.const)
        # Written out per coordinate: a BLAS (M, 3) @ (3, 3) product is 10-50x slower on a busy machine
        # (thread start-up and spinning for a tiny inner dimension).
        m = self.quad
        x, y, z = r[:, 0], r[:, 1], r[:, 2]
        q = x * (m[0, 0] * x + 2.0 * m[0, 1] * y + 2.0 * m[0, 2] * z + b[0])
        q += y * (m[1, 1] * y + 2.0 * m[1, 2] * z + b[1])
        q += z * (m[2, 2] * z + b[2])
        q += k
        np.maximum(q, 0.0, out=q)
        if fle_scale != 1.0:
            q *= fle_scale ** 2
        return q[0] if single else q

    def tre_rms_mm(self, points, fle_scale: float = 1.0) -> np.ndarray:
        """Predicted RMS TRE (mm) at points (M, 3) or (3,)."""
        q = self.tre_squared(points, fle_scale)
        return np.sqrt(q, out=q) if isinstance(q, np.ndarray) else np.sqrt(q)

    def tre_covariance(self, point) -> np.ndarray:
        """3x3 covariance of the target registration error vector at one point (moving frame)."""
        d = np.asarray(point, dtype=float).reshape(3) - self.centroid
        b = np.hstack([-_skew(d), np.eye(3)])
        return b @ self.covariance @ b.T


def tre_model(fiducials, fle=1.0, weights=None, fle_fixed=None) -> TreModel:
    """Build the Danilchenko & Fitzpatrick (2011) first-order TRE model.

    ``fiducials`` (N, 3) moving-frame positions. ``fle``: FLE of the moving (or combined) localisation
    in any form accepted by :func:`fle_covariances` (scalar RMS = isotropic, as in the 1998 formula).
    ``fle_fixed``: optional FLE of the fixed-space localisation, in the moving frame's axes (rotate
    fixed-frame covariances by R^T first); the two add. ``weights``: the registration's thesis
    omega_i (scalar least-squares weight omega_i^2), or (N, 3, 3) weight matrices W_i.
    """
    p = _fiducials(fiducials)
    n = len(p)
    sigma = fle_covariances(fle, n)
    if fle_fixed is not None:
        sigma = sigma + fle_covariances(fle_fixed, n)
    if weights is None:
        w = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    else:
        wa = np.asarray(weights, dtype=float)
        if wa.shape == (n,):
            if np.any(wa < 0) or not np.all(np.isfinite(wa)):
                raise RegistrationError("weights must be finite and non-negative")
            w = (wa ** 2)[:, None, None] * np.eye(3)[None]
        elif wa.shape == (n, 3, 3):
            w = wa.copy()
        else:
            raise RegistrationError(f"weights must have shape ({n},) or ({n}, 3, 3)")
    wsum = np.einsum("nij->ij", w)
    centroid = np.linalg.solve(wsum, np.einsum("nij,nj->i", w, p))
    pc = p - centroid
    a = np.concatenate([-_skew(pc), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)   # (N, 3, 6)
    atwa = np.einsum("nki,nkl,nlj->ij", a, w, a)
    if np.linalg.cond(atwa) > 1e12:
        raise RegistrationError("fiducial configuration is degenerate for TRE prediction")
    inv = np.linalg.inv(atwa)
    wa_ = np.einsum("nij,njk->nik", w, a)                          # W_i A_i (N, 3, 6)
    mid = np.einsum("nki,nkl,nlj->ij", wa_, sigma, wa_)            # A^T W Sigma W A
    cov = inv @ mid @ inv
    cov = 0.5 * (cov + cov.T)
    c_thth = cov[:3, :3]
    c_tth = cov[3:, :3]                                           # Cov(t, theta)
    quad = np.trace(c_thth) * np.eye(3) - c_thth
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    lin = np.einsum("abc,bc->a", eps, c_tth)
    const = float(np.trace(cov[3:, 3:]))
    # Expected FRE: residual_i = eps_i + A_i dx, dx = -(A^T W A)^-1 A^T W eps (first order).
    # residual = (I - A inv A^T W) eps over the stacked 3N vector.
    a_full = a.reshape(3 * n, 6)
    w_full = np.zeros((3 * n, 3 * n))
    s_full = np.zeros((3 * n, 3 * n))
    for i in range(n):
        w_full[3 * i:3 * i + 3, 3 * i:3 * i + 3] = w[i]
        s_full[3 * i:3 * i + 3, 3 * i:3 * i + 3] = sigma[i]
    proj = np.eye(3 * n) - a_full @ inv @ a_full.T @ w_full
    rc = proj @ s_full @ proj.T
    fre_exp = np.sqrt(np.clip([np.trace(rc[3 * i:3 * i + 3, 3 * i:3 * i + 3]) for i in range(n)], 0, None))
    return TreModel(fiducials=p, centroid=centroid, covariance=cov, quad=quad, lin=lin, const=const,
                    fre_expected_mm=np.asarray(fre_exp))


def predict_tre(fiducials, fle, points, weights=None) -> np.ndarray:
    """Predicted RMS TRE (mm) at ``points`` (first order; Danilchenko & Fitzpatrick 2011).
    With scalar ``fle`` and no weights it equals :func:`tre_fitzpatrick_1998`."""
    return tre_model(fiducials, fle, weights).tre_rms_mm(points)


class TreField:
    """A callable ``points (M, 3) -> predicted RMS TRE (M,)`` for a :class:`TreModel`, with a settable
    FLE scale and a cache of the last geometry factor (so moving an FLE slider re-scales, not recomputes).

    ``fle_scale`` multiplies the FLE the model was built with (build with FLE 1 mm and set the scale to
    the RMS FLE in mm for an isotropic slider)."""

    def __init__(self, model: TreModel, fle_scale: float = 1.0) -> None:
        self.model = model
        self.fle_scale = float(fle_scale)
        self._last_points: np.ndarray | None = None
        self._last_shape: tuple | None = None
        self._last_g: np.ndarray | None = None
        self._last_key: tuple | None = None

    @staticmethod
    def _fingerprint(points) -> tuple:
        p = np.asarray(points, dtype=float)
        flat = p.reshape(-1)
        step = max(1, flat.size // 48)
        return (p.shape, float(flat.sum()), float(np.abs(flat).sum()), flat[::step].tobytes())

    def geometry_factor(self, points) -> np.ndarray:
        """sqrt(<TRE^2>) for unit scale, cached for the last point set (same object, or the same shape,
        sums and sampled values: a view re-evaluating its unchanged grid hits the cache)."""
        if self._last_points is not None and points is self._last_points and np.shape(points) == self._last_shape:
            return self._last_g
        key = self._fingerprint(points)
        if self._last_g is not None and key == self._last_key:
            self._last_points = points
            return self._last_g
        g = self.model.tre_rms_mm(points, 1.0)
        self._last_points, self._last_shape, self._last_g, self._last_key = points, np.shape(points), g, key
        return g

    def __call__(self, points) -> np.ndarray:
        return self.geometry_factor(points) * self.fle_scale
