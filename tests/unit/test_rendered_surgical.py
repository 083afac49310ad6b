"""The rendered (VTK) surgical image generator: ground truth from the 3D geometry checked on the renders."""

from __future__ import annotations

import math

import numpy as np
import pytest

from misen_app.phantoms import rendered_surgical as R


def _top_camera(tilt_deg=0.0, field=40.0, target=(0.0, 0.0, 0.0), dist=150.0):
    t = math.radians(tilt_deg)
    d = np.array([math.sin(t), 0.0, math.cos(t)])
    va = math.degrees(2 * math.atan(field * R.HEIGHT / R.WIDTH / 2 / dist))
    return R.Camera(np.asarray(target, float), d, np.array([0.2, 1.0, 0.0]), dist, va)


def test_projection_matches_vtk_camera():
    import vtk

    cam = _top_camera(tilt_deg=12.0)
    vc = vtk.vtkCamera()
    vc.SetPosition(*cam.position)
    vc.SetFocalPoint(*cam.target)
    vc.SetViewUp(*cam.frame()[1])
    vc.SetViewAngle(cam.view_angle_deg)
    vc.SetClippingRange(50, 300)
    m = vc.GetCompositeProjectionTransformMatrix(R.WIDTH / R.HEIGHT, -1, 1)
    M = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
    pts = np.array([[0, 0, 0], [5, -3, 1], [-12, 8, -4], [15, 10, 2.5]], float)
    h = np.c_[pts, np.ones(len(pts))] @ M.T
    ndc = h[:, :3] / h[:, 3:]
    vtk_px = np.c_[(ndc[:, 0] + 1) / 2 * R.WIDTH - 0.5, (1 - ndc[:, 1]) / 2 * R.HEIGHT - 0.5]
    assert np.allclose(cam.project(pts), vtk_px, atol=1e-6)
    assert cam.project(cam.target)[0] == pytest.approx([R.WIDTH / 2 - 0.5, R.HEIGHT / 2 - 0.5])


def test_projected_circle_matches_rendered_dark_disc():
    """A black disc of radius 5 mm on a white plane, camera tilted 10 deg: the circle fitted to the
    projected rim (the burr-hole truth) matches the circle fitted to the rendered disc's edge within 1 px."""
    import cv2

    res = 0.05
    X, Y = R._grid(12.0, res)
    Z = np.zeros_like(X)
    alb = np.where(((X - 1.0) ** 2 + (Y + 0.5) ** 2 < 25.0)[..., None], 0.0, 1.0) * np.ones(3, np.float32)
    scene = R.Scene([R.Surface(X, Y, Z, alb.astype(np.float32), specular=0.0, step=2)])
    cam = _top_camera(tilt_deg=10.0, field=24.0)
    img = R.render_groups(scene, cam)["all"]
    grey = (img.mean(axis=2) * 255).astype(np.uint8)
    _, bw = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    n, lab, stats, cent = cv2.connectedComponentsWithStats(bw)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    cnts, _ = cv2.findContours((lab == k).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    (mx, my), mr = R.fit_circle(max(cnts, key=len)[:, 0, :].astype(float))
    a = np.linspace(0, 2 * math.pi, 90, endpoint=False)
    rim = np.c_[1.0 + 5 * np.cos(a), -0.5 + 5 * np.sin(a), np.zeros_like(a)]
    (tx, ty), tr = R.fit_circle(cam.project(rim))
    assert tr > 60  # a meaningful size in pixels
    assert math.hypot(mx - tx, my - ty) < 1.0
    assert abs(mr - tr) < 1.0


def test_retraction_free_diameter_matches_render():
    """The exposed bone (painted white, everything else black, steel black) rendered top-down: its largest
    inscribed circle in px x the known scale at the bone plane = the true free diameter (within 4 %)."""
    import cv2

    rng = np.random.default_rng(5)
    ctx, truth = R.retraction_scene(rng, 0, 12.0, 1.2, engaged=True, res=0.06)
    T = ctx["T"]
    floor = (ctx["Z0"] - ctx["Z"]) >= T - 0.06
    alb = np.where(floor[..., None], 1.0, 0.0) * np.ones(3, np.float32)
    surf = R.Surface(ctx["X"], ctx["Y"], ctx["Z"], alb.astype(np.float32), specular=0.0, step=2)
    scene = R.Scene([surf], steel=ctx["caps"], steel_colour=(0.0, 0.0, 0.0), steel_specular=0.0)
    cam = _top_camera(tilt_deg=0.0, field=ctx["field_mm"], target=(0.0, 0.0, -T))
    img = R.render_groups(scene, cam)["all"]
    grey = (img.mean(axis=2) * 255).astype(np.uint8)
    _, bw = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    dt = cv2.distanceTransform(bw, cv2.DIST_L2, 5)
    d_img_mm = 2 * float(dt.max()) * cam.mm_per_px_at((0, 0, -T))
    assert truth["true_diameter_mm"] == pytest.approx(d_img_mm, rel=0.04)
    assert 12.0 * 1.2 * 0.9 < truth["true_diameter_mm"] < 12.0 * 1.2 * 1.1


def test_free_diameter_of_known_shape():
    res = 0.02
    yy, xx = np.mgrid[0:500, 0:1000] * res  # 10 x 20 mm
    mask = np.ones(xx.shape, bool)
    mask[:, :2] = mask[:, -2:] = mask[:2, :] = mask[-2:, :] = False  # walls
    d, _ = R._free_diameter(mask, res)
    assert d == pytest.approx(10.0 - 4 * res, abs=2 * res)


def test_written_set_is_read_by_load_set(tmp_path):
    from misen_app.core.inspection.dataset import load_set

    out = R.write_set("burrhole", tmp_path / "bh", n=1, seed=3)
    ds = load_set(tmp_path / "bh", action="burrhole")
    assert len(ds) == 1 and out["n"] == 1
    it = ds.items[0]
    img = it.image()
    assert img.shape == (R.HEIGHT, R.WIDTH, 3)
    assert it.complete == bool(int(it.row["complete"]))
    r = it.float("radius_px")
    cx, cy = it.float("center_x"), it.float("center_y")
    assert 20 < r < 200 and 0 < cx < R.WIDTH and 0 < cy < R.HEIGHT
    assert ds.meta["generator"] == "rendered_surgical"
