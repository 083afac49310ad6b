"""Leave-one-out error tables of the burr-hole classifiers laid out as thesis Tables 7-13, with the
thesis's own figures beside ours.

Each cell is the leave-one-out misclassification error (%) at the Bayes decision (as the thesis), average
and maximum over ``iterations`` random stratified subsets of ``subset`` of the images (the thesis
repeated its training and testing ten times on 108 images, 54 per class). Tables:

- 7: CIE delta-E (median) of the hole against the annulus r..1.5 r, naive Bayes / LDA / QDA;
- 8, 9, 10: mean / median / mode L*, a*, b*, L*a*, L*b*, a*b*, L*a*b* of the hole for naive Bayes, LDA, QDA;
- 11: LDA on mean L*a*b*, every iteration;
- 12: every combination of the GLCM contrast (1), correlation (2), energy (3), homogeneity (4), x classifier
  (the thesis used a 256-level GLCM, we use ``GLCM_LEVELS``);
- 13: LDA on mean L*a*b* vs mean L*a*b* + texture, every iteration;
- and, not in the thesis, ``operating_point``: the error and false positives at the zero-false-positive
  operating threshold chosen inside each fold, for the thesis's best feature set, the bone-referenced
  colour, and the operating features (LDA, the operating classifier, and logistic regression).

The Gaussian leave-one-out loops are numpy (:func:`misen_app.core.inspection.burrhole.loocv_logits`; a unit
test checks them against scikit-learn's estimators), the logistic regression is scikit-learn's.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any, Sequence

import numpy as np

CLASSIFIER_NAMES = {"nb": "Naive Bayes", "lda": "LDA", "qda": "QDA", "logreg": "LogReg"}
CHANNEL_LABELS = {"L": "L*", "a": "a*", "b": "b*", "La": "L*a*", "Lb": "L*b*", "ab": "a*b*", "Lab": "L*a*b*"}
STAT_LABELS = {"mean": "Mean", "median": "Median", "mode": "Mode"}
GLCM_COMBOS = ["".join(map(str, c)) for r in range(1, 5) for c in combinations(range(1, 5), r)]


def _c(avg: float, mx: float) -> dict:
    return {"average": avg, "maximum": mx}


_CH = ("L", "a", "b", "La", "Lb", "ab", "Lab")


def _rows(avg: list[float], mx: list[float]) -> dict:
    return {ch: _c(a, m) for ch, a, m in zip(_CH, avg, mx)}


#: the thesis's figures (Chapter 6.5-6.6, 108 pig-head images), as printed
THESIS = {
    "table7_delta_e": {"nb": _c(19.5, 24.1), "lda": _c(19.5, 24.1), "qda": _c(18.7, 22.2)},
    "table8_naive_bayes": {
        "mean": _rows([13.8, 35.2, 10.8, 9.7, 3.7, 15.6, 4.5], [14.8, 38.9, 13.0, 11.1, 6.5, 17.6, 7.4]),
        "median": _rows([13.3, 36.6, 13.2, 8.1, 4.1, 18.6, 5.6], [15.7, 39.8, 15.7, 10.2, 5.6, 20.4, 8.3]),
        "mode": _rows([14.4, 34.8, 19.3, 9.6, 5.9, 24.6, 6.8], [18.5, 37.0, 21.3, 12.0, 9.3, 29.6, 9.3])},
    "table9_lda": {
        "mean": _rows([13.8, 35.2, 10.8, 8.9, 3.7, 10.7, 2.3], [14.8, 38.9, 13.0, 10.2, 6.5, 13.9, 3.7]),
        "median": _rows([13.3, 36.6, 13.2, 7.0, 4.1, 13.1, 4.1], [15.7, 39.8, 15.7, 10.2, 5.6, 15.7, 4.6]),
        "mode": _rows([14.4, 34.8, 19.3, 9.8, 6.1, 19.4, 6.0], [18.5, 37.0, 21.3, 13.0, 9.3, 21.3, 9.3])},
    "table10_qda": {
        "mean": _rows([13.9, 35.1, 10.7, 10.0, 4.5, 6.3, 3.0], [14.8, 38.0, 13.0, 13.0, 6.5, 8.3, 3.7]),
        "median": _rows([13.2, 35.0, 13.3, 8.5, 5.4, 10.8, 3.8], [15.7, 38.0, 15.7, 12.0, 7.4, 13.0, 5.6]),
        "mode": _rows([14.8, 35.8, 20.4, 9.8, 5.5, 19.7, 5.2], [18.5, 40.7, 23.1, 13.0, 7.4, 22.2, 7.4])},
    # Table 11 prints nine iterations; the tenth (2.8) is its row in Table 13. The thesis states 2.3 / 3.7.
    "table11_lda_iterations": {"mean": [3.7, 3.7, 1.9, 1.9, 3.7, 2.8, 3.7, 3.7, 1.9, 2.8], **_c(2.3, 3.7)},
    "table12_glcm": {k: {"nb": _c(a[0], a[1]), "lda": _c(a[2], a[3]), "qda": _c(a[4], a[5])} for k, a in {
        "1": (39.4, 41.7, 39.4, 41.7, 39.7, 42.6), "2": (22.8, 25.0, 22.8, 25.0, 23.0, 25.9),
        "3": (43.9, 48.1, 43.9, 48.1, 42.4, 45.4), "4": (40.1, 46.3, 40.1, 46.3, 37.9, 44.4),
        "12": (20.6, 22.2, 22.1, 25.0, 21.6, 23.1), "13": (42.1, 45.4, 38.0, 40.7, 30.7, 36.1),
        "14": (22.3, 28.7, 18.3, 20.4, 19.0, 21.3), "23": (24.0, 25.9, 21.8, 24.1, 19.4, 25.0),
        "24": (19.8, 23.1, 19.9, 23.1, 18.2, 20.4), "34": (26.6, 32.4, 16.3, 21.3, 17.0, 25.9),
        "123": (21.8, 24.1, 15.0, 17.6, 15.6, 18.5), "124": (17.5, 21.3, 10.3, 13.9, 11.9, 16.7),
        "134": (25.6, 32.4, 11.9, 14.8, 13.2, 16.7), "234": (20.5, 22.2, 15.7, 19.4, 15.1, 21.3),
        "1234": (19.1, 22.2, 9.7, 13.0, 10.5, 15.7)}.items()},
    "table13_lda_colour_texture": {
        "colour": {"iterations": [3.7, 3.7, 1.9, 1.9, 3.7, 2.8, 3.7, 3.7, 1.9, 2.8], **_c(2.3, 3.7)},
        "colour+texture": {"iterations": [3.7, 2.8, 2.8, 3.7, 3.7, 0.9, 2.8, 2.8, 2.8, 3.7], **_c(3.0, 3.7)}},
}

TITLES = {
    "table7_delta_e": "Table 7: LOOCV error (%) on CIE delta-E (median) against the annulus to 1.5 r",
    "table8_naive_bayes": "Table 8: naive Bayes LOOCV error (%) on L*a*b* statistics of the hole",
    "table9_lda": "Table 9: LDA LOOCV error (%) on L*a*b* statistics of the hole",
    "table10_qda": "Table 10: QDA LOOCV error (%) on L*a*b* statistics of the hole",
    "table11_lda_iterations": "Table 11: LDA LOOCV error (%) on mean L*a*b*, every iteration",
    "table12_glcm": "Table 12: LOOCV error (%) on GLCM texture (1 contrast, 2 correlation, 3 energy, 4 homogeneity)",
    "table13_lda_colour_texture": "Table 13: LDA LOOCV error (%), mean L*a*b* vs mean L*a*b* + texture",
    "operating_point": "Not in the thesis: LOOCV at the zero-false-positive operating threshold (chosen per fold)",
}


def error_tables(feats: Sequence[dict], y: np.ndarray, iterations: int = 3, subset: float = 0.9, seed: int = 0,
                 include_texture: bool = True, operating_specs: Sequence[str] | None = None) -> dict:
    """All tables (see the module docstring); ``seed`` fixes the random subsets, so the figures are
    reproducible from the images."""
    from misen_app.core.inspection import burrhole as B

    y = np.asarray(y).astype(int)
    counts = [int(np.sum(y == c)) for c in (0, 1)]
    if min(counts) < 4:
        return {"n": int(len(y)), "skipped": f"too few images per class for the tables ({counts[0]} incomplete, "
                                             f"{counts[1]} complete; need >= 4 each)"}
    rng = np.random.default_rng(seed)
    idx_sets = []
    for _ in range(iterations):
        keep: list[int] = []
        for c in (0, 1):
            ids = np.nonzero(y == c)[0]
            keep += list(rng.choice(ids, max(2, int(round(subset * len(ids)))), replace=False))
        idx_sets.append(np.sort(keep))
    cache: dict[str, np.ndarray] = {}

    def X_of(spec: str) -> np.ndarray:
        if spec not in cache:
            cache[spec] = np.stack([B.feature_vector(f, spec) for f in feats])
        return cache[spec]

    def errs(spec: str, kind: str) -> list[float]:
        X = X_of(spec)
        return [round(100 * B.loocv_error(X[ix], y[ix], kind), 1) for ix in idx_sets]

    def cell(spec: str, kind: str) -> dict:
        e = errs(spec, kind)
        return _c(round(float(np.mean(e)), 1), round(float(np.max(e)), 1))

    def table(key: str, ours: Any) -> dict:
        return {"title": TITLES[key], "ours": ours, "thesis": THESIS.get(key)}

    n_sub = int(len(idx_sets[0])) if idx_sets else 0
    out: dict[str, Any] = {"n": int(len(y)), "n_per_iteration": n_sub, "iterations": iterations, "subset": subset,
                           "seed": seed, "glcm_levels": B.GLCM_LEVELS, "thesis_n": 108, "thesis_iterations": 10,
                           "thesis_glcm_levels": 256}
    out["table7_delta_e"] = table("table7_delta_e", {k: cell("delta_e_median", k) for k in B.CLASSIFIERS})
    for key, kind in (("table8_naive_bayes", "nb"), ("table9_lda", "lda"), ("table10_qda", "qda")):
        out[key] = table(key, {st: {ch: cell(f"{st}_{ch}", kind) for ch in _CH} for st in B.STATISTICS})
    it = errs("mean_Lab", "lda")
    out["table11_lda_iterations"] = table("table11_lda_iterations", {
        "mean": it, **_c(round(float(np.mean(it)), 1), round(float(np.max(it)), 1))})
    if include_texture:
        out["table12_glcm"] = table("table12_glcm", {c: {k: cell(f"glcm_{c}", k) for k in B.CLASSIFIERS}
                                                     for c in GLCM_COMBOS})
        ct = errs("mean_Lab+glcm", "lda")
        out["table13_lda_colour_texture"] = table("table13_lda_colour_texture", {
            "colour": {"iterations": it, **_c(round(float(np.mean(it)), 1), round(float(np.max(it)), 1))},
            "colour+texture": {"iterations": ct, **_c(round(float(np.mean(ct)), 1), round(float(np.max(ct)), 1))}})
    specs = list(operating_specs or ("mean_Lab", B.DEFAULT_FEATURES, B.OPERATING_FEATURES))
    op: dict[str, Any] = {}
    for spec in specs:
        try:
            X = X_of(spec)
        except KeyError:   # features of another version (no floor-structure features): not in this table
            continue
        op[spec] = {}
        for kind in (("lda", "logreg") if spec == B.OPERATING_FEATURES else B.CLASSIFIERS):
            lo = B.loocv_at_zero_fp_threshold(X, y, kind)
            op[spec][kind] = {"error": round(100 * lo["error"], 1), "false_positives": lo["false_positives"],
                              "false_negatives": lo["false_negatives"]}
    out["operating_point"] = {"title": TITLES["operating_point"], "ours": op, "thesis": None,
                              "n": int(len(y)), "margin_z": B.DEFAULT_MARGIN_Z}
    return out


def _fmt(c: dict | None) -> str:
    return "-" if not c else f"{c['average']:.1f}/{c['maximum']:.1f}"


def format_tables(t: dict) -> str:
    """Readable text: every table with our average/maximum and, in brackets, the thesis's."""
    if "skipped" in t:
        return f"Burr-hole error tables skipped: {t['skipped']}"
    lines = [f"Burr-hole LOOCV error tables: ours on n={t['n']} ({t['iterations']} random {t['subset']:.0%} subsets, "
             f"{t['n_per_iteration']} images each) [thesis: n=108, 10 iterations]; cells average/maximum %"]

    def both(o, th):
        return f"{_fmt(o):>11s} [{_fmt(th):>9s}]"

    if "table7_delta_e" in t:
        tb = t["table7_delta_e"]
        lines += ["", tb["title"], "  " + "".join(f"{CLASSIFIER_NAMES[k]:>24s}" for k in ("nb", "lda", "qda")),
                  "  " + "".join(f"{both(tb['ours'][k], tb['thesis'][k]):>24s}" for k in ("nb", "lda", "qda"))]
    for key in ("table8_naive_bayes", "table9_lda", "table10_qda"):
        if key not in t:
            continue
        tb = t[key]
        lines += ["", tb["title"], f"  {'':8s}" + "".join(f"{CHANNEL_LABELS[c]:>24s}" for c in _CH)]
        for st in ("mean", "median", "mode"):
            lines.append(f"  {STAT_LABELS[st]:8s}" + "".join(f"{both(tb['ours'][st][c], tb['thesis'][st][c]):>24s}"
                                                             for c in _CH))
    if "table11_lda_iterations" in t:
        tb = t["table11_lda_iterations"]
        lines += ["", tb["title"], "  ours  : " + " ".join(f"{v:.1f}" for v in tb["ours"]["mean"])
                  + f"  -> {_fmt(tb['ours'])}",
                  "  thesis: " + " ".join(f"{v:.1f}" for v in tb["thesis"]["mean"]) + f"  -> {_fmt(tb['thesis'])}"]
    if "table12_glcm" in t:
        tb = t["table12_glcm"]
        lines += ["", tb["title"] + f" [ours {t['glcm_levels']} levels, thesis 256]",
                  f"  {'props':8s}" + "".join(f"{CLASSIFIER_NAMES[k]:>24s}" for k in ("nb", "lda", "qda"))]
        for c in GLCM_COMBOS:
            lines.append(f"  {','.join(c):8s}" + "".join(f"{both(tb['ours'][c][k], tb['thesis'][c][k]):>24s}"
                                                         for k in ("nb", "lda", "qda")))
    if "table13_lda_colour_texture" in t:
        tb = t["table13_lda_colour_texture"]
        lines += ["", tb["title"]]
        for row in ("colour", "colour+texture"):
            o, th = tb["ours"][row], tb["thesis"][row]
            lines.append(f"  {row:15s} ours " + " ".join(f"{v:.1f}" for v in o["iterations"]) + f" -> {_fmt(o)}"
                         + f"   [thesis {_fmt(th)}]")
    if "operating_point" in t:
        tb = t["operating_point"]
        lines += ["", tb["title"] + f", n={tb['n']}, margin z={tb['margin_z']}"]
        for spec, row in tb["ours"].items():
            lines.append(f"  {spec:24s}" + "".join(
                f"  {CLASSIFIER_NAMES[k]} {row[k]['error']:.1f} % (FP {row[k]['false_positives']})" for k in row))
    return "\n".join(lines)
