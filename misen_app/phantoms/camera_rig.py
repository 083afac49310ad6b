"""The simulated camera rig (thesis Figure 26): N virtual cameras on an arc facing the head phantom.

Ground truth everywhere: each camera's intrinsics (K, 5 distortion coefficients) and its ``world_to_cam``
pose; the patient pose ``ct_to_world`` (the head phantom's CT/LPS frame in the world), which may change
during a run (movement alarm). World frame (mm): origin near the head centre, x toward the patient's
left, y posterior, z superior (the CT's LPS axes at the neutral pose); the face looks toward -y.

Images:

- :meth:`SimulatedRig.render_board` - a ChArUco/chessboard view: the printed board texture mapped through
  the exact plane homography and the camera's lens distortion (every output pixel undistorted with
  ``cv2.undistortPoints (iterated to convergence)``), 2x supersampled and area-averaged, with uneven lighting, vignetting,
  optical blur and sensor noise, so the calibration sees realistic, not ideal, corners.
- :meth:`SimulatedRig.render_head` - the phantom's skin rendered off-screen with VTK (``pv.Plotter
  (off_screen=True)``, EGL without X) through an ideal pinhole camera of the same K, then warped by the
  lens distortion: per-vertex skin colour with a seeded mottled texture, darker lids and lashes, brows,
  redder lips, white sclera and dark iris, two lights.

Landmark "picks" for the simulated rig are the true projections of the CT landmarks (through the known
``ct_to_world``) plus seeded Gaussian noise, restricted to the cameras that actually see them (a ray march
through the skin distance field from the landmark toward the camera, tolerating occluders thinner than 2 mm, and a grazing-angle limit).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from misen_app.core.photogrammetry.camera_model import CameraModel

DEFAULT_SIZE = (1280, 720)
_SCENES: dict = {}
_SCENES_LOCK = threading.Lock()
HEAD_TARGET = np.array([0.0, -20.0, 15.0])       # the point the arc looks at (world mm)


def look_at(centre, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera at ``centre`` looking at ``target`` with image-up toward ``up`` (OpenCV axes:
    x right, y down, z forward)."""
    c = np.asarray(centre, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return R, -R @ c


def arc_cameras(n: int = 5, radius_mm: float = 500.0, span_deg: float = 120.0, size=DEFAULT_SIZE,
                focal_px: float | None = None, seed: int = 0, elevation_mm: float = 60.0,
                distortion: bool = True) -> list[CameraModel]:
    """N cameras on a horizontal arc of ``radius_mm`` around :data:`HEAD_TARGET`, spread over ``span_deg``
    centred on the face direction (-y), each with its own seeded principal point and distortion."""
    if n < 2:
        raise ValueError("a rig needs at least 2 cameras")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2601]))
    w, h = size
    f0 = focal_px if focal_px is not None else 1400.0 * w / 1280.0
    cams = []
    for i, az in enumerate(np.linspace(-span_deg / 2, span_deg / 2, n)):
        a = np.radians(az)
        centre = HEAD_TARGET + np.array([radius_mm * np.sin(a), -radius_mm * np.cos(a), elevation_mm])
        R, t = look_at(centre, HEAD_TARGET)
        f = f0 * rng.uniform(0.97, 1.03)
        K = np.array([[f, 0, (w - 1) / 2 + rng.uniform(-0.02, 0.02) * w],
                      [0, f, (h - 1) / 2 + rng.uniform(-0.02, 0.02) * h], [0, 0, 1]])
        dist = (np.array([rng.uniform(-0.16, -0.08), rng.uniform(0.02, 0.10), rng.uniform(-8e-4, 8e-4),
                          rng.uniform(-8e-4, 8e-4), 0.0]) if distortion else np.zeros(5))
        cams.append(CameraModel(f"cam{i}", (w, h), K, dist, R, t))
    return cams


def _undistort_grid(cam: CameraModel, ss: int) -> np.ndarray:
    """Normalised coordinates (h*ss, w*ss, 2) of every supersampled pixel centre of ``cam``."""
    import cv2

    w, h = cam.image_size
    u = (np.arange(w * ss) + 0.5) / ss - 0.5
    v = (np.arange(h * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
    xy = cv2.undistortPoints(pts, cam.K, cam.dist, None, None, None, crit)
    return xy.reshape(h * ss, w * ss, 2).astype(np.float32)


def rotation_about(axis, deg) -> np.ndarray:
    import cv2

    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    return cv2.Rodrigues(a * np.radians(deg))[0]


@dataclass
class SimulatedRig:
    """Virtual cameras (ground truth ``world_to_cam`` in each :class:`CameraModel`) and the head scene."""

    cameras: list[CameraModel]
    seed: int = 0
    noise_grey: float = 2.0                       # sensor noise (grey levels, SD)
    ct_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    head_seed: int = 0
    mesh_mm: float = 1.0                          # skin mesh resolution of the rendered head
    subject: str = "head"                         # "head" (the head phantom) or "skull" (the phantom skull)
    _grids: dict = field(default_factory=dict, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _scene: object = field(default=None, repr=False)
    pose_version: int = 0

    @classmethod
    def arc(cls, n: int = 5, size=DEFAULT_SIZE, seed: int = 0, **kw) -> "SimulatedRig":
        return cls(arc_cameras(n, size=size, seed=seed), seed=seed, **kw)

    def camera(self, cid: str) -> CameraModel:
        for c in self.cameras:
            if c.id == cid:
                return c
        raise KeyError(cid)

    def set_pose(self, ct_to_world: np.ndarray) -> None:
        """Move the patient (the head) in the rig; re-rendered images follow."""
        with self._lock:
            self.ct_to_world = np.asarray(ct_to_world, float).copy()
            self.pose_version += 1

    # ------------------------------------------------------------------ calibration views
    def board_poses(self, n_views: int, board, rng: np.random.Generator | None = None) -> list[np.ndarray]:
        """Seeded ``board_to_world`` poses around the head position, each turned toward a random camera
        pair so every camera sees the board from several angles and neighbours share views."""
        rng = rng or np.random.default_rng(np.random.SeedSequence([self.seed, 77]))
        sx, sy = board.squares
        half = np.array([sx * board.square_mm / 2, sy * board.square_mm / 2, 0.0])
        out = []
        ncam = len(self.cameras)
        for k in range(n_views):
            i = k % ncam
            j = min(i + 1, ncam - 1) if rng.random() < 0.5 else max(i - 1, 0)
            towards = 0.5 * (self.cameras[i].centre + self.cameras[j].centre)
            centre = HEAD_TARGET + rng.uniform([-110, -90, -75], [110, 90, 75])
            # board axes as seen from ``towards``: x right, y down, z into the board (away from the viewer)
            R_look, _ = look_at(towards, centre, up=(0, 0, 1))
            R_bw = R_look.T
            R_bw = R_bw @ rotation_about([1, 0, 0], rng.uniform(-35, 35)) @ rotation_about(
                [0, 1, 0], rng.uniform(-35, 35)) @ rotation_about([0, 0, 1], rng.uniform(-25, 25))
            m = np.eye(4)
            m[:3, :3] = R_bw
            m[:3, 3] = centre - R_bw @ half
            out.append(m)
        return out

    def solo_board_poses(self, cam: CameraModel, n_views: int, board, rng: np.random.Generator) -> list[np.ndarray]:
        """Board poses for one camera alone, spread over its image (3 x 3 cells) and tilted up to 40 degrees
        (what the calibration wizard asks for: fill the corners, tilt the board)."""
        sx, sy = board.squares
        half = np.array([sx * board.square_mm / 2, sy * board.square_mm / 2, 0.0])
        w, h = cam.image_size
        out = []
        for k in range(n_views):
            gx, gy = k % 3, (k // 3) % 3
            uv = np.array([[(0.2 + 0.3 * gx) * w + rng.uniform(-0.05, 0.05) * w,
                            (0.2 + 0.3 * gy) * h + rng.uniform(-0.05, 0.05) * h]])
            c, d = cam.ray(uv)
            centre = c + rng.uniform(380, 600) * d[0]
            R_look, _ = look_at(c, centre, up=-cam.R[1])
            R_bw = R_look.T @ rotation_about([1, 0, 0], rng.uniform(-40, 40)) @ rotation_about(
                [0, 1, 0], rng.uniform(-40, 40)) @ rotation_about([0, 0, 1], rng.uniform(-30, 30))
            m = np.eye(4)
            m[:3, :3] = R_bw
            m[:3, 3] = centre - R_bw @ half
            out.append(m)
        return out

    def render_board(self, cid: str, board, board_to_world: np.ndarray, rng: np.random.Generator,
                     ss: int = 2, px_per_mm: float | None = None, margin_mm: float = 12.0) -> np.ndarray:
        """A realistic BGR image of the board seen by camera ``cid`` (see the module docstring)."""
        import cv2

        cam = self.camera(cid)
        with self._lock:
            grid = self._grids.get((cid, ss))
            if grid is None:
                grid = self._grids[(cid, ss)] = _undistort_grid(cam, ss)
        w, h = cam.image_size
        m = cam.rig_to_cam @ board_to_world                         # board -> cam
        H = np.column_stack([m[:3, 0], m[:3, 1], m[:3, 3]])         # (X, Y, 1) -> (x, y, 1) * z
        Hi = np.linalg.inv(H)
        # resolution of the texture ~ the image's sampling of the board (no aliasing, no blur)
        depth = float(np.linalg.norm(m[:3, 3]))
        ppmm = board.texture_px_per_mm(px_per_mm or max(1.0, cam.K[0, 0] / depth * ss * 1.5))
        tex = board.board_image(ppmm, margin_mm)
        x, y = grid[..., 0], grid[..., 1]
        den = Hi[2, 0] * x + Hi[2, 1] * y + Hi[2, 2]
        X = (Hi[0, 0] * x + Hi[0, 1] * y + Hi[0, 2]) / den
        Y = (Hi[1, 0] * x + Hi[1, 1] * y + Hi[1, 2]) / den
        # the board must face the camera: its plane in front (den > 0 <-> positive depth along the ray)
        mapx = ((X + margin_mm) * ppmm - 0.5).astype(np.float32)
        mapy = ((Y + margin_mm) * ppmm - 0.5).astype(np.float32)
        front = den > 0
        mapx[~front] = -10
        # background: a mottled grey wall
        bg_rng = np.random.default_rng(np.random.SeedSequence([self.seed, 5, int(rng.integers(1 << 30))]))
        small = bg_rng.uniform(70, 140, (max(2, h // 40), max(2, w // 40))).astype(np.float32)
        bg = cv2.resize(small, (w * ss, h * ss), interpolation=cv2.INTER_CUBIC)
        paper = cv2.remap(tex.astype(np.float32), mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=-1.0)
        inside = paper >= 0
        img = np.where(inside, 20.0 + paper * (215.0 / 255.0), bg)
        # lighting: a smooth gradient across the image and vignetting
        with self._lock:
            lg = self._grids.get(("light", cid, ss))
            if lg is None:
                yy, xx = np.mgrid[0:h * ss, 0:w * ss].astype(np.float32)
                ax_, ay_ = xx / (w * ss) - 0.5, yy / (h * ss) - 0.5
                lg = self._grids[("light", cid, ss)] = (ax_, ay_, 1.0 - 0.25 * (ax_ ** 2 + ay_ ** 2) / 0.5)
        gx, gy = rng.uniform(-0.25, 0.25, 2)
        light = (1.0 + gx * lg[0] + gy * lg[1]) * lg[2]
        img *= light * rng.uniform(0.8, 1.05)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        img += rng.normal(0.0, self.noise_grey, img.shape).astype(np.float32)
        grey = np.clip(np.round(img), 0, 255).astype(np.uint8)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)

    def calibration_images(self, board, n_views: int = 24, ss: int = 2, seed: int | None = None,
                           progress=None, solo_views: int = 9) -> dict[str, dict[str, np.ndarray]]:
        """``{camera_id: {view_key: image}}`` of ``n_views`` simultaneous board poses (only the cameras that
        see the board get an image of it) plus ``solo_views`` poses per camera seen by that camera alone
        (spread over its image; keys ``<camera>_solo<k>``)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed if seed is None else seed, 31]))
        poses = self.board_poses(n_views, board, rng)
        corners = board.corner_positions()
        out: dict[str, dict[str, np.ndarray]] = {c.id: {} for c in self.cameras}
        for k, m in enumerate(poses):
            if progress:
                progress(k / max(n_views, 1), f"rendering calibration view {k + 1}/{n_views}")
            pw = corners @ m[:3, :3].T + m[:3, 3]
            normal = m[:3, 2]
            for c in self.cameras:
                # printed side faces the camera when the board's +z points away from it
                view = c.centre - pw.mean(0)
                cosang = -float(normal @ view) / np.linalg.norm(view)
                if cosang < np.cos(np.radians(75)):
                    continue
                uv = c.project(pw)
                if not np.all(c.in_front(pw)) or c.in_image(uv, 5).mean() < 0.5:
                    continue
                out[c.id][f"view{k:03d}.png"] = self.render_board(c.id, board, m, rng, ss=ss)
        for c in self.cameras:
            for k, m in enumerate(self.solo_board_poses(c, solo_views, board, rng)):
                pw = corners @ m[:3, :3].T + m[:3, 3]
                if np.all(c.in_front(pw)) and c.in_image(c.project(pw), 2).mean() > 0.6:
                    out[c.id][f"{c.id}_solo{k}.png"] = self.render_board(c.id, board, m, rng, ss=ss)
        return out

    # ------------------------------------------------------------------ the head
    def _head(self):
        with self._lock:
            if self._scene is None:
                with _SCENES_LOCK:       # one scene (mesh, off-screen plotter) per head seed and process
                    key = (self.subject, self.head_seed, float(self.mesh_mm))
                    if key not in _SCENES:
                        _SCENES[key] = (SkullScene(self.mesh_mm) if self.subject == "skull"
                                        else HeadScene(self.head_seed, self.mesh_mm))
                    self._scene = _SCENES[key]
            return self._scene

    def landmarks_ct(self) -> dict[str, np.ndarray]:
        return self._head().landmarks_ct

    def targets_ct(self) -> dict[str, np.ndarray]:
        return self._head().targets_ct

    def landmarks_world(self, ct_to_world: np.ndarray | None = None) -> dict[str, np.ndarray]:
        m = self.ct_to_world if ct_to_world is None else ct_to_world
        return {k: m[:3, :3] @ v + m[:3, 3] for k, v in self.landmarks_ct().items()}

    def visible(self, cam: CameraModel, point_ct: np.ndarray, ct_to_world: np.ndarray | None = None,
                max_angle_deg: float = 80.0) -> bool:
        """Does ``cam`` see the skin point ``point_ct`` (unoccluded, not grazing, inside the image)?"""
        m = self.ct_to_world if ct_to_world is None else ct_to_world
        key = (cam.id, np.asarray(point_ct, float).round(6).tobytes(), np.asarray(m, float).round(6).tobytes(),
               max_angle_deg)
        with self._lock:
            cache = self._grids.setdefault("visibility", {})
            if key in cache:
                return cache[key]
            if len(cache) > 5000:
                cache.clear()
        cache[key] = self._visible(cam, point_ct, m, max_angle_deg)
        return cache[key]

    def _visible(self, cam, point_ct, m, max_angle_deg) -> bool:
        scene = self._head()
        pw = m[:3, :3] @ point_ct + m[:3, 3]
        if not cam.in_front(pw[None])[0] or not cam.in_image(cam.project(pw), 2)[0]:
            return False
        # in CT coordinates: direction to the camera
        c_ct = np.linalg.solve(m[:3, :3], cam.centre - m[:3, 3])
        return scene.sees(point_ct, c_ct, max_angle_deg)

    def picks(self, sigma_px: float, rng: np.random.Generator, ct_to_world: np.ndarray | None = None,
              names=None) -> dict[str, dict[str, list[float]]]:
        """Simulated manual picks: true projections + N(0, sigma_px^2) per axis, in the cameras that see
        each landmark."""
        m = self.ct_to_world if ct_to_world is None else ct_to_world
        out: dict[str, dict[str, list[float]]] = {}
        for name, p in self.landmarks_ct().items():
            if names is not None and name not in names:
                continue
            views = {}
            pw = m[:3, :3] @ p + m[:3, 3]
            for c in self.cameras:
                if self.visible(c, p, m):
                    uv = c.project(pw)[0] + rng.normal(0.0, sigma_px, 2)
                    views[c.id] = [float(uv[0]), float(uv[1])]
            out[name] = views
        return out

    def render_head(self, cid: str, rng: np.random.Generator | None = None, noise: bool = True) -> np.ndarray:
        """The head seen by ``cid`` (BGR uint8), lens distortion and (optionally) sensor noise applied."""
        import cv2

        cam = self.camera(cid)
        with self._lock:
            grid = self._grids.get((cid, 1))
            if grid is None:
                grid = self._grids[(cid, 1)] = _undistort_grid(cam, 1)
            pose = self.ct_to_world.copy()
        # an ideal pinhole render with the same focal length, large enough for the distorted field
        fx, fy = cam.K[0, 0], cam.K[1, 1]
        x0, x1 = float(grid[..., 0].min()), float(grid[..., 0].max())
        y0, y1 = float(grid[..., 1].min()), float(grid[..., 1].max())
        mx = int(np.ceil(max(cam.K[0, 2] - (x0 * fx + cam.K[0, 2]), (x1 * fx + cam.K[0, 2]) - cam.K[0, 2]))) + 2
        my = int(np.ceil(max(cam.K[1, 2] - (y0 * fy + cam.K[1, 2]), (y1 * fy + cam.K[1, 2]) - cam.K[1, 2]))) + 2
        W, H = 2 * mx, 2 * my
        K_r = np.array([[fx, 0, mx - 0.5], [0, fy, my - 0.5], [0, 0, 1.0]])
        ideal = self._head().render(cam, K_r, (W, H), pose)
        mapx = (grid[..., 0] * K_r[0, 0] + K_r[0, 2]).astype(np.float32)
        mapy = (grid[..., 1] * K_r[1, 1] + K_r[1, 2]).astype(np.float32)
        img = cv2.remap(ideal, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if noise:
            rng = rng or np.random.default_rng()
            img = np.clip(img.astype(np.float32) + rng.normal(0, self.noise_grey, img.shape), 0, 255).astype(np.uint8)
        return img


class HeadScene:
    """The head phantom's skin as a coloured VTK mesh (head seed ``seed``), with its CT landmarks and
    ventricle targets (the CT/LPS frame is the phantom's at the neutral pose)."""

    def __init__(self, seed: int = 0, spacing_mm: float = 1.0) -> None:
        from misen_app.phantoms.anatomy import HeadModel, sample_anatomy
        from misen_app.phantoms.head import HeadPhantomParams, _landmarks_head, head_to_lps_matrix

        self.model = HeadModel(sample_anatomy(seed))
        self.head_to_ct = head_to_lps_matrix(HeadPhantomParams(seed=seed))
        lm = _landmarks_head(self.model)
        self.landmarks_ct = {k: self._ct(v) for k, v in lm.items()}
        m = self.model.monro()
        oy, oz = m[1] + 14.0, m[2] - 41.0
        mirror = np.array([-1.0, 1.0, 1.0])
        self.targets_ct = {
            "foramen_of_monro_left": self._ct(m), "foramen_of_monro_right": self._ct(m * mirror),
            "third_ventricle": self._ct(np.array([0.0, -2 + oy, 31 + oz])),
            "lateral_ventricle_body_left": self._ct(np.array([13.0, 8 + oy, 56 + oz])),
            "lateral_ventricle_body_right": self._ct(np.array([-13.0, 8 + oy, 56 + oz])),
            "frontal_horn_left": self._ct(np.array([11.0, -28 + oy, 50 + oz])),
            "frontal_horn_right": self._ct(np.array([-11.0, -28 + oy, 50 + oz])),
        }
        self.spacing = spacing_mm
        self.occluder_tolerance_mm = 2.0
        self._mesh = None
        self._plotter = None
        self._lock = threading.Lock()

    def _ct(self, p) -> np.ndarray:
        return self.head_to_ct[:3, :3] @ np.asarray(p, float) + self.head_to_ct[:3, 3]

    def _head(self, p_ct) -> np.ndarray:
        m = np.linalg.inv(self.head_to_ct)
        return np.atleast_2d(p_ct) @ m[:3, :3].T + m[:3, 3]

    def sdf_ct(self, p_ct) -> np.ndarray:
        q = self._head(p_ct).astype(np.float32)
        return self.model.skin(q[:, 0], q[:, 1], q[:, 2]).astype(float)

    def sees(self, p_ct, centre_ct, max_angle_deg: float = 80.0) -> bool:
        d = np.asarray(centre_ct, float) - p_ct
        dist = np.linalg.norm(d)
        d /= dist
        hgrad = 0.05
        g = np.array([(self.sdf_ct(p_ct + e)[0] - self.sdf_ct(p_ct - e)[0]) / (2 * hgrad)
                      for e in np.eye(3) * hgrad])
        g /= max(np.linalg.norm(g), 1e-9)
        if g @ d < np.cos(np.radians(max_angle_deg)):
            return False
        s = np.arange(1.5, min(200.0, dist), 0.5)
        vals = self.sdf_ct(p_ct[None] + s[:, None] * d[None])
        # The phantom's medial canthus lies ~1.6 mm under a thin lid fold seen from the front; a clinician
        # still places the corner there, so thin occluders (< 2 mm deep) do not hide a landmark.
        return bool(np.all(vals > -self.occluder_tolerance_mm))

    # ------------------------------------------------------------------ mesh and colour
    def mesh(self):
        with self._lock:
            if self._mesh is None:
                self._mesh = self._build_mesh()
            return self._mesh

    def _build_mesh(self):
        import pyvista as pv
        from skimage.measure import marching_cubes

        h = self.spacing
        m = self.model
        xs = np.arange(-95, 95, h, dtype=np.float32)
        ys = np.arange(-112, 112, h, dtype=np.float32)
        zs = np.arange(-70, 135, h, dtype=np.float32)
        X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
        f = m.skin(X.ravel(), Y.ravel(), Z.ravel()).reshape(X.shape)
        v, faces, _n, _ = marching_cubes(f, 0.0, spacing=(h, h, h))
        v = v + np.array([xs[0], ys[0], zs[0]])
        # the eyes at 0.4 mm (the palpebral fissure narrows to a point at the medial canthus, which a 1 mm
        # mesh misses by millimetres): coarse triangles inside the eye boxes are replaced by fine ones
        ex, ey, ez = m.eye_c
        boxes = [(np.array([sx * ex - 19, ey - 24, ez - 13]), np.array([sx * ex + 19, ey + 4, ez + 13]))
                 for sx in (-1.0, 1.0)]
        cen = v[faces].mean(1)
        inside = np.zeros(len(faces), bool)
        for lo, hi in boxes:
            inside |= np.all((cen > lo) & (cen < hi), axis=1)
        parts_v, parts_f = [v], [faces[~inside]]
        off = len(v)
        fine = max(0.4, h / 3.0)
        for lo, hi in boxes:
            gx, gy, gz = (np.arange(lo[a] - 1.0, hi[a] + 1.0, fine, dtype=np.float32) for a in range(3))
            Xf, Yf, Zf = np.meshgrid(gx, gy, gz, indexing="ij")
            ff = m.skin(Xf.ravel(), Yf.ravel(), Zf.ravel()).reshape(Xf.shape)
            if ff.min() > 0 or ff.max() < 0:
                continue
            vf, fcf, _n2, _ = marching_cubes(ff, 0.0, spacing=(fine, fine, fine))
            parts_v.append(vf + np.array([gx[0], gy[0], gz[0]]))
            parts_f.append(fcf + off)
            off += len(vf)
        v = np.concatenate(parts_v)
        faces = np.concatenate(parts_f)
        poly = pv.PolyData(v.astype(np.float64), np.hstack([np.full((len(faces), 1), 3), faces]).ravel())
        poly = poly.clean()
        poly = poly.compute_normals(auto_orient_normals=False, consistent_normals=True, split_vertices=False)
        poly.point_data["rgb"] = self._colours(np.asarray(poly.points, np.float32))
        return poly

    def _colours(self, v: np.ndarray) -> np.ndarray:
        """Per-vertex skin colour (RGB uint8): mottled skin, darker lids/lashes and brows, lips, eyes."""
        m = self.model
        rng = np.random.default_rng(1234)
        x, y, z = v[:, 0], v[:, 1], v[:, 2]
        base = np.array([222.0, 178.0, 150.0])
        mott = np.zeros(len(v))
        for _ in range(6):
            k = rng.normal(0, 0.35, 3)
            mott += np.sin(v @ k + rng.uniform(0, 6.3))
        col = base[None] * (1.0 + 0.02 * mott[:, None]) + rng.normal(0, 4.0, (len(v), 1))
        ax = np.abs(x)
        ex, ey, ez = m.eye_c
        # eyes: sclera, iris (front of the globe), lashes along the lid margin
        on_ball = np.abs(m.eyeball(x, y, z)) < 0.6
        col[on_ball] = [235, 232, 225]
        dz, dx = z - ez, ax - ex
        iris = on_ball & (y < ey - m.R_eye * 0.8) & (dx ** 2 + dz ** 2 < 5.5 ** 2)
        col[iris] = [70, 50, 35]
        pupil = iris & (dx ** 2 + dz ** 2 < 2.2 ** 2)
        col[pupil] = [15, 12, 10]
        fis = m._fissure(ax, y, z)
        lash = (~on_ball) & (np.abs(fis) < 1.1) & (np.abs(dx) < 22) & (np.abs(dz) < 14)
        col[lash] = col[lash] * 0.35
        lid = (~on_ball) & (~lash) & (fis > 0) & (fis < 4.0) & (np.abs(dx) < 20) & (dz > 0) & (dz < 12)
        col[lid] = col[lid] * 0.82
        brow = (np.abs(dx + 2) < 18) & (z > ez + 14) & (z < ez + 21) & (y < ey + 5)
        col[brow] = col[brow] * 0.45
        s = m.a.scale
        lips = (np.abs(x) < 21) & (z < -38 * s) & (z > -57 * s) & (y < -72 * s)
        col[lips] = col[lips] * np.array([0.95, 0.62, 0.62])
        scalp = z > 95
        col[scalp] = col[scalp] * 0.35
        return np.clip(col, 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------ render
    def render(self, cam: CameraModel, K: np.ndarray, size: tuple[int, int], ct_to_world: np.ndarray) -> np.ndarray:
        """Ideal pinhole render (BGR uint8) with intrinsics ``K`` (fx = fy) and ``cam``'s pose."""
        import pyvista as pv
        import vtk

        from misen_app.core.offscreen import plotter_rgb

        mesh = self.mesh()
        W, H = size
        with self._lock:
            if self._plotter is not None and tuple(self._plotter.window_size) != (W, H):
                # resized, never closed and rebuilt: closing a render window from another thread crashes
                self._plotter.window_size = [W, H]
            if self._plotter is None:
                p = pv.Plotter(off_screen=True, window_size=(W, H), lighting="none")
                p.set_background((0.16, 0.18, 0.2))
                self._actor = p.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True,
                                         ambient=0.25, diffuse=0.75, specular=0.08, specular_power=15)
                self._plotter = p
            p = self._plotter
            world = ct_to_world @ self.head_to_ct
            vm = vtk.vtkMatrix4x4()
            for i in range(4):
                for j in range(4):
                    vm.SetElement(i, j, float(world[i, j]))
            self._actor.SetUserMatrix(vm)
            p.remove_all_lights()
            for pos, inten in (((600.0, -900.0, 500.0), 0.75), ((-700.0, -600.0, 200.0), 0.45),
                               ((0.0, -200.0, 900.0), 0.25)):
                light = pv.Light(position=pos, focal_point=(0, 0, 0), intensity=inten)
                light.positional = False
                p.add_light(light)
            vc = p.renderer.GetActiveCamera()
            C = cam.centre
            fwd = cam.R[2]
            vc.SetPosition(*C)
            vc.SetFocalPoint(*(C + 500.0 * fwd))
            vc.SetViewUp(*(-cam.R[1]))
            fy = K[1, 1]
            vc.SetViewAngle(float(np.degrees(2 * np.arctan(H / 2.0 / fy))))
            vc.SetWindowCenter(float(-2 * (K[0, 2] - (W - 1) / 2) / W), float(2 * (K[1, 2] - (H - 1) / 2) / H))
            vc.SetClippingRange(100.0, 3000.0)
            p.camera_set = True          # or pyvista resets the camera on render
            rgb = plotter_rgb(p)
        return np.ascontiguousarray(rgb[..., ::-1])


class SkullScene(HeadScene):
    """The phantom skull of thesis 3.6.7 (bone-coloured outer table) with its surface markers rendered
    as blue 2 mm spheres; ``landmarks_ct`` are the marker centres (Table 2 CT coordinates) by id."""

    MARKER_RGB = (25, 45, 205)

    def __init__(self, spacing_mm: float = 1.0, marker_diameter_mm: float = 2.0) -> None:
        from misen_app.phantoms.skull import SkullModel, read_marker_table

        ids, _roles, ct, _cmm = read_marker_table()
        self.model = SkullModel(ids, ct, 0.5 * marker_diameter_mm)
        self.head_to_ct = self.model.skull_to_lps
        self.marker_ids = [str(i) for i in ids]
        self.internal = {str(i) for i in self.model.internal}
        self.landmarks_ct = {str(i): np.asarray(c, float) for i, c in zip(ids, ct)}
        self.targets_ct = {}
        self.spacing = spacing_mm
        self.occluder_tolerance_mm = 0.0
        self._mesh = None
        self._plotter = None
        self._lock = threading.Lock()

    def sdf_ct(self, p_ct) -> np.ndarray:
        q = self._head(p_ct).astype(np.float32)
        return self.model.outer(q[:, 0], q[:, 1], q[:, 2]).astype(float)

    def sees(self, p_ct, centre_ct, max_angle_deg: float = 75.0) -> bool:
        """A marker centre is visible when the ray from the sphere's surface toward the camera clears the
        bone and the bone under it faces the camera."""
        d = np.asarray(centre_ct, float) - p_ct
        d /= np.linalg.norm(d)
        h = 0.05
        g = np.array([(self.sdf_ct(p_ct + e)[0] - self.sdf_ct(p_ct - e)[0]) / (2 * h) for e in np.eye(3) * h])
        g /= max(np.linalg.norm(g), 1e-9)
        if g @ d < np.cos(np.radians(max_angle_deg)):
            return False
        s = np.arange(self.model.r_m + 0.3, 200.0, 0.5)
        return bool(np.all(self.sdf_ct(p_ct[None] + s[:, None] * d[None]) > 0.0))

    def _build_mesh(self):
        import pyvista as pv
        from skimage.measure import marching_cubes

        h = self.spacing
        m = self.model
        c, r = np.asarray(m.vault_c, float), np.asarray(m.vault_r, float)
        lo = np.minimum(c - r - 15, m.m.min(0) - 15)
        hi = np.maximum(c + r + 15, m.m.max(0) + 15)
        lo[2] = min(lo[2], m.canthus_z - 80)
        xs, ys, zs = (np.arange(lo[a], hi[a], h, dtype=np.float32) for a in range(3))
        X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
        f = m.outer(X.ravel(), Y.ravel(), Z.ravel()).reshape(X.shape)
        v, faces, _n, _ = marching_cubes(f, 0.0, spacing=(h, h, h))
        v = v + np.array([xs[0], ys[0], zs[0]])
        bone = pv.PolyData(v.astype(np.float64), np.hstack([np.full((len(faces), 1), 3), faces]).ravel())
        bone = bone.compute_normals(consistent_normals=True, split_vertices=False)
        rng = np.random.default_rng(7)
        col = np.array([226.0, 214.0, 188.0])[None] * (1 + rng.normal(0, 0.02, (bone.n_points, 1)))
        bone.point_data["rgb"] = np.clip(col, 0, 255).astype(np.uint8)
        parts = [bone]
        for mid, p in zip(self.marker_ids, m.m):
            if mid in self.internal:
                continue
            s = pv.Sphere(radius=m.r_m, center=p, theta_resolution=18, phi_resolution=18)
            s.point_data["rgb"] = np.tile(np.array(self.MARKER_RGB, np.uint8), (s.n_points, 1))
            parts.append(s)
        return pv.merge(parts)


def detect_blue_markers(image: np.ndarray, min_area: int = 3, max_area: int = 400) -> np.ndarray:
    """Centres (n, 2) of blue marker blobs (B - max(R, G) > 50), intensity-weighted, OpenCV pixel convention."""
    import cv2

    img = image.astype(np.int16)
    blue = np.clip(img[..., 0] - np.maximum(img[..., 1], img[..., 2]), 0, 255).astype(np.uint8)
    mask = (blue > 50).astype(np.uint8)
    n, lab, stats, _cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for k in range(1, n):
        if not (min_area <= stats[k, cv2.CC_STAT_AREA] <= max_area):
            continue
        ys, xs = np.nonzero(lab == k)
        w = blue[ys, xs].astype(float)
        out.append([float((xs * w).sum() / w.sum()), float((ys * w).sum() / w.sum())])
    return np.array(out).reshape(-1, 2)
