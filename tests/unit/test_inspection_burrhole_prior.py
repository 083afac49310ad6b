"""The plan's prior of the burr hole (expected centre and radius in the image): the generator draws it with
a realistic error, the detector chooses the circle with it, and a circle that disagrees with it is never
complete (known answers on generated scenes with known circles)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from misen_app.core.inspection import burrhole as B
from misen_app.phantoms import surgical_images as S


def _sample(seed: int, i: int) -> S.BurrHoleSample:
    """Image ``i`` of the labelled set of ``seed`` (what ``misen phantom surgical burrhole`` writes)."""
    return S.generate_burrhole(np.random.default_rng([seed, S.ACTIONS.index("burrhole"), i]), i % 2 == 0,
                               S._level_of(i, 100))


def _err(r: dict, s: S.BurrHoleSample) -> float:
    return float(np.hypot(r["circle"]["center_px"][0] - s.center_px[0], r["circle"]["center_px"][1] - s.center_px[1]))


def test_generator_prior_has_a_realistic_error_and_leaves_the_scene_alone():
    rng = np.random.default_rng(900)
    r = 45.0
    pri = np.array([S._burrhole_prior(rng, (200.0, 150.0), r) for _ in range(4000)])
    mm = np.hypot(pri[:, 0] - 200.0, pri[:, 1] - 150.0) / (r / S.PRIOR_HOLE_RADIUS_MM)
    rel = pri[:, 2] / r - 1
    assert np.all(mm > 0) and np.all(rel != 0)                       # never the truth itself
    assert mm.max() <= S.PRIOR_CENTER_WORSE_MM[1] + 1e-9 and np.abs(rel).max() <= S.PRIOR_RADIUS_WORSE[1] + 1e-9
    # sigma 0.7 mm per axis (Rayleigh median 0.82 mm), one in ten worse than 2 mm; radius sigma 4 %
    assert 0.75 < np.median(mm) < 0.95 and 0.08 < np.mean(mm > 2.0) < 0.13
    assert 0.025 < np.median(np.abs(rel)) < 0.04 and 0.08 < np.mean(np.abs(rel) > 0.1) < 0.13
    # drawn after the scene: the sample's image and its truth do not depend on the prior's draws
    a = S.generate_burrhole(np.random.default_rng([900, 1]), True, 1)
    b = S.generate_burrhole(np.random.default_rng([900, 1]), True, 1)
    assert np.array_equal(a.image, b.image) and a.expected_center_px == b.expected_center_px
    assert a.expected_center_px != a.center_px and a.expected_radius_px != a.radius_px


def test_dataset_columns_carry_the_prior(tmp_path):
    rows = list(csv.DictReader(open(S.write_dataset("burrhole", tmp_path, 3, 911), encoding="utf-8")))
    for r in rows:
        assert float(r["expected_radius_px"]) > 0
        assert (r["expected_center_x"], r["expected_center_y"]) != (r["center_x"], r["center_y"])


def test_prior_agreeing_with_a_clean_hole_changes_nothing():
    model = B.load_default_model()
    s = S.generate_burrhole(np.random.default_rng([21, 77]), True, 0, subtype="dura")
    free = B.inspect_burrhole(s.image, model)
    r = B.inspect_burrhole(s.image, model, prior=B.HolePrior(s.expected_center_px, s.expected_radius_px))
    assert r["complete"] is True and r["prior"]["agrees"] is True and _err(r, s) < 4
    assert r["circle"] == free["circle"] and r["logit"] == pytest.approx(free["logit"])


def test_prior_moves_the_detection_from_a_blood_ring_to_the_true_hole():
    """Tuning seed 117, image 72: dura under blood at the hard level; the best edge ratio of the frame is a
    ring through the blood patches 45 px beside the hole (the verdict: incomplete, a missed complete hole);
    with the plan's prior (0.3 r off the truth, as drawn) the hole itself, and complete."""
    model = B.load_default_model()
    s = _sample(117, 72)
    assert s.complete and s.subtype == "dura_bloody" and s.difficulty == 2
    free = B.inspect_burrhole(s.image, model)
    assert _err(free, s) > 30 and free["complete"] is False
    r = B.inspect_burrhole(s.image, model, prior=B.HolePrior(s.expected_center_px, s.expected_radius_px))
    assert _err(r, s) < 3 and r["prior"]["agrees"] and r["complete"] is True
    assert r["prior"]["best_circle_without_prior"]["center_px"] == free["circle"]["center_px"]


@pytest.mark.parametrize("where", [(60.0, 60.0), (340.0, 240.0)])
def test_prior_far_from_any_circle_is_uncertain(where):
    """A complete hole the classifier calls complete, and a plan that puts it elsewhere: not complete."""
    model = B.load_default_model()
    s = S.generate_burrhole(np.random.default_rng([21, 77]), True, 0, subtype="dura")
    r = B.inspect_burrhole(s.image, model, prior=B.HolePrior(where, s.radius_px))
    assert r["complete"] is False and r["outcome"] == "uncertain" and r["confidence"] == 0.0
    assert r["prior"]["agrees"] is False and r["prior"]["center_offset_px"] > 100
    assert any("not where the plan expects" in w for w in r["warnings"])


def test_a_clearly_better_ring_elsewhere_contradicts_the_prior():
    # a perfect ring (the hole) and a faint one at the plan's place: two candidate holes, neither is evidence
    strong = B.Circle((100.0, 100.0), 40.0, 0.9)
    faint = B.Circle((250.0, 100.0), 40.0, 0.5)
    p = B.HolePrior((250.0, 100.0), 40.0)
    assert p.agrees(faint) and not p.agrees(strong)
    assert p.conflict(faint, strong) and p.describe(faint, strong)["agrees"] is False
    assert not p.conflict(faint, B.Circle((100.0, 100.0), 40.0, 0.6))   # within the margin: the plan's ring
    with pytest.raises(ValueError, match="radius"):
        B.HolePrior((1.0, 2.0), -3.0)


def test_inspect_cli_with_the_prior(capsys, tmp_path):
    import cv2

    from misen_app.cli import main

    s = _sample(117, 72)
    img = tmp_path / "bh.png"
    cv2.imwrite(str(img), s.image)
    cx, cy = s.expected_center_px
    rc = main(["inspect", "burrhole", str(img), f"--expect-center={cx:.2f},{cy:.2f}",
               "--expect-radius", f"{s.expected_radius_px:.2f}", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and set(out) >= {"complete", "score", "circle", "features", "prior"}
    assert set(out["circle"]) >= {"center_px", "radius_px"} and out["complete"] is True
    rc = main(["inspect", "burrhole", str(img), "--expect-radius", "40", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and "--expect-center" in out["error"]


def test_eval_never_counts_an_off_plan_circle_complete(tmp_path):
    """On a small set, move every prior far away: every row is uncertain and none is a positive."""
    from misen_app.core.inspection.dataset import load_set
    from misen_app.core.inspection.evaluate import eval_burrhole

    csv_path = S.write_dataset("burrhole", tmp_path, 4, 912)
    rows = list(csv.DictReader(open(csv_path, encoding="utf-8")))
    for r in rows:
        r["expected_center_x"] = f"{(float(r['center_x']) + 150) % 400:.2f}"
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    r = eval_burrhole(load_set(tmp_path))
    assert r["prior"]["circle_disagrees"] == r["circles_found"] == 4
    assert r["uncertain"] == 4 and r["confusion_matrix"][0][1] == r["confusion_matrix"][1][1] == 0
    assert r["model_on_set"]["false_positives"] == 0 and r["model_on_set"]["matrix"][1][1] == 0
    free = eval_burrhole(load_set(tmp_path), use_prior=False)
    assert free["prior"]["rows_with_prior"] == 0 and free["confusion_matrix"][1][1] >= 1


def test_demo_reports_with_and_without_the_prior(capsys):
    from misen_app.cli import main

    rc = main(["demo", "inspection", "--seed", "913", "--n", "3", "--action", "burrhole", "--no-tables",
               "--compare-prior", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["burrhole"]["prior"]["used"] and not out["burrhole_no_prior"]["prior"]["used"]
    assert out["burrhole"]["prior"]["rows_with_prior"] == out["burrhole"]["n"] == 3
    assert set(out["burrhole_no_prior"]) >= {"loocv_error", "false_positives", "n", "per_difficulty"}
