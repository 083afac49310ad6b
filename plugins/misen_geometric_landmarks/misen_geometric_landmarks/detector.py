"""A curvature-free landmark detector: depth maps of the skin seen from the front and from each side.

The built-in finder (thesis Chapter 4) meshes the skin and classifies surface curvature. This detector
never builds a mesh or computes a curvature; it casts parallel rays in a head frame and keeps where
each ray first meets the skin (HU above ``SKIN_HU``), giving three 2-D depth maps, and reads the
landmarks off them with simple geometric rules:

1. head frame: centroid and in-plane principal axes of the head mask (2-mm grid, largest component);
   the long in-plane axis is antero-posterior; superior is the scanner's z (no pitch/roll correction);
2. frontal map ``v(u, w)`` (how far back the skin is, at lateral ``u`` and height ``w``): the nose tip
   is its most anterior point near the midline; each medial canthus is the deepest point of the
   frontal map in a window beside the nasal bridge above the nose tip (the recess between the nose and
   the eye);
3. lateral maps ``l(v, w)`` (how far out the skin is): the ear canal is the deepest pit (white top-hat of
   the depth) in the ear region; the tragus is the most lateral skin point in a small window in front of
   the canal.

What the frontal map sees at a medial canthus is the medial tip of the open lid fissure (where the
rays suddenly go deeper, onto the eyeball); the canthus itself is the corner inside the recess, hidden
from a frontal ray by the skin beside the nose. On the tuning phantom (seed 0, 1 mm) the pick was 4 mm
lateral/anterior of the truth and on held-out seeds up to ~6.5 mm, so the canthi are always flagged
(confidence at most ``CANTHUS_MAX_CONFIDENCE``); the tragi were within 1 mm and keep ``MAX_CONFIDENCE``
when the bilateral checks pass.

It is fast (no mesh, no curvature: about 1 s on a 1-mm head) and it is what a plugin can be: a different
method behind the same contract (``detect(volume, progress=None, cancel=None) -> LandmarkResult``). It is
cruder than the built-in finder (no pitch/roll, fixed windows), so its confidence is capped at
``MAX_CONFIDENCE`` and lowered when the left/right mirror check fails; coarse slices flag everything.
Written by hand because no library reads landmarks off skin depth maps; the numerics (interpolation,
labelling, top-hat) are scipy's.
"""

from __future__ import annotations

import time

import numpy as np

from misen_app.core.landmarks import LANDMARK_NAMES, Landmark, LandmarkError, LandmarkResult
from misen_app.core.volume import Volume
from misen_app.pipelines.progress import check_cancel, report

SKIN_HU = -300.0
GRID_MM = 1.0            # depth-map pixel
RAY_STEP_MM = 1.0        # the crossing is refined linearly between samples
MAX_CONFIDENCE = 0.7
CANTHUS_MAX_CONFIDENCE = 0.45   # always flagged: see the module docstring
LOW_CONFIDENCE = 0.5
MAX_RELIABLE_SPACING_MM = 1.5
MIRROR_TOL_MM = 8.0
CANTHUS_WINDOW_U_MM = (7.0, 26.0)     # lateral distance from the midline
CANTHUS_WINDOW_W_MM = (12.0, 48.0)    # height above the nose tip
CANTHUS_FLOOR_MM = 1.5              # depth tolerance along the floor of the canthal recess
TRAGUS_WINDOW_MM = (2.0, 14.0)        # in front of the canal pit
TRAGI_RANGE_MM = (100.0, 200.0)
CANTHI_RANGE_MM = (15.0, 45.0)


def _head_mask(volume: Volume):
    from scipy import ndimage

    f = np.maximum(1, np.round(2.0 / volume.spacing)).astype(int)
    a = volume.array[::f[2], ::f[1], ::f[0]]
    mask = a > SKIN_HU
    lab, n = ndimage.label(mask)
    if n == 0:
        raise LandmarkError("no skin in the image (nothing above -300 HU)")
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    mask = lab == int(np.argmax(sizes))
    m = volume.voxel_to_lps.copy()
    m[:3, :3] = m[:3, :3] * f
    return Volume(array=mask.astype(np.uint8), voxel_to_lps=m)


def _frame(mask: Volume) -> tuple[np.ndarray, np.ndarray]:
    """(centre_lps, R) with R's columns lateral (+left), posterior, superior in LPS."""
    k, j, i = np.nonzero(mask.array)
    pts = mask.voxel_to_lps_points(np.stack([i, j, k], axis=1).astype(float))
    centre = pts.mean(axis=0)
    xy = pts[:, :2] - centre[:2]
    evals, evecs = np.linalg.eigh(np.cov(xy.T))
    ap = evecs[:, int(np.argmax(evals))]
    if ap[1] < 0:
        ap = -ap                               # posterior: +y in LPS
    lat = np.array([ap[1], -ap[0]])            # perpendicular in the axial plane
    if lat[0] < 0:
        lat = -lat                             # lateral: +x (patient left) in LPS
    r = np.zeros((3, 3))
    r[:2, 0], r[:2, 1], r[2, 2] = lat, ap, 1.0
    return centre, r


def _to_voxel(vol: Volume, pts: np.ndarray, direction: bool = False) -> np.ndarray:
    inv = np.linalg.inv(vol.voxel_to_lps)
    out = pts @ inv[:3, :3].T
    return out if direction else out + inv[:3, 3]


def _first_hit(volume: Volume, mask: Volume, starts: np.ndarray, direction: np.ndarray, length: float) -> np.ndarray:
    """Distance (mm) along ``direction`` from each start (N, 3 LPS) to the first skin sample, linearly refined
    between samples; NaN where a ray meets no skin within ``length`` or first meets something that is not
    the head's connected component (a headrest)."""
    from scipy import ndimage

    t = np.arange(0.0, length + 1e-9, RAY_STEP_MM)
    ijk = _to_voxel(volume, starts)[:, None, :] + t[None, :, None] * _to_voxel(volume, direction[None], True)[0]
    hu = ndimage.map_coordinates(volume.array, ijk.reshape(-1, 3)[:, ::-1].T, order=1, mode="constant",
                                 cval=-1000.0, output=np.float32).reshape(len(starts), len(t))
    hit = hu > SKIN_HU
    first = np.argmax(hit, axis=1)
    ok = hit[np.arange(len(starts)), first] & (first > 0)
    d = np.full(len(starts), np.nan)
    idx = np.flatnonzero(ok)
    a, b = hu[idx, first[idx] - 1], hu[idx, first[idx]]
    frac = np.clip((SKIN_HU - a) / np.maximum(b - a, 1e-6), 0.0, 1.0)
    d[idx] = t[first[idx] - 1] + frac * RAY_STEP_MM
    # the hit must lie in (or within 2 coarse voxels of) the head's component
    hits = starts[idx] + d[idx, None] * direction
    near = ndimage.binary_dilation(mask.array > 0, iterations=2)
    m = np.round(_to_voxel(mask, hits)).astype(int)
    dims = np.array(mask.dims_ijk)
    inside = np.all((m >= 0) & (m < dims), axis=1)
    good = np.zeros(len(idx), bool)
    good[inside] = near[m[inside, 2], m[inside, 1], m[inside, 0]]
    d[idx[~good]] = np.nan
    return d


def detect(volume: Volume, progress=None, cancel=None) -> LandmarkResult:
    """Right/left tragus and medial canthus of a head CT (LPS mm) from skin depth maps. See the module."""
    from scipy import ndimage

    if not isinstance(volume, Volume):
        raise TypeError("volume must be a misen_app.core.volume.Volume")
    if min(volume.shape) < 8:
        raise LandmarkError(f"volume too small for landmark localisation: {volume.shape}")
    timings: dict[str, float] = {}
    t_all = t0 = time.perf_counter()
    report(progress, 0.05, "head frame")
    mask = _head_mask(volume)
    centre, r = _frame(mask)
    lat, post, sup = r[:, 0], r[:, 1], r[:, 2]
    zmin, zmax = volume.bounds_lps()[:, 2]
    timings["frame"] = round(time.perf_counter() - t0, 4)
    check_cancel(cancel)

    # --- frontal depth map: rays from 150 mm in front of the centre, going posterior -------------------
    report(progress, 0.2, "frontal depth map")
    t0 = time.perf_counter()
    us = np.arange(-45.0, 45.0 + 1e-9, GRID_MM)
    ws = np.arange(zmin - centre[2], zmax - centre[2] + 1e-9, GRID_MM)
    uu, ww = np.meshgrid(us, ws, indexing="ij")
    starts = centre + uu.reshape(-1, 1) * lat + (-150.0) * post + ww.reshape(-1, 1) * sup
    front = _first_hit(volume, mask, starts, post, 130.0).reshape(uu.shape) - 150.0   # v of the skin
    timings["frontal_map"] = round(time.perf_counter() - t0, 4)
    check_cancel(cancel)

    landmarks: dict[str, Landmark] = {}
    missing: dict[str, str] = {}
    warnings: list[str] = []
    mid = np.abs(us) <= 15.0
    fm = np.where(mid[:, None], front, np.nan)
    if not np.any(np.isfinite(fm)):
        raise LandmarkError("no face in front of the head centre (frontal depth map empty)")
    iu, iw = np.unravel_index(int(np.nanargmin(fm)), fm.shape)
    nose_w = float(ws[iw])
    evidence_common = {"detector": "geometric", "frame": "mask principal axes (no pitch/roll)",
                       "nose_tip_head_mm": [round(float(us[iu]), 1), round(float(front[iu, iw]), 1), round(nose_w, 1)]}

    def to_lps(u: float, v: float, w: float) -> np.ndarray:
        return centre + u * lat + v * post + w * sup

    # --- medial canthi: deepest point of the frontal map beside the nasal bridge, above the nose tip ----
    report(progress, 0.5, "medial canthi")
    t0 = time.perf_counter()
    canthi = {}
    for side, sgn in (("right", -1.0), ("left", 1.0)):
        su = (np.abs(us) >= CANTHUS_WINDOW_U_MM[0]) & (np.abs(us) <= CANTHUS_WINDOW_U_MM[1]) & (np.sign(us) == sgn)
        sw = (ws >= nose_w + CANTHUS_WINDOW_W_MM[0]) & (ws <= nose_w + CANTHUS_WINDOW_W_MM[1])
        win = np.where(su[:, None] & sw[None, :], front, np.nan)
        # the recess must be in front of the head's centre (a ray through the orbit would go deep)
        win = np.where(win < -20.0, win, np.nan)
        if not np.any(np.isfinite(win)):
            missing[f"{side}_medial_canthus"] = "no skin in the canthus window beside the nasal bridge (eyes outside the scan?)"
            continue
        a, b = np.unravel_index(int(np.nanargmax(win)), win.shape)
        # the floor of the recess runs laterally into the lid fissure; the canthus is its medial end
        floor = float(front[a, b])
        while 0 < a < len(us) - 1 and abs(us[a - int(sgn)]) >= CANTHUS_WINDOW_U_MM[0] \
                and np.isfinite(front[a - int(sgn), b]) and front[a - int(sgn), b] >= floor - CANTHUS_FLOOR_MM:
            a -= int(sgn)
        canthi[side] = (float(us[a]), float(front[a, b]), float(ws[b]))
    timings["canthus"] = round(time.perf_counter() - t0, 4)
    check_cancel(cancel)

    # --- tragi: lateral depth maps, the canal pit, the most lateral skin in front of it --------------
    report(progress, 0.7, "tragi")
    t0 = time.perf_counter()
    vs = np.arange(-60.0, 40.0 + 1e-9, GRID_MM)
    wt = ws[(ws >= nose_w - 10.0) & (ws <= nose_w + 60.0)] if np.any(ws >= nose_w) else ws
    tragi = {}
    for side, sgn in (("right", -1.0), ("left", 1.0)):
        vv, ww2 = np.meshgrid(vs, wt, indexing="ij")
        starts = (centre + (sgn * 130.0) * lat + vv.reshape(-1, 1) * post + ww2.reshape(-1, 1) * sup)
        d = _first_hit(volume, mask, starts, -sgn * lat, 110.0).reshape(vv.shape)
        lateral = 130.0 - d                                          # |u| of the skin
        if np.sum(np.isfinite(lateral)) < 50:
            missing[f"{side}_tragus"] = "no skin on this side of the head in the lateral depth map"
            continue
        depth = np.where(np.isfinite(lateral), -lateral, np.nanmin(-lateral))
        pit = depth - ndimage.grey_opening(depth, size=(15, 15))      # white top-hat: holes in the skin
        ear = lateral > np.nanpercentile(lateral, 60)                 # the ear region sticks out
        ear = ndimage.binary_dilation(ear, iterations=8)
        score = np.where(ear & np.isfinite(lateral), pit, -np.inf)
        a, b = np.unravel_index(int(np.argmax(score)), score.shape)
        if not np.isfinite(score[a, b]) or score[a, b] < 2.0:
            missing[f"{side}_tragus"] = "no ear canal pit in the lateral depth map"
            continue
        canal_v, canal_w = float(vs[a]), float(wt[b])
        sv = (vs >= canal_v - TRAGUS_WINDOW_MM[1]) & (vs <= canal_v - TRAGUS_WINDOW_MM[0])
        sw = np.abs(wt - canal_w) <= 6.0
        win = np.where(sv[:, None] & sw[None, :], lateral, np.nan)
        if not np.any(np.isfinite(win)):
            missing[f"{side}_tragus"] = "no skin in front of the ear canal"
            continue
        c, e = np.unravel_index(int(np.nanargmax(win)), win.shape)
        tragi[side] = ((sgn * float(lateral[c, e]), float(vs[c]), float(wt[e])),
                       {"canal_pit_mm": round(float(score[a, b]), 2),
                        "canal_head_mm": [round(sgn * float(lateral[a, b]), 1), round(canal_v, 1), round(canal_w, 1)]})
    timings["tragus"] = round(time.perf_counter() - t0, 4)

    # --- confidence: fixed cap, bilateral checks, data quality --------------------------------------
    def mirror(pair) -> float:
        (ur, vr, wr), (ul, vl, wl) = pair
        return float(np.linalg.norm(np.array([-ur - ul, vr - vl, wr - wl])))

    coarse = float(np.max(volume.spacing)) > MAX_RELIABLE_SPACING_MM
    if coarse:
        warnings.append(f"voxels up to {np.max(volume.spacing):.1f} mm (reliable up to {MAX_RELIABLE_SPACING_MM} mm): "
                        "every landmark is flagged")
    for kind, found, rng, rule in (
            ("medial_canthus", {s: (p, {"limitation": "medial tip of the lid fissure seen from the front; the "
                                        "canthal corner is hidden in the recess (typically 3-7 mm off)"})
                                for s, p in canthi.items()}, CANTHI_RANGE_MM,
             "deepest point of the frontal skin depth map beside the nasal bridge, above the nose tip"),
            ("tragus", tragi, TRAGI_RANGE_MM,
             "most lateral skin point in front of the ear-canal pit of the lateral depth map")):
        checks: dict[str, float] = {}
        ok = False
        if len(found) == 2:
            pr, pl = found["right"][0], found["left"][0]
            dist = float(np.linalg.norm(to_lps(*pr) - to_lps(*pl)))
            checks = {"distance_mm": round(dist, 2), "mirror_error_mm": round(mirror((pr, pl)), 2)}
            ok = rng[0] <= dist <= rng[1] and checks["mirror_error_mm"] <= MIRROR_TOL_MM
        for side, (p, extra) in found.items():
            cap = CANTHUS_MAX_CONFIDENCE if kind == "medial_canthus" else MAX_CONFIDENCE
            conf = cap * (1.0 if ok else 0.6)
            if coarse:
                conf = min(conf, 0.35)
            ev = {**evidence_common, "step": kind, "rule": rule, "head_mm": [round(x, 2) for x in p],
                  "bilateral_checks_passed": bool(ok), **checks, **extra}
            ev["flagged"] = conf < LOW_CONFIDENCE
            name = f"{side}_{kind}"
            landmarks[name] = Landmark(name, to_lps(*p), round(float(conf), 3), "auto", ev)
            if ev["flagged"]:
                warnings.append(f"{name}: low confidence {conf:.2f}; check it before validating")
    timings["total"] = round(time.perf_counter() - t_all, 4)
    report(progress, 1.0, "landmarks done")
    return LandmarkResult(landmarks={n: landmarks[n] for n in LANDMARK_NAMES if n in landmarks},
                          missing={n: missing[n] for n in LANDMARK_NAMES if n in missing},
                          timings_s=timings, warnings=tuple(warnings), threshold_hu=SKIN_HU,
                          head_to_lps=r.copy(), head_centre_lps=centre.copy())
