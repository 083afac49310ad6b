"""Step 6b: the tragi (thesis §4.3.8-4.3.9).

Coarse estimate from the ear canals. The thesis looks for the axial and coronal slices whose 2D
skeleton end points come nearest the mid-sagittal plane (where the canal is longest) and for the first
sagittal slice, lateral to medial, whose largest region has Euler number <= 0. Those three 2D searches
only work with the head square to the image axes. We find the same structure directly in 3D, which
works for any pose: the canal is a deep air cavity open to the outside, so it is the set difference
between a morphological closing of the head mask (ball of ``CLOSING_MM``, on a ~2 mm grid) and the
mask. Per side (head frame, lateral third) the depth basin reaching deepest into the closed head is the
canal (with the concha); following the canal's axis from its deepest point outward to the closed
surface gives the entrance, the coarse tragus estimate (the tragus overhangs the entrance from the
front; the thesis found its estimates within 10 mm, 8 mm on average). The Euler-number
test survives as evidence: the sagittal section of the head mask through the opening must contain a
hole (Euler number <= 0) when the canal is enclosed there.

Which cavity is the canal (issue 9): the deepest depth basin shaped like a canal, not the deepest cavity
(``find_ear_canals``); its axis is the deep part's principal direction when plausible, else the line
through both canals (``_canal_axis``).

Fine localisation (thesis): the largest candidate cluster (C_gauss >= t, C_mean > 0) within 10 mm of
the estimate; its vertex of highest Gaussian curvature is the apex. We encode what the tragus is instead:
the convex flap that overhangs the canal opening from the front. Positions are taken in the canal's own
frame (``canal_frame``: outward along the canal axis from the CT's air canal, anterior and superior
perpendicular to it), so roll and yaw cannot turn the posterior rim of the opening (concha side) into
"the front". The cluster with the most vertices in the flap region (in front of the opening, at the
canal's level, within ``SEARCH_MM``; ``_flap_mask``) is the tragus, and its apex is the most lateral
point in the head frame (thesis Fig. 52) among its vertices in front of the opening at its level
(``APEX_MIN_ANTERIOR_MM``, ``APEX_HALF_HEIGHT_MM``), refined below the vertex spacing (``refine_peak``).
Tuning seeds 0-67 (truth in the canal frame from the entrance): lateral 1.2-8.5 mm, anterior 4.3-9.7,
superior -4.4..+4.4, distance 6.6-11.7 mm. The lobule (15-25 mm below), the antitragus (below and
behind) and the concha's rim (behind) are convex peaks too, and often larger clusters (bench seed 1,
case 12: the rim; seeds 1013 and 50: the lobule and the antitragus merged into the tragus's cluster).

The apex along z (session 4): the cluster says which bump is the tragus, not where its top is. At a
higher curvature threshold the cluster can shrink to the tragus's lower flank (where it meets the cheek)
and its most lateral vertex then lies on the cluster's upper edge, 3-5 mm below the apex (bench seeds
36, 1063, 1073, 1076, 1091; the artefacts those cases carried, motion blur, a dressing, a collar, were not
the cause: the tragus looked sharp in their slices). So the apex climbs the skin's lateral height from
the cluster's apex to the local maximum (``climb_apex``), within the region an apex may occupy, and is
refined on the connected cap of that top (a flat, z-smeared top gives the centre of its plateau). How
well the apex is defined is measured (``apex_profile``: the skin's drop 3-5 mm above/below and in
front/behind it): a drop under ``APEX_FLAT_MM`` flags the pick ("apex ill-defined"), and the pipeline
lowers the confidence of flat tops (``pipeline._apex_sharpness``). Two canal hypotheses whose picks lie
on one bump (a free climb from both reaches the same top) agree (``_same_bump``).

Weak evidence gives a flagged tragus with the reason (``TragusPick.weak``), never a missing one while
the ear is imaged: no cluster on the flap but one within ``SEARCH_WIDE_MM``; no cluster at all (the most
lateral convex skin point in front of the canal); the canal's axis and the inter-canal line giving tragi
more than ``HYPOTHESES_AGREE_MM`` apart; an apex farther than ``APEX_FAR_MM`` from the opening; no canal
on this side (the search is placed at the mirror image of the other canal,
``pipeline.estimate_missing_canals``) or on either side (the largest cluster of the ear region). Without
a canal and without clusters the tragus is reported missing with the canal's reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from misen_app.core.volume import Volume

CLOSING_MM = 8.0
OPENING_DEPTH_MM = 3.0
MIN_CANAL_DEPTH_MM = 5.0
SEARCH_MM = 15.0
APEX_FIT_MM = 3.0
CAP_MM = 0.6
APEX_SEARCH_MM = 10.0
FRONT_MARGIN_MM = 2.0   # a vertex more than this behind the canal entrance (head frame) is not the tragus
MIN_BASIN_VOLUME_MM3 = 300.0    # the canal's depth basin: ~700-900 mm^3; specks at the scan-range cut: < 50 mm^3
BASIN_SEPARATION_MM = 12.0      # depth maxima closer than this are one basin
MAX_DEEP_VOLUME_MM3 = 800.0     # the canal's deep half: <= 490 mm^3; collar/dressing pockets >= 1160 mm^3
CANAL_AXIS_TOL_DEG = 30.0       # the deep part's direction is used up to this far from the inter-canal line
SEARCH_WIDE_MM = 25.0           # second, flagged search radius around the opening
FLAP_HALF_HEIGHT_MM = 10.0      # the tragus lies at the canal's level (the lobule 15-25 mm below it)
FLAP_HALF_HEIGHT_WIDE_MM = 15.0
FLAP_DEPTH_MM = 8.0             # vertices deeper than this inside the canal (along its axis) are its walls
APEX_MIN_ANTERIOR_MM = 2.0      # the apex lies in front of the opening (tuning seeds 0-67: 4.3-9.7 mm) ...
APEX_HALF_HEIGHT_MM = 7.0       # ... at its level (-4.4..+4.4 mm); the antitragus lies below and behind
APEX_FAR_MM = 14.0              # ... 6.6-11.7 mm from it: farther is flagged
ALT_AXIS_DEG = 12.0             # canal axis this far from the inter-canal line: a second hypothesis ...
HYPOTHESES_AGREE_MM = 3.0       # ... whose tragus must agree within this, else flagged
MIN_FLAP_VERTICES = 5           # fewer convex-peak vertices on the flap: the evidence is weak (flagged)
CLIMB_STEP_MM = 1.5             # apex climb: neighbourhood of one step on the skin (mesh ~1 mm) ...
CLIMB_MM = 9.0                  # ... staying within this of the cluster's own apex
PROFILE_MM = (3.0, 5.0)         # apex definition: skin 3-5 mm from the apex, above/below and in front/behind
PROFILE_SECTOR_DEG = 35.0       # ... within this of the head's superior axis / of the in-plane normal to it
APEX_FLAT_MM = 0.1              # a drop below this (3-5 mm from the apex) leaves the apex ill-defined: flagged
_CROP_MM = SEARCH_WIDE_MM + APEX_SEARCH_MM + CLIMB_MM + 1.0   # skin the pick can reach from the opening


@dataclass(frozen=True)
class EarCanal:
    side: str                   # "right" | "left"
    found: bool
    opening_lps: np.ndarray | None
    deepest_lps: np.ndarray | None
    depth_mm: float
    volume_mm3: float
    sagittal_euler: int | None
    reason: str
    axis_lps: np.ndarray | None = None      # outward canal axis (unit, LPS)
    axis_source: str = ""                   # "canal" (its deep part) | "inter-canal line" | "estimated"
    opening_alt_lps: np.ndarray | None = None   # the entrance along the inter-canal line (second hypothesis)



def _ball(radius_vox: int) -> np.ndarray:
    r = int(radius_vox)
    z, y, x = np.ogrid[-r:r + 1, -r:r + 1, -r:r + 1]
    return (x * x + y * y + z * z) <= r * r


@dataclass(frozen=True)
class CanalCavities:
    """The cavity open to the outside (``find_ear_canals``'s closing and depth basins), which does not
    depend on the head frame: computed once and shared by several frame hypotheses (a head cut by the
    field of view, ``pipeline._cut_head_frame``)."""
    f: np.ndarray
    vox: np.ndarray
    m: np.ndarray
    cavity: np.ndarray
    depth: np.ndarray
    n: int
    labels: np.ndarray
    lps: np.ndarray
    dvals: np.ndarray
    mask_lps: np.ndarray


def canal_cavities(volume: Volume, head_mask: np.ndarray, grid_mm: float = 2.0) -> CanalCavities:
    """The frame-independent part of ``find_ear_canals``: closing, cavity, closed-hull depth, depth basins."""
    sp = volume.spacing                              # (i, j, k)
    f = np.maximum(1, np.round(grid_mm / sp)).astype(int)   # per axis (i, j, k)
    m = head_mask[::f[2], ::f[1], ::f[0]]
    vox = sp * f
    r_vox = int(np.ceil(CLOSING_MM / float(np.min(vox))))
    pad = r_vox + 1
    mp = np.pad(m, pad, mode="edge")                 # the scan-range cut stays open-ended, not closed
    from misen_app.core.fftconv import binary_closing_fft   # = ndimage.binary_closing, ~7x less CPU

    closed = binary_closing_fft(mp, _ball(r_vox))[pad:-pad, pad:-pad, pad:-pad]
    closed = ndimage.binary_fill_holes(closed)
    cavity = closed & ~m
    lab, n = ndimage.label(cavity)
    hm_pts = volume.voxel_to_lps_points(np.stack(np.nonzero(m)[::-1], axis=1)[:: max(1, int(m.sum() // 200000))] * f)
    if n == 0:
        e = np.zeros((0, 3))
        return CanalCavities(f, vox, m, cavity, closed.astype(float), 0, np.zeros(0, int), e, np.zeros(0), hm_pts)
    depth = ndimage.distance_transform_edt(closed, sampling=vox[::-1])
    # depth basins: a canal can open into a larger cavity (under a dressing, behind the auricle); each
    # local depth maximum with its watershed basin is one candidate (skimage)
    from skimage.feature import peak_local_max
    from skimage.segmentation import watershed

    peaks = peak_local_max(np.where(cavity, depth, 0.0), min_distance=max(1, int(round(BASIN_SEPARATION_MM / float(np.min(vox))))),
                           threshold_abs=MIN_CANAL_DEPTH_MM, labels=lab)
    markers = np.zeros(cavity.shape, np.int32)
    markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
    basins = watershed(-depth, markers, mask=cavity)
    k, j, i = np.nonzero(basins)
    labels = basins[k, j, i]
    ijk_full = np.stack([i * f[0], j * f[1], k * f[2]], axis=1).astype(float)
    lps = volume.voxel_to_lps_points(ijk_full)
    dvals = depth[k, j, i]
    return CanalCavities(f, vox, m, cavity, depth, int(n), labels, lps, dvals, hm_pts)


def find_ear_canals(volume: Volume, head_mask: np.ndarray, orientation, grid_mm: float = 2.0,
                    cavities: "CanalCavities | None" = None) -> dict[str, EarCanal]:
    """Locate both ear canals from the head mask (see module docstring).

    Per side, every depth basin of the cavity (a local maximum of the closed-hull depth with its
    watershed basin, ``BASIN_SEPARATION_MM`` apart) reaching the lateral part of the head is a candidate:
    a canal can open into a larger cavity (under a dressing, behind the auricle), so whole connected
    components are not the unit. The canal is the deepest basin shaped like a canal: at least
    ``MIN_BASIN_VOLUME_MM3`` (specks at the scan-range cut are deep but tiny) and a deep part
    (depth >= half its maximum) of at most ``MAX_DEEP_VOLUME_MM3`` (a tube of ~3 mm radius). Pockets
    under a collar or a dressing and the hollow behind the auricle can reach deeper than the canal, but
    their deep part is a wide slab (tuning seeds 0-32: canals' deep parts <= 490 mm^3, such pockets
    >= 1160 mm^3). Bench seeds 1005, 1007, 1035 and 1037 took such pockets for the canal (the
    deepest component) and lost that side's tragus ("no convex-peak cluster within 15 mm")."""
    cv = cavities if cavities is not None else canal_cavities(volume, head_mask, grid_mm)
    out: dict[str, EarCanal] = {}
    if cv.n == 0:
        for side in ("right", "left"):
            out[side] = EarCanal(side, False, None, None, 0.0, 0.0, None, "no cavity open to the outside near the ears")
        return out
    f, vox, m, depth, cavity = cv.f, cv.vox, cv.m, cv.depth, cv.cavity
    labels, lps, dvals = cv.labels, cv.lps, cv.dvals
    head = orientation.to_head(lps)
    hm_pts = cv.mask_lps
    half_w = float(np.max(np.abs(orientation.to_head(hm_pts)[:, 0])))
    voxel_mm3 = float(np.prod(vox))
    chosen: dict[str, tuple] = {}
    for side, sign in (("right", -1.0), ("left", 1.0)):
        lateral = sign * head[:, 0] > 0.45 * half_w
        # per-basin measures, vectorised (a large cavity holds hundreds of basins)
        lab_l, d_l = labels[lateral], dvals[lateral]
        nb = int(labels.max()) + 1 if labels.size else 1     # no basin deep enough: no candidates
        dmax_b = np.zeros(nb)
        np.maximum.at(dmax_b, lab_l, d_l)
        n_b = np.bincount(lab_l, minlength=nb)
        deep_b = np.bincount(lab_l[d_l >= 0.5 * dmax_b[lab_l]], minlength=nb)
        cands = [(float(dmax_b[b]), float(n_b[b]) * voxel_mm3, float(deep_b[b]) * voxel_mm3, int(b))
                 for b in np.flatnonzero((n_b > 0) & (dmax_b >= MIN_CANAL_DEPTH_MM))]
        cands.sort(key=lambda c: -c[0])
        good = [c for c in cands if c[1] >= MIN_BASIN_VOLUME_MM3 and c[2] <= MAX_DEEP_VOLUME_MM3]
        if not good:
            if cands:
                d0, v0, dp0, _ = cands[0]
                why = (f"no canal-shaped cavity on this side: the deepest cavity ({d0:.0f} mm deep, {v0:.0f} mm^3, "
                       f"deep part {dp0:.0f} mm^3) is not a tube (a pocket under a dressing or collar, or the ear "
                       f"pressed flat or covered)")
            else:
                why = "no ear canal found on this side (ear outside the scan range or covered)"
            out[side] = EarCanal(side, False, None, None, 0.0 if not cands else cands[0][0], 0.0, None, why)
            continue
        dmax, vol_mm3, _, lb = good[0]
        sel = (labels == lb) & lateral
        dv = dvals[sel]
        pts = lps[sel]
        chosen[side] = (sign, pts, dv, pts[int(np.argmax(dv))], dmax, vol_mm3)
    # the line through both canals' deepest points: the lateral axis with roll (the moments' axis has none)
    if len(chosen) == 2:
        line = chosen["left"][3] - chosen["right"][3]
        line = line / max(float(np.linalg.norm(line)), 1e-9)
    else:
        line = orientation.head_to_lps[:, 0].astype(float)
    for side, (sign, pts, dv, deepest, dmax, vol_mm3) in chosen.items():
        axis, axis_src = _canal_axis(pts, dv, sign * line, deepest, depth, cavity, volume, f)
        opening_lps = _canal_entrance(deepest, depth, volume, f, axis)
        alt = None
        if axis_src == "canal" and float(axis @ (sign * line)) < np.cos(np.radians(ALT_AXIS_DEG)):
            alt = _canal_entrance(deepest, depth, volume, f, sign * line)
        euler = _sagittal_euler(m, volume, f, orientation, opening_lps, deepest)
        out[side] = EarCanal(side, True, opening_lps, deepest, dmax, vol_mm3, euler, "ear canal found",
                             axis_lps=axis, axis_source=axis_src, opening_alt_lps=alt)
    return out


def _canal_axis(pts: np.ndarray, dv: np.ndarray, lateral: np.ndarray, deepest: np.ndarray, depth: np.ndarray,
                cavity: np.ndarray, volume: Volume, f: np.ndarray) -> tuple[np.ndarray, str]:
    """The canal's outward axis: the principal direction of the cavity's deep part (a straight tube; the
    shallow concha bowl excluded) when it lies within ``CANAL_AXIS_TOL_DEG`` of ``lateral`` (the line
    through both canals, outward), else ``lateral``. On a 2 mm grid the deep part is only 30-60 voxels and its
    principal direction was 30-65 deg off on bench seeds 33, 1013 and 1032 (the entrance landed 12-22 mm
    from the tragus), while the phantom's canals run up to ~30 deg off the inter-canal line (tuning seeds
    0-67: with a 20-deg limit the entrance landed 5-10 mm in front of the real one on 9 of 136 canals;
    30 deg: 1 of 136, seed 33; requiring the walk along it to stay in air rejected good axes on the
    coarse grid)."""
    lateral = np.asarray(lateral, float) / max(float(np.linalg.norm(lateral)), 1e-12)
    deep = pts[dv >= 0.5 * float(dv.max())]
    if deep.shape[0] >= 3:
        c = deep - deep.mean(axis=0)
        axis = np.linalg.svd(c, full_matrices=False)[2][0]
        if float(axis @ lateral) < 0:
            axis = -axis
        if float(axis @ lateral) >= np.cos(np.radians(CANAL_AXIS_TOL_DEG)):
            return axis, "canal"
    return lateral.copy(), "inter-canal line"


def _walk(start: np.ndarray, axis: np.ndarray, depth: np.ndarray, cavity: np.ndarray | None, volume: Volume,
          f: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """Follow ``axis`` from ``start`` until the closed-hull depth drops below OPENING_DEPTH_MM (the
    entrance: reached True) or, with ``cavity``, the walk leaves the air (tissue, reached False).
    Returns (end point, length walked in air, reached)."""
    step = 0.5
    inv = volume.lps_to_voxel
    p = start.astype(float).copy()
    walked = 0.0
    for _ in range(int(80 / step)):
        ijk = (inv[:3, :3] @ p + inv[:3, 3]) / f
        k, j, i = int(round(ijk[2])), int(round(ijk[1])), int(round(ijk[0]))
        if not (0 <= k < depth.shape[0] and 0 <= j < depth.shape[1] and 0 <= i < depth.shape[2]):
            return p, walked, False
        if depth[k, j, i] < OPENING_DEPTH_MM:
            return p, walked, True
        if cavity is not None and not cavity[k, j, i]:
            return p, walked, False
        p = p + step * axis
        walked += step
    return p, walked, False


def _canal_entrance(deepest: np.ndarray, depth: np.ndarray, volume: Volume, f: np.ndarray,
                    axis: np.ndarray) -> np.ndarray:
    """Where the canal's axis leaves the closed head: followed from the deepest point outward until the
    closed-hull depth drops below OPENING_DEPTH_MM. The concha's centroid would lie ~15-20 mm behind the
    canal; this lands at the entrance, beside the tragus."""
    return _walk(deepest, axis, depth, None, volume, f)[0]


def _sagittal_euler(m: np.ndarray, volume: Volume, f: np.ndarray, orientation, opening_lps, deepest_lps) -> int | None:
    """Euler number of the largest region in the array's sagittal (i = const) section midway between
    the opening and the deepest point: <= 0 when the canal is enclosed there (thesis Fig. 49)."""
    from skimage.measure import euler_number, label

    mid = 0.5 * (np.asarray(opening_lps) + np.asarray(deepest_lps))
    ijk = volume.lps_to_voxel_points(mid[None])[0] / f
    i = int(round(ijk[0]))
    if not 0 <= i < m.shape[2]:
        return None
    sl = m[:, :, i]
    lab = label(sl, connectivity=2)
    if lab.max() == 0:
        return None
    big = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    return int(euler_number(big, connectivity=2))


@dataclass(frozen=True)
class TragusPick:
    found: bool
    position_lps: np.ndarray | None
    vertex_id: int | None
    cluster_size: int
    peak_gaussian: float
    distance_to_estimate_mm: float
    reason: str
    weak: str = ""              # why the evidence is weak ('' = none): the pipeline flags the landmark with it
    rule: str = "flap_cluster"  # flap_cluster | wide_cluster | flap_skin | ear_cluster
    n_flap: int = 0             # convex-peak vertices of the chosen cluster in the flap region
    climb_mm: float = 0.0       # how far the apex moved off the cluster's own apex (``climb_apex``)
    drop_sup_mm: float = float("nan")   # apex definition (``apex_profile``): skin drop 3-5 mm above/below it
    drop_ant_mm: float = float("nan")   # ... and in front of/behind it (smaller side), along the lateral axis
    resolved: str = ""          # two canal hypotheses disagreed and the evidence chose this one (``_pick_hypotheses``)


def canal_frame(canal: EarCanal, head_axes: np.ndarray) -> np.ndarray:
    """3x3, columns in LPS: the canal's outward axis, anterior and superior perpendicular to it.
    "In front of the canal" is measured perpendicular to the canal's own axis (from the CT's air canal),
    so neither roll nor yaw of the head can turn the posterior rim into the front. ``head_axes``: columns
    lateral (toward the patient's left), posterior, superior."""
    head_axes = np.asarray(head_axes, float)
    sign = 1.0 if canal.side == "left" else -1.0
    a = canal.axis_lps if canal.axis_lps is not None else sign * head_axes[:, 0]
    a = np.asarray(a, float) / max(float(np.linalg.norm(a)), 1e-12)
    ant = -head_axes[:, 1] + float(head_axes[:, 1] @ a) * a
    ant /= max(float(np.linalg.norm(ant)), 1e-12)
    sup = head_axes[:, 2] - float(head_axes[:, 2] @ a) * a - float(head_axes[:, 2] @ ant) * ant
    sup /= max(float(np.linalg.norm(sup)), 1e-12)
    return np.stack([a, ant, sup], axis=1)


def _head_axes(to_head) -> np.ndarray:
    """Columns lateral/posterior/superior in LPS of the affine map ``to_head`` (p -> (p - c) @ r)."""
    return np.asarray(to_head(np.eye(3)), float) - np.asarray(to_head(np.zeros((1, 3))), float)


def _flap_mask(q: np.ndarray, search_mm: float, half_height_mm: float) -> np.ndarray:
    """Vertices (canal-frame coordinates from the opening: outward, anterior, superior) in the region of
    the pre-canal flap: in front of the opening (at most ``FRONT_MARGIN_MM`` behind it), at the canal's
    level (within ``half_height_mm``), within ``search_mm`` of the opening and not deep in the canal."""
    return ((q[:, 1] >= -FRONT_MARGIN_MM) & (np.abs(q[:, 2]) <= half_height_mm) & (q[:, 0] >= -FLAP_DEPTH_MM)
            & (np.linalg.norm(q, axis=1) <= search_mm))


def pick_tragus(points_lps: np.ndarray, gaussian: np.ndarray, clusters, canal: EarCanal, to_head,
                lateral_lps: np.ndarray, mean: np.ndarray | None = None) -> TragusPick:
    """``_pick_hypotheses`` on the skin within ``_CROP_MM`` of the canal's entrance (and its second
    hypothesis): every rule looks no farther (flap ``SEARCH_WIDE_MM``, apex search ``APEX_SEARCH_MM``,
    climb ``CLIMB_MM``, profile ``PROFILE_MM``), and the skin mesh holds ~150-300k vertices, so the
    crop makes each pick ~5-10x cheaper than working on the whole mesh (vertex ids are mapped back)."""
    from dataclasses import replace

    if not canal.found or canal.axis_source == "estimated" or canal.opening_lps is None:
        return _pick_hypotheses(points_lps, gaussian, clusters, canal, to_head, lateral_lps, mean)
    centres = [np.asarray(canal.opening_lps, float)]
    if canal.opening_alt_lps is not None:
        centres.append(np.asarray(canal.opening_alt_lps, float))
    lo = np.min(centres, axis=0) - _CROP_MM
    hi = np.max(centres, axis=0) + _CROP_MM
    sub = np.flatnonzero(np.all((points_lps >= lo) & (points_lps <= hi), axis=1))
    lut = np.full(len(points_lps), -1, np.int64)
    lut[sub] = np.arange(sub.size)
    local = []
    for c in clusters:
        v = lut[np.asarray(c.vertex_ids)]
        v = v[v >= 0]
        if v.size:
            local.append(replace(c, vertex_ids=v))
    pick = _pick_hypotheses(points_lps[sub], np.asarray(gaussian)[sub], local, canal, to_head, lateral_lps,
                            None if mean is None else np.asarray(mean)[sub])
    if pick.vertex_id is not None:
        pick = replace(pick, vertex_id=int(sub[pick.vertex_id]))
    return pick


def _pick_hypotheses(points_lps: np.ndarray, gaussian: np.ndarray, clusters, canal: EarCanal, to_head,
                     lateral_lps: np.ndarray, mean: np.ndarray | None = None) -> TragusPick:
    """``_pick_tragus`` for the canal's entrance; when the canal's own axis and the inter-canal line
    disagree by more than ``ALT_AXIS_DEG`` the entrance along the line is a second hypothesis: both
    picks within ``HYPOTHESES_AGREE_MM`` confirm each other (or lie on one bump, ``_same_bump``); when
    exactly one of them has full evidence (``_strong``) and ``RESOLVE_FLAP_RATIO`` times the other's flap
    vertices, it is kept unflagged with the reason in ``resolved`` (session 5); else the one with more
    flap evidence is kept and flagged (the canal's deep part is only 30-60 voxels: its direction was 30 deg off on
    tuning seed 33, whose pick then lay 18 mm off)."""
    from dataclasses import replace

    pick = _pick_tragus(points_lps, gaussian, clusters, canal, to_head, lateral_lps, mean)
    if not canal.found or canal.opening_alt_lps is None or not pick.found:
        return pick
    alt_canal = replace(canal, opening_lps=canal.opening_alt_lps, axis_lps=None, axis_source="inter-canal line",
                        opening_alt_lps=None)
    alt = _pick_tragus(points_lps, gaussian, clusters, alt_canal, to_head, lateral_lps, mean)
    if not alt.found:
        return pick
    d = float(np.linalg.norm(alt.position_lps - pick.position_lps))
    if d <= HYPOTHESES_AGREE_MM:
        return pick
    same = _same_bump(points_lps, pick, alt, lateral_lps)
    if same is not None:
        return same
    keep = pick if (not pick.weak, pick.n_flap) >= (not alt.weak, alt.n_flap) else alt
    why = f"the canal's axis and the inter-canal line give tragi {d:.0f} mm apart"
    other = alt if keep is pick else pick
    if (_strong(keep) and not _strong(other)
            and keep.n_flap >= RESOLVE_FLAP_RATIO * max(other.n_flap, 1)):
        # one hypothesis shows a tragus (a convex-peak cluster on the flap in front of its opening, a defined
        # apex at the tragus's distance from it), the other does not (no cluster there, an ill-defined apex, a
        # cluster off the flap): the evidence decides (tuning seeds 30, 33 at 1 mm: the strong one 0.4 and
        # 0.9 mm off, the weak one 17-19 mm); placed unflagged, its confidence capped by the pipeline
        src = "canal's axis" if keep is pick else "inter-canal line"
        return replace(keep, resolved=(f"{why}; the {src} hypothesis shows the tragus ({keep.n_flap} convex-peak "
                                       f"vertices on the flap), the other not ({other.weak or 'fewer vertices'})"))
    return replace(keep, weak="; ".join(w for w in (keep.weak, why) if w))


RESOLVE_FLAP_RATIO = 1.5    # the chosen hypothesis needs this many times the other's flap vertices


def _strong(p: TragusPick) -> bool:
    """A tragus pick with full evidence: a convex-peak cluster on the flap in front of the opening
    (``flap_cluster``, at least ``MIN_FLAP_VERTICES``) and no weak-evidence reason (apex defined, at the
    tragus's distance from the opening, in front of it at its level)."""
    return p.found and not p.weak and p.rule == "flap_cluster" and p.n_flap >= MIN_FLAP_VERTICES


def _same_bump(points_lps: np.ndarray, a: TragusPick, b: TragusPick, lateral: np.ndarray) -> TragusPick | None:
    """Two hypotheses' picks more than ``HYPOTHESES_AGREE_MM`` apart that lie on one bump: climbing the
    skin freely (``climb_apex`` without the canal-frame limits) from both reaches the same top within
    ``HYPOTHESES_AGREE_MM``, and one of them is at that top (within ``CAP_MM`` + 0.4 mm) with strong
    evidence: that one is the apex (the other stopped on the flank at its canal frame's height limit:
    bench seed 1076, a canal axis 30 deg off the inter-canal line put its entrance 6 mm low). Else None."""
    tops = []
    for p in (a, b):
        dd = points_lps - p.position_lps
        region = np.flatnonzero(np.all(np.abs(dd) <= CLIMB_MM, axis=1))
        tops.append(climb_apex(points_lps, region, p.position_lps, lateral))
    if float(np.linalg.norm(tops[0] - tops[1])) > HYPOTHESES_AGREE_MM:
        return None
    for p, top in ((a, tops[0]), (b, tops[1])):
        if not p.weak and float(np.linalg.norm(p.position_lps - top)) <= CAP_MM + 0.4:
            return p
    return None


def _pick_tragus(points_lps: np.ndarray, gaussian: np.ndarray, clusters, canal: EarCanal, to_head,
                 lateral_lps: np.ndarray, mean: np.ndarray | None = None) -> TragusPick:
    """The tragus: the convex flap that overhangs the canal opening from the front (module docstring).

    In the canal's own frame (``canal_frame``), the candidate cluster with the most vertices in the flap
    region (``_flap_mask``: in front of the opening, at the canal's level, within ``SEARCH_MM``) is the
    tragus; its apex is the most lateral point in the head frame among those vertices (``refine_peak``).
    Weaker evidence, each flagged with the reason (``weak``): no cluster there but one within
    ``SEARCH_WIDE_MM`` (rule ``wide_cluster``); no cluster at all: the most lateral convex skin point of
    the flap region (``flap_skin``; ``mean``: mean curvature per vertex, convex > 0). A canal estimated
    rather than found (``canal.found`` with ``axis_source`` "estimated") is passed through as weak."""
    estimated = canal.found and canal.axis_source == "estimated"
    if not canal.found or estimated:
        if not clusters:
            return TragusPick(False, None, None, 0, 0.0, np.inf, canal.reason)
        # no canal on this side: the thesis's rule without its canal estimate (largest cluster of the ear
        # region, its most lateral point), flagged; with an estimate mirrored from the other side (whose
        # roll is unknown), the largest cluster within SEARCH_WIDE_MM + 15 mm of it
        pool = clusters
        if estimated:
            near = [c for c in clusters if float(np.min(np.linalg.norm(points_lps[c.vertex_ids] - canal.opening_lps,
                                                                       axis=1))) <= SEARCH_WIDE_MM + 15.0]
            pool = near or clusters
        c = max(pool, key=lambda c: c.size)
        ids = c.vertex_ids
        top = ids[int(np.argmax(gaussian[ids]))]
        pos = refine_peak(points_lps, ids, top, lateral_lps)
        return TragusPick(True, pos, int(top), int(c.size), float(gaussian[top]),
                          float(np.linalg.norm(pos - canal.opening_lps)) if estimated else np.inf,
                          "largest convex-peak cluster of the ear region (no ear canal)",
                          f"{canal.reason}: largest convex-peak cluster of the ear region, not checked against "
                          f"the canal", "ear_cluster")
    est = canal.opening_lps
    loc = canal_frame(canal, _head_axes(to_head))
    best = None
    for search, half_h, rule in ((SEARCH_MM, FLAP_HALF_HEIGHT_MM, "flap_cluster"),
                                 (SEARCH_WIDE_MM, FLAP_HALF_HEIGHT_WIDE_MM, "wide_cluster")):
        for c in clusters:
            q = (points_lps[c.vertex_ids] - est) @ loc
            inside = _flap_mask(q, search, half_h)
            n_in = int(inside.sum())
            if n_in and (best is None or n_in > best[0]):
                best = (n_in, c, c.vertex_ids[inside], rule)
        if best is not None:
            break
    if best is not None:
        n_in, c, ids, rule = best
        top = ids[int(np.argmax(gaussian[ids]))]
        # the apex: among the cluster's vertices in front of the canal and at its level, up to
        # SEARCH_WIDE_MM from the opening (the cluster was chosen by its vertices within ``search``)
        q = (points_lps[c.vertex_ids] - est) @ loc
        apex_ok = (_flap_mask(q, SEARCH_WIDE_MM, FLAP_HALF_HEIGHT_WIDE_MM if rule == "wide_cluster" else FLAP_HALF_HEIGHT_MM)
                   & (q[:, 1] >= APEX_MIN_ANTERIOR_MM) & (np.abs(q[:, 2]) <= APEX_HALF_HEIGHT_MM))
        allowed = c.vertex_ids[apex_ok]
        if allowed.size and top not in set(allowed.tolist()):
            top = allowed[int(np.argmax(gaussian[allowed]))]
        pos = refine_peak(points_lps, c.vertex_ids, top, lateral_lps, allowed=allowed)
        pos0 = pos
        region = _apex_region(points_lps, est, loc, pos,
                              FLAP_HALF_HEIGHT_WIDE_MM if rule == "wide_cluster" else FLAP_HALF_HEIGHT_MM)
        pos = climb_apex(points_lps, region, pos, lateral_lps)
        drops = apex_profile(points_lps, pos, lateral_lps, _head_axes(to_head)[:, 2])
        d = float(np.linalg.norm(pos - est))
        weak = []
        if not allowed.size:
            weak.append("no part of the convex-peak cluster lies in front of the canal at its level")
        if d > APEX_FAR_MM:
            weak.append(f"apex {d:.0f} mm from the canal opening (the tragus lies 6-12 mm from it)")
        if rule == "wide_cluster":
            weak.append(f"no convex-peak cluster in front of the ear canal within {SEARCH_MM:.0f} mm; the nearest "
                        f"one, {d:.0f} mm from the opening")
        for drop, where in zip(drops, ("above/below", "in front of/behind")):
            if np.isfinite(drop) and drop < APEX_FLAT_MM:
                weak.append(f"apex ill-defined: the skin {where} it drops only {drop:.2f} mm within "
                            f"{PROFILE_MM[1]:.0f} mm (a flat or z-smeared tragus: its most lateral point is a plateau)")
        if n_in < MIN_FLAP_VERTICES:
            weak.append(f"small tragus evidence ({n_in} convex-peak vertices in front of the canal)")
        reason = ("convex-peak cluster on the flap in front of the ear canal" if rule == "flap_cluster"
                  else "convex-peak cluster near the ear canal (none on the flap in front of it)")
        return TragusPick(True, pos, int(top), int(c.size), float(gaussian[top]), d, reason, "; ".join(weak), rule,
                          n_in, float(np.linalg.norm(pos - pos0)), *drops)
    # no convex-peak cluster near the canal: the most lateral convex skin point of the flap region
    q = (points_lps - est) @ loc
    inside = _flap_mask(q, SEARCH_MM, FLAP_HALF_HEIGHT_MM)
    if mean is not None:
        inside &= np.asarray(mean) > 0
    ids = np.flatnonzero(inside)
    if ids.size == 0:
        return TragusPick(False, None, None, 0, 0.0, np.inf,
                          f"no skin in front of the ear canal opening within {SEARCH_MM:.0f} mm (ear not imaged?)")
    h = points_lps[ids] @ (np.asarray(lateral_lps, float) / max(float(np.linalg.norm(lateral_lps)), 1e-12))
    top = int(ids[int(np.argmax(h))])
    pos = refine_peak(points_lps, ids, top, lateral_lps, allowed=ids)
    weak = ["no convex-peak cluster near the ear canal: the most lateral convex skin point in front of it"]
    return TragusPick(True, pos, top, 0, float(gaussian[top]), float(np.linalg.norm(pos - est)),
                      "most lateral convex skin point in front of the ear canal", "; ".join(weak), "flap_skin")


def _apex_region(points_lps: np.ndarray, est: np.ndarray, loc: np.ndarray, centre: np.ndarray,
                 half_height_mm: float) -> np.ndarray:
    """Ids of the skin vertices within ``CLIMB_MM`` + ``APEX_SEARCH_MM`` of ``centre`` (the climb and then
    the top's cap) where the apex may lie: in front of the canal opening ``est`` at its level (canal
    frame ``loc``; the apex rules of ``_pick_tragus``)."""
    reach = CLIMB_MM + APEX_SEARCH_MM
    d = points_lps - centre
    near = np.flatnonzero(np.all(np.abs(d) <= reach, axis=1))
    near = near[np.linalg.norm(d[near], axis=1) <= reach]
    q = (points_lps[near] - est) @ loc
    ok = (_flap_mask(q, SEARCH_WIDE_MM, half_height_mm) & (q[:, 1] >= APEX_MIN_ANTERIOR_MM)
          & (np.abs(q[:, 2]) <= APEX_HALF_HEIGHT_MM))
    return near[ok]


def climb_apex(points_lps: np.ndarray, region: np.ndarray, start: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """The apex as the local maximum of the lateral height on the skin, not only on the cluster.

    The convex-peak cluster says *which* bump is the tragus; its apex is that bump's most lateral point,
    which need not lie in the cluster: at a higher C_gauss threshold the cluster can shrink to the
    tragus's lower flank, where it meets the cheek (bench seeds 36, 1063, 1073, 1076, 1091: the retry at
    0.02 mm^-2 kept 27-64 vertices there and the apex landed 3.4-5 mm below the real one, on the
    cluster's upper edge). From ``start`` (the cluster's apex) the climb moves to the most lateral skin
    vertex within ``CLIMB_STEP_MM`` while that rises, inside ``region`` (``_apex_region``: in front of
    the canal at its level; the climb within ``CLIMB_MM`` of ``start``); the apex is then refined on the top's cap (the skin
    within ``CAP_MM`` of its height connected to it, ``refine_peak``), so a flat, z-smeared top gives
    its plateau's centre, not the end the climb arrived at. ``start`` is kept when the result is within
    0.3 mm of it or lower. Hand-written: a steepest ascent on a point set (no library one)."""
    from scipy.spatial import cKDTree

    lateral = np.asarray(lateral, float) / max(float(np.linalg.norm(lateral)), 1e-12)
    if region.size < 8:
        return start
    p = points_lps[region]
    h = p @ lateral
    tree = cKDTree(p)
    gap, cur = tree.query(start)
    cur = int(cur)
    if gap > CLIMB_STEP_MM:
        return start                                  # the cluster's apex lies outside the apex region
    reach = np.linalg.norm(p - start, axis=1) <= CLIMB_MM
    reach[cur] = True
    for _ in range(4 * int(CLIMB_MM / CLIMB_STEP_MM) + 4):
        nb = np.asarray(tree.query_ball_point(p[cur], CLIMB_STEP_MM), int)
        nb = nb[reach[nb]]
        nxt = int(nb[int(np.argmax(h[nb]))])
        if h[nxt] <= h[cur] + 1e-6:
            break
        cur = nxt
    # the top's cap: skin within CAP_MM of its height and connected to it (a flat, z-smeared top is one
    # plateau whose centre is the apex, not its first vertex; a separate bump of equal height is not in it)
    cap = np.zeros(len(p), bool)
    cap[cur] = True
    front = [cur]
    high = h >= h[cur] - CAP_MM
    while front:
        nb = np.unique(np.concatenate([np.asarray(n, int) for n in tree.query_ball_point(p[front], CLIMB_STEP_MM)]))
        nb = nb[high[nb] & ~cap[nb]]
        cap[nb] = True
        front = nb.tolist()
    ci = np.flatnonzero(cap)
    mid = int(ci[int(np.argmin(np.linalg.norm(p[ci] - p[ci].mean(axis=0), axis=1)))])   # the cap's centre
    pos = refine_peak(points_lps, region[ci], int(region[mid]), lateral, allowed=region[ci])
    if float(pos @ lateral) < float(start @ lateral) - 0.1 or float(np.linalg.norm(pos - start)) < 0.3:
        return start                                  # the cluster's apex is the top already
    return pos


def apex_profile(points_lps: np.ndarray, apex: np.ndarray, lateral: np.ndarray,
                 superior: np.ndarray) -> tuple[float, float]:
    """How well the apex is defined: the skin's drop along ``lateral`` at ``PROFILE_MM`` from the apex,
    (above/below: the smaller of the two, along the head's ``superior`` axis; in front/behind: the
    smaller of the two), each the highest skin vertex in a ``PROFILE_SECTOR_DEG`` sector. A flat
    lateral profile (a z-smeared or flattened tragus) gives a drop near 0 along that direction: the
    most lateral point is then ill-defined there. NaN when a sector holds no skin."""
    lat = np.asarray(lateral, float) / max(float(np.linalg.norm(lateral)), 1e-12)
    sup = np.asarray(superior, float) - float(np.asarray(superior, float) @ lat) * lat
    sup /= max(float(np.linalg.norm(sup)), 1e-12)
    fwd = np.cross(lat, sup)
    d = points_lps - apex
    near = np.flatnonzero(np.all(np.abs(d) <= PROFILE_MM[1], axis=1))
    q = d[near]
    h, u, v = q @ lat, q @ sup, q @ fwd
    r = np.hypot(u, v)
    ring = (r >= PROFILE_MM[0]) & (r <= PROFILE_MM[1])
    ang = np.degrees(np.arctan2(v, u))
    out = []
    for centres in ((0.0, 180.0), (90.0, -90.0)):
        drops = []
        for a in centres:
            da = np.abs((ang - a + 180.0) % 360.0 - 180.0)
            sel = ring & (da <= PROFILE_SECTOR_DEG)
            drops.append(float(-np.max(h[sel])) if np.any(sel) else float("nan"))
        out.append(float(np.min(drops)) if np.all(np.isfinite(drops)) else float("nan"))
    return out[0], out[1]


def _fit_apex(points_lps: np.ndarray, n: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, bool]:
    """Quadratic height field along ``n`` around ``centre``; its maximum (or the highest vertex)."""
    near = np.flatnonzero(np.linalg.norm(points_lps - centre, axis=1) <= APEX_FIT_MM)
    if near.size < 8:
        return centre.copy(), False
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    q = points_lps[near] - centre
    x, y, z = q @ u, q @ v, q @ n
    a = np.stack([x * x, y * y, x * y, x, y, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    hess = np.array([[2 * coef[0], coef[2]], [coef[2], 2 * coef[1]]])
    if np.all(np.linalg.eigvalsh(hess) < 0):
        st = np.linalg.solve(hess, -coef[3:5])
        if np.linalg.norm(st) <= 0.6 * APEX_FIT_MM:
            hz = coef[0] * st[0] ** 2 + coef[1] * st[1] ** 2 + coef[2] * st[0] * st[1] + coef[3] * st[0] \
                + coef[4] * st[1] + coef[5]
            return centre + st[0] * u + st[1] * v + hz * n, True
    return centre.copy(), False


def refine_peak(points_lps: np.ndarray, ids: np.ndarray, top: int, axis: np.ndarray,
                allowed: np.ndarray | None = None) -> np.ndarray:
    """Sub-vertex apex of the tragus: its most lateral point along ``axis`` (the head frame's lateral
    direction on that side, from the ear canals; thesis Fig. 52 shows "the most lateral point of the
    tragus").

    The cluster's vertices within ``APEX_SEARCH_MM`` of the highest-C_gauss vertex ``top`` are the
    search set (the C_gauss peak often sits on the tragus's flank, where it meets the incisura); the cap of those within ``CAP_MM`` of the highest one along ``axis`` is averaged (an
    elongated tragus has a flat top, where the single highest vertex wanders with the mesh), and a
    least-squares quadratic height field over the plane normal to ``axis`` around that centroid gives
    the apex when it is a maximum inside the patch; else the cap centroid lifted to the cap's height.
    ``allowed``: optional vertex ids the search set is limited to (those not behind the canal entrance);
    ignored when that would leave it empty.
    """
    axis = np.asarray(axis, float) / max(float(np.linalg.norm(axis)), 1e-12)
    p0 = points_lps[top]
    cand = ids[np.linalg.norm(points_lps[ids] - p0, axis=1) <= APEX_SEARCH_MM]
    if allowed is not None:
        kept = np.intersect1d(cand, allowed)
        if kept.size:
            cand = kept
    h = points_lps[cand] @ axis
    cap = cand[h >= h.max() - CAP_MM]
    c = points_lps[cap].mean(axis=0)
    c = c + (float(h.max()) - float(c @ axis)) * axis
    fitted, ok = _fit_apex(points_lps, axis, c)
    if ok and np.linalg.norm(fitted - c) <= APEX_FIT_MM:
        return fitted
    return c
