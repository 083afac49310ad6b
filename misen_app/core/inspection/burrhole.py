"""Burr-hole inspection (thesis 6.5-6.6): has the drill broken through to the dura?

1. Circle detection (6.5.1): Canny edges, circle candidates, and for each candidate the ratio of edge
   pixels on its perimeter to the perimeter length; candidates below 10 % are disregarded and the best
   ratio wins (not the largest accumulator count, which favours big circles). Candidates come from
   OpenCV's gradient Hough transform (fast; voted in three radius bands, because it keeps one radius per
   centre and the outline of the retracted opening around the hole would suppress the hole) or, with
   ``method="accumulator"``, from scikit-image's full accumulator (``hough_circle`` with
   ``normalize=True`` *is* the edge-pixel/perimeter ratio), smoothed so one principal circle stands out.
   A nearly-as-good ring nested inside the best is preferred (the hole inside the opening), and the rim
   of the bevelled wall is reported when the best ring is the floor edge.
2. Features (6.5.4-6.6): mean, median and mode CIELAB colour of the hole floor, CIE delta-E (Eq. 6.10)
   against the annulus r..1.5 r, and the GLCM contrast/correlation/energy/homogeneity (8 directions,
   distance 1) via ``skimage.feature.graycomatrix``/``graycoprops``; and, beyond the thesis, the floor
   colour referenced to the bone around the hole (von Kries: the skull is the one surface of known colour
   in every image, so this removes white balance, colour temperature and exposure), the floor-minus-
   annulus colour and the fraction of blood-red floor pixels -- the default model's features.
3. Classification (6.5.2): naive Bayes, LDA or QDA (Gaussian class models with scikit-learn's estimates;
   the leave-one-out loops are written with numpy for speed, a test checks them against scikit-learn);
   leave-one-out error tables like Tables 7-13 (:mod:`.tables`); the operating threshold from the ROC so
   that no incomplete hole of the training set is called complete, raised to a margin of 2.33 standard
   deviations over the incomplete class's log-odds (the bare ROC point lets the next incomplete hole
   through about once per training set), and the honest (Clopper-Pearson) upper bound on the
   false-positive rate that the observed false positives allow.
4. Model files: JSON (format ``misen-burrhole-model``, version 2: the threshold on the log-odds scale;
   version-1 files still load) holding the fitted Gaussian class parameters, so no pickle is ever
   loaded; the score is recomputed from them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from misen_app.core.inspection.colour import bgr_to_grey, bgr_to_lab, to_bgr

MODEL_FORMAT = "misen-burrhole-model"
MODEL_VERSION = 2   # 2: threshold_logit + margin_z (format-1 files still load)
EDGE_RATIO_MIN = 0.10
FLOOR_FRACTION = 0.75          # features from the disc of 0.75 r (inside the bevelled wall)
ANNULUS_OUTER = 1.5
GLCM_LEVELS = 32
CLASSIFIERS = ("nb", "lda", "qda")
STATISTICS = ("mean", "median", "mode")
CHANNEL_SETS = {"L": [0], "a": [1], "b": [2], "La": [0, 1], "Lb": [0, 2], "ab": [1, 2], "Lab": [0, 1, 2]}
GLCM_PROPS = ("contrast", "correlation", "energy", "homogeneity")
#: chosen on tuning seeds 101-104 (n=150, 150, 100, 100; generator v2): LDA on the bone-referenced floor
#: colour (ref_Lab), the floor-minus-annulus colour (rel_Lab) and the fraction of blood-red floor pixels:
#: pooled LOOCV error 2.2 % (easy 0.0, medium 0.6, hard 6.0 %), 1 false positive of ~250 incomplete holes
#: at the operating threshold; the thesis's mean L*a*b* had 11-38 % there (white balance, blood)
DEFAULT_FEATURES = "ref_Lab+rel_Lab+red_fraction"
DEFAULT_KIND = "lda"
#: safety margin of the operating threshold over the incomplete class (z of its logits), see operating_threshold
DEFAULT_MARGIN_Z = 2.33


# ----------------------------------------------------------------------------------------- circles
@dataclass
class Circle:
    center_px: tuple[float, float]
    radius_px: float
    edge_ratio: float

    def to_dict(self) -> dict:
        return {"center_px": [round(self.center_px[0], 2), round(self.center_px[1], 2)],
                "radius_px": round(float(self.radius_px), 2), "edge_ratio": round(float(self.edge_ratio), 4)}


def edge_map(grey: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """Canny edges (OpenCV; Gaussian pre-smoothing ``sigma``, hysteresis on the Sobel magnitude)."""
    import cv2

    g8 = cv2.GaussianBlur((np.clip(grey, 0, 1) * 255).astype(np.uint8), (0, 0), sigma)
    return cv2.Canny(g8, 12, 30, L2gradient=True) > 0


_N_PERIM = 256
_COS, _SIN = np.cos(np.linspace(0, 2 * np.pi, _N_PERIM, endpoint=False)), np.sin(
    np.linspace(0, 2 * np.pi, _N_PERIM, endpoint=False))


def perimeter_ratios(edges: np.ndarray, cx, cy, r) -> np.ndarray:
    """Edge-pixel/perimeter ratio of many circles at once: the fraction of 256 equally spaced perimeter
    samples that fall on an edge pixel (pass :func:`tolerant_edges` for a 1-px tolerance)."""
    cx, cy, r = (np.atleast_1d(np.asarray(v, float)) for v in (cx, cy, r))
    h, w = edges.shape
    xs = np.rint(cx[:, None] + r[:, None] * _COS[None, :]).astype(np.intp)
    ys = np.rint(cy[:, None] + r[:, None] * _SIN[None, :]).astype(np.intp)
    ok = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    hits = np.zeros(xs.shape, bool)
    hits[ok] = edges[ys[ok], xs[ok]]
    return hits.mean(axis=1)


def perimeter_ratio(edges: np.ndarray, cx: float, cy: float, r: float) -> float:
    return float(perimeter_ratios(edges, cx, cy, r)[0])


def tolerant_edges(edges: np.ndarray, tol_px: float = 1.0) -> np.ndarray:
    import cv2

    k = int(np.ceil(tol_px)) * 2 + 1
    return cv2.dilate(edges.astype(np.uint8), np.ones((k, k), np.uint8)) > 0


def detect_circle(image: np.ndarray, radius_range: tuple[float, float] = (25, 80), *,
                  method: str = "gradient", min_ratio: float = EDGE_RATIO_MIN) -> Circle | None:
    """The burr hole: the candidate circle with the best edge-pixel/perimeter ratio (>= ``min_ratio``); if
    that is the floor edge of the bevelled wall, the rim around it (:func:`_rim_of`) is reported."""
    import cv2

    img = to_bgr(image)
    grey = bgr_to_grey(img)
    edges = tolerant_edges(edge_map(grey), 1.0)
    rmin, rmax = int(radius_range[0]), int(radius_range[1])
    cands: list[tuple[float, float, float]] = []
    if method == "gradient":
        # votes on the half-resolution image (4x fewer pixels), refined on the full-resolution edges below
        g8 = cv2.GaussianBlur((grey * 255).astype(np.uint8), (0, 0), 1.5)
        small = cv2.resize(g8, (g8.shape[1] // 2, g8.shape[0] // 2), interpolation=cv2.INTER_AREA)
        # OpenCV's gradient Hough keeps one radius per centre, so concentric rings (the hole inside the
        # outline of the retracted opening) suppress each other: vote in three overlapping radius bands
        lo, hi = max(rmin // 2, 3), rmax // 2 + 1
        edges_b = np.linspace(lo, hi, 4)
        for b in range(3):
            b_lo, b_hi = int(edges_b[b]) - 1, int(edges_b[b + 1]) + 1
            for p2 in (25, 12):
                found = cv2.HoughCircles(small, cv2.HOUGH_GRADIENT, dp=1.0, minDist=4, param1=60, param2=p2,
                                         minRadius=max(b_lo, 3), maxRadius=b_hi)
                if found is not None:
                    cands += [(2 * float(x) + 0.5, 2 * float(y) + 0.5, 2 * float(r)) for x, y, r in found[0][:40]]
                    break
    elif method == "accumulator":
        from scipy.ndimage import gaussian_filter
        from skimage.transform import hough_circle, hough_circle_peaks

        radii = np.arange(rmin, rmax + 1, 2)
        acc = hough_circle(edge_map(grey), radii, normalize=True)
        acc = gaussian_filter(acc, sigma=(0.7, 1.5, 1.5))  # accumulator smoothing: one principal circle
        _, xs, ys, rs = hough_circle_peaks(acc, radii, min_xdistance=5, min_ydistance=5, total_num_peaks=10)
        cands = [(float(x), float(y), float(r)) for x, y, r in zip(xs, ys, rs)]
    else:
        raise ValueError(f"unknown circle method {method!r} (gradient or accumulator)")
    if not cands:
        return None
    c = np.asarray(cands, float)
    coarse = perimeter_ratios(edges, c[:, 0], c[:, 1], c[:, 2])
    dx, dy, dr = (g.ravel() for g in np.meshgrid([-1, 0, 1], [-1, 0, 1], [-2, -1, 0, 1, 2], indexing="ij"))
    found: list[Circle] = []
    # the 12 best distinct candidates (near-duplicates of one circle -- the Hough transform returns many
    # around a strong ring such as the outline of the retracted opening -- would crowd out the hole)
    picked: list[int] = []
    for i in np.argsort(-coarse):
        if all(np.hypot(c[i, 0] - c[j, 0], c[i, 1] - c[j, 1]) > 5 or abs(c[i, 2] - c[j, 2]) > 5 for j in picked):
            picked.append(int(i))
        if len(picked) == 12:
            break
    for i in picked:
        # refine centre and radius locally on the full-resolution edge map
        cx, cy, r = c[i]
        rat = perimeter_ratios(edges, cx + dx, cy + dy, r + dr)
        j = int(np.argmax(rat))
        if rat[j] >= min_ratio:
            found.append(Circle((float(cx + dx[j]), float(cy + dy[j])), float(r + dr[j]), float(rat[j])))
    if not found:
        return None
    # the best ratio wins (thesis), but a ring nearly as good (>= NESTED_RATIO of it) lying inside it
    # is the hole and the outer one the outline of the retracted opening around it (which, with the
    # blood-stained lip, can be as complete a ring as the rim); tried and dropped: preferring rings with
    # a concentric partner (19 vs 12 wrong circles of 150 on tuning seed 101)
    best = max(found, key=lambda f: f.edge_ratio)
    while True:
        inner = [f for f in found if f.edge_ratio >= NESTED_RATIO * best.edge_ratio
                 and f.radius_px <= 0.85 * best.radius_px
                 and np.hypot(f.center_px[0] - best.center_px[0], f.center_px[1] - best.center_px[1])
                 + f.radius_px <= best.radius_px + 2]
        if not inner:
            break
        best = max(inner, key=lambda f: f.edge_ratio)
    return _rim_of(edges, best, rmax)


NESTED_RATIO = 0.9


#: a drilled hole's bevelled wall shows two concentric rings, the floor edge at 0.70-0.92 of the rim radius
_INNER_RING = (0.70, 0.92)


def _rim_of(edges: np.ndarray, best: Circle, rmax: int) -> Circle:
    """A drilled hole shows two concentric rings (its rim and the floor inside the bevelled wall) with
    similar edge ratios: if the best ring has a concentric partner 1/0.92-1/0.70 times as large whose
    ratio is at least 60 % of the best one, the best ring is the floor edge and the partner is the rim.
    The band excludes the outline of the retracted opening (>= 1.5 r), which a search out to the largest
    radius would pick."""
    cx, cy = best.center_px
    lo, hi = _INNER_RING
    radii = np.arange(int(np.ceil(best.radius_px / hi)), min(rmax, int(best.radius_px / lo)) + 1, dtype=float)
    if radii.size == 0:
        return best
    ratios = perimeter_ratios(edges, np.full(radii.size, cx), np.full(radii.size, cy), radii)
    k = int(np.argmax(ratios))
    if ratios[k] >= max(EDGE_RATIO_MIN, 0.6 * best.edge_ratio):
        return Circle((cx, cy), float(radii[k]), float(ratios[k]))
    return best


# ----------------------------------------------------------------------------------------- features
def _mode(values: np.ndarray, bin_width: float = 1.0) -> float:
    if values.size == 0:
        return float("nan")
    lo = math.floor(values.min())
    bins = np.arange(lo, values.max() + 2 * bin_width, bin_width)
    hist, edges = np.histogram(values, bins)
    i = int(np.argmax(hist))
    return float((edges[i] + edges[i + 1]) / 2)


def glcm_features(grey: np.ndarray, mask: np.ndarray, levels: int = GLCM_LEVELS) -> dict[str, float]:
    """GLCM contrast/correlation/energy/homogeneity over ``mask`` (8 directions, distance 1).

    Pixels outside the mask get grey level 0 and row/column 0 of the co-occurrence matrix is dropped, so
    only pairs inside the mask count (graycomatrix has no mask argument)."""
    from skimage.feature import graycomatrix, graycoprops

    ys, xs = np.nonzero(mask)
    if ys.size < 16:
        return {p: float("nan") for p in GLCM_PROPS}
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    g = grey[y0:y1, x0:x1]
    m = mask[y0:y1, x0:x1]
    q = (np.clip(g, 0, 1 - 1e-6) * levels).astype(np.uint8) + 1
    q[~m] = 0
    P = graycomatrix(q, [1], [0, np.pi / 4, np.pi / 2, 3 * np.pi / 4], levels=levels + 1, symmetric=True)
    P = P[1:, 1:].astype(float)
    P = P / P.sum(axis=(0, 1), keepdims=True).clip(1e-12)
    return {p: float(graycoprops(P, p).mean()) for p in GLCM_PROPS}


def hole_features(image: np.ndarray, circle: Circle) -> dict[str, Any]:
    img = to_bgr(image)
    lab = bgr_to_lab(img)
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    rr = np.hypot(xx - circle.center_px[0], yy - circle.center_px[1])
    floor = rr <= FLOOR_FRACTION * circle.radius_px
    annulus = (rr > circle.radius_px) & (rr <= ANNULUS_OUTER * circle.radius_px)
    px = lab[floor]
    ann = lab[annulus]
    if px.shape[0] < 10:
        raise ValueError("the detected burr hole is too small to measure")
    feats: dict[str, Any] = {
        "mean_lab": px.mean(axis=0).tolist(),
        "median_lab": np.median(px, axis=0).tolist(),
        "mode_lab": [_mode(px[:, i]) for i in range(3)],
        "annulus_mean_lab": ann.mean(axis=0).tolist() if ann.size else [float("nan")] * 3,
    }
    for stat in STATISTICS:
        a_stat = {"mean": ann.mean(axis=0), "median": np.median(ann, axis=0),
                  "mode": np.array([_mode(ann[:, i]) for i in range(3)])}[stat] if ann.size else np.full(3, np.nan)
        feats[f"delta_e_{stat}"] = float(np.linalg.norm(np.asarray(feats[f"{stat}_lab"]) - a_stat))
    feats["glcm"] = glcm_features(bgr_to_grey(img), floor)
    feats["n_floor_pixels"] = int(floor.sum())
    feats.update(reference_features(img, floor, annulus))
    return feats


#: pixels of the bone-referenced image: blood = chroma > 22 with a* > b* (red); specular = L* > 97
BLOOD_CHROMA = 22.0
SPECULAR_L = 97.0
#: dura-like = little chroma (< 10) and darker than the surrounding bone (L* < 78 after referencing)
DURA_CHROMA, DURA_L = 10.0, 78.0


def reference_features(img: np.ndarray, floor: np.ndarray, annulus: np.ndarray) -> dict[str, Any]:
    """Colour of the floor referenced to the bone around the hole (von Kries adaptation).

    The skull in the annulus r..1.5 r is the one surface of known colour in every burr-hole image, so
    dividing the floor's RGB by the annulus bone's median RGB (blood and glints excluded) removes the white
    balance, colour temperature and exposure of the camera (the bone then maps to grey 0.9, L* ~ 96).
    On the referenced floor: the median L*a*b* of the pixels that are neither blood nor specular
    (``ref_lab``), the fraction of blood-red pixels (``red_fraction``) and of dura-like pixels among the
    rest (``dura_fraction``: achromatic and darker than bone), and the 10th/90th percentiles of the
    referenced L* (``ref_L_p10``/``ref_L_p90``)."""
    import cv2

    rgb = img[..., ::-1].astype(np.float32) / 255.0
    lab = cv2.cvtColor(img.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
    ann_lab = lab[annulus]
    if ann_lab.shape[0] < 10:
        ref = np.median(rgb[floor], axis=0)
    else:
        chroma = np.hypot(ann_lab[:, 1], ann_lab[:, 2])
        ok = ~(((chroma > BLOOD_CHROMA) & (ann_lab[:, 1] > ann_lab[:, 2])) | (ann_lab[:, 0] > SPECULAR_L))
        px = rgb[annulus][ok] if ok.sum() >= 10 else rgb[annulus]
        # the brighter half: bone, not the shadows, periosteum or lip of the opening
        lum = px.mean(axis=1)
        px = px[lum >= np.median(lum)]
        ref = np.median(px, axis=0)
    ref = np.clip(ref, 0.05, 1.0)
    adapted = np.clip(rgb[floor] / ref[None, :] * 0.9, 0, 1.2).astype(np.float32)
    alab = cv2.cvtColor(adapted[None, :, ::-1].copy(), cv2.COLOR_BGR2Lab)[0]
    chroma = np.hypot(alab[:, 1], alab[:, 2])
    red = (chroma > BLOOD_CHROMA) & (alab[:, 1] > alab[:, 2])
    spec = alab[:, 0] > SPECULAR_L
    clean = ~(red | spec)
    cl = alab[clean] if clean.sum() >= 10 else alab
    dura = (np.hypot(cl[:, 1], cl[:, 2]) < DURA_CHROMA) & (cl[:, 0] < DURA_L)
    return {"reference_rgb": ref.tolist(), "ref_lab": np.median(cl, axis=0).tolist(),
            "red_fraction": float(np.mean(red)), "specular_fraction": float(np.mean(spec)),
            "dura_fraction": float(np.mean(dura)),
            "ref_L_p10": float(np.percentile(cl[:, 0], 10)), "ref_L_p90": float(np.percentile(cl[:, 0], 90))}


def feature_vector(feats: dict, spec: str = "mean_lab") -> np.ndarray:
    """Named feature vectors: ``{mean,median,mode}_{L,a,b,La,...,Lab}``, ``delta_e_{stat}``, ``glcm[_1234]``,
    ``mean_lab+glcm``."""
    parts = spec.split("+")
    out: list[float] = []
    for p in parts:
        if p.startswith("ref_") and p[4:] in CHANNEL_SETS:  # bone-referenced median colour: ref_Lab, ref_ab ...
            out += [float(feats["ref_lab"][i]) for i in CHANNEL_SETS[p[4:]]]
        elif p in ("red_fraction", "dura_fraction", "specular_fraction", "ref_L_p10", "ref_L_p90"):
            out.append(float(feats[p]))
        elif p.startswith("rel_"):  # floor minus annulus (bone around the hole): exposure/white-balance robust
            chans = p.split("_", 1)[1]
            chans = "Lab" if chans == "lab" else chans
            d = np.asarray(feats["mean_lab"]) - np.asarray(feats["annulus_mean_lab"])
            out += [float(d[i]) for i in CHANNEL_SETS[chans]]
        elif p.startswith("delta_e_"):
            out.append(float(feats[p]))
        elif p.startswith("glcm"):
            sel = p.split("_")[1] if "_" in p else "1234"
            out += [float(feats["glcm"][GLCM_PROPS[int(c) - 1]]) for c in sel]
        else:
            stat, chans = p.split("_", 1)
            if chans == "lab":
                chans = "Lab"
            vals = feats[f"{stat}_lab"]
            out += [float(vals[i]) for i in CHANNEL_SETS[chans]]
    return np.asarray(out, float)


# ----------------------------------------------------------------------------------------- classifiers
def make_classifier(kind: str):
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis, QuadraticDiscriminantAnalysis
    from sklearn.naive_bayes import GaussianNB

    if kind == "nb":
        return GaussianNB()
    if kind == "lda":
        return LinearDiscriminantAnalysis()
    if kind == "qda":
        return QuadraticDiscriminantAnalysis(reg_param=1e-3)
    raise ValueError(f"unknown classifier {kind!r} (nb, lda, qda)")


QDA_REG = 1e-3


def gaussian_fit(X: np.ndarray, y: np.ndarray, kind: str) -> tuple[list, list, list]:
    """Class means, covariances and priors of the Gaussian classifiers, as scikit-learn estimates them:
    LDA the pooled within-class covariance (biased, as its ``svd`` solver), naive Bayes the per-class
    variances (+1e-9 of the largest variance, ``var_smoothing``), QDA the per-class unbiased covariance
    shrunk as ``(1 - reg) C + reg I`` (``reg_param``)."""
    X, y = np.asarray(X, float), np.asarray(y)
    d = X.shape[1]
    parts = [X[y == c] for c in (0, 1)]
    means = [p.mean(axis=0) for p in parts]
    if kind == "lda":
        pooled = sum((p - m).T @ (p - m) for p, m in zip(parts, means)) / len(y)
        covs = [pooled, pooled]
    elif kind == "nb":
        eps = max(1e-9 * float(X.var(axis=0).max()), 1e-12)
        covs = [np.diag(p.var(axis=0) + eps) for p in parts]
    elif kind == "qda":
        covs = [(1 - QDA_REG) * (np.cov(p.T, bias=False).reshape(d, d) if len(p) > 1 else np.zeros((d, d)))
                + QDA_REG * np.eye(d) for p in parts]
    else:
        raise ValueError(f"unknown classifier {kind!r} (nb, lda, qda)")
    covs = [C + 1e-9 * np.eye(d) for C in covs]
    priors = [len(p) / len(y) for p in parts]
    return means, covs, priors


def gaussian_logits(X: np.ndarray, means, covs, priors) -> np.ndarray:
    """log P(complete | x) - log P(incomplete | x) of the fitted Gaussians (Eq. 6.7 per class)."""
    X = np.atleast_2d(np.asarray(X, float))
    lp = []
    for m, C, p in zip(means, covs, priors):
        D = X - m
        _, logdet = np.linalg.slogdet(C)
        lp.append(math.log(max(p, 1e-300)) - 0.5 * logdet - 0.5 * np.einsum("ij,ij->i", D, np.linalg.solve(C, D.T).T))
    return lp[1] - lp[0]


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -700, 700)))


def loocv_logits(X: np.ndarray, y: np.ndarray, kind: str = "lda") -> np.ndarray:
    """Leave-one-out logits: the classifier refitted without each sample, then applied to it.

    Written out with numpy (:func:`gaussian_fit` reproduces scikit-learn's estimates, a unit test checks
    it) because scikit-learn's per-fit overhead (input validation, naive Bayes ~50 ms per fit on the
    loaded build machine) made the ~350 leave-one-out runs of the thesis tables take minutes."""
    X, y = np.asarray(X, float), np.asarray(y)
    n = len(y)
    out = np.zeros(n)
    keep = np.ones(n, bool)
    for i in range(n):
        keep[i] = False
        out[i] = gaussian_logits(X[i:i + 1], *gaussian_fit(X[keep], y[keep], kind))[0]
        keep[i] = True
    return out


def loocv_scores(X: np.ndarray, y: np.ndarray, kind: str = "lda") -> np.ndarray:
    """Leave-one-out P(complete) for every sample."""
    return _sigmoid(loocv_logits(X, y, kind))


def loocv_error(X: np.ndarray, y: np.ndarray, kind: str = "lda") -> float:
    p = loocv_scores(X, y, kind)
    return float(np.mean((p >= 0.5) != (y == 1)))


def zero_fp_threshold(scores: np.ndarray, y: np.ndarray) -> float:
    """The lowest score threshold with no false positive on (scores, y): just above the highest score of
    an incomplete sample (ROC point with fpr == 0 and the highest tpr). ``score >= threshold`` = complete."""
    from sklearn.metrics import roc_curve

    neg = scores[y == 0]
    if neg.size == 0:
        return 0.5
    fpr, tpr, thr = roc_curve(y, scores)
    k = int(np.nonzero(fpr == 0)[0][-1])
    top_neg = float(neg.max())
    # any threshold in (top_neg, thr[k]] has fpr 0 at tpr[k]; take a point just above the top negative
    upper = float(thr[k]) if np.isfinite(thr[k]) else 1.0
    return float(min(max(np.nextafter(top_neg, 2.0), 0.5 * (top_neg + upper)) if upper > top_neg else upper, 1.0))


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound on a binomial rate after ``k`` events in ``n`` trials."""
    from scipy.stats import beta

    if n <= 0:
        return 1.0
    if k >= n:
        return 1.0
    return float(beta.ppf(confidence, k + 1, n - k))


def zero_fp_cut(scores: np.ndarray, y: np.ndarray) -> float:
    """The ROC operating point with no false positive on (scores, y) and the most true positives, on any
    monotone score scale: midway between the highest-scoring negative and the next positive above it."""
    scores, y = np.asarray(scores, float), np.asarray(y)
    neg, pos = scores[y == 0], scores[y == 1]
    if neg.size == 0:
        return float(pos.min()) if pos.size else 0.0
    top = float(neg.max())
    above = pos[pos > top]
    return 0.5 * (top + float(above.min())) if above.size else float(np.nextafter(top, np.inf))


def operating_threshold(logits: np.ndarray, y: np.ndarray, margin_z: float | None = None) -> float:
    """The operating threshold (logit scale): the zero-false-positive ROC point on the training set, raised
    if needed to ``margin_z`` standard deviations above the mean logit of the incomplete class.

    The ROC point alone sits just above the highest training negative, so a new negative slightly beyond
    it -- the next-highest of a larger sample -- is a false positive about once per training set (leave-one-
    out shows exactly that). The margin treats the negatives' logits as the Gaussian the LDA model assumes
    them to be and keeps the threshold above its upper 1-Phi(margin_z) tail."""
    margin_z = DEFAULT_MARGIN_Z if margin_z is None else margin_z
    logits, y = np.asarray(logits, float), np.asarray(y)
    t = zero_fp_cut(logits, y)
    neg = logits[y == 0]
    if margin_z > 0 and neg.size >= 3:
        t = max(t, float(neg.mean() + margin_z * neg.std(ddof=1)))
    return float(t)


def loocv_at_zero_fp_threshold(X: np.ndarray, y: np.ndarray, kind: str = "lda",
                               margin_z: float | None = None) -> dict:
    """Honest leave-one-out: each held-out sample is classified by a model *and* an operating threshold
    (:func:`operating_threshold`) chosen on the other n-1 samples only (from their resubstitution scores)."""
    X, y = np.asarray(X, float), np.asarray(y)
    n = len(y)
    pred = np.zeros(n, bool)
    logit = np.zeros(n)
    keep = np.ones(n, bool)
    for i in range(n):
        keep[i] = False
        params = gaussian_fit(X[keep], y[keep], kind)
        thr = operating_threshold(gaussian_logits(X[keep], *params), y[keep], margin_z)
        logit[i] = gaussian_logits(X[i:i + 1], *params)[0]
        pred[i] = logit[i] >= thr
        keep[i] = True
    fp = int(np.sum(pred & (y == 0)))
    fn = int(np.sum(~pred & (y == 1)))
    return {"error": float(np.mean(pred != (y == 1))), "false_positives": fp, "false_negatives": fn,
            "predicted": pred, "scores": _sigmoid(logit), "logits": logit}


def error_tables(feats: Sequence[dict], y: np.ndarray, iterations: int = 3, subset: float = 0.9,
                 seed: int = 0, include_texture: bool = True) -> dict:
    """Leave-one-out error (%) tables like thesis Tables 7-13 with the thesis's figures beside ours
    (:mod:`misen_app.core.inspection.tables`)."""
    from misen_app.core.inspection.tables import error_tables as _tables

    return _tables(feats, y, iterations=iterations, subset=subset, seed=seed, include_texture=include_texture)


# ----------------------------------------------------------------------------------------- model
@dataclass
class BurrHoleModel:
    """A fitted Gaussian classifier on one feature vector, stored as its parameters (JSON)."""

    kind: str
    features: str
    classes_mean: list[list[float]]
    covariances: list[list[list[float]]]   # per class (qda/nb: own; lda: the pooled one twice)
    priors: list[float]
    threshold: float
    n_train: int
    n_negative: int
    fp_rate_upper_95: float
    loocv: dict = field(default_factory=dict)
    radius_range_px: tuple[float, float] = (25.0, 80.0)
    trained_on: dict = field(default_factory=dict)
    #: the operating threshold on the logit scale (format 2; ``None`` in format-1 files: use ``threshold``)
    threshold_logit: float | None = None
    margin_z: float = 0.0

    def logit(self, x: np.ndarray) -> float:
        """log P(complete | x) - log P(incomplete | x) from the stored Gaussians."""
        x = np.asarray(x, float)
        logp = []
        for m, C, p in zip(self.classes_mean, self.covariances, self.priors):
            C = np.asarray(C)
            d = x - np.asarray(m)
            sign, logdet = np.linalg.slogdet(C)
            logp.append(math.log(p) - 0.5 * logdet - 0.5 * float(d @ np.linalg.solve(C, d)))
        return float(logp[1] - logp[0])

    def score(self, x: np.ndarray) -> float:
        """P(complete | x) from the stored Gaussians (the same value sklearn's predict_proba gives)."""
        z = self.logit(x)
        return float(1.0 / (1.0 + math.exp(-z))) if z > -700 else 0.0

    def is_complete(self, x: np.ndarray) -> bool:
        """The verdict at the operating threshold (no false positive on the training set, plus the margin)."""
        if self.threshold_logit is not None:
            return bool(self.logit(x) >= self.threshold_logit)
        return bool(self.score(x) >= self.threshold)

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["radius_range_px"] = list(self.radius_range_px)
        return {"format": MODEL_FORMAT, "format_version": MODEL_VERSION, **d}

    def save(self, path: str | Path) -> Path:
        from misen_app.core.inspection.dataset import atomic_write_text

        return atomic_write_text(Path(path), json.dumps(self.to_json(), indent=1))

    @staticmethod
    def load(path: str | Path) -> "BurrHoleModel":
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{p}: not a readable burr-hole model ({exc})") from None
        if d.get("format") != MODEL_FORMAT:
            raise ValueError(f"{p}: not a burr-hole model file (format {d.get('format')!r})")
        if int(d.get("format_version", 0)) > MODEL_VERSION:
            raise ValueError(f"{p}: model format version {d['format_version']} is newer than this app "
                             f"understands ({MODEL_VERSION})")
        d.pop("format"), d.pop("format_version")
        d["radius_range_px"] = tuple(d.get("radius_range_px", (25.0, 80.0)))
        return BurrHoleModel(**d)


def train_model(feats: Sequence[dict], y: np.ndarray, kind: str = DEFAULT_KIND, features: str = DEFAULT_FEATURES,
                trained_on: dict | None = None, margin_z: float | None = None) -> BurrHoleModel:
    y = np.asarray(y).astype(int)
    if len(np.unique(y)) < 2:
        raise ValueError("training needs both complete and incomplete burr holes")
    X = np.stack([feature_vector(f, features) for f in feats])
    means, covs, priors = gaussian_fit(X, y, kind)
    model = BurrHoleModel(kind, features, [m.tolist() for m in means], [C.tolist() for C in covs], priors,
                          0.5, int(len(y)), int(np.sum(y == 0)), 1.0, trained_on=trained_on or {})
    margin_z = DEFAULT_MARGIN_Z if margin_z is None else float(margin_z)
    z = np.array([model.logit(x) for x in X])
    model.threshold_logit = operating_threshold(z, y, margin_z)
    model.margin_z = margin_z
    model.threshold = float(1.0 / (1.0 + math.exp(-model.threshold_logit))) if model.threshold_logit > -700 else 0.0
    model.fp_rate_upper_95 = clopper_pearson_upper(int(np.sum((z >= model.threshold_logit) & (y == 0))),
                                                   model.n_negative)
    lo = loocv_at_zero_fp_threshold(X, y, kind, margin_z)
    model.loocv = {"error_bayes": loocv_error(X, y, kind), "error_at_threshold": lo["error"],
                   "false_positives_at_threshold": lo["false_positives"],
                   "false_negatives_at_threshold": lo["false_negatives"],
                   "fp_rate_upper_95": clopper_pearson_upper(lo["false_positives"], model.n_negative)}
    return model


def default_model_path() -> Path:
    from misen_app.paths import resources_dir

    return resources_dir() / "inspection" / "burrhole_model.json"


_DEFAULT_MODEL: dict = {}


def load_default_model() -> BurrHoleModel:
    """The shipped model (resources/inspection/burrhole_model.json), loaded once."""
    p = default_model_path()
    if p not in _DEFAULT_MODEL:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: the shipped burr-hole model is missing")
        _DEFAULT_MODEL[p] = BurrHoleModel.load(p)
    return _DEFAULT_MODEL[p]


def inspect_burrhole(image: np.ndarray, model: BurrHoleModel | None = None, *, method: str = "gradient") -> dict:
    """Detect the burr hole and classify it. Returns the contract dict of ``misen inspect burrhole``."""
    if model is None:
        model = load_default_model()
    circle = detect_circle(image, model.radius_range_px, method=method)
    warnings: list[str] = []
    if circle is None:
        return {"complete": False, "score": 0.0, "circle": None, "features": {}, "confidence": 0.0,
                "reason": f"no circle with edge-pixel/perimeter ratio >= {EDGE_RATIO_MIN:.0%}",
                "warnings": ["no burr hole found in the image"]}
    feats = hole_features(image, circle)
    x = feature_vector(feats, model.features)
    s = model.score(x)
    complete = model.is_complete(x)
    if circle.edge_ratio < 0.25:
        warnings.append(f"weak circle evidence (edge ratio {circle.edge_ratio:.2f})")
    z = model.logit(x)
    if model.threshold_logit is not None:
        # distance from the operating threshold in log-odds: 4 nats away is confident (tanh 0.76)
        conf = math.tanh(abs(z - model.threshold_logit) / 4.0)
        margin = f"log-odds {z:.2f} {'>=' if complete else '<'} threshold {model.threshold_logit:.2f}"
    else:
        conf = ((s - model.threshold) / max(1 - model.threshold, 1e-9) if complete
                else (model.threshold - s) / max(model.threshold, 1e-9))
        margin = f"score {s:.3f} {'>=' if complete else '<'} threshold {model.threshold:.3f}"
    if conf < 0.25:
        warnings.append(f"close to the operating threshold ({margin}): weak evidence, look again")
    return {"complete": complete, "score": float(s), "threshold": float(model.threshold),
            "logit": float(z), "threshold_logit": model.threshold_logit,
            "circle": circle.to_dict(), "features": feats, "confidence": float(np.clip(conf, 0, 1)),
            "model": {"kind": model.kind, "features": model.features, "n_train": model.n_train,
                      "fp_rate_upper_95": model.fp_rate_upper_95, "margin_z": model.margin_z},
            "reason": ("dura visible (" if complete else "no dura (") + margin + ")",
            "warnings": warnings}
