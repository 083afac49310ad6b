"""The phantom-skull demonstration through the cameras (beside the CMM route of thesis 3.6.7-3.6.8).

The simulated rig images the phantom skull (its blue 2 mm surface markers on the bone); the markers are
found in every image (blue blobs, intensity-weighted centres), matched across cameras without knowing
which is which (pairs of neighbouring cameras: a blob in one image and the single blob near its epipolar
line in the other (or far nearer than the next: a ratio test both ways), triangulated; candidates from all pairs merged within 2 mm and re-triangulated from
every view that sees them), and the triangulated set is paired with the CT markers order-free
(:func:`misen_app.core.registration.markers.pair_markers`, internal markers the cameras cannot see left
out by the pairing). Then the same analysis as the CMM route: registration on markers 1, 3, 4, 7, per-marker
FRE and TRE (measured against the triangulated positions, like the CMM's), and in addition the TRE
against the known true transform.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from misen_app.core.photogrammetry.camera_model import session_identity
from misen_app.core.photogrammetry.triangulation import triangulate, triangulate_point


def _match_markers(cams, blobs: dict[str, np.ndarray], sigma_px: float, epi_tol_px: float = 2.0,
                   merge_mm: float = 2.0):
    cands = []
    ids = [c.id for c in cams]
    for a, b in zip(ids[:-1], ids[1:]):
        ca, cb = next(c for c in cams if c.id == a), next(c for c in cams if c.id == b)
        if not len(blobs[a]) or not len(blobs[b]):
            continue
        F = ca.fundamental_to(cb)
        ua, ub = ca.undistort_pixels(blobs[a]), cb.undistort_pixels(blobs[b])
        ha, hb = np.hstack([ua, np.ones((len(ua), 1))]), np.hstack([ub, np.ones((len(ub), 1))])
        lines = ha @ F.T                                    # epipolar lines in b of a's blobs
        dist = np.abs(lines @ hb.T) / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
        for i in range(len(ua)):
            order = np.argsort(dist[i])
            j = int(order[0])
            if dist[i, j] > epi_tol_px:
                continue
            # unambiguous: the only blob near the line, or far better than the next (ratio test), both ways
            second = dist[i, order[1]] if len(order) > 1 else np.inf
            col = np.sort(dist[:, j])
            second_back = col[1] if len(col) > 1 else np.inf
            if second < max(3.0 * dist[i, j], epi_tol_px / 2) or second_back < max(3.0 * dist[i, j], epi_tol_px / 2):
                continue
            p = triangulate_point("c", [ca, cb], np.array([blobs[a][i], blobs[b][j]]), sigma_px)
            if p.ok and p.reprojection_rms_px < 3 * max(sigma_px, 0.3):
                cands.append(p.position)
    # merge candidates seen by several pairs
    merged: list[list[np.ndarray]] = []
    for p in cands:
        for grp in merged:
            if np.linalg.norm(np.mean(grp, axis=0) - p) < merge_mm:
                grp.append(p)
                break
        else:
            merged.append([p])
    # re-triangulate each from every camera with a blob within 3 px of its projection
    obs = {}
    for k, grp in enumerate(merged):
        x = np.mean(grp, axis=0)
        views = {}
        for c in cams:
            if not len(blobs[c.id]) or not c.in_front(x[None])[0]:
                continue
            uv = c.project(x)[0]
            d = np.linalg.norm(blobs[c.id] - uv, axis=1)
            j = int(np.argmin(d))
            if d[j] < 3.0:
                views[c.id] = blobs[c.id][j].tolist()
        obs[f"m{k}"] = views
    return obs


def run_camera_route(cameras: int = 5, seed: int = 0, size=(1280, 720), calibrate: bool = True,
                     n_views: int = 24, fiducials=("1", "3", "4", "7"), progress=None, cancel=None,
                     mesh_mm: float = 1.0) -> dict[str, Any]:
    from misen_app.core.photogrammetry.boards import BoardSpec
    from misen_app.core.photogrammetry.calibrate import calibrate_from_images
    from misen_app.core.photogrammetry.rig_demo import patient_pose, world_to_rig
    from misen_app.core.registration.analysis import analyse
    from misen_app.core.registration.markers import pair_markers
    from misen_app.phantoms.camera_rig import SimulatedRig, detect_blue_markers
    from misen_app.pipelines.progress import check_cancel, report

    rig = SimulatedRig.arc(cameras, size=tuple(size), seed=seed, subject="skull", mesh_mm=mesh_mm)
    scene = rig._head()
    rig.set_pose(patient_pose(seed) @ scene.model.lps_to_skull)
    if calibrate:
        report(progress, 0.05, "calibrating the rig from rendered ChArUco views")
        board = BoardSpec("charuco", (7, 5), 30.0, 22.0, "DICT_5X5_100")
        cal = calibrate_from_images(rig.calibration_images(board, n_views=n_views, seed=seed), board)
        cams, cal_rms = cal.cameras, cal.rig_rms_px
    else:
        cams, cal_rms = rig.cameras, None
    check_cancel(cancel)
    w2r = world_to_rig(rig.cameras, cams)
    report(progress, 0.6, "imaging the phantom skull, finding the markers")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 17]))
    blobs = {c.id: detect_blue_markers(rig.render_head(c.id, rng)) for c in rig.cameras}
    sigma = 0.3
    obs = _match_markers(cams, blobs, sigma)
    tri = triangulate(cams, obs, sigma_px=sigma)
    found = {k: p.position for k, p in tri.points.items() if p.ok and p.views >= 2}
    ct = scene.landmarks_ct
    report(progress, 0.8, "pairing with the CT markers and registering")
    pairing = pair_markers(np.array([ct[k] for k in scene.marker_ids]), found, tolerance_mm=1.5,
                           allow_extra_detected=True)
    by_ct = {scene.marker_ids[pairing.detected_index[k]]: found[k] for k in found}
    missing_fid = [f for f in fiducials if f not in by_ct]
    if missing_fid:
        raise ValueError(f"registration markers {missing_fid} not seen by two cameras")
    an = analyse({k: ct[k] for k in by_ct}, by_ct, list(fiducials))
    p = an.payload()
    true = w2r @ rig.ct_to_world
    tre_true = {k: float(np.linalg.norm(np.atleast_2d(an.result.apply(ct[k]))[0] - (true[:3, :3] @ ct[k] + true[:3, 3])))
                for k in by_ct if k not in fiducials}
    loc = {k: float(np.linalg.norm(v - (true[:3, :3] @ ct[k] + true[:3, 3]))) for k, v in by_ct.items()}
    report(progress, 1.0, "done")
    fre, tre = p["fre"]["per_fiducial"], p["tre"]["per_target"]
    return {
        "route": "cameras", "cameras": cameras, "calibration_rms_px": cal_rms,
        "markers_detected_per_camera": {k: int(len(v)) for k, v in blobs.items()},
        "markers_triangulated": len(found), "markers_paired": sorted(by_ct, key=int),
        "not_seen": sorted([k for k in scene.marker_ids if k not in by_ct], key=int),
        "internal_markers": sorted(scene.internal, key=int),
        "fiducials": list(fiducials), "fre": fre, "tre": tre,
        "fre_mean": float(np.mean(list(fre.values()))), "tre_mean": float(np.mean(list(tre.values()))) if tre else None,
        "tre_max": float(np.max(list(tre.values()))) if tre else None,
        "tre_vs_truth": tre_true, "tre_vs_truth_mean": float(np.mean(list(tre_true.values()))) if tre_true else None,
        "localisation_error_mm": loc, "localisation_error_mean_mm": float(np.mean(list(loc.values()))),
        "pairing_rms_mm": pairing.rms_mm, "warnings": list(p["warnings"]) + list(pairing.warnings),
        "session": session_identity(cams),
    }


def run_skull_cameras_demo(cameras: int = 5, seed: int = 0, size=(1280, 720), calibrate: bool = True,
                           progress=None, cancel=None) -> dict[str, Any]:
    """The CMM route (thesis Table 2 coordinates) and the camera route side by side, per marker."""
    from misen_app.core.registration.skull_demo import published

    cmm = published()
    cam = run_camera_route(cameras, seed, size, calibrate, progress=progress, cancel=cancel)
    table = {}
    for k in sorted(set(cmm["fre"]) | set(cmm["tre"]) | set(cam["fre"]) | set(cam["tre"]), key=int):
        table[k] = {"role": "fiducial" if k in cmm["fre"] else "target",
                    "cmm_mm": cmm["fre"].get(k, cmm["tre"].get(k)),
                    "cameras_mm": cam["fre"].get(k, cam["tre"].get(k))}
    return {"cmm": {k: cmm[k] for k in ("fiducials", "fre_mean", "tre_mean", "tre_max", "fre", "tre", "thesis")},
            "cameras": cam, "per_marker": table}
