"""A calibrated camera (OpenCV conventions) and the camera-session identity (no Qt).

A rig point X (mm) maps to camera coordinates ``Xc = R X + t``; the OpenCV distortion model
(k1, k2, p1, p2, k3[, ...]) and ``K`` give pixels, u right, v down, origin at the centre of the
top-left pixel. ``R``/``t`` are therefore the ``rig_to_cam`` transform. Projection is OpenCV's own
(:func:`cv2.projectPoints`), so the model here and a calibration made by OpenCV agree exactly.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


@dataclass
class CameraModel:
    """One calibrated camera. ``pose_covariance``: optional 6x6 covariance of (rvec, t) of the
    rig-to-camera pose from the rig bundle adjustment (mm, rad), used by the triangulation."""

    id: str
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rms_px: float | None = None
    pose_covariance: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=float).ravel()
        self.R = np.asarray(self.R, dtype=float).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=float).reshape(3)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    # ------------------------------------------------------------------ geometry
    @property
    def rvec(self) -> np.ndarray:
        import cv2

        return cv2.Rodrigues(self.R)[0].ravel()

    @property
    def centre(self) -> np.ndarray:
        """Optical centre in the rig frame (mm)."""
        return -self.R.T @ self.t

    @property
    def rig_to_cam(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R, self.t
        return m

    @property
    def projection_matrix(self) -> np.ndarray:
        """3x4 ``K [R | t]`` (ignores distortion: use on undistorted pixels)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def to_camera(self, points) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return p @ self.R.T + self.t

    def project(self, points) -> np.ndarray:
        """Pixels (N, 2) of rig points (N, 3), with distortion."""
        import cv2

        p = np.atleast_2d(np.asarray(points, dtype=float)).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(p, self.rvec, self.t, self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_with_jacobian(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels (N, 2), d(pixel)/d(point) (N, 2, 3) and d(pixel)/d(rvec, t) (N, 2, 6)."""
        import cv2

        p = np.atleast_2d(np.asarray(points, dtype=float)).reshape(-1, 1, 3)
        uv, jac = cv2.projectPoints(p, self.rvec, self.t, self.K, self.dist)
        n = len(p)
        j = jac.reshape(n, 2, -1)
        j_pose = j[:, :, :6]
        j_point = j[:, :, 3:6] @ self.R          # Xc = R X + t -> dXc/dX = R
        return uv.reshape(-1, 2), j_point, j_pose

    def in_front(self, points) -> np.ndarray:
        return self.to_camera(points)[:, 2] > 1e-6

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        uv = np.atleast_2d(uv)
        w, h = self.image_size
        return ((uv[:, 0] >= -0.5 + margin) & (uv[:, 0] <= w - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] <= h - 0.5 - margin))

    def undistort_normalised(self, uv) -> np.ndarray:
        """Normalised image coordinates (N, 2) (x = Xc/Zc, y = Yc/Zc) of distorted pixels."""
        import cv2

        uv = np.atleast_2d(np.asarray(uv, dtype=float)).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        return cv2.undistortPoints(uv, self.K, self.dist, None, None, None, crit).reshape(-1, 2)

    def undistort_pixels(self, uv) -> np.ndarray:
        """Ideal (distortion-free) pixels of distorted pixels, same K."""
        xy = self.undistort_normalised(uv)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def ray(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Optical centre and unit ray directions (N, 3) in the rig frame through pixels."""
        xy = self.undistort_normalised(uv)
        d = np.hstack([xy, np.ones((len(xy), 1))]) @ self.R    # R^T d (row form)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.centre, d

    # ------------------------------------------------------------------ epipolar geometry
    def fundamental_to(self, other: "CameraModel") -> np.ndarray:
        """F with ``x_other^T F x_self = 0`` for ideal (undistorted) pixels."""
        r = other.R @ self.R.T
        t = other.t - r @ self.t
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        e = tx @ r
        return np.linalg.inv(other.K).T @ e @ np.linalg.inv(self.K)

    def epipolar_curve(self, other: "CameraModel", uv_self, depths=None) -> np.ndarray:
        """Points (M, 2) of the epipolar curve in ``other``'s (distorted) image of the pixel ``uv_self``:
        the ray sampled over ``depths`` (mm from the optical centre) and projected with distortion, so
        it is exact under lens distortion (a straight line only without it)."""
        c, d = self.ray(np.asarray(uv_self, dtype=float).reshape(1, 2))
        depths = np.linspace(150.0, 1500.0, 64) if depths is None else np.asarray(depths, dtype=float)
        pts = c[None, :] + depths[:, None] * d[0][None, :]
        pts = pts[other.in_front(pts)]
        if len(pts) == 0:
            return np.zeros((0, 2))
        return other.project(pts)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        d = {"id": self.id, "image_size": list(self.image_size), "K": self.K.tolist(),
             "dist": self.dist.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
             "rms_px": None if self.rms_px is None else float(self.rms_px)}
        if self.pose_covariance is not None:
            d["pose_covariance"] = np.asarray(self.pose_covariance).tolist()
        d.update(self.extra)
        return d


def session_identity(cameras: Sequence[CameraModel]) -> dict:
    """The camera-session identity: a hash of every camera's geometry (id, size, K, dist, R, t, rounded
    to 1e-9 so a re-saved file keeps it) and the camera ids. Results carry it; the app refuses to
    apply a triangulation made with another calibration."""
    canon = [{"id": c.id, "image_size": list(c.image_size),
              "K": np.round(c.K, 9).tolist(), "dist": np.round(c.dist, 9).tolist(),
              "R": np.round(c.R, 9).tolist(), "t": np.round(c.t, 9).tolist()} for c in cameras]
    h = hashlib.sha256(json.dumps(canon, sort_keys=True).encode()).hexdigest()
    return {"calibration_sha256": h, "camera_ids": [c.id for c in cameras]}


class SessionMismatch(ValueError):
    """A result made with one camera session / CT volume applied to another."""


def check_same_session(expected: dict, got: dict, what: str = "result") -> None:
    """Raise :class:`SessionMismatch` unless two session identities match."""
    if expected.get("calibration_sha256") != got.get("calibration_sha256"):
        raise SessionMismatch(f"{what} was made with another camera calibration "
                              f"({str(got.get('calibration_sha256'))[:12]} vs "
                              f"{str(expected.get('calibration_sha256'))[:12]}); re-triangulate")
    if list(expected.get("camera_ids", [])) != list(got.get("camera_ids", [])):
        raise SessionMismatch(f"{what} was made with cameras {got.get('camera_ids')}, "
                              f"this session has {expected.get('camera_ids')}")
