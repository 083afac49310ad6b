"""``misen bench kocher`` runs both foramen searches in one run and reports their CPU times and the
differences of their answers (zero): here on a 1.5 mm head phantom standing in for the demo head (the demo
head itself takes ~50 s CPU for both searches: the benchmark, not a test, measures it)."""

from __future__ import annotations

import json

import numpy as np
import pytest

head = pytest.importorskip("misen_app.phantoms.head")


def test_bench_kocher_reports_new_vs_old_with_identical_answers(monkeypatch, capsys):
    from misen_app.cli import main
    from misen_app.phantoms import demo

    ph = head.generate_head_phantom(head.HeadPhantomParams(spacing_mm=1.5, rows=171, columns=171, seed=2, vessels=True))
    vol = ph.volume
    vol = type(vol)(np.round(vol.array).astype(np.int16), vol.voxel_to_lps)  # as the demo cache holds it
    monkeypatch.setattr(demo, "load_demo_case", lambda *a, **k: (vol, {"ground_truth": ph.ground_truth,
                                                                   "labels": ph.labels, "label_names": ph.label_names}))
    assert main(["bench", "kocher", "--side", "left", "--drags", "2", "--critical", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["volume"] == "demo head phantom" and set(out["sides"]) == {"left"}
    for side, row in out["sides"].items():
        assert row["entry_difference_mm"] == 0.0 and row["target_difference_mm"] == 0.0 and row["same_warnings"]
        assert row["new"]["cpu_s"] > 0 and row["old"]["cpu_s"] > 0 and row["cpu_speedup"] > 0
        truth = np.asarray(ph.ground_truth["points"][f"foramen_of_monro_{side}"])
        assert np.linalg.norm(np.asarray(row["new"]["target"]) - truth) < 3.5  # a real foramen, not a stub
    d = out["drag_refresh"]
    assert d["ct_dtype"] == "int16" and d["new"]["depth_from_skin_mm"] == d["old"]["depth_from_skin_mm"]
    assert d["new"]["cpu_ms_per_refresh"] > 0 and d["old"]["cpu_ms_per_refresh"] > 0
    c = d["critical"]
    assert c["structures"] == "the phantom's vessel labels" and c["voxels"] > 100
    # the distance index (new) gives the whole transform's (old) figure, up to its float32 rounding
    assert c["new"]["min_distance_to_critical_mm"] == pytest.approx(c["old"]["min_distance_to_critical_mm"], abs=1e-4)
    assert np.isfinite(c["new"]["min_distance_to_critical_mm"]) and c["distance_map_cpu_s"] > 0
    assert c["index_cpu_s"] > 0 and c["one_time_speedup"] == pytest.approx(c["distance_map_cpu_s"] / c["index_cpu_s"])
