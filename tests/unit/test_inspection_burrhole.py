"""Burr-hole inspection: the realistic generator (v2), the bone-referenced features, the Gaussian
classifiers against scikit-learn, the operating threshold with its margin, the shipped model on hard
cases, and the thesis-layout error tables (known answers, reproducible from a fixed seed)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from misen_app.core.inspection import burrhole as B
from misen_app.core.inspection import tables as T
from misen_app.phantoms import surgical_images as S


def _scene(complete: bool, level: int, subtype: str, seed: int) -> S.BurrHoleSample:
    return S.generate_burrhole(np.random.default_rng([seed, 77]), complete, level, subtype=subtype)


# ------------------------------------------------------------------------------------------ generator
def test_generator_v2_labels_subtypes_and_hard_nuisances():
    samples = list(S.iter_samples("burrhole", 6, 3))
    assert [s.difficulty for s in samples] == [0, 0, 1, 1, 2, 2]
    for s in samples:
        allowed = S.BURRHOLE_SUBTYPES_COMPLETE if s.complete else S.BURRHOLE_SUBTYPES_INCOMPLETE
        assert s.subtype in allowed and s.truth["generator_version"] == 2
        assert s.image.shape == (300, 400, 3) and s.image.dtype == np.uint8
    # the hard level is oblique (elliptical hole) and can have a retractor blade over the hole
    hard = [S.generate_burrhole(np.random.default_rng([5, i]), bool(i % 2), 2) for i in range(8)]
    assert max(s.truth["tilt_deg"] for s in hard) > 15
    assert any(s.truth["occluded_fraction"] > 0.02 for s in hard)
    with pytest.raises(ValueError, match="not incomplete"):
        _scene(False, 0, "dura", 1)


def test_generator_floor_colours_follow_the_anatomy():
    """Cancellous bone is reddish-yellow, dura grey-bluish and darker than the surrounding bone."""
    def floor_lab(s):
        lab = cv2.cvtColor(s.image.astype(np.float32) / 255, cv2.COLOR_BGR2Lab)
        yy, xx = np.mgrid[0:300, 0:400]
        m = np.hypot(xx - s.center_px[0], yy - s.center_px[1]) < 0.5 * s.radius_px
        return np.median(lab[m], axis=0)

    canc = floor_lab(_scene(False, 0, "cancellous", 2))
    dura = floor_lab(_scene(True, 0, "dura", 2))
    assert canc[1] > 2 and canc[2] > 10       # a* and b* > 0: reddish-yellow
    assert dura[0] < canc[0] - 15 and dura[2] < canc[2] - 10


# ------------------------------------------------------------------------------------------ features
def _bone_and_dura(gains=(1.0, 1.0, 1.0)):
    img = np.zeros((240, 320, 3), np.float32)
    img[:] = (0.90, 0.86, 0.76)                  # ivory bone (RGB)
    cv2.circle(img, (160, 120), 42, (0.45, 0.44, 0.48), -1)
    img = np.clip(img * np.asarray(gains, np.float32), 0, 1)
    return (img[..., ::-1] * 255 + 0.5).astype(np.uint8)


def test_bone_referenced_colour_cancels_the_white_balance():
    c = B.Circle((160.0, 120.0), 42.0, 1.0)
    f0 = B.hole_features(_bone_and_dura(), c)
    f1 = B.hole_features(_bone_and_dura((1.08, 1.0, 0.8)), c)   # warm camera (no channel clipped)
    raw = np.linalg.norm(np.subtract(f0["mean_lab"], f1["mean_lab"]))
    ref = np.linalg.norm(np.subtract(f0["ref_lab"], f1["ref_lab"]))
    assert raw > 8 and ref < 1.0, (raw, ref)
    assert f0["ref_lab"][0] < 70 and f0["ref_lab"][2] < -5   # darker and bluer than the bone
    assert f0["red_fraction"] == 0.0
    assert B.feature_vector(f0, "ref_Lab+red_fraction").shape == (4,)


# ------------------------------------------------------------------------------------------ classifiers
def test_gaussian_fit_reproduces_scikit_learn():
    rng = np.random.default_rng(4)
    X = np.r_[rng.normal([80, 2, 10], 3, (30, 3)), rng.normal([74, 3, 6], [3, 2, 5], (25, 3))]
    y = np.r_[np.zeros(30), np.ones(25)].astype(int)
    for kind, tol in (("nb", 1e-6), ("lda", 1e-6), ("qda", 2e-2)):
        ref = B.make_classifier(kind).fit(X, y).predict_proba(X)[:, 1]
        mine = B._sigmoid(B.gaussian_logits(X, *B.gaussian_fit(X, y, kind)))
        assert np.abs(ref - mine).max() < tol, kind
    # leave-one-out by hand == refitting without the sample
    lo = B.loocv_logits(X, y, "lda")
    keep = np.arange(len(y)) != 7
    assert lo[7] == pytest.approx(B.gaussian_logits(X[7:8], *B.gaussian_fit(X[keep], y[keep], "lda"))[0])


def test_operating_threshold_zero_fp_and_margin():
    rng = np.random.default_rng(0)
    z = np.r_[rng.normal(-5, 1, 200), rng.normal(5, 1, 200)]
    y = np.r_[np.zeros(200), np.ones(200)].astype(int)
    t0 = B.operating_threshold(z, y, margin_z=0.0)
    assert z[y == 0].max() < t0 <= z[(y == 1) & (z > z[y == 0].max())].min()
    t3 = B.operating_threshold(z, y, margin_z=3.0)
    assert t3 == pytest.approx(max(t0, z[y == 0].mean() + 3 * z[y == 0].std(ddof=1)))
    # overlapping classes: still no training false positive
    zz = np.r_[rng.normal(0, 1, 50), rng.normal(1, 1, 50)]
    yy = np.r_[np.zeros(50), np.ones(50)].astype(int)
    assert not np.any((zz >= B.operating_threshold(zz, yy)) & (yy == 0))


# ------------------------------------------------------------------------------------------ shipped model
@pytest.mark.parametrize("subtype", ["cancellous", "cancellous_bloody", "cortical"])
def test_shipped_model_does_not_call_hard_incomplete_holes_complete(subtype):
    model = B.load_default_model()
    assert model.features == B.DEFAULT_FEATURES and model.threshold_logit is not None
    for seed in (11, 12):
        s = _scene(False, 2, subtype, seed)
        r = B.inspect_burrhole(s.image, model)
        assert r["complete"] is False, (subtype, seed, r["reason"])


def test_shipped_model_calls_clean_dura_complete():
    model = B.load_default_model()
    s = _scene(True, 0, "dura", 21)
    r = B.inspect_burrhole(s.image, model)
    assert r["complete"] is True, r["reason"]
    assert np.hypot(r["circle"]["center_px"][0] - s.center_px[0], r["circle"]["center_px"][1] - s.center_px[1]) < 4
    assert r["logit"] >= r["threshold_logit"] and 0 <= r["confidence"] <= 1


# ------------------------------------------------------------------------------------------ tables
def _toy_features(n_per: int, sep: float, seed: int) -> tuple[list[dict], np.ndarray]:
    rng = np.random.default_rng(seed)
    feats = []
    y = np.r_[np.zeros(n_per), np.ones(n_per)].astype(int)
    for lab in y:
        m = np.array([80.0, 2.0, 12.0]) - lab * np.array([sep, 0.0, sep / 2])
        v = m + rng.normal(0, 3, 3)
        feats.append({"mean_lab": v.tolist(), "median_lab": v.tolist(), "mode_lab": v.tolist(),
                      "delta_e_median": float(30 - lab * sep + rng.normal(0, 3)),
                      "glcm": {"contrast": rng.normal(5, 1), "correlation": rng.normal(0.5, 0.1),
                               "energy": rng.normal(0.3, 0.05), "homogeneity": rng.normal(0.6, 0.05)},
                      "ref_lab": v.tolist(), "annulus_mean_lab": [90.0, 1.0, 10.0],
                      "red_fraction": float(rng.uniform(0, 0.2))})
    return feats, y


def test_error_tables_have_the_thesis_layout_and_are_reproducible():
    feats, y = _toy_features(12, 30.0, 1)
    t = T.error_tables(feats, y, iterations=2, seed=3)
    assert t == T.error_tables(feats, y, iterations=2, seed=3)      # fixed seed -> same figures
    assert t["n_per_iteration"] == 22 and t["iterations"] == 2
    assert set(t["table9_lda"]["ours"]) == {"mean", "median", "mode"}
    assert set(t["table9_lda"]["ours"]["mean"]) == {"L", "a", "b", "La", "Lb", "ab", "Lab"}
    assert set(t["table12_glcm"]["ours"]) == set(T.GLCM_COMBOS) and len(T.GLCM_COMBOS) == 15
    # the thesis's own figures sit beside ours
    assert t["table9_lda"]["thesis"]["mean"]["Lab"] == {"average": 2.3, "maximum": 3.7}
    assert t["table7_delta_e"]["thesis"]["qda"] == {"average": 18.7, "maximum": 22.2}
    assert t["table12_glcm"]["thesis"]["1234"]["lda"] == {"average": 9.7, "maximum": 13.0}
    # known answers: well separated L* and delta-E -> no error; a* carries no information -> ~chance or worse
    assert t["table9_lda"]["ours"]["mean"]["L"]["maximum"] == 0.0
    assert t["table7_delta_e"]["ours"]["lda"]["maximum"] == 0.0
    assert t["table9_lda"]["ours"]["mean"]["a"]["average"] >= 30.0
    assert t["table12_glcm"]["ours"]["1234"]["lda"]["average"] >= 20.0   # random texture
    assert len(t["table11_lda_iterations"]["ours"]["mean"]) == 2
    assert t["operating_point"]["ours"][B.DEFAULT_FEATURES]["lda"]["false_positives"] == 0
    txt = T.format_tables(t)
    assert "Table 7" in txt and "Table 13" in txt and "2.3/3.7]" in txt
    assert "skipped" in T.error_tables(feats[:3] + feats[-3:], np.r_[y[:3], y[-3:]])
