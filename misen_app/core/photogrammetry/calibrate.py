"""Camera and rig calibration (no Qt).

Per camera: board corners in every view (:mod:`.boards`), ``cv2.calibrateCamera`` (5 distortion
coefficients), per-view RMS, outlier views (RMS > max(3 x median, 1 px)) rejected, listed and the
calibration repeated; for ChArUco a second detection pass with the intrinsics (OpenCV interpolates the
corners by homography without them, opencv#23873). Coverage: an 8 x 6 grid over the image counting
the corners that fell in each cell.

Rig: views with the same key (file name) in several cameras are simultaneous. Pairwise relative poses
from the per-view board poses (``rig_to_cam_b = board_to_cam_b @ inv(board_to_cam_a)``, averaged over
shared views, rotations by SVD projection of their mean) are chained over the maximum spanning tree of
"views seen together" from the reference camera (the rig frame = the reference camera's frame). Then
one joint bundle adjustment of every camera pose and every board pose (``scipy.optimize.least_squares``,
sparse Jacobian, ``soft_l1`` loss at 1 px), refining each camera's intrinsics (fx, fy, cx, cy, 5
distortion coefficients) together with the poses (``refine_intrinsics=False`` holds them); views
whose rig residual is an outlier are dropped and the adjustment repeated. The pose covariance of each
camera (s^2 (J^T J)^-1 of the adjustment) goes into the calibration file for the triangulation.
Hand-written because OpenCV has no N-camera bundle adjustment (``stereoCalibrate`` is pairwise).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from misen_app.core.photogrammetry.boards import BoardSpec, Detection
from misen_app.core.photogrammetry.camera_model import CameraModel


class CalibrationError(ValueError):
    """Calibration impossible (too few views, no shared views...)."""


MIN_VIEWS = 4
ENOUGH_VIEWS = 10
COVERAGE_GRID = (8, 6)


@dataclass
class IntrinsicResult:
    camera_id: str
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    per_view_rms: dict[str, float]
    views_used: list[str]
    views_rejected: dict[str, str]              # view -> reason
    poses: dict[str, tuple[np.ndarray, np.ndarray]]   # view -> (rvec, tvec) board_to_cam
    detections: dict[str, Detection] = field(repr=False, default_factory=dict)
    coverage: np.ndarray = field(default_factory=lambda: np.zeros(COVERAGE_GRID[::-1], int))

    @property
    def coverage_fraction(self) -> float:
        return float((self.coverage > 0).mean())

    @property
    def enough_views(self) -> bool:
        """The wizard's "enough views" signal: >= 10 good views covering >= 60 % of the image cells."""
        return len(self.views_used) >= ENOUGH_VIEWS and self.coverage_fraction >= 0.6

    def summary(self) -> dict:
        return {"id": self.camera_id, "rms_px": self.rms_px, "K": self.K.tolist(), "dist": self.dist.tolist(),
                "views_used": len(self.views_used), "views_rejected": len(self.views_rejected),
                "rejected": dict(self.views_rejected), "per_view_rms_px": dict(self.per_view_rms),
                "image_size": list(self.image_size), "coverage_fraction": self.coverage_fraction,
                "coverage": self.coverage.tolist(), "enough_views": self.enough_views}


def coverage_map(size: tuple[int, int], detections: Sequence[Detection], grid=COVERAGE_GRID) -> np.ndarray:
    """Corners per cell of a ``grid`` (cols, rows) over an image of ``size`` (w, h)."""
    w, h = size
    gx, gy = grid
    cov = np.zeros((gy, gx), int)
    for d in detections:
        p = d.image_points
        i = np.clip((p[:, 0] / w * gx).astype(int), 0, gx - 1)
        j = np.clip((p[:, 1] / h * gy).astype(int), 0, gy - 1)
        np.add.at(cov, (j, i), 1)
    return cov


def _view_rms(det: Detection, rvec, tvec, K, dist) -> float:
    import cv2

    proj, _ = cv2.projectPoints(det.object_points.reshape(-1, 1, 3), rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.image_points) ** 2, axis=1))))


def calibrate_intrinsics(camera_id: str, detections: Mapping[str, Detection | None], image_size: tuple[int, int],
                         board: BoardSpec | None = None, images: Mapping[str, np.ndarray] | None = None,
                         min_corners: int = 8) -> IntrinsicResult:
    """``cv2.calibrateCamera`` on the views of one camera; ``None`` detections count as rejected.
    With ``board`` and ``images`` (ChArUco) the corners are re-detected with the first intrinsics."""
    import cv2

    rejected: dict[str, str] = {}
    good: dict[str, Detection] = {}
    for key, det in detections.items():
        if det is None:
            rejected[key] = "board not found"
        elif len(det) < min_corners:
            rejected[key] = f"only {len(det)} corners"
        elif _degenerate(det):
            rejected[key] = "corners collinear"
        else:
            good[key] = det
    if len(good) < MIN_VIEWS:
        raise CalibrationError(f"camera {camera_id}: {len(good)} usable board views, at least {MIN_VIEWS} needed")

    def run(dets: dict[str, Detection]):
        keys = sorted(dets)
        obj = [dets[k].object_points.astype(np.float32).reshape(-1, 1, 3) for k in keys]
        img = [dets[k].image_points.astype(np.float32).reshape(-1, 1, 2) for k in keys]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        rms, K, dist, rv, tv = cv2.calibrateCamera(obj, img, tuple(image_size), None, None, criteria=crit)
        per = {k: _view_rms(dets[k], r, t, K, dist) for k, r, t in zip(keys, rv, tv)}
        poses = {k: (np.asarray(r).ravel(), np.asarray(t).ravel()) for k, r, t in zip(keys, rv, tv)}
        return float(rms), K, dist.ravel(), per, poses

    rms, K, dist, per, poses = run(good)
    for _ in range(3):
        med = float(np.median(list(per.values())))
        thr = max(3.0 * med, 1.0)
        bad = [k for k, v in per.items() if v > thr]
        if not bad or len(good) - len(bad) < MIN_VIEWS:
            break
        for k in bad:
            rejected[k] = f"reprojection error {per[k]:.2f} px > {thr:.2f} px"
            del good[k]
        rms, K, dist, per, poses = run(good)
    if board is not None and board.kind == "charuco" and images is not None:
        redo = {}
        for k in good:
            if k in images:
                d = board.detect(images[k], K, dist)
                if d is not None and len(d) >= min_corners:
                    redo[k] = d
        if len(redo) == len(good):
            r2 = run(redo)
            if r2[0] <= rms * 1.05:
                good = redo
                rms, K, dist, per, poses = r2
    return IntrinsicResult(camera_id, tuple(image_size), K, dist, rms, per, sorted(good), rejected, poses, good,
                           coverage_map(image_size, list(good.values())))


def _degenerate(det: Detection) -> bool:
    p = det.object_points[:, :2] - det.object_points[:, :2].mean(0)
    s = np.linalg.svd(p, compute_uv=False)
    return s[-1] < 1e-6 * max(s[0], 1e-12)


# ---------------------------------------------------------------------------- rig
def _rt_to_m(rvec, tvec) -> np.ndarray:
    import cv2

    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]
    m[:3, 3] = np.asarray(tvec, float).ravel()
    return m


def _m_to_rt(m) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    return cv2.Rodrigues(m[:3, :3])[0].ravel(), m[:3, 3].copy()


def _mean_pose(ms: Sequence[np.ndarray]) -> np.ndarray:
    r = np.mean([m[:3, :3] for m in ms], axis=0)
    u, _s, vt = np.linalg.svd(r)
    rr = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
    out = np.eye(4)
    out[:3, :3] = rr
    out[:3, 3] = np.median([m[:3, 3] for m in ms], axis=0)
    return out


@dataclass
class RigResult:
    cameras: list[CameraModel]
    rig_rms_px: float
    per_view_rms: dict[str, dict[str, float]]        # camera -> view -> px
    rejected: dict[str, dict[str, str]]             # camera -> view -> reason
    intrinsics: dict[str, IntrinsicResult]
    reference: str
    board_poses: dict[str, np.ndarray] = field(default_factory=dict)   # view -> board_to_rig 4x4
    spanning_tree: list[tuple[str, str, int]] = field(default_factory=list)

    def summary(self) -> dict:
        cams = []
        for c in self.cameras:
            ir = self.intrinsics[c.id]
            rej = dict(ir.views_rejected)
            rej.update(self.rejected.get(c.id, {}))
            used = [v for v in ir.views_used if v not in self.rejected.get(c.id, {})]
            cams.append({"id": c.id, "rms_px": ir.rms_px, "K": c.K.tolist(), "dist": c.dist.tolist(),
                         "views_used": len(used), "views_rejected": len(rej), "rejected": rej,
                         "rig_rms_px": c.extra.get("rig_rms_px"),
                         "per_view_rms_px": ir.per_view_rms, "coverage_fraction": ir.coverage_fraction,
                         "coverage": ir.coverage.tolist(), "enough_views": ir.enough_views,
                         "R": c.R.tolist(), "t": c.t.tolist()})
        return {"cameras": cams, "rig_rms_px": self.rig_rms_px, "reference_camera": self.reference,
                "rig_per_view_rms_px": self.per_view_rms,
                "spanning_tree": [{"from": a, "to": b, "shared_views": n} for a, b, n in self.spanning_tree]}


def _spanning_tree(ids: list[str], poses: dict[str, dict[str, tuple]], ref: str):
    """Prim's maximum spanning tree on the number of shared views."""
    shared = {(a, b): len(set(poses[a]) & set(poses[b])) for a in ids for b in ids if a != b}
    inside, edges = {ref}, []
    while len(inside) < len(ids):
        best = max(((shared[(a, b)], a, b) for a in inside for b in ids if b not in inside), default=(0, None, None))
        if best[0] == 0:
            missing = [b for b in ids if b not in inside]
            raise CalibrationError(f"camera(s) {', '.join(missing)} share no board view with "
                                   f"{', '.join(sorted(inside))}: capture views the cameras see together")
        edges.append((best[1], best[2], best[0]))
        inside.add(best[2])
    return edges


def calibrate_rig(intrinsics: Mapping[str, IntrinsicResult], reference: str | None = None,
                  progress: Callable[[float, str], None] | None = None, refine_intrinsics: bool = True) -> RigResult:
    """Extrinsics of every camera in the reference camera's frame (see module docstring)."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    ids = list(intrinsics)
    ref = reference or ids[0]
    if ref not in intrinsics:
        raise CalibrationError(f"reference camera {ref!r} is not calibrated")
    poses = {c: {k: _rt_to_m(*intrinsics[c].poses[k]) for k in intrinsics[c].views_used} for c in ids}
    rig_to_cam = {ref: np.eye(4)}
    tree = []
    if len(ids) > 1:
        tree = _spanning_tree(ids, poses, ref)
        for a, b, _n in tree:
            common = sorted(set(poses[a]) & set(poses[b]))
            rel = [poses[b][k] @ np.linalg.inv(poses[a][k]) for k in common]   # cam_a -> cam_b
            rig_to_cam[b] = _mean_pose(rel) @ rig_to_cam[a]
    # board poses in the rig frame (median over the cameras that saw each view)
    views = sorted({k for c in ids for k in poses[c]})
    board_to_rig = {}
    for k in views:
        ms = [np.linalg.inv(rig_to_cam[c]) @ poses[c][k] for c in ids if k in poses[c]]
        board_to_rig[k] = _mean_pose(ms)
    rejected: dict[str, dict[str, str]] = {c: {} for c in ids}

    def observations():
        raw = [(ci, k, intrinsics[c].detections[k]) for ci, c in enumerate(ids)
               for k in intrinsics[c].views_used if k not in rejected[c]]
        active = sorted({k for _ci, k, _d in raw})
        return [(ci, active.index(k), d) for ci, k, d in raw], active

    cam_ids = [c for c in ids if c != ref]
    n_cam = len(cam_ids)
    n_int = 9 if refine_intrinsics else 0                  # fx, fy, cx, cy, k1, k2, p1, p2, k3
    nc = len(ids)
    intr = {c: (intrinsics[c].K.copy(), np.resize(intrinsics[c].dist, 5).astype(float)) for c in ids}

    def unpack_intr(x, ci):
        if not n_int:
            return intr[ids[ci]]
        q = x[n_int * ci:n_int * ci + n_int]
        K = np.array([[q[0], 0, q[2]], [0, q[1], q[3]], [0, 0, 1.0]])
        return K, q[4:9]

    off_c = n_int * nc
    for rnd in range(3):
        obs, views = observations()
        x0 = []
        for c in ids if n_int else []:
            K, d = intr[c]
            x0.extend([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:5]])
        for c in cam_ids:
            x0.extend(np.concatenate(_m_to_rt(rig_to_cam[c])))
        for k in views:
            x0.extend(np.concatenate(_m_to_rt(board_to_rig[k])))
        x0 = np.asarray(x0, float)
        off_b = off_c + 6 * n_cam
        n_res = sum(2 * len(d) for _ci, _vi, d in obs)
        sp = lil_matrix((n_res, len(x0)), dtype=int)
        row = 0
        for ci, vi, d in obs:
            m = 2 * len(d)
            c = ids[ci]
            if n_int:
                sp[row:row + m, n_int * ci:n_int * ci + n_int] = 1
            if c != ref:
                j = cam_ids.index(c)
                sp[row:row + m, off_c + 6 * j:off_c + 6 * j + 6] = 1
            sp[row:row + m, off_b + 6 * vi:off_b + 6 * vi + 6] = 1
            row += m

        def fun(x, obs=obs, off_b=off_b):
            import cv2

            out = []
            cams_m = {ref: (np.zeros(3), np.zeros(3))}
            for j, c in enumerate(cam_ids):
                cams_m[c] = (x[off_c + 6 * j:off_c + 6 * j + 3], x[off_c + 6 * j + 3:off_c + 6 * j + 6])
            for ci, vi, d in obs:
                c = ids[ci]
                b = x[off_b + 6 * vi:off_b + 6 * vi + 6]
                rb = cv2.Rodrigues(b[:3])[0]
                rc = cv2.Rodrigues(cams_m[c][0])[0]
                pts = (d.object_points @ rb.T + b[3:]) @ rc.T + cams_m[c][1]
                K, dist = unpack_intr(x, ci)
                proj, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
                out.append((proj.reshape(-1, 2) - d.image_points).ravel())
            return np.concatenate(out)

        def jac(x, obs=obs, off_b=off_b):
            import cv2
            from scipy.sparse import csr_matrix

            rows_, cols_, vals_ = [], [], []
            row = 0
            for ci, vi, d in obs:
                c = ids[ci]
                n = len(d)
                b = x[off_b + 6 * vi:off_b + 6 * vi + 6]
                if c == ref:
                    rc, tc = np.zeros(3), np.zeros(3)
                else:
                    j = cam_ids.index(c)
                    rc, tc = x[off_c + 6 * j:off_c + 6 * j + 3], x[off_c + 6 * j + 3:off_c + 6 * j + 6]
                r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(
                    b[:3].reshape(3, 1), b[3:].reshape(3, 1), rc.reshape(3, 1), tc.reshape(3, 1))
                K, dist = unpack_intr(x, ci)
                _p, jj = cv2.projectPoints(d.object_points.reshape(-1, 1, 3), r3, t3, K, dist)
                jj = jj.reshape(2 * n, -1)
                jr, jt = jj[:, 0:3], jj[:, 3:6]
                blocks = [(off_b + 6 * vi, np.hstack([jr @ dr3dr1 + jt @ dt3dr1, jr @ dr3dt1 + jt @ dt3dt1]))]
                if c != ref:
                    j = cam_ids.index(c)
                    blocks.append((off_c + 6 * j, np.hstack([jr @ dr3dr2 + jt @ dt3dr2, jr @ dr3dt2 + jt @ dt3dt2])))
                if n_int:
                    blocks.append((n_int * ci, jj[:, 6:15]))
                rr = np.arange(row, row + 2 * n)
                for col0, blk in blocks:
                    k = blk.shape[1]
                    rows_.append(np.repeat(rr, k))
                    cols_.append(np.tile(np.arange(col0, col0 + k), 2 * n))
                    vals_.append(blk.ravel())
                row += 2 * n
            jm = csr_matrix((np.concatenate(vals_), (np.concatenate(rows_), np.concatenate(cols_))),
                            shape=(row, len(x)))
            return jm.toarray()

        if progress:
            progress(0.2 + 0.25 * rnd, f"bundle adjustment (round {rnd + 1})")
        with _one_blas_thread():      # a small dense SVD per step: BLAS threads only spin on a busy machine
            sol = least_squares(fun, x0, jac=jac, loss="soft_l1", f_scale=1.0, x_scale="jac",
                                method="trf", xtol=1e-10, ftol=1e-10, max_nfev=100)
        x = sol.x
        for ci, c in enumerate(ids if n_int else []):
            intr[c] = unpack_intr(x, ci)
        for j, c in enumerate(cam_ids):
            rig_to_cam[c] = _rt_to_m(x[off_c + 6 * j:off_c + 6 * j + 3], x[off_c + 6 * j + 3:off_c + 6 * j + 6])
        for vi, k in enumerate(views):
            board_to_rig[k] = _rt_to_m(x[off_b + 6 * vi:off_b + 6 * vi + 3], x[off_b + 6 * vi + 3:off_b + 6 * vi + 6])
        r = fun(x)
        per: dict[str, dict[str, float]] = {c: {} for c in ids}
        row = 0
        for ci, vi, d in obs:
            m = 2 * len(d)
            per[ids[ci]][views[vi]] = float(np.sqrt(np.mean(r[row:row + m] ** 2) * 2))
            row += m
        allv = [v for c in per for v in per[c].values()]
        med = float(np.median(allv))
        thr = max(3.0 * med, 1.0)
        new_bad = [(c, k, v) for c in per for k, v in per[c].items() if v > thr]
        if not new_bad:
            break
        for c, k, v in new_bad:
            rejected[c][k] = f"rig reprojection error {v:.2f} px > {thr:.2f} px"
    rms = float(np.sqrt(np.mean(r ** 2) * 2))
    # pose covariance of each camera: s^2 (J^T J)^-1 (Gauss-Newton, unrobustified)
    covs: dict[str, np.ndarray] = {}
    try:
        jac = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
        dof = max(len(r) - len(x), 1)
        s2 = float(np.sum(r ** 2) / dof)
        # conditional on the intrinsics (their correlation with the poses is a near-gauge freedom that
        # the triangulation does not see: marginalising it over-states the point covariance ~3x)
        jp = jac[:, off_c:]
        with _one_blas_thread():
            inv_p = np.linalg.pinv(jp.T @ jp)
        inv = np.zeros((len(x), len(x)))
        inv[off_c:, off_c:] = inv_p
        for j, c in enumerate(cam_ids):
            a = off_c + 6 * j
            covs[c] = s2 * inv[a:a + 6, a:a + 6]
    except (MemoryError, np.linalg.LinAlgError):
        covs = {}
    cameras = []
    for c in ids:
        ir = intrinsics[c]
        m = rig_to_cam[c]
        cov = covs.get(c, np.zeros((6, 6)) if c == ref else None)
        cam_rms = float(np.sqrt(np.mean(np.square(list(per[c].values()))))) if per[c] else None
        K, dist = intr[c]
        cameras.append(CameraModel(c, ir.image_size, K, dist, m[:3, :3], m[:3, 3], rms_px=ir.rms_px,
                                   pose_covariance=cov,
                                   extra={"rig_rms_px": cam_rms, "views_used": len(per[c]),
                                          "views_rejected": len(ir.views_rejected) + len(rejected[c])}))
    return RigResult(cameras, rms, per, rejected, dict(intrinsics), ref, board_to_rig, tree)


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits

        return threadpool_limits(1)
    except ImportError:          # pragma: no cover - scikit-learn brings threadpoolctl
        import contextlib

        return contextlib.nullcontext()


def calibrate_from_images(images: Mapping[str, Mapping[str, np.ndarray]], board: BoardSpec,
                          progress: Callable[[float, str], None] | None = None) -> RigResult:
    """Everything from images: ``{camera_id: {view_key: image}}`` (same key = simultaneous view)."""
    intr = {}
    n = len(images)
    for i, (cid, views) in enumerate(images.items()):
        if progress:
            progress(0.2 * i / max(n, 1), f"detecting the board ({cid})")
        if not views:
            raise CalibrationError(f"camera {cid}: no images")
        sizes = {(im.shape[1], im.shape[0]) for im in views.values()}
        if len(sizes) != 1:
            raise CalibrationError(f"camera {cid}: images of different sizes {sorted(sizes)}")
        dets = {k: board.detect(im) for k, im in views.items()}
        intr[cid] = calibrate_intrinsics(cid, dets, sizes.pop(), board, views)
    return calibrate_rig(intr, progress=progress)


def straightness_px(camera: CameraModel, detection: Detection, board: BoardSpec) -> float:
    """Worst RMS distance (px) of undistorted board corners from the straight line fitted to their row or
    column (ChArUco/chessboard corner ids are row-major over (columns-1) per row): 0 for perfect
    distortion correction, the residual distortion (plus corner noise) otherwise."""
    cols = board.squares[0] - 1 if board.kind == "charuco" else (board.chessboard_inner or
                                                                 (board.squares[0] - 1, 0))[0]
    und = camera.undistort_pixels(detection.image_points)
    ids = detection.ids
    worst = 0.0
    lines = [ids // cols == r for r in range(int(ids.max()) // cols + 1)] + [ids % cols == q for q in range(cols)]
    for sel in lines:
        p = und[sel]
        if len(p) < 4:
            continue
        q = p - p.mean(0)
        _u, _s, vt = np.linalg.svd(q, full_matrices=False)
        worst = max(worst, float(np.sqrt(np.mean((q @ vt[1]) ** 2))))
    return worst
