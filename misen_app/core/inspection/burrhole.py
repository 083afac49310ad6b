"""Burr-hole inspection (thesis 6.5-6.6): has the drill broken through to the dura?

1. Circle detection (6.5.1): Canny edges, circle candidates, and for each candidate the ratio of edge
   pixels on its perimeter to the perimeter length; candidates below 10 % are disregarded and the best
   ratio wins (not the largest accumulator count, which favours big circles). Candidates come from
   OpenCV's gradient Hough transform (fast, ~5 ms) or, with ``method="accumulator"``, from scikit-image's
   full accumulator (``hough_circle`` with ``normalize=True`` *is* the edge-pixel/perimeter ratio),
   smoothed by a Gaussian so one principal circle stands out of the ring of near-duplicates.
2. Features (6.5.4-6.6): mean, median and mode CIELAB colour of the hole floor, CIE delta-E (Eq. 6.10)
   against the annulus r..1.5 r, and the GLCM contrast/correlation/energy/homogeneity (8 directions,
   distance 1) via ``skimage.feature.graycomatrix``/``graycoprops``.
3. Classification (6.5.2): naive Bayes, LDA or QDA (scikit-learn); leave-one-out error tables like
   Tables 7-13; the operating threshold from the ROC so that no incomplete hole of the training set is
   called complete, and the honest (Clopper-Pearson) upper bound on the false-positive rate that zero
   observed false positives allow.
4. Model files: JSON (format ``misen-burrhole-model``, versioned) holding the fitted Gaussian class
   parameters, so no pickle is ever loaded; the score is recomputed from them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from misen_app.core.inspection.colour import bgr_to_grey, bgr_to_lab, to_bgr

MODEL_FORMAT = "misen-burrhole-model"
MODEL_VERSION = 1
EDGE_RATIO_MIN = 0.10
FLOOR_FRACTION = 0.75          # features from the disc of 0.75 r (inside the bevelled wall)
ANNULUS_OUTER = 1.5
GLCM_LEVELS = 32
CLASSIFIERS = ("nb", "lda", "qda")
STATISTICS = ("mean", "median", "mode")
CHANNEL_SETS = {"L": [0], "a": [1], "b": [2], "La": [0, 1], "Lb": [0, 2], "ab": [1, 2], "Lab": [0, 1, 2]}
GLCM_PROPS = ("contrast", "correlation", "energy", "homogeneity")
#: chosen on tuning seeds 101-103 (LDA: 0 false positives at the fold-wise threshold, 0-1.1 % LOOCV error);
#: the thesis best, LDA on mean L*a*b*, had one false positive per 90 images on each tuning seed
DEFAULT_FEATURES = "rel_Lab+glcm"
DEFAULT_KIND = "lda"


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
    """The burr hole: the candidate circle with the best edge-pixel/perimeter ratio (>= ``min_ratio``)."""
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
        for p2 in (25, 12):
            found = cv2.HoughCircles(small, cv2.HOUGH_GRADIENT, dp=1.0, minDist=4, param1=60, param2=p2,
                                     minRadius=max(rmin // 2, 3), maxRadius=rmax // 2 + 1)
            if found is not None:
                cands += [(2 * float(x) + 0.5, 2 * float(y) + 0.5, 2 * float(r)) for x, y, r in found[0][:60]]
            if cands:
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
    best: Circle | None = None
    if not cands:
        return None
    c = np.asarray(cands, float)
    coarse = perimeter_ratios(edges, c[:, 0], c[:, 1], c[:, 2])
    dx, dy, dr = (g.ravel() for g in np.meshgrid([-1, 0, 1], [-1, 0, 1], [-2, -1, 0, 1, 2], indexing="ij"))
    for i in np.argsort(-coarse)[:8]:
        # refine centre and radius locally on the full-resolution edge map
        cx, cy, r = c[i]
        rat = perimeter_ratios(edges, cx + dx, cy + dy, r + dr)
        j = int(np.argmax(rat))
        if rat[j] >= min_ratio and (best is None or rat[j] > best.edge_ratio):
            best = Circle((float(cx + dx[j]), float(cy + dy[j])), float(r + dr[j]), float(rat[j]))
    if best is None:
        return None
    # A drilled hole shows two concentric rings (its rim and the floor inside the bevelled wall) with
    # similar edge ratios: report the rim, the outermost ring whose ratio is close to the best one.
    cx, cy = best.center_px
    radii = np.arange(max(rmin, int(best.radius_px) + 3), rmax + 1)
    if radii.size:
        ratios = perimeter_ratios(edges, np.full(radii.size, cx), np.full(radii.size, cy), radii)
        ok = np.nonzero(ratios >= max(min_ratio, 0.75 * best.edge_ratio))[0]
        if ok.size:
            j = int(ok[-1])
            while j + 1 < len(radii) and ratios[j + 1] >= ratios[j]:
                j += 1
            best = Circle((cx, cy), float(radii[j]), float(ratios[j]))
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
    return feats


def feature_vector(feats: dict, spec: str = "mean_lab") -> np.ndarray:
    """Named feature vectors: ``{mean,median,mode}_{L,a,b,La,...,Lab}``, ``delta_e_{stat}``, ``glcm[_1234]``,
    ``mean_lab+glcm``."""
    parts = spec.split("+")
    out: list[float] = []
    for p in parts:
        if p.startswith("rel_"):  # floor minus annulus (bone around the hole): exposure/white-balance robust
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


def loocv_scores(X: np.ndarray, y: np.ndarray, kind: str = "lda") -> np.ndarray:
    """Leave-one-out P(complete) for every sample."""
    from sklearn.model_selection import LeaveOneOut, cross_val_predict

    return cross_val_predict(make_classifier(kind), X, y, cv=LeaveOneOut(), method="predict_proba")[:, 1]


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


def loocv_at_zero_fp_threshold(X: np.ndarray, y: np.ndarray, kind: str = "lda") -> dict:
    """Honest leave-one-out: each held-out sample is classified by a model *and* a zero-FP threshold
    chosen on the other n-1 samples only (threshold from their resubstitution scores)."""
    n = len(y)
    pred = np.zeros(n, bool)
    score = np.zeros(n)
    for i in range(n):
        tr = np.arange(n) != i
        clf = make_classifier(kind).fit(X[tr], y[tr])
        s_tr = clf.predict_proba(X[tr])[:, 1]
        thr = zero_fp_threshold(s_tr, y[tr])
        score[i] = clf.predict_proba(X[i:i + 1])[0, 1]
        pred[i] = score[i] >= thr
    fp = int(np.sum(pred & (y == 0)))
    fn = int(np.sum(~pred & (y == 1)))
    return {"error": float(np.mean(pred != (y == 1))), "false_positives": fp, "false_negatives": fn,
            "predicted": pred, "scores": score}


def error_tables(feats: Sequence[dict], y: np.ndarray, iterations: int = 3, subset: float = 0.9,
                 seed: int = 0, include_texture: bool = True) -> dict:
    """Leave-one-out error (%) tables like thesis Tables 7-13: average/maximum over ``iterations``
    random stratified subsets of ``subset`` of the samples."""
    rng = np.random.default_rng(seed)
    y = np.asarray(y)
    idx_sets = []
    for _ in range(iterations):
        keep = []
        for c in (0, 1):
            ids = np.nonzero(y == c)[0]
            keep += list(rng.choice(ids, max(2, int(round(subset * len(ids)))), replace=False))
        idx_sets.append(np.sort(keep))

    def cell(spec: str, kind: str) -> dict:
        X = np.stack([feature_vector(f, spec) for f in feats])
        errs = [100 * loocv_error(X[ix], y[ix], kind) for ix in idx_sets]
        return {"average": round(float(np.mean(errs)), 1), "maximum": round(float(np.max(errs)), 1)}

    tables: dict[str, Any] = {"iterations": iterations, "subset": subset, "n": int(len(y))}
    tables["table7_delta_e"] = {k: cell("delta_e_median", k) for k in CLASSIFIERS}
    for t, kind in (("table8_naive_bayes", "nb"), ("table9_lda", "lda"), ("table10_qda", "qda")):
        tables[t] = {stat: {ch: cell(f"{stat}_{ch}", kind) for ch in CHANNEL_SETS} for stat in STATISTICS}
    if include_texture:
        combos = ["".join(map(str, c)) for r in range(1, 5) for c in combinations(range(1, 5), r)]
        tables["table12_glcm"] = {c: {k: cell(f"glcm_{c}", k) for k in CLASSIFIERS} for c in combos}
        tables["table13_lda_colour_texture"] = {"colour": cell("mean_Lab", "lda"),
                                                "colour+texture": cell("mean_Lab+glcm", "lda")}
    return tables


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

    def score(self, x: np.ndarray) -> float:
        """P(complete | x) from the stored Gaussians (the same value sklearn's predict_proba gives)."""
        x = np.asarray(x, float)
        logp = []
        for m, C, p in zip(self.classes_mean, self.covariances, self.priors):
            C = np.asarray(C)
            d = x - np.asarray(m)
            sign, logdet = np.linalg.slogdet(C)
            logp.append(math.log(p) - 0.5 * logdet - 0.5 * float(d @ np.linalg.solve(C, d)))
        logp = np.array(logp)
        logp -= logp.max()
        pr = np.exp(logp)
        return float(pr[1] / pr.sum())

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


def _gaussians(clf, kind: str, X: np.ndarray, y: np.ndarray):
    means = [X[y == c].mean(axis=0) for c in (0, 1)]
    if kind == "lda":
        pooled = sum(np.cov(X[y == c].T, bias=True).reshape(X.shape[1], X.shape[1]) * np.sum(y == c)
                     for c in (0, 1)) / len(y)
        covs = [pooled, pooled]
    elif kind == "nb":
        covs = [np.diag(clf.var_[c]) for c in (0, 1)]
    else:
        covs = []
        for c in (0, 1):
            C = np.cov(X[y == c].T, bias=False).reshape(X.shape[1], X.shape[1])
            covs.append(C * (1 - 1e-3) + 1e-3 * np.eye(X.shape[1]) * np.trace(C) / X.shape[1])
    covs = [C + 1e-9 * np.eye(len(C)) for C in covs]
    return means, covs


def train_model(feats: Sequence[dict], y: np.ndarray, kind: str = DEFAULT_KIND, features: str = DEFAULT_FEATURES,
                trained_on: dict | None = None) -> BurrHoleModel:
    y = np.asarray(y).astype(int)
    if len(np.unique(y)) < 2:
        raise ValueError("training needs both complete and incomplete burr holes")
    X = np.stack([feature_vector(f, features) for f in feats])
    clf = make_classifier(kind).fit(X, y)
    means, covs = _gaussians(clf, kind, X, y)
    priors = [float(np.mean(y == 0)), float(np.mean(y == 1))]
    model = BurrHoleModel(kind, features, [m.tolist() for m in means], [C.tolist() for C in covs], priors,
                          0.5, int(len(y)), int(np.sum(y == 0)), 1.0, trained_on=trained_on or {})
    s = np.array([model.score(x) for x in X])
    model.threshold = zero_fp_threshold(s, y)
    model.fp_rate_upper_95 = clopper_pearson_upper(0, model.n_negative)
    lo = loocv_at_zero_fp_threshold(X, y, kind)
    model.loocv = {"error_bayes": loocv_error(X, y, kind), "error_at_threshold": lo["error"],
                   "false_positives_at_threshold": lo["false_positives"],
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
    s = model.score(feature_vector(feats, model.features))
    complete = bool(s >= model.threshold)
    if circle.edge_ratio < 0.25:
        warnings.append(f"weak circle evidence (edge ratio {circle.edge_ratio:.2f})")
    if complete:
        conf = (s - model.threshold) / max(1 - model.threshold, 1e-9)
    else:
        conf = (model.threshold - s) / max(model.threshold, 1e-9)
    return {"complete": complete, "score": float(s), "threshold": float(model.threshold),
            "circle": circle.to_dict(), "features": feats, "confidence": float(np.clip(conf, 0, 1)),
            "model": {"kind": model.kind, "features": model.features, "n_train": model.n_train,
                      "fp_rate_upper_95": model.fp_rate_upper_95},
            "reason": ("dura visible (score {:.3f} >= threshold {:.3f})" if complete else
                       "no dura (score {:.3f} < threshold {:.3f})").format(s, model.threshold),
            "warnings": warnings}
