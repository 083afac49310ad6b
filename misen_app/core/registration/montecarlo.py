"""Monte Carlo simulation of registration error under a chosen FLE model.

Each trial perturbs the fiducial localisations, registers (weighted SVD, thesis Eq. 3.8-3.14, batched
over trials) and measures FRE at the fiducials and TRE at the targets against the true positions.
FLE models (:class:`FleModel`):

- ``"gaussian"``: isotropic Gaussian with the given RMS 3D error per landmark (per-axis sigma = rms/sqrt 3),
  the assumption of Fitzpatrick, West & Maurer (1998);
- ``"fixed_magnitude"``: every landmark displaced by exactly ``rms`` mm in a uniformly random direction,
  as in the thesis's phantom-skull experiment (Section 3.6.7, FLE = 5 mm);
- ``"anisotropic"``: zero-mean Gaussian with a per-landmark 3x3 covariance (Danilchenko & Fitzpatrick 2011).

Errors are applied to the moving (image/CT) localisations, as in the thesis; with ``space="both"``
half of each covariance goes to each space. Randomness comes only from the given ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from misen_app.core.registration.errors import fle_covariances
from misen_app.core.registration.rigid import RegistrationError, _as_points, _as_weights, check_configuration


@dataclass(frozen=True)
class FleModel:
    """A fiducial localisation error model. ``rms_mm``: scalar or per-landmark RMS 3D error (mm);
    ``covariances``: (N, 3, 3) for ``kind="anisotropic"``; ``space``: "moving", "fixed" or "both"."""

    kind: str = "gaussian"
    rms_mm: float | tuple[float, ...] = 1.0
    covariances: np.ndarray | None = None
    space: str = "moving"

    def __post_init__(self) -> None:
        if self.kind not in ("gaussian", "fixed_magnitude", "anisotropic"):
            raise RegistrationError(f"unknown FLE model {self.kind!r}")
        if self.space not in ("moving", "fixed", "both"):
            raise RegistrationError(f"unknown FLE space {self.space!r}")
        if self.kind == "anisotropic" and self.covariances is None:
            raise RegistrationError("an anisotropic FLE model needs covariances")

    def covariance_per_landmark(self, n: int) -> np.ndarray:
        """(N, 3, 3) covariance of the total localisation error (what the analytic prediction uses)."""
        if self.kind == "anisotropic":
            return fle_covariances(self.covariances, n)
        return fle_covariances(np.broadcast_to(np.asarray(self.rms_mm, dtype=float), (n,)), n)

    def sample(self, n: int, n_trials: int, rng: np.random.Generator) -> np.ndarray:
        """Errors (n_trials, N, 3)."""
        if self.kind == "fixed_magnitude":
            mag = np.broadcast_to(np.asarray(self.rms_mm, dtype=float), (n,))
            d = rng.standard_normal((n_trials, n, 3))
            d /= np.linalg.norm(d, axis=2, keepdims=True)
            return d * mag[None, :, None]
        cov = self.covariance_per_landmark(n)
        chol = np.linalg.cholesky(cov + 1e-15 * np.eye(3))
        z = rng.standard_normal((n_trials, n, 3))
        return np.einsum("nij,tnj->tni", chol, z)


@dataclass(frozen=True)
class MonteCarloResult:
    """Per-trial errors: ``fre_mm`` (trials, N fiducials), ``tre_mm`` (trials, M targets), and
    ``fre_rms_mm`` (trials,) the RMS FRE of each trial."""

    fre_mm: np.ndarray
    tre_mm: np.ndarray
    fre_rms_mm: np.ndarray

    @property
    def n_trials(self) -> int:
        return int(self.fre_mm.shape[0])

    def tre_rms_per_target(self) -> np.ndarray:
        return np.sqrt(np.mean(self.tre_mm ** 2, axis=0))

    def fre_rms_per_fiducial(self) -> np.ndarray:
        return np.sqrt(np.mean(self.fre_mm ** 2, axis=0))

    def percentiles(self, values: np.ndarray, q=(5, 25, 50, 75, 95)) -> dict[str, float]:
        return {f"p{int(k)}": float(v) for k, v in zip(q, np.percentile(values, q))}


def batched_rigid(moving: np.ndarray, fixed: np.ndarray, weights: np.ndarray | None = None):
    """Weighted SVD registration for a batch: moving, fixed (T, N, 3) -> R (T, 3, 3), t (T, 3).
    Same equations as :func:`misen_app.core.registration.rigid.register_points` (Eq. 3.9-3.14)."""
    n = moving.shape[1]
    w2 = np.ones(n) if weights is None else np.asarray(weights, dtype=float) ** 2
    wn = w2 / w2.sum()
    xb = np.einsum("n,tni->ti", wn, moving)
    yb = np.einsum("n,tni->ti", wn, fixed)
    h = np.einsum("n,tni,tnj->tij", w2, moving - xb[:, None], fixed - yb[:, None])
    u, _s, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, 1, 2)
    det = np.sign(np.linalg.det(v @ np.swapaxes(u, 1, 2)))
    det[det == 0] = 1.0
    d = np.zeros((len(det), 3, 3))
    d[:, 0, 0] = 1.0
    d[:, 1, 1] = 1.0
    d[:, 2, 2] = det
    r = v @ d @ np.swapaxes(u, 1, 2)
    t = yb - np.einsum("tij,tj->ti", r, xb)
    return r, t


def simulate(fiducials_moving, fle: FleModel, n_trials: int, rng: np.random.Generator,
             targets_moving=None, fiducials_fixed=None, targets_fixed=None, weights=None,
             chunk: int = 20000) -> MonteCarloResult:
    """Simulate ``n_trials`` registrations with localisation errors drawn from ``fle``.

    True positions: ``fiducials_moving`` (N, 3) and ``targets_moving`` (M, 3) in the moving frame;
    ``fiducials_fixed``/``targets_fixed`` their true fixed-space positions (default: the same, i.e. the
    identity is the true transform). Measured TRE is |T_est(target_moving) - target_fixed|; FRE is the
    residual at each (perturbed) fiducial.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy.random.Generator (seeded)")
    if n_trials < 1:
        raise RegistrationError("n_trials must be at least 1")
    x = _as_points(fiducials_moving, "moving fiducial")
    n = len(x)
    if n < 3:
        raise RegistrationError(f"at least 3 fiducials are needed, got {n}")
    y = x.copy() if fiducials_fixed is None else _as_points(fiducials_fixed, "fixed fiducial")
    if y.shape != x.shape:
        raise RegistrationError("moving and fixed fiducials differ in shape")
    check_configuration(x)
    w = _as_weights(weights, n)
    if targets_moving is None:
        tm = np.zeros((0, 3))
    else:
        tm = np.atleast_2d(np.asarray(targets_moving, dtype=float)).reshape(-1, 3)
    tf = tm.copy() if targets_fixed is None else np.atleast_2d(np.asarray(targets_fixed, dtype=float)).reshape(-1, 3)
    if tf.shape != tm.shape:
        raise RegistrationError("moving and fixed targets differ in shape")
    fre_all, tre_all = [], []
    done = 0
    while done < n_trials:
        k = min(chunk, n_trials - done)
        err = fle.sample(n, k, rng)
        if fle.space == "moving":
            xm, ym = x[None] + err, np.broadcast_to(y, (k, n, 3))
        elif fle.space == "fixed":
            xm, ym = np.broadcast_to(x, (k, n, 3)), y[None] + err
        else:
            err2 = fle.sample(n, k, rng)
            xm, ym = x[None] + err / np.sqrt(2), y[None] + err2 / np.sqrt(2)
        r, t = batched_rigid(xm, ym, w)
        fre = np.linalg.norm(np.einsum("tij,tnj->tni", r, xm) + t[:, None] - ym, axis=2)
        if len(tm):
            tre = np.linalg.norm(np.einsum("tij,mj->tmi", r, tm) + t[:, None] - tf[None], axis=2)
        else:
            tre = np.zeros((k, 0))
        fre_all.append(fre)
        tre_all.append(tre)
        done += k
    fre_mm = np.concatenate(fre_all)
    return MonteCarloResult(fre_mm=fre_mm, tre_mm=np.concatenate(tre_all),
                            fre_rms_mm=np.sqrt(np.mean(fre_mm ** 2, axis=1)))
