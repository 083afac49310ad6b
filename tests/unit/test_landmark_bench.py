"""Issue 9 section 3: the landmark bench's protocol and scoring, and a small validation sample in CI.

The CI sample is taken from the *seen* part of the held-out range (``SEEN_HELDOUT_SEEDS``, 1000-1299,
looked at in sessions 2-5), so the unseen part (1300-1399) stays unseen until the lead reports it. It is
checked against the targets that must hold on every case: no landmark more than 3 mm off without a
flag, none missing that the phantom says is visible. Seeds 1026 and 1028 are the swollen-lid cases whose
canthi were confidently wrong (3.2-3.6 mm) in session 2. The accuracy targets (means, p95) are measured
by ``misen bench landmarks`` (>= 40 cases)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.pipelines.landmark_bench import (DEFAULT_HELDOUT_FIRST, HELDOUT_SEEDS, SEEN_HELDOUT_SEEDS, TUNING_SEEDS,
                                                UNSEEN_HELDOUT_SEEDS, WRONG_MM, case_params, format_report,
                                                run_landmark_bench, summarise)


def test_split_and_case_parameters():
    assert set(TUNING_SEEDS).isdisjoint(HELDOUT_SEEDS)
    assert set(SEEN_HELDOUT_SEEDS) | set(UNSEEN_HELDOUT_SEEDS) == set(HELDOUT_SEEDS)
    assert set(SEEN_HELDOUT_SEEDS).isdisjoint(UNSEEN_HELDOUT_SEEDS)
    assert HELDOUT_SEEDS.start + DEFAULT_HELDOUT_FIRST == UNSEEN_HELDOUT_SEEDS.start == 1300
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
    assert "NOTE: 0 of" not in format_report(out, "x")
    rows[0]["seed"] = 1026
    assert "1 of these cases are in the seen validation range" in format_report(summarise(rows), "x")


def test_cli_default_heldout_range_is_the_unseen_part(monkeypatch):
    import argparse

    import misen_app.cli.landmark_cmds as cmds
    import misen_app.pipelines.landmark_bench as lb

    seen = {}

    def fake_bench(seeds, **kw):
        seen["seeds"] = list(seeds)
        return summarise([])

    monkeypatch.setattr(lb, "run_landmark_bench", fake_bench)
    base = dict(timing=False, json=True, spacing=None, rows=None, cache=None, cases=3)
    for split, first, want in (("heldout", None, [1300, 1301, 1302]), ("heldout", 26, [1026, 1027, 1028]),
                               ("tuning", None, [0, 1, 2])):
        cmds._bench(argparse.Namespace(split=split, first=first, **base))
        assert seen["seeds"] == want, (split, first)


@pytest.mark.slow
def test_heldout_sample_has_no_confidently_wrong_landmark(tmp_path):
    seeds = (1026, 1028)             # seen validation cases (swollen lids), never the unseen 1300-1399
    assert all(s in SEEN_HELDOUT_SEEDS for s in seeds)
    out = run_landmark_bench(seeds, spacing_mm=1.0)
    s = out["summary"]
    wrong = [(r["seed"], n, round(v["error_mm"], 2)) for r in out["cases"] for n, v in r["landmarks"].items()
             if "error_mm" in v and not v["flagged"] and v["error_mm"] > WRONG_MM]
    assert wrong == [], wrong
    assert s["missing_visible"] == 0, [(r["seed"], n, v.get("missing")) for r in out["cases"]
                                       for n, v in r["landmarks"].items() if v.get("visible") and "missing" in v]
    assert s["tragi"]["n"] >= 4 and s["tragi"]["max_mm"] <= WRONG_MM
    assert np.isfinite(s["canthi"]["mean_mm"]) and s["canthi"]["max_mm"] <= WRONG_MM
