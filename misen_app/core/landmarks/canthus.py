"""Step 6a: the medial canthi (thesis §4.3.6-4.3.7).

For each eye region the candidate clusters' curve skeletons are computed (``skeleton``). The thesis's
rule: a cluster whose skeleton has two branch points is the eye (open or partly open); otherwise the
cluster with the longest skeleton and no branch points (closed eye); otherwise retry at another
threshold. Its most medial vertex is the medial canthus.

Departures:
- "Most medial" is measured in the head frame (distance to the mid-sagittal plane along the head's
  lateral axis, refined from the detected ear canals), not along the image x axis, so a rolled or
  yawed head gives the same vertex.
- When no fissure-like cluster has 0 or 2 branch points (a skeleton with 1 or 3+ branches), the
  largest fissure-like cluster is used at a lower confidence (rule "largest_fissure_like") instead of
  reporting nothing.
- A cluster must look like a palpebral fissure: at least ``MIN_FISSURE_MM`` wide and no taller than
  wide (``FISSURE_ASPECT``); the vertical valley beside the nose passes the curvature test too and
  would otherwise win on length.
- Final step (``recess_bottom``): the medial canthus lies at the bottom of the recess where the lids
  meet, medial to the eye; the thresholded cluster's medial tip usually sits on the recess's front
  wall (2-4 mm anterior on the head phantom). We move to the skin vertex within ``RECESS_MM`` that is
  deepest along the local face normal (mean over ``FACE_NORMAL_MM``).
- Then (``refine_corner``, run by ``pipeline``) to the sharpest concave point within
  ``CORNER_SEARCH_MM`` at a fine curvature scale: the pit where the lid margins meet. On scans finer
  than the skin mesh (0.5-0.6 mm slices, mesh strided to ~1 mm) the pipeline contours a local patch at
  the CT's own resolution for this step (``pipeline._local_skin_mesh_fn``).
- Crease fragments (``pipeline.find_canthi``): an unbranched cluster whose medial band is narrower than
  ``pipeline.WEAK_TIP_SPREAD_MM`` is a piece of the lid crease, and its medial end is not the canthus
  (all 5 such picks among 80 canthi of bench seeds 0 and 1 were 1.6-4.2 mm off, no other pick had a
  band under 9 mm); when the other side's cluster is sound, the corner search starts at its mirror
  image in the head frame instead (confidence x 0.8).
- Ambiguity (``medial_tip``): C_mean-weighted centroid of the medial band;
  the band's size is reported and lowers the confidence when large (the rule was ambiguous there).

Measured (``misen bench landmarks --cases 20``, 40 canthi; yaw +-30, pitch +-20, roll +-15 deg,
0.5-1.0 mm, 2-20 HU, open/closed/partial eyes): seed 0 mean 0.79 mm, max 2.16 mm (before the 1-ring
corner scale, the crease-fragment rule and the native-resolution patch: 1.09 / 3.88); ``--seed 1``
mean 0.72, max 2.14 (before: 1.34 / 6.10). The errors left are largest at 1.0 mm slices (mean ~1.0-1.1
mm, no finer patch to be had) and on closed eyes, whose pit tends to lie ~0.5 mm medial of the
phantom's "medial end of the valley between the lids" (bias measured before the native patch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from misen_app.core.landmarks.skeleton import curve_skeleton

MIN_FISSURE_MM = 8.0
FISSURE_ASPECT = 0.9
TIP_BAND_MM = 1.5
CORNER_PATCH_MM = 14.0
CORNER_RADIUS_MM = 1.0
CORNER_SEARCH_MM = 5.5
CORNER_TOP_FRACTION = 0.10
CORNER_SMOOTHING_RINGS = 1
RECESS_MM = 5.0
FACE_NORMAL_MM = 10.0


@dataclass(frozen=True)
class CanthusPick:
    found: bool
    position_lps: np.ndarray | None
    vertex_id: int | None
    cluster_size: int
    n_branch_points: int
    skeleton_length_mm: float
    rule: str
    reason: str
    tip_spread_mm: float = 0.0


def _fissure_like(points_head: np.ndarray, skel) -> tuple[bool, float]:
    """A palpebral fissure (closed eye: a crease; open: the ring around the opening) is at least
    ``MIN_FISSURE_MM`` wide (head-frame x) and wider than ``FISSURE_ASPECT`` times its height; the
    valley beside the nose is tall and narrow. Returns (ok, width/height)."""
    ext = points_head.max(axis=0) - points_head.min(axis=0)
    aspect = float(ext[0] / max(ext[2], 1e-6))
    wide = max(skel.length_mm, float(ext[0])) >= MIN_FISSURE_MM and float(ext[0]) >= 0.5 * MIN_FISSURE_MM
    return (wide and aspect >= FISSURE_ASPECT), aspect


def choose_eye_cluster(clusters, points_lps: np.ndarray, to_head):
    """Apply the thesis's skeleton rule to one eye region's clusters.

    Returns (cluster | None, skeleton | None, rule, reason). rule: "two_branch_points" |
    "longest_unbranched" | "none".
    """
    two, unbranched, other, rejected = [], [], [], []
    for c in clusters:
        pts = points_lps[c.vertex_ids]
        skel = curve_skeleton(pts)
        ok, aspect = _fissure_like(to_head(pts), skel)
        if not ok:
            rejected.append((c, skel, aspect))
            continue
        if skel.n_branch_points == 2:
            two.append((c, skel))
        elif skel.n_branch_points == 0:
            unbranched.append((c, skel))
        else:
            other.append((c, skel))
    if two:
        c, s = max(two, key=lambda t: t[0].size)
        return c, s, "two_branch_points", "cluster with two skeleton branch points (open or partly open eye)"
    if unbranched:
        c, s = max(unbranched, key=lambda t: t[1].length_mm)
        return c, s, "longest_unbranched", "longest unbranched skeleton (closed eye)"
    if other:
        c, s = max(other, key=lambda t: t[0].size)
        return c, s, "largest_fissure_like", (f"largest fissure-like cluster ({s.n_branch_points} branch points; "
                                              "the thesis's 0/2 rule did not apply)")
    return None, None, "none", (f"{len(clusters)} cluster(s), none fissure-like with 0 or 2 branch points"
                                if clusters else "no valley cluster in this eye region")


def medial_tip(points_lps: np.ndarray, mean_curv: np.ndarray, ids: np.ndarray, to_head) -> tuple[np.ndarray, int, float]:
    """The cluster's medial tip: (position, vertex id, tip spread in mm).

    The most medial vertex (head frame |x|) is the thesis's rule; its position along the valley is
    refined as the C_mean-weighted centroid of the vertices within ``TIP_BAND_MM`` of the most medial
    x (it follows the valley floor instead of the threshold's ragged edge). When the cluster's medial
    end is a wall rather than a point (a valley running vertically beside the nose), every vertex of
    that wall is "most medial" within a millimetre and the rule is ill-defined: ``spread`` (the size
    of that medial band) then lowers the confidence (``pipeline``) so the landmark is flagged.
    """
    h = to_head(points_lps[ids])
    med = np.abs(h[:, 0])
    i0 = int(np.argmin(med))
    band = np.flatnonzero(med <= med[i0] + TIP_BAND_MM)
    spread = float(np.max(np.linalg.norm(h[band] - h[band].mean(axis=0), axis=1))) * 2.0 if band.size > 1 else 0.0
    w = np.clip(-mean_curv[ids[band]], 0, None)
    if w.sum() <= 0:
        return points_lps[ids[i0]].copy(), int(ids[i0]), spread
    pos = (points_lps[ids[band]] * w[:, None]).sum(axis=0) / w.sum()
    return pos, int(ids[i0]), spread


def recess_bottom(points_lps: np.ndarray, normals: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int, float]:
    """The bottom of the medial canthal recess near ``start``: the skin vertex within ``RECESS_MM``
    that lies deepest along the face's local outward direction (the mean normal over
    ``FACE_NORMAL_MM``). Frame-free (pitch does not matter). Returns (position, vertex, depth moved mm)."""
    d = np.linalg.norm(points_lps - start, axis=1)
    face = d <= FACE_NORMAL_MM
    n = normals[face].mean(axis=0)
    norm = float(np.linalg.norm(n))
    near = np.flatnonzero(d <= RECESS_MM)
    if norm < 1e-6 or near.size == 0:
        i = int(np.argmin(d))
        return points_lps[i].copy(), i, 0.0
    n /= norm
    depth = (points_lps[near] - start) @ n
    i = int(near[int(np.argmin(depth))])
    if d[i] > 0.8 * RECESS_MM:
        # the deepest point is at the edge of the search ball: the surface keeps descending (a long
        # crease, not a recess), so there is no bottom here; keep the cluster's medial tip
        j = int(np.argmin(d))
        return points_lps[j].copy(), j, 0.0
    return points_lps[i].copy(), i, float(-depth.min())


def refine_corner(mesh, start_lps: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Sub-cluster refinement: the sharpest concave point near ``start_lps``.

    Where the lid margins meet, the skin forms a small pit, sharper than the broad medial canthal
    recess around it. The curvature at the landmarks' scale (1/100 of the diagonal, 10 rings) blurs
    it away, so it is recomputed on a local patch (``CORNER_PATCH_MM``) at a fine scale
    (``CORNER_RADIUS_MM``, ``CORNER_SMOOTHING_RINGS`` ring of averaging), and the C_mean-weighted centroid of the most concave vertices
    within ``CORNER_SEARCH_MM`` (the ``CORNER_TOP_FRACTION`` most negative) is taken, on the tangent
    plane of the sharpest one. The three constants were chosen on 8 bench phantoms (mean error 1.50 ->
    1.33 mm over the variants tried: search 3-6.5 mm, radius 1.0-1.6 mm, fraction 2-10 %).
    ``CORNER_SMOOTHING_RINGS`` = 1 (was 2): on the 80 canthi of bench seeds 0 and 1 (40 each), mean
    error 1.09 -> 0.95 mm (seed 0) and 1.34 -> 1.11 mm (seed 1), max 3.9 -> 3.1 and 6.1 -> 4.2 mm; a
    second ring blurs the pit into the recess. Variants tried on the same cases (search 4-7 mm,
    fraction 3-20 %, squared weights, two iterations, only vertices within 1.5-3 mm of the sharpest)
    were within 0.05 mm of it or worse on one of the two seed ranges.
    Along a uniform crease (no pit; the analytic test head's groove) the move is arbitrary within
    ``CORNER_SEARCH_MM``: requiring a distinct pit (30 % sharper) cost 1-2 mm on closed-eye phantoms,
    whose pits are shallow, so it is not required.
    Returns (position, distance moved, fine C_mean there)."""
    from misen_app.core.landmarks.curvature import compute_curvature

    pts = np.asarray(mesh.points)
    d = np.linalg.norm(pts - start_lps, axis=1)
    ids = np.flatnonzero(d <= CORNER_PATCH_MM)
    if ids.size < 50:
        return np.asarray(start_lps, float).copy(), 0.0, float("nan")
    patch = mesh.extract_points(ids, adjacent_cells=False).extract_surface(algorithm=None).triangulate().clean()
    if patch.n_points < 50 or patch.n_cells < 50:
        return np.asarray(start_lps, float).copy(), 0.0, float("nan")
    c = compute_curvature(patch, radius_mm=CORNER_RADIUS_MM, smoothing_rings=CORNER_SMOOTHING_RINGS)
    p = np.asarray(patch.points)
    near = np.flatnonzero(np.linalg.norm(p - start_lps, axis=1) <= CORNER_SEARCH_MM)
    if near.size < 5:
        return np.asarray(start_lps, float).copy(), 0.0, float("nan")
    h = c.mean[near]
    k = max(3, int(round(CORNER_TOP_FRACTION * near.size)))
    top = near[np.argsort(h)[:k]]
    w = np.clip(-c.mean[top], 0, None)
    if w.sum() <= 0:
        return np.asarray(start_lps, float).copy(), 0.0, float("nan")
    pos = (p[top] * w[:, None]).sum(axis=0) / w.sum()
    best = top[0]
    n = c.normals[best]
    pos = pos - float((pos - p[best]) @ n) * n       # onto the tangent plane of the sharpest vertex
    return pos, float(np.linalg.norm(pos - start_lps)), float(c.mean[best])


def pick_canthus(clusters, points_lps: np.ndarray, mean_curv: np.ndarray, to_head,
                 normals: np.ndarray | None = None) -> CanthusPick:
    c, skel, rule, reason = choose_eye_cluster(clusters, points_lps, to_head)
    if c is None:
        return CanthusPick(False, None, None, 0, -1, 0.0, rule, reason, 0.0)
    pos, vid, spread = medial_tip(points_lps, mean_curv, c.vertex_ids, to_head)
    if normals is not None:
        pos, vid, _moved = recess_bottom(points_lps, normals, pos)
    return CanthusPick(True, pos, vid, c.size, skel.n_branch_points, skel.length_mm, rule, reason, spread)
