"""CT -> patient (camera rig) registration from triangulated landmarks, with anisotropic FLE (no Qt).

The triangulated landmarks (rig frame) carry 3x3 covariances (:mod:`.triangulation`). The registration:

1. weighted SVD (:func:`misen_app.core.registration.rigid.register_points`) with thesis weights
   omega_i = 1 / sqrt(tr(Sigma_i)/3) as a start;
2. the maximum-likelihood refinement of the 6 pose parameters minimising
   sum_i r_i^T W_i r_i, W_i = (Sigma_i + R Sigma_ct,i R^T)^-1 (Balachandran & Fitzpatrick 2009; no
   closed form, so ``scipy.optimize.least_squares`` on the whitened residuals);
3. the expected TRE from the Danilchenko & Fitzpatrick (2011) first-order model
   (:func:`misen_app.core.registration.errors.tre_model`) with those same weights and covariances
   (rotated into the CT frame), so the TRE panel shows the expected error of *this* measurement.

The result carries the camera-session identity and the CT volume identity; :meth:`CameraRegistration.
check_applicable` refuses another session or volume. :func:`reproject` gives the CT landmarks and a
planned entry point in every camera (the AR check).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from misen_app.core.photogrammetry.camera_model import CameraModel, SessionMismatch, check_same_session
from misen_app.core.registration.errors import TreModel, tre_model
from misen_app.core.registration.rigid import RegistrationError, register_points


@dataclass
class CameraRegistration:
    ct_to_patient: np.ndarray                  # 4x4 CT (LPS mm) -> rig frame (mm)
    ids: list[str]
    fre_mm: dict[str, float]
    fre_rms_mm: float
    fle_covariances: dict[str, np.ndarray]     # rig frame
    tre_model: TreModel
    session: dict
    ct_identity: dict
    warnings: list[str] = field(default_factory=list)

    def predicted_tre_mm(self, points_ct) -> np.ndarray:
        return self.tre_model.tre_rms_mm(np.atleast_2d(points_ct))

    def apply(self, points_ct) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points_ct, float))
        return p @ self.ct_to_patient[:3, :3].T + self.ct_to_patient[:3, 3]

    def check_applicable(self, session: dict, ct_identity: dict) -> None:
        """Raise :class:`SessionMismatch` for another camera session or CT volume."""
        check_same_session(self.session, session, "this registration")
        if ct_identity != self.ct_identity:
            raise SessionMismatch(f"this registration belongs to CT {self.ct_identity}, not {ct_identity}")

    def to_dict(self) -> dict:
        return {"ct_to_patient": self.ct_to_patient.tolist(), "fiducials": list(self.ids),
                "fre_mm": dict(self.fre_mm), "fre_rms_mm": self.fre_rms_mm,
                "expected_fre_mm": {i: float(v) for i, v in zip(self.ids, self.tre_model.fre_expected_mm)},
                "session": self.session, "ct_identity": self.ct_identity, "warnings": list(self.warnings)}


def _rodrigues(w: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def register_ct_to_patient(landmarks_ct: Mapping[str, Sequence[float]], triangulated: Mapping[str, Sequence[float]],
                           covariances: Mapping[str, np.ndarray], session: dict, ct_identity: dict,
                           ct_fle_mm: float | Mapping[str, float] = 0.0) -> CameraRegistration:
    """Register validated CT landmarks onto triangulated ones (ids in common; >= 3 needed).
    ``ct_fle_mm``: RMS localisation error of the CT landmarks (isotropic), scalar or per id."""
    from scipy.optimize import least_squares

    ids = [i for i in landmarks_ct if i in triangulated and triangulated[i] is not None]
    if len(ids) < 3:
        raise RegistrationError(f"{len(ids)} landmarks are both validated in CT and triangulated; 3 or more needed")
    x = np.array([landmarks_ct[i] for i in ids], float)
    y = np.array([triangulated[i] for i in ids], float)
    cov_p = np.array([np.asarray(covariances[i], float) for i in ids])
    ct_fle = np.array([float(ct_fle_mm[i]) if isinstance(ct_fle_mm, Mapping) else float(ct_fle_mm) for i in ids])
    cov_ct = (ct_fle ** 2 / 3.0)[:, None, None] * np.eye(3)[None]
    w0 = 1.0 / np.sqrt(np.maximum(np.trace(cov_p + cov_ct, axis1=1, axis2=2) / 3.0, 1e-12))
    start = register_points(x, y, weights=w0, ids=ids)
    R0, t0 = start.rotation, start.translation

    def whiteners(R):
        tot = cov_p + np.einsum("ij,njk,lk->nil", R, cov_ct, R)
        return np.array([np.linalg.cholesky(np.linalg.inv(c + 1e-12 * np.eye(3))).T for c in tot])

    L = whiteners(R0)

    def fun(q):
        R = _rodrigues(q[:3]) @ R0
        r = x @ R.T + q[3:] - y
        return np.einsum("nij,nj->ni", L, r).ravel()

    sol = least_squares(fun, np.concatenate([np.zeros(3), t0]), method="lm", xtol=1e-12, ftol=1e-12)
    R = _rodrigues(sol.x[:3]) @ R0
    t = sol.x[3:]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    fre = np.linalg.norm(x @ R.T + t - y, axis=1)
    # TRE model in the CT (moving) frame: both FLEs and the weights rotated by R^T
    cov_p_ct = np.einsum("ji,njk,kl->nil", R, cov_p, R)
    tot_ct = cov_p_ct + cov_ct
    W = np.linalg.inv(tot_ct + 1e-12 * np.eye(3))
    model = tre_model(x, fle=cov_ct, fle_fixed=cov_p_ct, weights=W)
    warnings = list(start.warnings)
    warnings = [w for w in warnings if "weighted" not in w]
    return CameraRegistration(m, ids, {i: float(v) for i, v in zip(ids, fre)},
                              float(np.sqrt(np.mean(fre ** 2))), {i: cov_p[k] for k, i in enumerate(ids)},
                              model, dict(session), dict(ct_identity), warnings)


def reproject(cameras: Sequence[CameraModel], registration: CameraRegistration,
              points_ct: Mapping[str, Sequence[float]]) -> dict[str, dict[str, list[float]]]:
    """CT points (landmarks, the planned entry) mapped by the registration and projected into every
    camera: ``{camera_id: {name: [u, v]}}`` (only points in front of the camera and inside its image)."""
    out: dict[str, dict[str, list[float]]] = {}
    names = list(points_ct)
    if not names:
        return {c.id: {} for c in cameras}
    pw = registration.apply(np.array([points_ct[n] for n in names], float))
    for c in cameras:
        uv = c.project(pw)
        ok = c.in_front(pw) & c.in_image(uv)
        out[c.id] = {n: [float(uv[k, 0]), float(uv[k, 1])] for k, n in enumerate(names) if ok[k]}
    return out
