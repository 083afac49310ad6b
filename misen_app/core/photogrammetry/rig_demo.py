"""``misen demo rig``: the simulated rig end to end against ground truth (no Qt).

1. N simulated cameras on an arc (:mod:`misen_app.phantoms.camera_rig`); calibration from rendered
   ChArUco views (7x5 squares, 30/22 mm, DICT_5X5_100): intrinsics, chained extrinsics, bundle adjustment.
2. The head phantom at a seeded pose (the true ``ct_to_world``); the four landmarks picked in the
   cameras that see them (true projection + N(0, noise_px^2) per axis), triangulated with covariances.
3. CT -> patient registration from the CT landmarks (ground truth) with anisotropic FLE; TRE at the
   phantom's ventricle targets against the true transform; expected TRE from the 2011 model.
4. Movement: 60 s (simulated, 10 Hz) of re-triangulation with noise only, then a 3 mm head shift.

The rig frame is the reference camera's calibrated frame. To compare with the truth, the world is
mapped into it by the rigid fit of the true to the calibrated camera poses (centres and axes of all
cameras): the calibration's own datum, not any single camera's, so a principal-point error of the
reference camera (a small rotation of its frame) does not masquerade as a triangulation error.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from misen_app.core.photogrammetry.boards import BoardSpec
from misen_app.core.photogrammetry.calibrate import calibrate_from_images
from misen_app.core.photogrammetry.camera_model import session_identity
from misen_app.core.photogrammetry.movement import MovementMonitor
from misen_app.core.photogrammetry.patient_registration import register_ct_to_patient
from misen_app.core.photogrammetry.triangulation import triangulate
from misen_app.core.registration.rigid import register_points
from misen_app.pipelines.progress import check_cancel, report


def patient_pose(seed: int) -> np.ndarray:
    """A seeded ``ct_to_world`` (a few degrees and millimetres from neutral)."""
    from misen_app.phantoms.camera_rig import rotation_about

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 4242]))
    R = rotation_about([0, 0, 1], rng.uniform(-8, 8)) @ rotation_about([1, 0, 0], rng.uniform(-6, 6)) @ \
        rotation_about([0, 1, 0], rng.uniform(-5, 5))
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = rng.uniform(-10, 10, 3)
    return m


def world_to_rig(true_cams, calibrated) -> np.ndarray:
    """Rigid fit of the true camera poses (world) onto the calibrated ones (rig frame)."""
    def pts(cams):
        out = []
        for c in cams:
            out.append(c.centre)
            out.extend(c.centre + 100.0 * c.R[k] for k in range(3))
        return np.array(out)

    return register_points(pts(true_cams), pts(calibrated)).matrix


def ct_identity_of_phantom(seed: int) -> dict:
    from misen_app.phantoms.head import PHANTOM_VERSION

    return {"kind": "head_phantom", "phantom_version": PHANTOM_VERSION, "seed": int(seed)}


def run_demo_rig(cameras: int = 5, seed: int = 0, noise_px: float = 0.5, size=(1280, 720), n_views: int = 30,
                 monitor_s: float = 60.0, rate_hz: float = 10.0, shift_mm: float = 3.0, render: bool = False,
                 images_out: str | Path | None = None, progress=None, cancel=None) -> dict[str, Any]:
    from misen_app.phantoms.camera_rig import SimulatedRig

    t_start = time.monotonic()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 99]))
    rig = SimulatedRig.arc(cameras, size=tuple(size), seed=seed)
    rig.set_pose(patient_pose(seed))
    board = BoardSpec("charuco", (7, 5), 30.0, 22.0, "DICT_5X5_100")
    report(progress, 0.02, "rendering calibration views")
    images = rig.calibration_images(board, n_views=n_views, seed=seed)
    check_cancel(cancel)
    report(progress, 0.25, "calibrating")
    cal = calibrate_from_images(images, board)
    check_cancel(cancel)
    cams = cal.cameras
    session = session_identity(cams)
    w2r = world_to_rig(rig.cameras, cams)
    intr = {}
    for c, true in zip(cams, rig.cameras):
        intr[c.id] = {"focal_error_pct": float(100 * (c.K[0, 0] / true.K[0, 0] - 1)),
                      "principal_point_error_px": float(np.linalg.norm(c.K[:2, 2] - true.K[:2, 2])),
                      "principal_point_error_pct": float(100 * np.max(np.abs(c.K[:2, 2] - true.K[:2, 2])
                                                                      / true.K[:2, 2]))}
    from misen_app.core.photogrammetry.calibrate import straightness_px

    # per view: worst line of undistorted corners, with the calibration and with the true model (the
    # floor set by corner detection at oblique views)
    s_cal, s_true = [], []
    for c, true in zip(cams, rig.cameras):
        for d in cal.intrinsics[c.id].detections.values():
            s_cal.append(straightness_px(c, d, board))
            s_true.append(straightness_px(true, d, board))
    straight = {"median": float(np.median(s_cal)), "p95": float(np.percentile(s_cal, 95)),
                "max": float(np.max(s_cal)), "max_with_true_model": float(np.max(s_true)),
                "median_with_true_model": float(np.median(s_true)), "views": len(s_cal)}
    # ---------------------------------------------------------------- landmarks
    report(progress, 0.6, "picking and triangulating the landmarks")
    ct_to_rig_true = w2r @ rig.ct_to_world
    lm_ct = rig.landmarks_ct()
    truth_rig = {k: ct_to_rig_true[:3, :3] @ v + ct_to_rig_true[:3, 3] for k, v in lm_ct.items()}
    picks = rig.picks(noise_px, rng)
    tri = triangulate(cams, picks, sigma_px=max(noise_px, 0.05))
    errs = {k: float(np.linalg.norm(p.position - truth_rig[k])) for k, p in tri.points.items() if p.ok}
    # ---------------------------------------------------------------- registration
    report(progress, 0.7, "registering CT to patient")
    ct_id = ct_identity_of_phantom(rig.head_seed)
    reg = register_ct_to_patient(lm_ct, tri.positions(), tri.covariances(), session, ct_id)
    targets = rig.targets_ct()
    tre = {k: float(np.linalg.norm(reg.apply(v)[0] - (ct_to_rig_true[:3, :3] @ v + ct_to_rig_true[:3, 3])))
           for k, v in targets.items()}
    pred = {k: float(reg.predicted_tre_mm(v)[0]) for k, v in targets.items()}
    # ---------------------------------------------------------------- movement
    report(progress, 0.75, "movement monitoring (simulated time)")
    ref = tri.positions()
    mon = MovementMonitor(ref, session=session)
    dt = 1.0 / rate_hz
    n_noise = int(round(monitor_s * rate_hz))
    false_alarms = 0
    max_noise_shift = 0.0
    t = 0.0
    for k in range(n_noise):
        if k % 50 == 0:
            check_cancel(cancel)
        r = triangulate(cams, rig.picks(noise_px, rng), sigma_px=max(noise_px, 0.05))
        st = mon.update(t, r.positions(), r.covariances())
        false_alarms += int(st.alarm)
        max_noise_shift = max(max_noise_shift, st.max_shift_mm)
        t += dt
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    moved = rig.ct_to_world.copy()
    # the shift is in the world; its size is the same in the rig frame (rigid datum)
    moved[:3, 3] += shift_mm * direction
    t_shift = t
    alarm_delay = None
    for _k in range(int(3 * rate_hz)):
        r = triangulate(cams, rig.picks(noise_px, rng, ct_to_world=moved), sigma_px=max(noise_px, 0.05))
        st = mon.update(t, r.positions(), r.covariances())
        if st.alarm and alarm_delay is None:
            alarm_delay = t - t_shift
            break
        t += dt
    # ---------------------------------------------------------------- images (optional)
    saved = []
    if render or images_out:
        report(progress, 0.9, "rendering the head")
        saved = _save_images(rig, cams, reg, lm_ct, picks, images_out, rng)
    out = {
        "calibration_rms_px": cal.rig_rms_px,
        "calibration": {"per_camera_rms_px": {c["id"]: c["rms_px"] for c in cal.summary()["cameras"]},
                        "intrinsics_vs_truth": intr,
                        "undistorted_line_rms_px": straight,
                        "views": {c["id"]: {"used": c["views_used"], "rejected": c["views_rejected"]}
                                  for c in cal.summary()["cameras"]}},
        "triangulation_error_mm": {"mean": float(np.mean(list(errs.values()))) if errs else None,
                                   "max": float(np.max(list(errs.values()))) if errs else None,
                                   "per_landmark": errs,
                                   "views": {k: p.views for k, p in tri.points.items()},
                                   "sigma_mm": {k: p.sigma_mm for k, p in tri.points.items() if p.ok},
                                   "not_triangulated": [k for k, p in tri.points.items() if not p.ok]},
        "registration": {"fre_rms_mm": reg.fre_rms_mm, "tre_mean_mm": float(np.mean(list(tre.values()))),
                         "tre_max_mm": float(np.max(list(tre.values()))), "tre_mm": tre,
                         "predicted_tre_mm": pred, "fre_mm": reg.fre_mm, "targets": "ventricle targets",
                         "warnings": reg.warnings},
        "movement": {"shift_mm": float(shift_mm), "alarm": alarm_delay is not None,
                     "alarm_delay_s": alarm_delay, "threshold_mm": mon.threshold_mm, "debounce_s": mon.debounce_s,
                     "noise_run_s": float(monitor_s), "noise_run_alarm_samples": false_alarms,
                     "noise_run_max_shift_mm": max_noise_shift, "rate_hz": rate_hz},
        "session": session, "ct_identity": ct_id,
        "parameters": {"cameras": cameras, "seed": seed, "noise_px": noise_px, "image_size": list(size),
                       "calibration_views": n_views},
        "seconds": time.monotonic() - t_start,
    }
    if saved:
        out["images"] = saved
    report(progress, 1.0, "done")
    return out


def _save_images(rig, cams, reg, lm_ct, picks, images_out, rng) -> list[str]:
    """Render the head in every camera with picks and the reprojected CT landmarks (AR check)."""
    import cv2

    from misen_app.core.photogrammetry.overlay import PaneOverlay, draw_overlay
    from misen_app.core.photogrammetry.patient_registration import reproject

    rep = reproject(cams, reg, lm_ct)
    saved = []
    folder = Path(images_out) if images_out else None
    if folder:
        folder.mkdir(parents=True, exist_ok=True)
    for c in cams:
        img = rig.render_head(c.id, rng)
        ov = PaneOverlay(picks={k: tuple(v[c.id]) for k, v in picks.items() if c.id in v},
                         reprojections={k: tuple(v) for k, v in rep[c.id].items()}, status=c.id)
        draw_overlay(img, ov)
        if folder:
            path = folder / f"{c.id}.png"
            cv2.imwrite(str(path), img)
            saved.append(str(path))
    return saved
