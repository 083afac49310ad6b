"""Issue 9 section 3: the landmark bench's protocol and scoring, and a small held-out sample in CI.

The held-out sample (``HELDOUT_SEEDS``, never used for tuning) is checked against the targets that must
hold on every case: no landmark more than 3 mm off without a flag, none missing that the phantom says is
visible. The accuracy targets (means, p95) are measured by ``misen bench landmarks`` (>= 40 cases)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.pipelines.landmark_bench import (HELDOUT_SEEDS, TUNING_SEEDS, WRONG_MM, case_params,
                                                run_landmark_bench, summarise)


def test_split_and_case_parameters():
    assert set(TUNING_SEEDS).isdisjoint(HELDOUT_SEEDS)
    a, b = case_params(1003), case_params(1003)
    assert a == b and a["varied"] and a["asymmetry_mm"] > 0
    many = [case_params(s) for s in HELDOUT_SEEDS]
    assert all(abs(p["yaw_deg"]) <= 30 and abs(p["pitch_deg"]) <= 20 and abs(p["roll_deg"]) <= 15 for p in many)
    assert {p["eyes"] for p in many} == {"open", "closed", "partial"}
    for art in ("bandage", "collar", "dental", "motion"):
        assert sum(art in p["artefacts"] for p in many) >= 8, art
    assert sum(p["fov_shift_mm"] != (0.0, 0.0) for p in many) >= 5
    assert {p["spacing_mm"] for p in many} >= {0.5, 1.0}


def _row(errs):
    lm = {}
    for name, v in errs.items():
        if v is None:
            lm[name] = {"visible": True, "missing": "x"}
        elif v == "hidden":
            lm[name] = {"visible": False, "missing": "outside"}
        else:
            e, flagged, conf = v
            lm[name] = {"visible": True, "error_mm": e, "flagged": flagged, "confidence": conf}
    return {"seed": 0, "landmarks": lm}


def test_scoring_counts_missing_and_confidently_wrong_as_failures():
    rows = [_row({"right_tragus": (0.5, False, 0.9), "right_medial_canthus": (4.0, False, 0.9),
                  "left_medial_canthus": (6.0, True, 0.3), "left_tragus": None}),
            _row({"right_tragus": "hidden", "right_medial_canthus": (1.0, False, 0.9),
                  "left_medial_canthus": (2.0, False, 0.6), "left_tragus": (0.3, False, 0.9)})]
    out = summarise(rows)
    s = out["summary"]
    assert s["missing_visible"] == 1 and s["missing_not_visible"] == 1
    assert s["unflagged_over_3mm"] == 1 and s["failures"] == 2
    assert s["flagged"] == 1 and abs(s["flagged_fraction"] - 1 / 6) < 1e-9
    assert out["per_landmark"]["right_medial_canthus"]["max_mm"] == 4.0       # unflagged only
    assert out["per_landmark"]["left_medial_canthus"]["n"] == 1
    assert not out["targets_met"]["unflagged_over_3mm"] and not out["targets_met"]["missing_visible"]
    band = {b["band"]: b for b in out["reliability"]}
    assert band["0.85-1.00"]["n"] == 4 and band["0.85-1.00"]["over_3mm"] == 1 and band["0.50-0.70"]["n"] == 1
    assert band["0.00-0.35"]["n"] == 1


@pytest.mark.slow
def test_heldout_sample_has_no_confidently_wrong_landmark(tmp_path):
    seeds = range(HELDOUT_SEEDS.start, HELDOUT_SEEDS.start + 3)
    out = run_landmark_bench(seeds, spacing_mm=1.0)
    s = out["summary"]
    wrong = [(r["seed"], n, round(v["error_mm"], 2)) for r in out["cases"] for n, v in r["landmarks"].items()
             if "error_mm" in v and not v["flagged"] and v["error_mm"] > WRONG_MM]
    assert wrong == [], wrong
    assert s["missing_visible"] == 0, [(r["seed"], n, v.get("missing")) for r in out["cases"]
                                       for n, v in r["landmarks"].items() if v.get("visible") and "missing" in v]
    assert s["tragi"]["n"] >= 4 and s["tragi"]["max_mm"] < 2.0
    assert np.isfinite(s["canthi"]["mean_mm"]) and s["canthi"]["max_mm"] <= WRONG_MM
