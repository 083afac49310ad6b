"""N-view triangulation with a 3D covariance per point (no Qt).

Each point: observations (distorted pixels) in two or more calibrated cameras. Steps:

1. undistort every observation to normalised coordinates (``cv2.undistortPoints (iterated to convergence)``);
2. Hartley-normalise them (centroid to the origin, RMS distance sqrt 2) and solve the linear DLT
   (stacked ``x p3 - p1``, ``y p3 - p2`` rows; last right singular vector);
3. refine the 3 coordinates by minimising the reprojection error in pixels of the original (distorted)
   images with ``scipy.optimize.least_squares`` (analytic Jacobian from ``cv2.projectPoints``);
4. covariance ``Sigma_X = (sum_i J_i^T C_i^-1 J_i)^-1`` with ``C_i = sigma_px^2 I + J_pose,i Sigma_pose,i
   J_pose,i^T``: the picking noise plus, where the calibration file gives it, the uncertainty of that
   camera's pose from the rig bundle adjustment (intrinsic uncertainty is not propagated).

A point seen by fewer than two cameras is reported (``status``), never given a position. With three or
more views a view whose residual exceeds ``max(6 sigma, 3 px)`` is dropped (a wrong pick) and listed.
OpenCV's ``triangulatePoints`` is two-view only and ignores distortion, hence the code here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from misen_app.core.photogrammetry.camera_model import CameraModel, session_identity


class TriangulationError(ValueError):
    """Bad triangulation input (unknown camera, malformed pixel)."""


@dataclass
class TriangulatedPoint:
    name: str
    position: np.ndarray | None          # rig frame, mm; None when it could not be triangulated
    covariance: np.ndarray | None        # 3x3 mm^2
    reprojection_rms_px: float | None
    views: int
    cameras: list[str] = field(default_factory=list)
    residuals_px: dict = field(default_factory=dict)
    rejected_views: list[str] = field(default_factory=list)
    status: str = "ok"                   # ok | too_few_views | behind_camera | failed
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.position is not None

    @property
    def sigma_mm(self) -> float | None:
        """RMS 3D standard deviation sqrt(trace Sigma)."""
        return None if self.covariance is None else float(np.sqrt(np.trace(self.covariance)))

    def to_dict(self) -> dict:
        d = {"position": None if self.position is None else [float(v) for v in self.position],
             "covariance": None if self.covariance is None else np.asarray(self.covariance).tolist(),
             "reprojection_rms_px": self.reprojection_rms_px, "views": self.views,
             "cameras": list(self.cameras), "status": self.status}
        if self.residuals_px:
            d["residuals_px"] = {k: float(v) for k, v in self.residuals_px.items()}
        if self.rejected_views:
            d["rejected_views"] = list(self.rejected_views)
        if self.message:
            d["message"] = self.message
        if self.covariance is not None:
            d["sigma_mm"] = self.sigma_mm
        return d


@dataclass
class TriangulationResult:
    points: dict[str, TriangulatedPoint]
    session: dict
    sigma_px: float

    def positions(self) -> dict[str, np.ndarray]:
        return {k: p.position for k, p in self.points.items() if p.ok}

    def covariances(self) -> dict[str, np.ndarray]:
        return {k: p.covariance for k, p in self.points.items() if p.ok}

    def to_dict(self) -> dict:
        return {"points": {k: p.to_dict() for k, p in self.points.items()}, "frame": "rig mm",
                "sigma_px": self.sigma_px, "session": self.session,
                "not_triangulated": [k for k, p in self.points.items() if not p.ok]}


def _hartley(xy: np.ndarray) -> np.ndarray:
    c = xy.mean(0)
    s = np.sqrt(2.0) / max(np.sqrt(((xy - c) ** 2).sum(1).mean()), 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def dlt(cameras: Sequence[CameraModel], xy_norm: np.ndarray) -> np.ndarray:
    """Linear N-view triangulation from normalised (undistorted) coordinates (N, 2), Hartley-normalised."""
    t = _hartley(xy_norm) if len(xy_norm) > 1 else np.eye(3)
    rows = []
    for cam, p in zip(cameras, xy_norm):
        P = t @ np.hstack([cam.R, cam.t[:, None]])
        q = t @ np.array([p[0], p[1], 1.0])
        rows.append(q[0] * P[2] - q[2] * P[0])
        rows.append(q[1] * P[2] - q[2] * P[1])
    a = np.asarray(rows)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    _u, _s, vt = np.linalg.svd(a)
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        raise TriangulationError("point at infinity (parallel rays)")
    return X[:3] / X[3]


def _refine(cameras, uv, x0, sigmas):
    from scipy.optimize import least_squares

    def fun(x):
        r = []
        for cam, obs, s in zip(cameras, uv, sigmas):
            r.append((cam.project(x)[0] - obs) / s)
        return np.concatenate(r)

    def jac(x):
        rows = []
        for cam, s in zip(cameras, sigmas):
            _uv, jp, _jpose = cam.project_with_jacobian(x)
            rows.append(jp[0] / s)
        return np.vstack(rows)

    sol = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
    return sol.x


def triangulate_point(name: str, cameras: Sequence[CameraModel], uv: np.ndarray, sigma_px: float = 0.5,
                      reject: bool = True) -> TriangulatedPoint:
    """Triangulate one point from its pixel observations ``uv`` (N, 2) in ``cameras`` (N)."""
    cams = list(cameras)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    ids = [c.id for c in cams]
    if len(cams) < 2:
        return TriangulatedPoint(name, None, None, None, len(cams), ids, status="too_few_views",
                                 message=f"seen by {len(cams)} camera(s); at least 2 are needed")
    if sigma_px <= 0 or not np.isfinite(sigma_px):
        raise TriangulationError("sigma_px must be positive")
    rejected: list[str] = []

    def solve(cs, obs):
        xy = np.vstack([c.undistort_normalised(p)[0] for c, p in zip(cs, obs)])
        x = _refine(cs, obs, dlt(cs, xy), [sigma_px] * len(cs))
        return x, np.array([np.linalg.norm(c.project(x)[0] - p) for c, p in zip(cs, obs)])

    try:
        x, res = solve(cams, uv)
        thr = max(6.0 * sigma_px, 3.0)
        while reject and len(cams) > 2 and res.max() > thr:
            # leave each view out in turn; drop the one whose removal leaves the most consistent rest
            best = None
            for k in range(len(cams)):
                cs = cams[:k] + cams[k + 1:]
                xk, rk = solve(cs, np.delete(uv, k, axis=0))
                score = float(np.sqrt(np.mean(rk ** 2)))
                if best is None or score < best[0]:
                    best = (score, k, xk, rk)
            _score, k, x, res = best
            rejected.append(cams[k].id)
            cams = cams[:k] + cams[k + 1:]
            uv = np.delete(uv, k, axis=0)
    except (TriangulationError, np.linalg.LinAlgError) as exc:
        return TriangulatedPoint(name, None, None, None, len(cams), ids, status="failed", message=str(exc))
    ids = [c.id for c in cams]
    depth = np.array([c.to_camera(x)[0, 2] for c in cams])
    if np.any(depth <= 0):
        return TriangulatedPoint(name, None, None, None, len(cams), ids, rejected_views=rejected,
                                 status="behind_camera",
                                 message="the rays meet behind a camera: check the picks and the calibration")
    info = np.zeros((3, 3))
    for c in cams:
        _uv, jp, jpose = c.project_with_jacobian(x)
        cov_px = sigma_px ** 2 * np.eye(2)
        if c.pose_covariance is not None:
            cov_px = cov_px + jpose[0] @ c.pose_covariance @ jpose[0].T
        info += jp[0].T @ np.linalg.solve(cov_px, jp[0])
    cond = np.linalg.cond(info)
    if not np.isfinite(cond) or cond > 1e12:
        return TriangulatedPoint(name, None, None, None, len(cams), ids, rejected_views=rejected, status="failed",
                                 message="rays nearly parallel: the depth is not determined")
    cov = np.linalg.inv(info)
    cov = 0.5 * (cov + cov.T)
    msg = ""
    if rejected:
        msg = f"view(s) {', '.join(rejected)} disagree with the others (residual > {max(6 * sigma_px, 3.0):.1f} px) and were left out"
    return TriangulatedPoint(name, x, cov, float(np.sqrt(np.mean(res ** 2))), len(cams), ids,
                             {c.id: float(r) for c, r in zip(cams, res)}, rejected, "ok", msg)


def triangulate(cameras: Sequence[CameraModel], observations: Mapping[str, Mapping[str, Sequence[float]]],
                sigma_px: float = 0.5) -> TriangulationResult:
    """Triangulate named points. ``observations``: ``{name: {camera_id: [u, v]}}``."""
    by_id = {c.id: c for c in cameras}
    out: dict[str, TriangulatedPoint] = {}
    for name, views in observations.items():
        if not isinstance(views, Mapping):
            raise TriangulationError(f"point {name!r}: expected {{camera_id: [u, v]}}")
        cams, uv = [], []
        for cid, p in views.items():
            if cid not in by_id:
                raise TriangulationError(f"point {name!r}: camera {cid!r} is not in the calibration "
                                         f"({', '.join(by_id)})")
            try:
                q = np.asarray(p, dtype=float).reshape(2)
            except (TypeError, ValueError):
                raise TriangulationError(f"point {name!r}, camera {cid!r}: expected [u, v]") from None
            if not np.all(np.isfinite(q)):
                raise TriangulationError(f"point {name!r}, camera {cid!r}: pixel must be finite")
            cams.append(by_id[cid])
            uv.append(q)
        out[name] = triangulate_point(name, cams, np.asarray(uv).reshape(-1, 2), sigma_px)
    return TriangulationResult(out, session_identity(cameras), float(sigma_px))
