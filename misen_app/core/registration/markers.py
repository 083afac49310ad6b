"""Radiopaque marker detection in CT and order-free pairing with a measured marker set.

Detection (:func:`detect_markers`): threshold at a high density (default 2000 HU, above cortical bone in
most scanners), label 26-connected components (``scipy.ndimage.label``), grow each by one voxel to take
in the partial-volume rim, weight voxels by HU above the local background (median of the next shell),
and keep the roughly spherical blobs of the expected size (weighted second-moment eigenvalue ratio;
partial-volume volume). Each marker starts at the intensity-weighted centroid and is refined to its
image's centre of point symmetry (L1 asymmetry minimised over a box of about the marker radius), which
is insensitive to bone or a support post touching one side; LPS mm. Markers
need a few voxels across: a 2 mm marker in 1 mm voxels peaks near cortical-bone HU and is missed.

Pairing (:func:`pair_markers`): the correspondence between detected markers and a measured set (e.g.
coordinate-measuring-machine points) is unknown. Rigid motion preserves inter-point distances, so for a
basis triangle of well-spread measured markers every detected triple with matching side lengths gives a
rigid hypothesis; each is verified by mapping all measured markers, solving the assignment on Euclidean
distances (Hungarian, ``scipy.optimize.linear_sum_assignment``) and checking every residual against a
tolerance. Exactly one distinct verified assignment is accepted; several (symmetric or near-symmetric
configurations) raise :class:`MarkerPairingError`, as do count mismatches and no consistent pairing.

Hand-written because no maintained library pairs point sets by rigid-invariant hypotheses with an
ambiguity test; the building blocks (labelling, assignment, SVD registration) come from scipy/numpy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from misen_app.core.registration.rigid import RegistrationError, register_points


class MarkerPairingError(RegistrationError):
    """Detected and measured markers cannot be paired unambiguously."""


@dataclass(frozen=True)
class DetectedMarkers:
    """Markers found in a CT. ``points_lps`` (K, 3) mm; per marker ``volume_mm3``, ``sphericity``
    (sqrt of the smallest/largest second-moment eigenvalue, 1 for a ball) and ``peak_hu``.
    ``rejected`` lists (centroid_lps, reason) of high-density blobs that were not markers."""

    points_lps: np.ndarray
    volume_mm3: np.ndarray
    sphericity: np.ndarray
    peak_hu: np.ndarray
    rejected: tuple[tuple[tuple[float, float, float], str], ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def __len__(self) -> int:
        return len(self.points_lps)


def _symmetric_centroid(contrast: np.ndarray, offs: np.ndarray, start_ijk: np.ndarray, radius_vox: int = 2
                        ) -> np.ndarray:
    """Centre of point symmetry of the marker's image: c minimising sum |g(x) - g(2c - x)| (L1, so a
    contaminated rim on one side, e.g. a marker touching bone or a support post, counts only linearly),
    over a box of +-``radius_vox`` voxels around the intensity centroid ``start_ijk``. ``contrast`` is HU
    above background indexed [k, j, i] from ``offs`` (k, j, i); positions are voxel (i, j, k)."""
    from scipy import ndimage, optimize

    c0 = np.asarray(start_ijk, dtype=float)
    r = np.arange(-radius_vox, radius_vox + 1)
    base = np.round(c0).astype(int)
    ii, jj, kk = np.meshgrid(base[0] + r, base[1] + r, base[2] + r, indexing="ij")
    pts = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1).astype(float)
    g = ndimage.map_coordinates(contrast, (pts - offs[::-1])[:, ::-1].T, order=1, mode="constant", cval=0.0)
    keep = g > 0.05 * g.max() if g.max() > 0 else np.ones(len(g), bool)
    pts, g = pts[keep], g[keep]
    scale = float(g.sum()) or 1.0

    def cost(c):
        gm = ndimage.map_coordinates(contrast, ((2.0 * c - pts) - offs[::-1])[:, ::-1].T, order=1,
                                     mode="constant", cval=0.0)
        return float(np.abs(g - gm).sum()) / scale

    res = optimize.minimize(cost, c0, method="Nelder-Mead",
                            options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 300,
                                     "initial_simplex": c0 + 0.3 * np.vstack([np.zeros(3), np.eye(3)])})
    c = np.asarray(res.x, dtype=float)
    return c if np.linalg.norm(c - c0) < 1.5 else c0


def detect_markers(volume, threshold_hu: float = 2000.0, diameter_mm: float | None = None,
                   volume_range_mm3: tuple[float, float] | None = None, min_sphericity: float = 0.6,
                   symmetric: bool = True, progress=None, cancel=None) -> DetectedMarkers:
    """Detect spherical high-density markers in ``volume`` (a :class:`misen_app.core.volume.Volume`, HU).

    ``diameter_mm``: expected marker diameter; accepted partial-volume (effective) volumes are 0.4-2.5x
    the ball's. Without it, ``volume_range_mm3`` (default 1-4000 mm^3). ``symmetric``: refine each
    centroid with the point-symmetric weighting of :func:`_symmetric_centroid` (robust to bone contact).
    """
    from scipy import ndimage

    from misen_app.pipelines.progress import check_cancel, report

    arr = np.asarray(volume.array)
    spacing = volume.spacing  # (i, j, k)
    voxel_mm3 = float(abs(np.linalg.det(volume.voxel_to_lps[:3, :3])))
    if diameter_mm is not None:
        if not diameter_mm > 0:
            raise ValueError("diameter_mm must be positive")
        ball = np.pi / 6.0 * diameter_mm ** 3
        vmin, vmax = 0.4 * ball, 2.5 * ball
    elif volume_range_mm3 is not None:
        vmin, vmax = volume_range_mm3
    else:
        vmin, vmax = 1.0, 4000.0
    report(progress, 0.05, "thresholding")
    mask = arr > threshold_hu
    labels, n = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    check_cancel(cancel)
    report(progress, 0.3, f"{n} high-density components")
    objects = ndimage.find_objects(labels)
    pts, vols, sph, peaks, rejected = [], [], [], [], []
    for lab, sl in enumerate(objects, start=1):
        if sl is None:
            continue
        if lab % 50 == 0:
            check_cancel(cancel)
        # Grow the box by 3 voxels for the rim and the background shell.
        sl2 = tuple(slice(max(s.start - 3, 0), min(s.stop + 3, dim)) for s, dim in zip(sl, arr.shape))
        sub_lab = labels[sl2] == lab
        offs = np.array([s.start for s in sl2])
        sub = arr[sl2].astype(float)
        # Partial-volume region: the component grown by one voxel; local background: the next shell.
        grown = ndimage.binary_dilation(sub_lab, structure=np.ones((3, 3, 3), dtype=bool))
        shell = ndimage.binary_dilation(grown, structure=np.ones((3, 3, 3), dtype=bool)) & ~grown
        background = float(np.median(sub[shell])) if shell.any() else float(sub[~sub_lab].min(initial=0.0))
        peak = float(sub[sub_lab].max())
        wts = np.clip(sub - background, 0.0, None) * grown
        if wts.sum() <= 0:
            wts = sub_lab.astype(float)
        kk, jj, ii = np.nonzero(wts)
        wv = wts[kk, jj, ii]
        ijk = np.stack([ii + offs[2], jj + offs[1], kk + offs[0]], axis=1).astype(float)
        centre_ijk = (ijk * wv[:, None]).sum(0) / wv.sum()
        if symmetric:
            # Box half-width: the expected marker radius in the finest voxels (at least 2 voxels). A box
            # much larger than the marker takes in surrounding bone and degrades the estimate.
            rad = 2 if diameter_mm is None else int(max(2, np.ceil(0.5 * diameter_mm / float(spacing.min()) - 1e-6)))
            centre_ijk = _symmetric_centroid(np.clip(sub - background, 0.0, None), offs, centre_ijk, rad)
        centre = volume.voxel_to_lps_points(centre_ijk)[0]
        # Size: partial-volume (effective) volume, each voxel counted by its fraction of the peak contrast.
        vol = float(np.clip(wv / max(peak - background, 1e-6), 0.0, 1.0).sum() * voxel_mm3)
        if not (vmin <= vol <= vmax):
            rejected.append((tuple(float(c) for c in centre), f"volume {vol:.1f} mm3 outside "
                             f"[{vmin:.1f}, {vmax:.1f}]"))
            continue
        # Shape: intensity-weighted second moments in mm (plus the voxel's own spread, spacing^2/12).
        p_mm = volume.voxel_to_lps_points(ijk) - centre
        cov = (p_mm * wv[:, None]).T @ p_mm / wv.sum()
        ev = np.clip(np.linalg.eigvalsh(cov), 0, None) + float(np.mean(spacing ** 2)) / 12.0
        s = float(np.sqrt(ev[0] / ev[-1])) if ev[-1] > 0 else 0.0
        if s < min_sphericity:
            rejected.append((tuple(float(c) for c in centre), f"not spherical (ratio {s:.2f})"))
            continue
        pts.append(centre)
        vols.append(vol)
        sph.append(s)
        peaks.append(peak)
    report(progress, 1.0, f"{len(pts)} markers")
    warnings = []
    if not pts:
        warnings.append(f"no markers found above {threshold_hu:g} HU")
    return DetectedMarkers(points_lps=np.array(pts).reshape(-1, 3), volume_mm3=np.array(vols),
                           sphericity=np.array(sph), peak_hu=np.array(peaks), rejected=tuple(rejected),
                           warnings=tuple(warnings))


@dataclass(frozen=True)
class MarkerPairing:
    """The accepted correspondence. ``detected_index[id]`` is the detected marker paired with measured
    ``id``; ``residual_mm[id]`` its distance after the rigid fit of measured onto detected;
    ``alternative_max_residual_mm`` the best distinct alternative's worst residual (inf if none),
    a margin against ambiguity."""

    ids: tuple[str, ...]
    detected_index: dict[str, int]
    detected_points: dict[str, np.ndarray]
    residual_mm: dict[str, float]
    rms_mm: float
    max_residual_mm: float
    alternative_max_residual_mm: float
    unmatched_detected: tuple[int, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)


def _basis_triangle(m: np.ndarray) -> tuple[int, int, int]:
    best, area = (0, 1, 2), -1.0
    for a, b, c in itertools.combinations(range(len(m)), 3):
        ar = np.linalg.norm(np.cross(m[b] - m[a], m[c] - m[a]))
        if ar > area:
            best, area = (a, b, c), ar
    return best


def pair_markers(detected, measured: Mapping[str, Sequence[float]], tolerance_mm: float = 2.0,
                 allow_extra_detected: bool = False) -> MarkerPairing:
    """Pair detected markers (K, 3, any order) with ``measured`` ``{id: (x, y, z)}`` (another frame).

    Raises :class:`MarkerPairingError` when counts differ (unless ``allow_extra_detected`` and K > M),
    when no rigid pairing fits within ``tolerance_mm`` at every marker, or when more than one does.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    d = np.asarray(detected, dtype=float).reshape(-1, 3)
    ids = tuple(str(k) for k in measured)
    m = np.array([measured[k] for k in measured], dtype=float).reshape(-1, 3)
    if len(m) < 3:
        raise MarkerPairingError(f"at least 3 measured markers are needed, got {len(m)}")
    if len(d) != len(m) and not (allow_extra_detected and len(d) > len(m)):
        raise MarkerPairingError(f"{len(d)} markers detected but {len(m)} measured: counts must match "
                                 "(check the threshold/diameter, or markers outside the scan)")
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(m))):
        raise MarkerPairingError("marker coordinates must be finite")
    a, b, c = _basis_triangle(m)
    dd = cdist(d, d)
    lab, lbc, lac = np.linalg.norm(m[a] - m[b]), np.linalg.norm(m[b] - m[c]), np.linalg.norm(m[a] - m[c])
    tol2 = 2.0 * tolerance_mm
    verified: dict[tuple[int, ...], float] = {}
    rms_of: dict[tuple[int, ...], float] = {}
    k = len(d)
    for i in range(k):
        js = np.nonzero(np.abs(dd[i] - lab) < tol2)[0]
        ks = np.nonzero(np.abs(dd[i] - lac) < tol2)[0]
        for j in js:
            if j == i:
                continue
            for kk in ks:
                if kk in (i, j) or abs(dd[j, kk] - lbc) > tol2:
                    continue
                try:
                    res = register_points(m[[a, b, c]], d[[i, j, kk]])
                except RegistrationError:
                    continue
                mapped = res.apply(m)
                cost = cdist(mapped, d)
                rows, cols = linear_sum_assignment(cost)
                assign = tuple(int(cc) for cc in cols[np.argsort(rows)])
                if assign in verified:
                    continue
                # Refit on all pairs and verify every residual.
                try:
                    full = register_points(m, d[list(assign)])
                except RegistrationError:
                    continue
                worst = float(full.fre_mm.max())
                if worst < 3 * tolerance_mm:
                    verified[assign] = worst
                    rms_of[assign] = full.fre_rms_mm
    good = {k_: v for k_, v in verified.items() if v <= tolerance_mm}
    if not good:
        best = min(verified.values()) if verified else float("inf")
        raise MarkerPairingError(
            "no rigid pairing of detected and measured markers fits within "
            f"{tolerance_mm:g} mm (best worst-residual {best:.2f} mm): wrong marker set or false detections")
    ranked = sorted(verified.items(), key=lambda kv: kv[1])
    best_assign, best_worst = min(good.items(), key=lambda kv: kv[1])
    alternatives = [v for a_, v in ranked if a_ != best_assign]
    alt = alternatives[0] if alternatives else float("inf")
    if len(good) > 1:
        raise MarkerPairingError(
            f"pairing is ambiguous: {len(good)} different assignments fit within {tolerance_mm:g} mm "
            f"(worst residuals {best_worst:.2f} and {alt:.2f} mm); the marker configuration is (nearly) "
            "symmetric — pair some markers by hand")
    warnings = []
    if np.isfinite(alt) and alt < 3 * tolerance_mm:
        warnings.append(f"an alternative pairing fits with worst residual {alt:.2f} mm (accepted: "
                        f"{best_worst:.2f} mm): check the pairing")
    full = register_points(m, d[list(best_assign)])
    idx = {ids[q]: int(best_assign[q]) for q in range(len(ids))}
    unmatched = tuple(sorted(set(range(k)) - set(best_assign)))
    if unmatched:
        warnings.append(f"{len(unmatched)} detected marker(s) left unpaired")
    return MarkerPairing(
        ids=ids, detected_index=idx, detected_points={q: d[idx[q]].copy() for q in ids},
        residual_mm={ids[q]: float(full.fre_mm[q]) for q in range(len(ids))}, rms_mm=float(full.fre_rms_mm),
        max_residual_mm=float(best_worst), alternative_max_residual_mm=float(alt), unmatched_detected=unmatched,
        warnings=tuple(warnings))
