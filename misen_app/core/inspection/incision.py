"""Skin-incision inspection (thesis 6.3).

(a) :func:`difference_image`: before/after grey differencing; a pixel changed if it differs by more than
    25 grey levels. The changed-pixel count separates superficial from deeper cuts (thesis Fig. 60) but
    not marginal from complete ones.
(b) :func:`detect_incision_line`: the complete-incision-line detector exactly as the thesis (6.3.4):
    the image is low-pass filtered with a 3x3 Gaussian (sigma 0.5); six equally spaced 13-px-wide line
    segments cross the incision between its known start and end; on each, pixels brighter than the
    segment mean are clamped to the mean (Eq. 6.3, specular highlights); the mean profile across the 13 px
    is fitted with a cubic smoothing spline; the pixel of maximum second derivative is on the line if that
    derivative exceeds 0.015 (intensity in 0..1, pixels). The incision is incomplete if three or fewer
    segments have a line; otherwise a least-squares line is fitted through the detections and the mean
    residual divided by the segment spacing must not exceed 0.04.
    ``method="weighted"`` is the improvement the thesis proposes in its discussion (6.3.4.3): the second
    derivative is weighted towards the middle of the segment and must sit in an intensity valley, so the
    lip edges are less often taken for the line; and the specular clamp replaces only local outliers,
    because on dark skin the wound is brighter than the skin and Eq. 6.3 would flatten it, line included.
(c) :func:`directional_edges`: Canny edges of images lit by the top and by the bottom half of the ring
    light, fused (logical OR), which brings out lip edges that the fully lit image misses (6.3.2.1.3).

Written by hand: the profile sampling and the decision rule (no library implements the thesis's
detector); the filtering, spline, Canny and least squares are library calls (OpenCV, SciPy, skimage).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from misen_app.core.inspection.colour import bgr_to_grey, to_bgr

N_SEGMENTS = 6
SEGMENT_WIDTH_PX = 13
SECOND_DERIVATIVE_THRESHOLD = 0.015
MIN_SEGMENTS_WITH_LINE = 4          # "incomplete if <= 3 segments have a line"
RESIDUAL_THRESHOLD = 0.04           # mean LSQ residual / segment spacing
CHANGE_THRESHOLD_GREY = 25          # grey levels (0..255), differencing
PROFILE_HALF_LENGTH_PX = 18         # each segment extends this far either side of the incision axis
VALLEY_HALF_WIDTH_PX = 4             # weighted method: the line is darker than the floor this far away
VALLEY_DEPTH = 0.05                 # ... by at least this much (0..1 grey), tuned on seeds 101-102
SPLINE_LAMBDA = 1.5                 # smoothing of make_smoothing_spline (px^3 units), tuned on seeds 101-102
SUPERFICIAL_CHANGED_WIDTH_PX = 4.5  # changed pixels near the cut / cut length below which it is superficial
SUPERFICIAL_SHADOW_CONTRAST = 0.95  # shadow_contrast below which a cut is superficial


@dataclass
class SegmentResult:
    index: int
    centre_px: tuple[float, float]     # where the segment crosses the start-end axis
    has_line: bool
    offset_px: float                   # signed position of the max-2nd-derivative pixel along the segment
    point_px: tuple[float, float]      # that pixel in the image
    max_second_derivative: float
    profile: list[float] = field(default_factory=list, repr=False)


@dataclass
class IncisionResult:
    complete: bool
    segments_with_line: int
    residual: float | None             # mean LSQ residual / segment spacing (None with < 2 detections)
    segment_spacing_px: float
    segments: list[SegmentResult]
    line_points_px: list[tuple[float, float]]
    method: str
    reason: str
    changed_pixels: int | None = None
    changed_fraction: float | None = None
    changed_width_px: float | None = None
    superficial: bool | None = None
    fused_edge_pixels: int | None = None
    shadow_contrast: float | None = None
    score: float = 0.0
    confidence: float = 0.0

    def to_dict(self) -> dict:
        return {
            "complete": bool(self.complete), "segments_with_line": int(self.segments_with_line),
            "residual": None if self.residual is None else float(self.residual),
            "segment_spacing_px": float(self.segment_spacing_px), "method": self.method, "reason": self.reason,
            "line_points_px": [[round(x, 2), round(y, 2)] for x, y in self.line_points_px],
            "segments": [{"index": s.index, "has_line": bool(s.has_line), "offset_px": round(s.offset_px, 2),
                          "point_px": [round(s.point_px[0], 2), round(s.point_px[1], 2)],
                          "centre_px": [round(s.centre_px[0], 2), round(s.centre_px[1], 2)],
                          "max_second_derivative": round(float(s.max_second_derivative), 5)}
                         for s in self.segments],
            "changed_pixels": self.changed_pixels, "changed_fraction": self.changed_fraction,
            "changed_width_px": self.changed_width_px,
            "superficial": self.superficial, "fused_edge_pixels": self.fused_edge_pixels,
            "shadow_contrast": self.shadow_contrast,
            "score": float(self.score), "confidence": float(self.confidence),
            "thresholds": {"second_derivative": SECOND_DERIVATIVE_THRESHOLD,
                           "min_segments_with_line": MIN_SEGMENTS_WITH_LINE, "residual": RESIDUAL_THRESHOLD},
        }


# ------------------------------------------------------------------------------------------- (a)
def difference_image(before: np.ndarray, after: np.ndarray, threshold: int = CHANGE_THRESHOLD_GREY,
                     mode: str = "colour") -> np.ndarray:
    """Boolean map of changed pixels: grey level changed by more than ``threshold`` (``mode="grey"``, the
    thesis) or any of the B, G, R channels changed by more than ``threshold`` (``"colour"``, default: a cut
    that is as bright as the skin around it but redder is still seen)."""
    import cv2

    b, a = to_bgr(before), to_bgr(after)
    if a.shape != b.shape:
        raise ValueError(f"before and after images differ in size: {b.shape[1::-1]} vs {a.shape[1::-1]}")
    if mode == "grey":
        bg = cv2.cvtColor(b, cv2.COLOR_BGR2GRAY).astype(np.int16)
        ag = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY).astype(np.int16)
        return np.abs(ag - bg) > threshold
    if mode != "colour":
        raise ValueError(f"unknown differencing mode {mode!r}")
    return (np.abs(a.astype(np.int16) - b.astype(np.int16)) > threshold).any(axis=2)


# ------------------------------------------------------------------------------------------- (c)
def directional_edges(lit_top: np.ndarray, lit_bottom: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """Fused Canny edge map of the top-lit and bottom-lit images (logical OR)."""
    from skimage.feature import canny

    e1 = canny(bgr_to_grey(lit_top), sigma=sigma, low_threshold=0.04, high_threshold=0.10)
    e2 = canny(bgr_to_grey(lit_bottom), sigma=sigma, low_threshold=0.04, high_threshold=0.10)
    return e1 | e2


def shadow_contrast(lit_top: np.ndarray, lit_bottom: np.ndarray, band: np.ndarray, length_px: float) -> float:
    """Mean |top-lit - bottom-lit| grey difference (0..1, 3x3-smoothed) summed across the band around the
    cut, per pixel of cut length: the shadows directional light casts in a deep cut. A superficial cut
    casts almost none (thesis 6.3.2.1.4: directional lighting does not work on superficial incisions)."""
    import cv2

    d = cv2.GaussianBlur(np.abs(bgr_to_grey(lit_top) - bgr_to_grey(lit_bottom)), (0, 0), 1.5)
    return float((d * band).sum() / max(length_px, 1.0))


def band_mask(shape: tuple[int, int], start, end, half_width: float) -> np.ndarray:
    """Pixels within ``half_width`` of the start-end segment."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    p0, p1 = np.asarray(start, float), np.asarray(end, float)
    d = p1 - p0
    L = float(np.hypot(*d)) or 1.0
    u = d / L
    t = (xx - p0[0]) * u[0] + (yy - p0[1]) * u[1]
    n = -(xx - p0[0]) * u[1] + (yy - p0[1]) * u[0]
    return (t >= 0) & (t <= L) & (np.abs(n) <= half_width)


# ------------------------------------------------------------------------------------------- (b)
def _sample_patch(grey: np.ndarray, centre: np.ndarray, u: np.ndarray, nrm: np.ndarray,
                  half_len: int, width: int) -> np.ndarray:
    """(width, 2*half_len+1) bilinear samples: rows step along the incision, columns across it."""
    import cv2

    s = np.arange(-half_len, half_len + 1, dtype=np.float32)
    o = (np.arange(width, dtype=np.float32) - (width - 1) / 2)
    xs = centre[0] + o[:, None] * u[0] + s[None, :] * nrm[0]
    ys = centre[1] + o[:, None] * u[1] + s[None, :] * nrm[1]
    return cv2.remap(grey, xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def segment_profile(patch: np.ndarray, clamp: str = "mean") -> np.ndarray:
    """Eq. 6.3 specular clamp (pixels above the segment mean -> the mean), then the mean across the width.

    ``clamp="robust"`` (the weighted method) replaces only local outliers, pixels brighter than the median
    of their 5x5 neighbourhood by more than 0.06, with that median (specular glints are small): on dark
    skin the wound is brighter than the skin around it and the thesis's clamp at the segment mean would
    flatten the whole wound, dark line included."""
    if clamp == "robust":
        from scipy.ndimage import median_filter

        med = median_filter(patch, size=5, mode="nearest")
        return np.where(patch > med + 0.06, med, patch).mean(axis=0)
    mean = float(patch.mean())
    return np.minimum(patch, mean).mean(axis=0)


def second_derivative(profile: np.ndarray, lam: float | None = None) -> np.ndarray:
    """Second derivative of a cubic smoothing spline through the profile, at the pixel positions."""
    from scipy.interpolate import make_smoothing_spline

    x = np.arange(len(profile), dtype=float)
    spl = make_smoothing_spline(x, np.asarray(profile, float), lam=SPLINE_LAMBDA if lam is None else lam)
    return spl.derivative(2)(x)


def detect_incision_line(after: np.ndarray, start, end, *, method: str = "thesis",
                         before: np.ndarray | None = None, lit_top: np.ndarray | None = None,
                         lit_bottom: np.ndarray | None = None,
                         half_length_px: int = PROFILE_HALF_LENGTH_PX) -> IncisionResult:
    """Decide whether the incision from ``start`` to ``end`` (pixels, x right / y down) is complete."""
    import cv2

    if method not in ("thesis", "weighted"):
        raise ValueError(f"unknown method {method!r} (thesis or weighted)")
    img = to_bgr(after)
    h, w = img.shape[:2]
    p0, p1 = np.asarray(start, float).reshape(2), np.asarray(end, float).reshape(2)
    for name, p in (("start", p0), ("end", p1)):
        if not (0 <= p[0] < w and 0 <= p[1] < h):
            raise ValueError(f"incision {name} {tuple(p)} is outside the {w}x{h} image")
    length = float(np.hypot(*(p1 - p0)))
    if length < 7 * 3:
        raise ValueError(f"incision too short ({length:.1f} px) for six segments")
    u = (p1 - p0) / length
    nrm = np.array([-u[1], u[0]])
    grey = cv2.GaussianBlur(bgr_to_grey(img), (3, 3), 0.5)
    spacing = length / (N_SEGMENTS + 1)
    segs: list[SegmentResult] = []
    s_axis = np.arange(-half_length_px, half_length_px + 1, dtype=float)
    weight = np.exp(-0.5 * (s_axis / (0.55 * half_length_px)) ** 2)
    for k in range(N_SEGMENTS):
        c = p0 + u * spacing * (k + 1)
        patch = _sample_patch(grey, c, u, nrm, half_length_px, SEGMENT_WIDTH_PX)
        prof = segment_profile(patch, "robust" if method == "weighted" else "mean")
        d2 = second_derivative(prof)
        d2[:2] = d2[-2:] = -np.inf  # spline end effects
        if method == "weighted":
            valley = np.zeros_like(prof, bool)
            valley[1:-1] = (prof[1:-1] <= prof[:-2]) & (prof[1:-1] <= prof[2:])
            # the complete-incision line is a thin dark line: darker than the wound floor 4 px either side
            n4 = VALLEY_HALF_WIDTH_PX
            left = np.concatenate([np.full(n4, np.inf), prof[:-n4]])
            right = np.concatenate([prof[n4:], np.full(n4, np.inf)])
            valley &= (np.minimum(left, right) - prof) >= VALLEY_DEPTH
            score = np.where(valley, d2 * weight, -np.inf)
            i = int(np.argmax(score))
            val = float(d2[i]) if np.isfinite(score[i]) else 0.0
            has = bool(np.isfinite(score[i]) and score[i] > SECOND_DERIVATIVE_THRESHOLD)
        else:
            i = int(np.argmax(d2))
            val = float(d2[i])
            has = val > SECOND_DERIVATIVE_THRESHOLD
        off = float(s_axis[i])
        pt = c + nrm * off
        segs.append(SegmentResult(k, (float(c[0]), float(c[1])), has, off, (float(pt[0]), float(pt[1])), val,
                                  [round(float(v), 4) for v in prof]))
    found = [s for s in segs if s.has_line]
    k = len(found)
    residual = None
    if k >= 2:
        along = np.array([spacing * (s.index + 1) for s in found])
        offs = np.array([s.offset_px for s in found])
        A = np.stack([along, np.ones_like(along)], 1)
        coef, *_ = np.linalg.lstsq(A, offs, rcond=None)
        res = np.abs(offs - A @ coef) / np.sqrt(1 + coef[0] ** 2)   # perpendicular distance to the line
        residual = float(res.mean() / spacing)
    if k < MIN_SEGMENTS_WITH_LINE:
        complete, reason = False, f"a complete-incision line in only {k} of {N_SEGMENTS} segments"
    elif residual is not None and residual > RESIDUAL_THRESHOLD:
        complete, reason = False, (f"line detections not collinear: residual/spacing {residual:.3f} > "
                                   f"{RESIDUAL_THRESHOLD}")
    else:
        complete, reason = True, f"line in {k} of {N_SEGMENTS} segments, residual/spacing {residual:.3f}"
    result = IncisionResult(complete, k, residual, spacing, segs, [s.point_px for s in found], method, reason)
    # (a) differencing: a superficial cut (few changed pixels) is never complete
    if before is not None:
        changed = difference_image(before, img)
        near = changed & band_mask(changed.shape, p0, p1, half_length_px)
        result.changed_pixels = int(near.sum())
        result.changed_fraction = float(changed.mean())
        result.changed_width_px = float(near.sum() / length)
        result.superficial = bool(result.changed_width_px < SUPERFICIAL_CHANGED_WIDTH_PX)
        if result.superficial and result.complete:
            result.complete = False
            result.reason = (f"superficial by differencing (changed band {result.changed_width_px:.1f} px wide "
                             f"< {SUPERFICIAL_CHANGED_WIDTH_PX} px, > {CHANGE_THRESHOLD_GREY} grey levels) "
                             f"although {reason}")
    if lit_top is not None and lit_bottom is not None:
        band = band_mask(img.shape[:2], p0, p1, half_length_px)
        edges = directional_edges(lit_top, lit_bottom)
        result.fused_edge_pixels = int((edges & band).sum())
        result.shadow_contrast = shadow_contrast(lit_top, lit_bottom, band, length)
        if result.shadow_contrast < SUPERFICIAL_SHADOW_CONTRAST:
            result.superficial = True
            if result.complete:
                result.complete = False
                result.reason = (f"superficial: directional light casts no shadow in the cut (contrast "
                                 f"{result.shadow_contrast:.2f} < {SUPERFICIAL_SHADOW_CONTRAST}) although {reason}")
    # score in [0, 1]: how many segments found the line, discounted by the residual
    frac = k / N_SEGMENTS
    res_term = 1.0 if residual is None else float(np.clip(1 - residual / (2 * RESIDUAL_THRESHOLD), 0, 1))
    result.score = float(frac * res_term)
    if result.complete:
        margin_k = (k - (MIN_SEGMENTS_WITH_LINE - 1)) / (N_SEGMENTS - MIN_SEGMENTS_WITH_LINE + 1)
        margin_r = 1 - (residual or 0.0) / RESIDUAL_THRESHOLD
        result.confidence = float(np.clip(min(margin_k, margin_r), 0, 1))
    else:
        if k < MIN_SEGMENTS_WITH_LINE:
            result.confidence = float(np.clip((MIN_SEGMENTS_WITH_LINE - k) / MIN_SEGMENTS_WITH_LINE, 0, 1))
        else:
            result.confidence = float(np.clip((residual - RESIDUAL_THRESHOLD) / RESIDUAL_THRESHOLD, 0, 1))
    return result
