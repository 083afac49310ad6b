"""Rendered surgical camera images: an INDEPENDENT labelled-image generator for the three inspectors.

Why this exists: the inspectors (:mod:`misen_app.core.inspection`) were tuned on our 2D image generator
(:mod:`misen_app.phantoms.surgical_images`), which is in-sample for them. This module makes the same three
labelled sets another way -- a 3D scene (a curved scalp/bone height field with layered tissue, a cut groove,
a self-retaining retractor, a drilled cylindrical cavity) rendered by VTK (pyvista, off-screen through EGL)
with a perspective camera and a four-quadrant ring light, then a camera model (white balance, vignetting,
defocus, shot/read noise, JPEG). It was written without reading ``surgical_images.py`` nor the inspectors'
internals (only the labelled-set format of :mod:`misen_app.core.inspection.dataset` and the CLI help).

Hand-written parts and why (VTK does the rasterisation, lighting and specular shading):

- the scene content (tissue layer colours by depth, procedural skin/bone/dura textures, blood, bone dust,
  the incision's dark complete line): no library draws surgical anatomy;
- cast shadows: VTK's shadow-map pass does not render through the EGL off-screen path here (tried:
  ``Plotter.enable_shadows`` gives unshadowed images), so each ring-light quadrant's shadows are computed by
  marching towards the quadrant's light through the scene's height raster (tissue + retractor) and baked into
  that quadrant's texture; the scene is rendered once per quadrant and the quadrant images are combined
  (all four = the ring light, top/bottom halves = the directional images of the incision inspector);
- the camera model after rendering (numpy/OpenCV): no library models a surgical video camera's artefacts.

Ground truth comes from the 3D geometry through the same pinhole camera as VTK's (``Camera.project``; a
test checks it against VTK's own composite projection): incision start/end pixels, the burr-hole rim circle
(least-squares circle through the projected rim) and, for a retraction, the true free diameter in mm (largest
circle inside the exposed bone bounded by the wound's walls and the retractor's tines, from a 0.02 mm mask of
the geometry; the free diameter at skin level is kept as ``lip_diameter_mm``).

Difficulty levels (``difficulty`` column):

- 0: camera within 4 deg of the surface normal, even ring light, white balance within 3 %, light blur and
  noise, JPEG quality >= 92, light skin tones, no blood, clear classes (retraction: the opening is drawn for
  a free diameter of 0.6-0.88 or 1.12-1.5 x planned -- the true diameter, computed from the geometry with the
  lips sagging between the tines, lands a few % below that, and ``complete`` is true >= planned; incision:
  strong dark line; burr hole: shallow cortical or cancellous floor vs clean dura).
- 1: tilt up to 10 deg, quadrant intensities +-15 %, white balance +-8 %, exposure +-15 %, blur up to 1.2 px,
  JPEG 85-92, medium skin tones, blood spots, bone dust; classes closer (retraction drawn at 0.80-0.94 /
  1.06-1.3; burr hole: the floor may be in the inner table, a ledge of inner table at the dura's rim).
- 2: tilt up to 18 deg, one quadrant possibly dim, white balance +-15 %, blur up to 2 px, strong noise and
  vignetting, JPEG 70-85, all skin tones (incl. dark), pooled blood, hard cases: a faint / interrupted
  complete line, a marginal cut with a blood streak at its bottom, marker-pen line next to the cut,
  retractor tines not engaged in the wound, near-threshold openings (0.88-0.98 / 1.02-1.15), a drilled
  inner table thin enough to show grey dura through it, blood over part of the dura.

Known flaws (seen in the report images, left after the freeze): no inter-reflection (a shadowed wall keeps
42 % of the light, so narrow deep cuts may look darker than wet tissue does), a saw-tooth rim on some burr
holes (the bone mesh's 0.36 mm vertex steps), a slightly lavender dura, steel more matte than polished steel.

CLI: ``misen phantom rendered incision|retraction|burrhole OUTDIR --n N --seed S [--first K] [--json]``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

GENERATOR = "rendered_surgical"
GENERATOR_VERSION = 1
ACTIONS = ("incision", "retraction", "burrhole")
WIDTH, HEIGHT = 640, 480

# --------------------------------------------------------------------------------------------- colours
# sRGB (0..1) reference colours; textures are sRGB-encoded (VTK shades them as given).
SKIN_TONES = [  # light (pig-like pale pink) ... dark
    (0.90, 0.74, 0.68), (0.86, 0.68, 0.60), (0.80, 0.60, 0.50), (0.70, 0.50, 0.40),
    (0.58, 0.40, 0.31), (0.45, 0.30, 0.22)]
DERMIS = (0.86, 0.60, 0.58)
FAT = (0.90, 0.78, 0.50)
GALEA = (0.84, 0.81, 0.79)
AREOLAR = (0.78, 0.56, 0.55)
PERICRANIUM = (0.86, 0.70, 0.66)
BONE = (0.86, 0.80, 0.69)
DIPLOE = (0.85, 0.70, 0.62)
DURA = (0.55, 0.55, 0.60)
BLOOD = (0.50, 0.05, 0.04)
DARK_LINE = (0.20, 0.07, 0.06)
STEEL = (0.60, 0.61, 0.63)


# ---------------------------------------------------------------------------------------------- camera
@dataclass
class Camera:
    """Pinhole camera looking at ``target`` from ``distance_mm`` along ``direction`` (unit, from target to
    the camera), image up ~ ``up``; ``view_angle_deg`` is the vertical field of view (VTK's convention)."""

    target: np.ndarray
    direction: np.ndarray
    up: np.ndarray
    distance_mm: float
    view_angle_deg: float
    width: int = WIDTH
    height: int = HEIGHT

    @property
    def position(self) -> np.ndarray:
        return self.target + self.distance_mm * self.direction

    def frame(self):
        """(right, up, back) unit vectors of the camera in the world."""
        back = self.direction / np.linalg.norm(self.direction)
        up = self.up - np.dot(self.up, back) * back
        up /= np.linalg.norm(up)
        right = np.cross(up, back)
        return right, up, back

    @property
    def focal_px(self) -> float:
        return (self.height / 2.0) / math.tan(math.radians(self.view_angle_deg) / 2.0)

    def project(self, pts) -> np.ndarray:
        """World points (N, 3) -> pixels (N, 2), x right / y down, pixel centres at integers."""
        p = np.atleast_2d(np.asarray(pts, float)) - self.position
        r, u, b = self.frame()
        xc, yc, zc = p @ r, p @ u, -(p @ b)
        f = self.focal_px
        return np.stack([self.width / 2.0 - 0.5 + f * xc / zc, self.height / 2.0 - 0.5 - f * yc / zc], axis=1)

    def mm_per_px_at(self, point) -> float:
        """Image scale at a world point (for a surface facing the camera)."""
        d = float(-(np.asarray(point, float) - self.position) @ self.frame()[2])
        return d / self.focal_px

    def light_positions(self, ring_radius_mm: float = 40.0, per_quadrant: int = 3):
        """World positions of the ring's LEDs grouped by quadrant: tr, tl, bl, br (image top = camera up)."""
        r, u, _ = self.frame()
        out = {}
        for q, name in enumerate(("tr", "tl", "bl", "br")):
            angs = [math.radians(q * 90 + (k + 0.5) * 90 / per_quadrant) for k in range(per_quadrant)]
            out[name] = [self.position + ring_radius_mm * (math.cos(a) * r + math.sin(a) * u) for a in angs]
        return out


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k


def make_camera(rng, level: int, field_mm: float, target=(0.0, 0.0, 0.0)) -> Camera:
    tilt = math.radians(rng.uniform(0, (4, 10, 18)[level]))
    az = rng.uniform(0, 2 * math.pi)
    d = _rot((math.cos(az), math.sin(az), 0.0), tilt) @ np.array([0.0, 0.0, 1.0])
    roll = rng.uniform(-math.pi, math.pi) if level > 0 else rng.uniform(-0.3, 0.3)
    up = _rot(d, roll) @ np.array([0.0, 1.0, 0.0])
    dist = rng.uniform(120, 200)
    va = math.degrees(2 * math.atan(field_mm * HEIGHT / WIDTH / 2 / dist))
    return Camera(np.asarray(target, float), d, up, dist, va)


# ----------------------------------------------------------------------------------------- textures
def _noise(rng, shape, scale_px: float, octaves: int = 4, persistence: float = 0.5) -> np.ndarray:
    """Fractal value noise in [-1, 1] (sum of upsampled random grids)."""
    import cv2

    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total, s = 1.0, 0.0, scale_px
    for _ in range(octaves):
        gh, gw = max(2, int(h / s) + 2), max(2, int(w / s) + 2)
        g = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
        s = max(1.0, s / 2.0)
    return np.clip(out / total * 1.6, -1, 1)


def _mix(a, b, t):
    t = np.clip(t, 0, 1)[..., None]
    return a * (1 - t) + b * t


def _col(c, shape):
    return np.broadcast_to(np.asarray(c, np.float32), tuple(shape) + (3,)).copy()


# ------------------------------------------------------------------------------------------ scene
@dataclass
class Surface:
    """A textured surface given at texture resolution: world X, Y, Z (ni, nj) and sRGB albedo (ni, nj, 3)."""

    X: np.ndarray
    Y: np.ndarray
    Z: np.ndarray
    albedo: np.ndarray
    specular: float = 0.15
    specular_power: float = 12.0
    step: int = 2            # mesh vertex every ``step`` texels
    offset_in: np.ndarray | None = None  # (ni, nj, 3) shadow-ray start offset (walls)


@dataclass
class Capsule:
    a: np.ndarray
    b: np.ndarray
    r: float


@dataclass
class Scene:
    surfaces: list
    steel: list = field(default_factory=list)     # Capsules
    steel_boxes: list = field(default_factory=list)  # (centre, size, rotation_deg_about_z)
    steel_specular: float = 0.7
    steel_power: float = 25.0
    steel_colour: tuple = STEEL
    raster: tuple | None = None  # (x0, y0, res, H) height raster for shadows (tissue + steel)


def _capsule_raster_height(caps, x0, y0, res, shape):
    """Top height of steel capsules on a raster (NaN where none)."""
    H = np.full(shape, -np.inf, np.float32)
    for c in caps:
        lo = np.minimum(c.a, c.b) - c.r
        hi = np.maximum(c.a, c.b) + c.r
        j0, j1 = max(0, int((lo[0] - x0) / res)), min(shape[1], int((hi[0] - x0) / res) + 2)
        i0, i1 = max(0, int((lo[1] - y0) / res)), min(shape[0], int((hi[1] - y0) / res) + 2)
        if j1 <= j0 or i1 <= i0:
            continue
        xs = x0 + res * np.arange(j0, j1)
        ys = y0 + res * np.arange(i0, i1)
        X, Y = np.meshgrid(xs, ys)
        ab = c.b[:2] - c.a[:2]
        L2 = float(ab @ ab) or 1e-9
        t = np.clip(((X - c.a[0]) * ab[0] + (Y - c.a[1]) * ab[1]) / L2, 0, 1)
        px, py = c.a[0] + t * ab[0], c.a[1] + t * ab[1]
        d2 = (X - px) ** 2 + (Y - py) ** 2
        zc = c.a[2] + t * (c.b[2] - c.a[2])
        h = np.where(d2 < c.r ** 2, zc + np.sqrt(np.maximum(c.r ** 2 - d2, 0)), -np.inf)
        H[i0:i1, j0:j1] = np.maximum(H[i0:i1, j0:j1], h)
    return H


def _shadow(raster, P, light_pos, max_h):
    """1 where points P (N, 3) see ``light_pos`` over the height raster, else 0 (height-field ray march)."""
    x0, y0, res, H = raster
    d = light_pos[None, :] - P
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lit = np.ones(len(P), bool)
    dz = np.maximum(d[:, 2], 1e-3)
    horiz = np.hypot(d[:, 0], d[:, 1]) / dz          # horizontal mm per mm of rise
    need = (max_h - P[:, 2]) > 0.02
    idx = np.nonzero(need)[0]
    if len(idx) == 0:
        return lit.astype(np.float32)
    Pn, dn = P[idx], d[idx]
    rise_max = max_h - Pn[:, 2]
    step = res * 1.2
    n_steps = int(np.ceil(np.max(rise_max * np.maximum(horiz[idx], 1e-6)) / step)) + 1
    n_steps = min(n_steps, 400)
    blocked = np.zeros(len(idx), bool)
    ts = step / np.maximum(np.hypot(dn[:, 0], dn[:, 1]), 1e-6)  # ray parameter per horizontal step
    ts = np.minimum(ts, 0.5)
    for k in range(1, n_steps + 1):
        t = ts * k
        q = Pn + dn * t[:, None]
        j = np.clip(((q[:, 0] - x0) / res).astype(np.int64), 0, H.shape[1] - 1)
        i = np.clip(((q[:, 1] - y0) / res).astype(np.int64), 0, H.shape[0] - 1)
        blocked |= H[i, j] > q[:, 2] + 0.03
        if np.all(blocked | (q[:, 2] > max_h)):
            break
    lit[idx] = ~blocked
    return lit.astype(np.float32)


def _surface_polydata(s: Surface):
    import pyvista as pv

    k = s.step
    X, Y, Z = s.X[::k, ::k], s.Y[::k, ::k], s.Z[::k, ::k]
    ni, nj = X.shape
    g = pv.StructuredGrid(X, Y, Z)
    # StructuredGrid(X, Y, Z) orders points with the first array axis fastest (Fortran order)
    ii, jj = np.meshgrid(np.arange(ni), np.arange(nj), indexing="ij")
    u = (jj.ravel(order="F") * k + 0.5) / s.X.shape[1]
    v = (ii.ravel(order="F") * k + 0.5) / s.X.shape[0]
    g.point_data["tc"] = np.c_[u, v].astype(np.float32)
    poly = g.extract_surface(algorithm="dataset_surface") if "algorithm" in _extract_kw() else g.extract_surface()
    poly.active_texture_coordinates = np.asarray(poly.point_data["tc"])
    return poly.compute_normals(auto_orient_normals=True, split_vertices=False)


_EXTRACT_KW = None


def _extract_kw():
    global _EXTRACT_KW
    if _EXTRACT_KW is None:
        import inspect

        import pyvista as pv

        try:
            _EXTRACT_KW = set(inspect.signature(pv.StructuredGrid.extract_surface).parameters)
        except (TypeError, ValueError):
            _EXTRACT_KW = set()
    return _EXTRACT_KW


def _to_texture(img):
    import pyvista as pv

    a = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    # pyvista treats array row 0 as the top of the image (v = 1): flip so that row i sits at v ~ i / ni
    return pv.Texture(np.ascontiguousarray(a[::-1]))


def render_groups(scene: Scene, cam: Camera, gains=None, groups=None, ambient: float = 0.18):
    """Render the scene once per group of ring-light quadrants (default: all four; the incision's
    directional images use {"top": ("tr", "tl"), "bottom": ("bl", "br")}) with the group's shadows baked
    into the textures (mean over its quadrants, each quadrant's LEDs seen as one light for the shadow
    march on a half-resolution raster). Returns float sRGB images keyed by group."""
    import cv2
    import pyvista as pv

    gains = gains or {"tr": 1.0, "tl": 1.0, "bl": 1.0, "br": 1.0}
    groups = groups or {"all": ("tr", "tl", "bl", "br")}
    lights = cam.light_positions()
    pl = _plotter(cam.width, cam.height)
    actors = []
    for s in scene.surfaces:
        act = pl.add_mesh(_surface_polydata(s), texture=_to_texture(s.albedo), smooth_shading=True,
                          ambient=ambient * _K, diffuse=(1.0 - ambient) * _K, specular=s.specular,
                          specular_power=s.specular_power)
        actors.append(act)
    steel = dict(color=scene.steel_colour, smooth_shading=True, ambient=0.15 * _K, diffuse=0.7 * _K,
                 specular=scene.steel_specular, specular_power=scene.steel_power)
    parts = []
    for c in scene.steel:
        L = float(np.linalg.norm(c.b - c.a))
        if L < 1e-6:
            continue
        parts.append(pv.Cylinder(center=(c.a + c.b) / 2, direction=c.b - c.a, radius=c.r, height=L,
                                 resolution=20, capping=False).triangulate())
        parts.extend(pv.Sphere(radius=c.r, center=e, theta_resolution=14, phi_resolution=10) for e in (c.a, c.b))
    if parts:
        pl.add_mesh(pv.merge(parts), **steel)
    c = pl.camera
    c.position = tuple(cam.position)
    c.focal_point = tuple(cam.target)
    c.up = tuple(cam.frame()[1])
    c.view_angle = cam.view_angle_deg
    c.clipping_range = (cam.distance_mm * 0.5, cam.distance_mm * 1.6)
    max_h = float(np.nanmax(scene.raster[3])) + 0.05 if scene.raster is not None else 0.0
    shadows = {}
    if scene.raster is not None:
        x0, y0, res, H = scene.raster
        coarse = (x0 - res / 2, y0 - res / 2, res * 2, _maxpool2(H))
        for q in {q for g in groups.values() for q in g}:
            centre = np.mean(lights[q], axis=0)
            per = []
            for s in scene.surfaces:
                P = np.stack([s.X[::2, ::2].ravel(), s.Y[::2, ::2].ravel(), s.Z[::2, ::2].ravel()], axis=1)
                if s.offset_in is not None:
                    P = P + s.offset_in[::2, ::2].reshape(-1, 3)
                sh = _shadow(coarse, P, centre, max_h).reshape(s.X[::2, ::2].shape)
                sh = cv2.resize(sh, (s.X.shape[1], s.X.shape[0]), interpolation=cv2.INTER_LINEAR)
                per.append(cv2.GaussianBlur(sh, (0, 0), 1.0))
            shadows[q] = per
    out = {}
    for gname, qs in groups.items():
        pl.remove_all_lights()
        for q in qs:
            for p in lights[q]:
                pl.add_light(pv.Light(position=tuple(p), focal_point=tuple(cam.target), positional=True,
                                      cone_angle=80, intensity=gains[q] * 0.78 / _K / (len(lights[q]) * len(qs))))
        for k, (s, act) in enumerate(zip(scene.surfaces, actors)):
            if shadows:
                sh = np.mean([shadows[q][k] for q in qs], axis=0)
                act.texture = _to_texture(s.albedo * (0.42 + 0.58 * sh)[..., None])
        img = _grab(pl, cam.width, cam.height)
        out[gname] = img[..., :3].astype(np.float32) / 255.0
    pl.clear_actors()
    pl.remove_all_lights()
    return out


_PLOTTERS: dict = {}
_K = 0.4  # material coefficients x _K, lights / _K: same diffuse, specular can exceed the diffuse light


def _grab(pl, width, height):
    """Render once and read the frame buffer (row 0 = image top)."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

    rw = pl.ren_win
    rw.Render()
    w2i = vtkWindowToImageFilter()
    w2i.SetInput(rw)
    w2i.ReadFrontBufferOff()
    w2i.Update()
    im = w2i.GetOutput()
    w, h, _ = im.GetDimensions()
    arr = vtk_to_numpy(im.GetPointData().GetScalars()).reshape(h, w, -1)[::-1]
    return np.ascontiguousarray(arr)


def _plotter(width, height):
    """One off-screen plotter per image size, reused (a new render window recompiles every shader)."""
    import pyvista as pv

    pl = _PLOTTERS.get((width, height))
    if pl is None:
        pl = pv.Plotter(off_screen=True, window_size=(width, height), lighting=None)
        pl.set_background((0.05, 0.05, 0.05))
        _PLOTTERS[(width, height)] = pl
    pl.clear_actors()
    pl.remove_all_lights()
    return pl


def _maxpool2(H):
    h, w = (H.shape[0] // 2) * 2, (H.shape[1] // 2) * 2
    return H[:h, :w].reshape(h // 2, 2, w // 2, 2).max(axis=(1, 3))


# ------------------------------------------------------------------------------------ camera artefacts
@dataclass
class Artefacts:
    wb: np.ndarray
    exposure: float
    blur_px: float
    read_noise: float
    shot_noise: float
    vignette: float
    jpeg_quality: int
    gamma: float


def draw_artefacts(rng, level: int) -> Artefacts:
    wbe = (0.03, 0.08, 0.15)[level]
    wb = np.array([1 + rng.uniform(-wbe, wbe), 1.0, 1 + rng.uniform(-wbe, wbe)]) * (1 + rng.uniform(-wbe, wbe) / 3)
    return Artefacts(wb=wb, exposure=float(1 + rng.uniform(-1, 1) * (0.05, 0.15, 0.25)[level]),
                     blur_px=float(rng.uniform(*((0.3, 0.6), (0.5, 1.2), (0.8, 2.0))[level])),
                     read_noise=float(rng.uniform(*((0.003, 0.006), (0.006, 0.012), (0.010, 0.022))[level])),
                     shot_noise=float(rng.uniform(*((0.004, 0.008), (0.008, 0.016), (0.014, 0.028))[level])),
                     vignette=float(rng.uniform(*((0.05, 0.12), (0.1, 0.22), (0.18, 0.35))[level])),
                     jpeg_quality=int(rng.integers(*((92, 96), (85, 93), (70, 86))[level])),
                     gamma=float(rng.uniform(0.95, 1.05) if level else 1.0))


def camera_image(img, art: Artefacts, rng, exposure_extra: float = 1.0) -> np.ndarray:
    """Float sRGB render -> uint8 BGR camera frame (white balance, vignetting, blur, noise, JPEG)."""
    import cv2

    h, w = img.shape[:2]
    lin = np.clip(img, 0, 1) ** 2.2
    yy, xx = np.mgrid[0:h, 0:w]
    rr = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    lin = lin * (1 - art.vignette * rr)[..., None] * (art.exposure * exposure_extra)
    lin = lin * art.wb[None, None, :]
    if art.blur_px > 0.05:
        lin = cv2.GaussianBlur(lin.astype(np.float32), (0, 0), art.blur_px)
    noise = rng.normal(0, 1, lin.shape) * np.sqrt(art.read_noise ** 2 + art.shot_noise ** 2 * np.clip(lin, 0, None))
    lin = np.clip(lin + noise, 0, 1)
    out = lin ** (1 / 2.2 * art.gamma)
    bgr = (np.clip(out, 0, 1)[..., ::-1] * 255 + 0.5).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, art.jpeg_quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


# ------------------------------------------------------------------------------------- tissue content
def skin_albedo(rng, shape, res, level):
    """Procedural scalp skin (shaved): tone, mottling, pores, stubble, small vessels."""
    ntones = (2, 4, 6)[level]
    t = rng.uniform(0, ntones - 1)
    i0 = int(t)
    base = np.array(SKIN_TONES[i0]) * (1 - (t - i0)) + np.array(SKIN_TONES[min(i0 + 1, 5)]) * (t - i0)
    A = _col(base, shape)
    low = _noise(rng, shape, 8.0 / res, 4)
    red = _noise(rng, shape, 3.0 / res, 3)
    A *= (1 + 0.04 * low)[..., None]
    A[..., 0] *= 1 + 0.03 * red
    A[..., 1] *= 1 - 0.03 * red
    fine = _noise(rng, shape, 0.25 / res, 2)
    A *= (1 + 0.04 * fine)[..., None]
    import cv2

    n = int(shape[0] * shape[1] * res * res * rng.uniform(0.8, 2.5))  # shaved follicles per mm^2
    dark = np.zeros(shape, np.float32)
    dark[rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)] = rng.uniform(0.3, 1.0, n)
    dark = cv2.GaussianBlur(dark, (0, 0), max(0.6, 0.05 / res))
    dark = dark / max(float(dark.max()), 1e-6)
    A *= (1 - dark * rng.uniform(0.2, 0.45))[..., None]
    spots = np.clip((_noise(rng, shape, 1.2 / res, 2) - 0.72) * 3, 0, 1)  # freckles / small naevi
    A *= (1 - 0.12 * spots)[..., None]
    A = np.clip(A, 0, 1)
    return A


def _layer_colour(depth, T, rng_fields):
    """Tissue colour at ``depth`` (mm below the skin surface) through a scalp of thickness T."""
    d = depth
    lob, vess = rng_fields
    fat = _col(FAT, d.shape) * (1 + 0.08 * lob)[..., None]
    fat = _mix(fat, _col((0.75, 0.35, 0.28), d.shape), np.clip(vess, 0, 1) * 0.6)
    c = _col(DERMIS, d.shape)
    c = _mix(c, fat, (d - 1.6) / 0.4)
    c = _mix(c, _col(GALEA, d.shape), (d - (T - 2.2)) / 0.3)
    c = _mix(c, _col(AREOLAR, d.shape), (d - (T - 1.4)) / 0.3)
    c = _mix(c, _col(PERICRANIUM, d.shape), (d - (T - 0.5)) / 0.2)
    c = _mix(c, _col(BONE, d.shape), (d - T + 0.05) / 0.1)
    return c


def _blood_blobs(rng, shape, res, n, size_mm, mask=None):
    """A blood-coverage map in [0, 1]: ``n`` irregular soft-edged smears of ~``size_mm`` (inside ``mask``)."""
    m = np.zeros(shape, np.float32)
    if n <= 0:
        return m
    cand = np.argwhere(mask) if mask is not None else None
    rough = _noise(rng, shape, 0.5 / res, 3)
    for _ in range(n):
        if cand is not None and len(cand):
            i, j = cand[rng.integers(len(cand))]
        else:
            i, j = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        r = max(2.0, rng.uniform(0.4, 1.0) * size_mm / res)
        e = rng.uniform(0.35, 1.0)
        a = rng.uniform(0, math.pi)
        h = int(2.5 * r)
        i0, i1, j0, j1 = max(0, i - h), min(shape[0], i + h), max(0, j - h), min(shape[1], j + h)
        if i1 <= i0 or j1 <= j0:
            continue
        yy, xx = np.mgrid[i0:i1, j0:j1]
        du, dv = (xx - j) * math.cos(a) + (yy - i) * math.sin(a), -(xx - j) * math.sin(a) + (yy - i) * math.cos(a)
        env = np.exp(-((du / r) ** 2 + (dv / (r * e)) ** 2))
        m[i0:i1, j0:j1] = np.maximum(m[i0:i1, j0:j1], env)
    cov = np.clip((m * 1.6 - 0.55 + 0.45 * rough) * 2.5, 0, 1)
    return cov * (mask if mask is not None else 1)


def _apply_blood(A, cover, rng, dark=0.0):
    """Blood over ``A``: dark clotted red where thick, brighter and translucent at the edges."""
    shp = A.shape[:2]
    thick = np.clip(cover, 0, 1) ** 1.5
    fresh = _col(np.array((0.62, 0.10, 0.07)) * rng.uniform(0.85, 1.1), shp)
    clot = _col(np.array((0.32, 0.03, 0.03)) * rng.uniform(0.8, 1.2) * (1 - dark), shp)
    col = _mix(fresh, clot, thick * rng.uniform(0.5, 1.0))
    return _mix(A, col, cover * rng.uniform(0.7, 0.92))


def _grid(extent, res):
    n = int(round(2 * extent / res))
    xs = -extent + res * (np.arange(n) + 0.5)
    X, Y = np.meshgrid(xs, xs)
    return X.astype(np.float32), Y.astype(np.float32)


def _dome(X, Y, R, centre=(0.0, 0.0)):
    r2 = (X - centre[0]) ** 2 + (Y - centre[1]) ** 2
    return (np.sqrt(np.maximum(R * R - r2, 0)) - R).astype(np.float32)


# ----------------------------------------------------------------------------------------- incision
@dataclass
class Sample:
    images: dict            # key -> uint8 BGR
    row: dict               # labels.csv columns (without file names)
    truth: dict = field(default_factory=dict)


def _incision_geometry(rng, level, subtype, T):
    L = rng.uniform(24, 34)
    if subtype == "superficial":
        D, G = rng.uniform(0.4, 1.4), rng.uniform(0.15, 0.6)
    elif subtype == "marginal":
        D, G = rng.uniform(2.0, T - 0.7), rng.uniform(0.9, 3.0)
    else:
        D, G = T, rng.uniform(1.4, 4.0)
    bend = rng.uniform(-1, 1) * (0.3, 0.8, 1.5)[level]
    return L, D, G, bend


def incision_sample(seed: int, index: int, level: int | None = None, subtype: str | None = None,
                    res: float = 0.12) -> Sample:
    import cv2

    rng = np.random.default_rng([seed, index, 11])
    level = int(index % 3) if level is None else level
    if subtype is None:  # half complete per level; the incomplete ones 70 % marginal, 30 % superficial
        r = rng.uniform()
        subtype = "complete" if (index // 3 + seed) % 2 == 0 else ("marginal" if r < 0.7 else "superficial")
    T = rng.uniform(5.0, 7.0)
    Rh = rng.uniform(75, 100)
    L, D, G, bend = _incision_geometry(rng, level, subtype, T)
    theta = math.radians(rng.uniform(-1, 1) * (15, 35, 90)[level])
    field_mm = L * rng.uniform(1.45, 1.8)
    ext = field_mm * 0.78
    X, Y = _grid(ext, res)
    cu, su = math.cos(theta), math.sin(theta)
    U = X * cu + Y * su
    V = -X * su + Y * cu
    V = V - bend * (1 - (2 * U / L) ** 2).clip(0) * 1.0  # slightly curved cut
    env = np.clip(1 - (2 * U / L) ** 2, 0, 1)
    hw = G / 2 * env ** 0.5 + 1e-4
    dpt = D * np.clip(env, 0, 1) ** 0.25 * (env > 0)
    rel = np.abs(V) / hw
    inside = rel < 1
    groove = -dpt * np.clip(1 - rel ** 2, 0, 1) ** 0.35
    lip = 0.12 * G / 3 * np.exp(-((np.abs(V) - hw) / 0.8) ** 2) * (env > 0) * (~inside)
    Z0 = _dome(X, Y, Rh)
    Z = Z0 + np.where(inside, groove, lip).astype(np.float32)
    # skin pulled apart: the skin material at v' = v - sign(v) * hw * falloff is now at v
    skin = skin_albedo(rng, X.shape, res, level)
    lam = rng.uniform(2.5, 5.0)
    shift = np.sign(V) * hw * np.exp(-np.clip(np.abs(V) - hw, 0, None) / lam) * (env > 0)
    mapx = ((X + shift * su) - (-ext)) / res - 0.5
    mapy = ((Y - shift * cu) - (-ext)) / res - 0.5
    after = cv2.remap(skin, mapx.astype(np.float32), mapy.astype(np.float32), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REFLECT)
    # marker-pen line parallel to the cut (level 2, sometimes)
    marker = None
    if level == 2 and rng.uniform() < 0.3:
        off = rng.choice([-1, 1]) * rng.uniform(1.5, 3.0)
        mk = np.exp(-((V - off) / 0.25) ** 2) * (np.abs(U) < L / 2 + 2) * (0.5 + 0.5 * (_noise(rng, X.shape, 1.5 / res, 2) > -0.3))
        marker = np.clip(mk, 0, 1).astype(np.float32)
        purple = _col((0.35, 0.22, 0.45), X.shape)
        skin = _mix(skin, purple, marker * 0.7)
        after = _mix(after, purple, (cv2.remap(marker, mapx.astype(np.float32), mapy.astype(np.float32),
                                               cv2.INTER_LINEAR)) * 0.7)
    depth = np.clip(Z0 - Z, 0, None)
    lob = _noise(rng, X.shape, 0.5 / res, 2)
    vess = (_noise(rng, X.shape, 0.3 / res, 2) - 0.55) * 4
    wound = _layer_colour(depth, T, (lob, vess))
    A = _mix(after, wound, np.clip((1 - rel) * 6, 0, 1) * (env > 0))
    # the cut surfaces bleed a little (ooze) in a living patient
    ooze = (_noise(rng, X.shape, 0.8 / res, 3) + 1) / 2 * inside * (0.15, 0.3, 0.45)[level]
    A = _mix(A, _col(BLOOD, X.shape), ooze)
    truth = {"subtype": subtype, "depth_mm": D, "gape_mm": G, "length_mm": L, "scalp_mm": T}
    if subtype == "complete":
        wl = rng.uniform(0.15, 0.4)
        strength = (rng.uniform(0.8, 1.0), rng.uniform(0.55, 0.9), rng.uniform(0.3, 0.75))[level]
        line = np.exp(-(V / wl) ** 2) * (np.abs(U) < L * rng.uniform(0.42, 0.47))
        if level == 2:
            gaps = _noise(rng, X.shape, 3.0 / res, 2)
            line = line * np.where(gaps > rng.uniform(0.3, 0.6), 0.25, 1.0)
        A = _mix(A, _col(DARK_LINE, X.shape), line * strength)
        truth["line_strength"] = strength
    elif subtype == "marginal" and level == 2 and rng.uniform() < 0.5:
        frac = rng.uniform(0.3, 0.6)
        u0 = rng.uniform(-L / 2 * (1 - frac), L / 2 * (1 - frac))
        streak = np.exp(-(V / rng.uniform(0.2, 0.5)) ** 2) * (np.abs(U - u0) < frac * L / 2)
        streak = streak * (0.6 + 0.4 * (_noise(rng, X.shape, 1.0 / res, 2) > -0.2))
        A = _mix(A, _col((0.33, 0.05, 0.04), X.shape), streak * 0.8)
        truth["blood_streak_fraction"] = frac
    if level >= 1:
        nb = int(rng.integers(0, (1, 3, 6)[level]))
        near = (np.abs(V) < 4) & (np.abs(U) < L / 2 + 2)
        A = _apply_blood(A, _blood_blobs(rng, X.shape, res, nb, rng.uniform(0.6, 1.8), near), rng)
    # the scene
    surf_after = Surface(X, Y, Z, np.clip(A, 0, 1), specular=0.18, specular_power=14)
    surf_before = Surface(X, Y, Z0, np.clip(skin, 0, 1), specular=0.15, specular_power=12)
    cam = make_camera(rng, level, field_mm, target=(0.0, 0.0, 0.0))
    raster_after = (float(X[0, 0]), float(Y[0, 0]), res, Z)
    raster_before = (float(X[0, 0]), float(Y[0, 0]), res, Z0)
    gains = _quadrant_gains(rng, level)
    art = draw_artefacts(rng, level)
    q_after = render_groups(Scene([surf_after], raster=raster_after), cam, gains,
                            {"top": ("tr", "tl"), "bottom": ("bl", "br")})
    jit = (0.0, 0.03, 0.08)[level]
    cam_b = Camera(cam.target + rng.normal(0, jit, 3) * np.array([1, 1, 0]), cam.direction, cam.up,
                   cam.distance_mm, cam.view_angle_deg)
    all_before = render_groups(Scene([surf_before], raster=raster_before), cam_b, gains)["all"]
    top, bottom = q_after["top"], q_after["bottom"]
    all_after = (top + bottom) / 2
    ex = 1 + rng.uniform(-1, 1) * (0.01, 0.03, 0.05)[level]
    images = {"image": camera_image(all_after, art, rng), "before": camera_image(all_before, art, rng, ex),
              "lit_top": camera_image(top, art, rng, 1.0), "lit_bottom": camera_image(bottom, art, rng, 1.0)}
    ends = []
    for s in (-L / 2, L / 2):
        x, y = s * cu, s * su
        ends.append((x, y, float(_dome(np.array([x]), np.array([y]), Rh)[0])))
    px = cam.project(np.array(ends))
    row = {"action": "incision", "complete": int(subtype == "complete"), "difficulty": level,
           "start_x": round(float(px[0, 0]), 2), "start_y": round(float(px[0, 1]), 2),
           "end_x": round(float(px[1, 0]), 2), "end_y": round(float(px[1, 1]), 2), "subtype": subtype}
    truth.update({"mm_per_px": cam.mm_per_px_at((0, 0, 0))})
    return Sample(images, row, truth)


def _quadrant_gains(rng, level):
    g = {q: 1.0 + rng.uniform(-1, 1) * (0.02, 0.15, 0.2)[level] for q in ("tr", "tl", "bl", "br")}
    if level == 2 and rng.uniform() < 0.35:
        g[("tr", "tl", "bl", "br")[rng.integers(4)]] *= rng.uniform(0.4, 0.8)
    return g


# ---------------------------------------------------------------------------------------- retraction
@dataclass
class Retractor:
    caps: list
    boxes: list
    tine_tips: list   # (u, v) of the tines' lowest points (local frame)


def _free_diameter(mask, res):
    from scipy import ndimage

    if not mask.any():
        return 0.0, (0, 0)
    dt = ndimage.distance_transform_edt(mask) * res
    i, j = np.unravel_index(np.argmax(dt), dt.shape)
    return float(2 * dt[i, j]), (int(i), int(j))


def _wound_open_half(U, L, A, ub, tines=(), s_p=5.0, sag=0.0):
    """Half-width of the retracted opening at the bone along the incision coordinate U: held at A/2 by the
    tines (at ``tines``, spacing ``s_p``), the lip sagging inwards by up to ``sag`` mm between them, tapering
    elliptically beyond the rakes to the ends of the cut (L)."""
    au = np.abs(U)
    tail = np.clip(1 - ((au - ub) / max(L / 2 - ub, 1e-3)) ** 2, 0, 1)
    half = np.where(au <= ub, A / 2, A / 2 * np.sqrt(tail))
    if len(tines) and sag > 0:
        d = np.min(np.abs(U[..., None] - np.asarray(tines)[None, ...]), axis=-1) if U.ndim else 0.0
        between = np.clip(d / (s_p / 2), 0, 1)
        outer = np.clip((au - max(np.abs(tines))) / max(s_p, 1e-3), 0, 1)
        half = half - sag * (np.sin(between * math.pi / 2) ** 2) * (1 - outer) * (au <= ub + s_p)
    return np.maximum(half, 0)


def retraction_scene(rng, level, planned, target_ratio, engaged=True, res=0.12):
    """The retracted wound: returns (surfaces, retractor capsules, raster, truth dict, field_mm, frame fn)."""
    T = rng.uniform(5.0, 7.0)
    Rh = rng.uniform(75, 100)
    L = rng.uniform(28, 36)
    s_p = float(rng.choice([4.0, 4.5, 5.0, 5.5, 6.0]))
    n_t = int(rng.choice([3, 4]))
    tine_r = rng.uniform(0.35, 0.5)
    t_in = rng.uniform(0.2, 0.8)           # how far the tines stand into the opening
    run = rng.uniform(0.6, 1.3)            # horizontal run of the wound wall (skin lip -> bone)
    ub = (n_t - 1) * s_p / 2 + rng.uniform(1.0, 3.0)
    target = target_ratio * planned
    A = target + 2 * (t_in + tine_r * 0.3) if engaged else target
    theta = math.radians(rng.uniform(-1, 1) * (20, 45, 90)[level])
    field_mm = max(A + 22, L * 1.05) * rng.uniform(1.05, 1.25)
    ext = field_mm * 0.8
    X, Y = _grid(ext, res)
    cu, su = math.cos(theta), math.sin(theta)
    U = X * cu + Y * su
    V = -X * su + Y * cu
    us_t = [(k - (n_t - 1) / 2) * s_p for k in range(n_t)]
    sag = rng.uniform(0.2, 0.8)
    half = _wound_open_half(U, L, A, ub, us_t, s_p, sag)
    av = np.abs(V)
    # wall profile: bone (z=-T) for |v| < half, rising to skin over ``run`` (smooth), with a rounded lip
    tw = np.clip((av - half) / run, 0, 1)
    wall = 3 * tw ** 2 - 2 * tw ** 3
    open_any = half > 1e-3
    Z0 = _dome(X, Y, Rh)
    Zb = Z0 - T
    Z = np.where(open_any, Zb + T * wall, Z0).astype(np.float32)
    lip = 0.25 * np.exp(-((av - half - run - 0.5) / 0.7) ** 2) * open_any
    Z = Z + lip.astype(np.float32)
    depth = np.clip(Z0 - Z, 0, None)
    skin = skin_albedo(rng, X.shape, res, level)
    lob = _noise(rng, X.shape, 0.5 / res, 2)
    vess = (_noise(rng, X.shape, 0.3 / res, 2) - 0.55) * 4
    wound = _layer_colour(depth, T, (lob, vess))
    # the cut walls are bloody and moist
    wallmask = (depth > 0.05) & (depth < T - 0.05)
    wound = _mix(wound, _col((0.62, 0.18, 0.14), X.shape), wallmask * rng.uniform(0.25, 0.55)
                 * (0.6 + 0.4 * (_noise(rng, X.shape, 0.6 / res, 2) + 1) / 2))
    # bone floor: cortical with pericranium remnants and small vessels
    floor = (depth >= T - 0.06)
    bone = _col(BONE, X.shape) * (1 + 0.05 * _noise(rng, X.shape, 1.0 / res, 3))[..., None]
    peri = np.clip((_noise(rng, X.shape, 1.5 / res, 3) - rng.uniform(0.1, 0.5)) * 3, 0, 1)
    bone = _mix(bone, _col(PERICRANIUM, X.shape) * 0.92, peri * 0.45)
    bone = _mix(bone, _col((0.70, 0.35, 0.30), X.shape), (_noise(rng, X.shape, 2.5 / res, 3) + 1) / 2
                * rng.uniform(0.2, (0.4, 0.55, 0.7)[level]))  # blood film over the exposed bone
    wound = np.where(floor[..., None], bone, wound)
    A_img = _mix(skin, wound, np.clip(depth / 0.15, 0, 1))
    nb = int(rng.integers(*((0, 2), (1, 4), (2, 7))[level]))
    A_img = _apply_blood(A_img, _blood_blobs(rng, X.shape, res, nb, rng.uniform(0.8, 2.5),
                                             (av < half + run + 1.5) & open_any), rng)
    # the retractor: two rakes parallel to the cut with n_t tines hooked over the lips
    caps, tips = [], []
    bar_r = rng.uniform(0.9, 1.3)
    for side in (-1, 1):
        v_lip = side * (A / 2 + run)
        if engaged:
            v_bar = side * (A / 2 + run + rng.uniform(1.0, 2.0) + bar_r)
        else:  # spread wider than the wound: tines sit on the skin beyond the lip
            v_bar = side * (A / 2 + run + rng.uniform(3.0, 5.0) + bar_r)
        zb = 2.5 + bar_r
        us = [(k - (n_t - 1) / 2) * s_p for k in range(n_t)]

        def w(u, v, z):
            return np.array([u * cu - v * su, u * su + v * cu, z + float(_dome(np.array([u * cu - v * su]),
                                                                               np.array([u * su + v * cu]), Rh)[0])])
        caps.append(Capsule(w(us[0] - 1.5, v_bar, zb), w(us[-1] + 1.5, v_bar, zb), bar_r))
        for u in us:
            if engaged:
                v_tip = side * (A / 2 - t_in)
                pts = [w(u, v_bar, zb), w(u, v_lip + side * 0.3, 1.2), w(u, side * (A / 2 + 0.2), -T * 0.45),
                       w(u, v_tip, -T + 0.4)]
            else:
                v_tip = side * (A / 2 + run + rng.uniform(0.3, 1.0))
                pts = [w(u, v_bar, zb), w(u, (v_tip + v_bar) / 2, 1.2), w(u, v_tip, 0.35)]
            for a, b in zip(pts[:-1], pts[1:]):
                caps.append(Capsule(a, b, tine_r))
            tips.append((u, v_tip))
        # arm from the rake's end towards the ratchet outside the field
        ue = us[-1] + 1.5
        caps.append(Capsule(w(ue, v_bar, zb), w(ue + 14, v_bar * 0.5 + side * 2.5, zb + 3), bar_r * 1.2))
        caps.append(Capsule(w(ue + 14, v_bar * 0.5 + side * 2.5, zb + 3), w(ue + 40, side * 3.0, zb + 6),
                            bar_r * 1.3))
    # truth: free region at the bone (opening minus tine footprints), on a 0.02 mm local mask
    fr = 0.02
    uu = np.arange(-L / 2 - 1, L / 2 + 1, fr)
    vv = np.arange(-A / 2 - 2, A / 2 + 2, fr)
    UU, VV = np.meshgrid(uu, vv)
    hh = _wound_open_half(UU, L, A, ub, us_t, s_p, sag)
    free = np.abs(VV) < hh
    lipfree = np.abs(VV) < (hh + run) * (hh > 1e-3)
    for (u, vt) in tips:
        side = np.sign(vt)
        if engaged:  # a tine is a strip from the lip down to its tip, tine_r wide
            strip = (np.abs(UU - u) < tine_r) & (side * VV > side * vt - tine_r)
            free &= ~strip
            lipfree &= ~strip
    d_true, _ = _free_diameter(free, fr)
    d_lip, _ = _free_diameter(lipfree, fr)
    truth = {"true_diameter_mm": d_true, "lip_diameter_mm": d_lip, "opening_mm": A, "tine_spacing_mm": s_p,
             "n_tines": n_t, "engaged": engaged, "scalp_mm": T, "theta": theta, "length_mm": L}
    surf = Surface(X, Y, Z, np.clip(A_img, 0, 1), specular=0.22, specular_power=16, step=3)
    steelH = _capsule_raster_height(caps, float(X[0, 0]), float(Y[0, 0]), res, X.shape)
    raster = (float(X[0, 0]), float(Y[0, 0]), res, np.maximum(Z, steelH))
    ctx = {"X": X, "Y": Y, "Z": Z, "Z0": Z0, "Zb": Zb, "A_img": A_img, "U": U, "V": V, "half": half, "T": T,
           "Rh": Rh, "res": res, "field_mm": field_mm, "surf": surf, "caps": caps, "raster": raster}
    return ctx, truth


def retraction_sample(seed: int, index: int, level: int | None = None, complete: bool | None = None,
                      res: float = 0.12) -> Sample:
    rng = np.random.default_rng([seed, index, 22])
    level = int(index % 3) if level is None else level
    complete = ((index // 3 + seed) % 2 == 0) if complete is None else complete  # balanced per level
    planned = float(rng.choice([10.0, 12.0, 14.0, 16.0]))
    ranges = {0: ((0.6, 0.88), (1.12, 1.5)), 1: ((0.8, 0.94), (1.06, 1.3)), 2: ((0.88, 0.98), (1.02, 1.15))}[level]
    ratio = rng.uniform(*ranges[1 if complete else 0])
    engaged = not (level == 2 and not complete and rng.uniform() < 0.4)
    if not engaged:
        ratio = rng.uniform(0.55, 0.9)
    ctx, truth = retraction_scene(rng, level, planned, ratio, engaged=engaged, res=res)
    cam = make_camera(rng, level, ctx["field_mm"], target=(0.0, 0.0, -ctx["T"] * 0.6))
    scene = Scene([ctx["surf"]], steel=ctx["caps"], raster=ctx["raster"],
                  steel_specular=rng.uniform(0.8, 1.0), steel_power=rng.uniform(25, 60),
                  steel_colour=tuple(np.array(STEEL) * rng.uniform(0.9, 1.08)))
    art = draw_artefacts(rng, level)
    img = camera_image(render_groups(scene, cam, _quadrant_gains(rng, level))["all"], art, rng)
    th = truth["theta"]
    p = cam.project(np.array([[0, 0, -ctx["T"]], [10 * math.cos(th), 10 * math.sin(th), -ctx["T"]]]))
    ang = math.degrees(math.atan2(p[1, 1] - p[0, 1], p[1, 0] - p[0, 0]))
    ang = (ang + 90) % 180 - 90
    d_true = truth["true_diameter_mm"]
    row = {"action": "retraction", "complete": int(d_true >= planned), "difficulty": level,
           "planned_diameter_mm": planned, "prong_spacing_mm": truth["tine_spacing_mm"],
           "incision_angle_deg": round(ang, 2), "true_diameter_mm": round(d_true, 3),
           "lip_diameter_mm": round(truth["lip_diameter_mm"], 3), "engaged": int(engaged),
           "mm_per_px": round(cam.mm_per_px_at((0, 0, -ctx["T"])), 5)}
    return Sample({"image": img}, row, truth)


# ---------------------------------------------------------------------------------------- burr hole
def _ring_surface(R, z_top, z_bot, albedo_fn, res, cx, cy):
    """The cylindrical wall of the hole, textured by depth (albedo_fn(depth_below_rim, theta))."""
    n_t = max(64, int(2 * math.pi * R / res))
    n_z = max(8, int((z_top - z_bot) / res))
    th = np.linspace(0, 2 * math.pi, n_t)
    zz = np.linspace(z_top + 0.05, z_bot - 0.05, n_z)
    TH, ZZ = np.meshgrid(th, zz)
    X = (cx + R * np.cos(TH)).astype(np.float32)
    Y = (cy + R * np.sin(TH)).astype(np.float32)
    Zs = ZZ.astype(np.float32)
    alb = albedo_fn(z_top - ZZ, TH)
    off = np.stack([-0.12 * np.cos(TH), -0.12 * np.sin(TH), np.zeros_like(TH)], axis=-1)
    return Surface(X, Y, Zs, alb, specular=0.2, specular_power=15, step=2, offset_in=off)


def burrhole_sample(seed: int, index: int, level: int | None = None, complete: bool | None = None,
                    res: float = 0.12) -> Sample:
    import cv2

    rng = np.random.default_rng([seed, index, 33])
    level = int(index % 3) if level is None else level
    complete = ((index // 3 + seed) % 2 == 0) if complete is None else complete  # balanced per level
    diam = rng.uniform(9.0, 14.0)
    R = diam / 2
    ctx, rtruth = retraction_scene(rng, level, diam + 6, rng.uniform(1.1, 1.45), engaged=True, res=res)
    X, Y, Z, T = ctx["X"], ctx["Y"], ctx["Z"], ctx["T"]
    th = rtruth["theta"]
    # hole centre: in the opening, a little off its middle
    ou, ov = rng.uniform(-2, 2), rng.uniform(-1, 1) * max(0.0, (rtruth["true_diameter_mm"] - diam) / 2 - 0.5)
    cx, cy = ou * math.cos(th) - ov * math.sin(th), ou * math.sin(th) + ov * math.cos(th)
    zr = float(_dome(np.array([cx]), np.array([cy]), ctx["Rh"])[0] - T)
    tb = rng.uniform(5.0, 8.0)            # bone thickness
    t_out, t_in = rng.uniform(1.2, 2.0), rng.uniform(1.0, 1.6)
    if complete:
        subtype = "complete"
        depth = tb
    else:
        if level == 0:
            subtype = str(rng.choice(["cortical", "cancellous"], p=[0.6, 0.4]))
        elif level == 1:
            subtype = str(rng.choice(["cortical", "cancellous", "inner_table"], p=[0.3, 0.4, 0.3]))
        else:
            subtype = str(rng.choice(["cancellous", "inner_table", "thin_table"], p=[0.3, 0.35, 0.35]))
        depth = {"cortical": rng.uniform(0.4, t_out - 0.1), "cancellous": rng.uniform(t_out + 0.3, tb - t_in - 0.2),
                 "inner_table": rng.uniform(tb - t_in + 0.1, tb - 0.4), "thin_table": tb - rng.uniform(0.1, 0.3)}[subtype]
    r2 = (X - cx) ** 2 + (Y - cy) ** 2
    inside = r2 < R * R
    # the bone surface outside the hole; floor texels inside are carried by the floor surface
    zf = zr - depth
    # floor surface (a disc grid slightly larger than the hole, under the wall)
    fe = R + 0.3
    n = int(2 * fe / res)
    fx = cx - fe + res * (np.arange(n) + 0.5)
    fy = cy - fe + res * (np.arange(n) + 0.5)
    FX, FY = np.meshgrid(fx.astype(np.float32), fy.astype(np.float32))
    fr2 = (FX - cx) ** 2 + (FY - cy) ** 2
    rho = np.sqrt(fr2) / R
    shp = FX.shape
    if complete:
        dura = _col(DURA, shp) * rng.uniform(0.85, 1.1)
        dura[..., 2] *= rng.uniform(0.98, 1.1)
        dura[..., 0] *= rng.uniform(0.95, 1.08)
        dura *= (1 + 0.06 * _noise(rng, shp, 1.0 / res, 3))[..., None]
        # meningeal vessels: thin dark-red branching lines
        vz = np.abs(_noise(rng, shp, 3.0 / res, 3))
        vessels = np.clip(1 - vz / 0.05, 0, 1)
        dura = _mix(dura, _col((0.45, 0.16, 0.20), shp), vessels * rng.uniform(0.4, 0.8))
        fib = _noise(rng, shp, 0.2 / res, 1)
        dura *= (1 + 0.03 * fib)[..., None]
        alb = dura
        zfl = zf + 0.3 * (1 - np.clip(rho, 0, 1) ** 2)
        if level >= 1 and rng.uniform() < 0.6:  # a ledge of inner table left at the floor's rim
            ledge = rng.uniform(0.3, 0.9) / R
            arc = (_noise(rng, shp, 4.0 / res, 2) > rng.uniform(-0.4, 0.3))
            m = (rho > 1 - ledge) & arc
            alb = np.where(m[..., None], _col(BONE, shp) * 0.95, alb)
    else:
        lay = depth
        if lay < t_out:
            base = _col(BONE, shp)
        elif lay < tb - t_in:
            base = _col(DIPLOE, shp)
        else:
            base = _col(BONE, shp) * 0.98
        alb = base * (1 + 0.05 * _noise(rng, shp, 1.0 / res, 3))[..., None]
        if t_out <= lay < tb - t_in:  # cancellous: pores and bleeding points
            por = _noise(rng, shp, 0.35 / res, 2)
            alb = _mix(alb, _col((0.55, 0.25, 0.22), shp), np.clip((por - 0.35) * 3, 0, 1))
        rings = 0.5 + 0.5 * np.sin(rho * R / rng.uniform(0.5, 0.9) * 2 * math.pi)
        alb *= (1 - 0.05 * rings)[..., None]  # drill marks
        if subtype == "thin_table":  # dura showing grey through a paper-thin inner table
            patch = np.clip((_noise(rng, shp, 2.0 / res, 2) - rng.uniform(0.0, 0.3)) * 2.5, 0, 1) * (rho < 0.8)
            alb = _mix(alb, _col(DURA, shp) * 1.1, patch * rng.uniform(0.4, 0.7))
        zfl = zf - 0.8 * (1 - np.clip(rho, 0, 1) ** 2) * (depth > 0.8)  # the perforator's conical floor
    # blood and bone dust
    if level >= 1:
        nb = int(rng.integers(1, (3, 6)[level - 1]))
        cover = _blood_blobs(rng, shp, res, nb, rng.uniform(0.8, 2.0) * (1 + (level == 2)), rho < 1.0)
        if level == 2 and complete and rng.uniform() < 0.5:
            edge = np.clip((rho - rng.uniform(0.6, 0.85)) * 8, 0, 1)
            cover = np.maximum(cover, edge * (_noise(rng, shp, 2.0 / res, 2) > -0.2))
        alb = _apply_blood(alb, cover, rng, dark=0.2)
        dust = np.zeros(shp, np.float32)
        k = int(rng.integers(10, 120) * level)
        dust[rng.integers(0, shp[0], k), rng.integers(0, shp[1], k)] = 1
        dust = np.clip(cv2.GaussianBlur(dust, (0, 0), 1.0) * 8, 0, 1)
        alb = _mix(alb, _col((0.93, 0.90, 0.84), shp), dust * 0.8)
    floor = Surface(FX, FY, zfl.astype(np.float32), np.clip(alb, 0, 1),
                    specular=0.35 if complete else 0.18, specular_power=25 if complete else 12)

    def wall_alb(dd, TH):
        c = _col(BONE, dd.shape)
        c = _mix(c, _col(DIPLOE, dd.shape), np.clip((dd - t_out) / 0.3, 0, 1) * np.clip((tb - t_in - dd) / 0.3, 0, 1))
        por = _noise(rng, dd.shape, 0.3 / res, 2)
        dip = (dd > t_out) & (dd < tb - t_in)
        c = _mix(c, _col((0.6, 0.3, 0.25), dd.shape), dip * np.clip((por - 0.3) * 3, 0, 1))
        return c * (1 + 0.04 * _noise(rng, dd.shape, 0.5 / res, 2))[..., None]
    wall = _ring_surface(R, zr, zf, wall_alb, res, cx, cy)
    # the bone surface with the hole cut out: push texels inside down to the floor (hidden under the floor)
    A_img = ctx["A_img"].copy()
    rim = np.clip(1 - np.abs(np.sqrt(r2) - R) / 0.6, 0, 1) * (r2 > R * R)
    A_img = _mix(A_img, _col((0.95, 0.93, 0.88), X.shape), rim * 0.35 * (level >= 1))  # dust on the rim
    if level >= 1:  # bone dust around the hole
        dust = np.zeros(X.shape, np.float32)
        near = np.argwhere((r2 > R * R) & (r2 < (R + 3) ** 2))
        if len(near):
            sel = near[rng.integers(0, len(near), int(rng.integers(100, 600) * level))]
            dust[sel[:, 0], sel[:, 1]] = 1
            dust = np.clip(cv2.GaussianBlur(dust, (0, 0), 1.2) * 6, 0, 1)
            A_img = _mix(A_img, _col((0.94, 0.91, 0.85), X.shape), dust * 0.7)
    Zs = np.where(inside, zf - 0.5, Z).astype(np.float32)
    surf = Surface(X, Y, Zs, np.clip(A_img, 0, 1), specular=0.22, specular_power=16, step=3)
    # shadows: the height raster includes the hole
    Hs = ctx["raster"][3].copy()
    Hs = np.where(inside, zf, Hs).astype(np.float32)
    raster = (ctx["raster"][0], ctx["raster"][1], res, Hs)
    cam = make_camera(rng, level, min(ctx["field_mm"], diam * rng.uniform(3.2, 4.5)),
                      target=(cx + rng.uniform(-1, 1), cy + rng.uniform(-1, 1), zr))
    scene = Scene([surf, floor, wall], steel=ctx["caps"], raster=raster, steel_specular=rng.uniform(0.8, 1.0),
                  steel_power=rng.uniform(25, 60))
    art = draw_artefacts(rng, level)
    img = camera_image(render_groups(scene, cam, _quadrant_gains(rng, level))["all"], art, rng)
    a = np.linspace(0, 2 * math.pi, 90, endpoint=False)
    rimpts = np.stack([cx + R * np.cos(a), cy + R * np.sin(a), np.full_like(a, zr)], axis=1)
    (ccx, ccy), rr = fit_circle(cam.project(rimpts))
    row = {"action": "burrhole", "complete": int(complete), "difficulty": level, "center_x": round(ccx, 2),
           "center_y": round(ccy, 2), "radius_px": round(rr, 2), "subtype": subtype,
           "diameter_mm": round(diam, 3), "depth_mm": round(depth, 3), "bone_mm": round(tb, 3)}
    return Sample({"image": img}, row, {"camera": cam, "rim": rimpts, "floor_z": zf})


def fit_circle(pts):
    """Least-squares (algebraic, Kasa) circle through 2D points: ((cx, cy), r)."""
    p = np.asarray(pts, float)
    A = np.c_[2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))]
    b = (p ** 2).sum(1)
    (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
    return (float(cx), float(cy)), float(math.sqrt(c + cx * cx + cy * cy))


# ------------------------------------------------------------------------------------------ writing
_SAMPLERS = {"incision": incision_sample, "retraction": retraction_sample, "burrhole": burrhole_sample}
_PREFIX = {"incision": "inc", "retraction": "ret", "burrhole": "bh"}


def write_set(action: str, outdir, n: int, seed: int, progress=None, first: int = 0) -> dict:
    """Write ``n`` rendered samples of ``action`` into ``outdir`` (images + labels.csv + dataset.json):
    samples ``first`` .. ``first + n - 1`` of the seed (sample i of a seed is the same whatever n and first)."""
    import cv2

    from misen_app.core.inspection.dataset import atomic_write_text

    if action not in _SAMPLERS:
        raise ValueError(f"unknown action {action!r} (one of {', '.join(ACTIONS)})")
    if n < 1:
        raise ValueError("--n must be >= 1")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(first, first + n):
        s = _SAMPLERS[action](seed, i)
        row = {}
        for key, img in s.images.items():
            name = f"{_PREFIX[action]}_{seed}_{i:04d}" + ("" if key == "image" else f"_{key}") + ".jpg"
            if not cv2.imwrite(str(out / name), img, [cv2.IMWRITE_JPEG_QUALITY, 97]):
                raise OSError(f"{out / name}: cannot write the image")
            row[key] = name
        row.update(s.row)
        rows.append(row)
        if progress:
            progress(i + 1 - first, n)
    cols = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    atomic_write_text(out / "labels.csv", buf.getvalue())
    meta = {"generator": GENERATOR, "generator_version": GENERATOR_VERSION, "action": action, "seed": seed,
            "n": n, "first": first, "format_version": 1, "image_size": [WIDTH, HEIGHT],
            "difficulty_levels": {"0": "easy", "1": "medium", "2": "hard"}}
    atomic_write_text(out / "dataset.json", json.dumps(meta, indent=2))
    levels = {}
    for r in rows:
        d = levels.setdefault(str(r["difficulty"]), {"n": 0, "complete": 0})
        d["n"] += 1
        d["complete"] += int(r["complete"])
    return {"labels": str(out / "labels.csv"), "action": action, "n": n, "seed": seed,
            "complete": sum(int(r["complete"]) for r in rows), "levels": levels,
            "generator": f"{GENERATOR} v{GENERATOR_VERSION}"}
