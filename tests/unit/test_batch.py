"""Batch landmarks without a multi-process cluster: the case list, rows of failing cases, results files
(CSV/Parquet round trip, journal resume), ground-truth errors with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from misen_app.pipelines import batch


def test_columns_are_the_contract():
    cols = batch.columns()
    assert cols[:3] == ["case", "status", "error"]
    for n in ("right_tragus", "right_medial_canthus", "left_medial_canthus", "left_tragus"):
        assert [f"{n}_{f}" for f in ("x", "y", "z", "confidence", "flagged")] == \
               cols[cols.index(f"{n}_x"):cols.index(f"{n}_x") + 5]
    assert {"seconds", "peak_mb", "worker"} <= set(cols)
    assert batch.columns(truth=True)[-4:] == [f"{n}_error_mm" for n in batch.landmark_names()]


def test_discover_cases_folder_and_list(tmp_path):
    root = tmp_path / "db"
    (root / "b_series").mkdir(parents=True)
    (root / "a_series").mkdir()
    (root / ".hidden").mkdir()
    (root / "scan.nii.gz").write_bytes(b"")
    (root / "scan.nrrd").write_bytes(b"")
    (root / "notes.txt").write_text("not a case")
    cases = batch.discover_cases(root)
    assert [c.name for c in cases] == ["a_series", "b_series", "scan", "scan_2"]
    listing = tmp_path / "cases.txt"
    listing.write_text("# my cases\ndb/a_series\n\n" + str(root / "scan.nrrd") + "\n")
    cases = batch.discover_cases(listing)
    assert [c.name for c in cases] == ["a_series", "scan"]
    assert cases[0].path == str((tmp_path / "db" / "a_series").resolve())
    with pytest.raises(batch.BatchInputError, match="no such"):
        batch.discover_cases(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(batch.BatchInputError, match="no sub-folders"):
        batch.discover_cases(tmp_path / "empty")


def test_unreadable_case_is_an_error_row(tmp_path):
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "slice.dcm").write_bytes(b"this is not DICOM")
    row = batch.run_case(batch.Case("broken", str(bad)))
    assert row["status"] == "error"
    assert "broken" in row["error"] and "DICOM" in row["error"]
    assert row["right_tragus_x"] is None and row["worker"] == "local"
    assert row["seconds"] >= 0 and row["peak_mb"] > 10
    row = batch.run_case(batch.Case("x", str(bad)), detector="no-such-detector")
    assert row["status"] == "error" and "no-such-detector" in row["error"]


def _row(case, status="ok", **kw):
    r = {c: None for c in batch.columns()}
    r.update(case=case, status=status, error="", seconds=1.5, peak_mb=300.0, worker="tcp://127.0.0.1:1")
    r.update(kw)
    return r


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_results_round_trip(tmp_path, suffix):
    rows = [_row("a", right_tragus_x=-70.25, right_tragus_y=-5.5, right_tragus_z=0.5, right_tragus_confidence=0.9,
                 right_tragus_flagged=False, left_tragus_flagged=True, n_found=4, n_flagged=1),
            _row("b", status="error", error="b: not a DICOM file, comma, \"quoted\"")]
    out = batch.write_results(tmp_path / f"r{suffix}", rows)
    back = batch.read_results(out)
    assert list(back) == ["a", "b"]
    a, b = back["a"], back["b"]
    assert a["right_tragus_x"] == -70.25 and a["right_tragus_flagged"] is False and a["left_tragus_flagged"] is True
    assert a["n_found"] == 4 and a["right_medial_canthus_x"] is None
    assert b["error"] == rows[1]["error"] and b["status"] == "error"


def test_truth_errors_and_summary(tmp_path):
    truth_csv = tmp_path / "truth.csv"
    truth_csv.write_text("case,right_tragus_x,right_tragus_y,right_tragus_z\n"
                         "a,0,0,0\nb,1,1,1\nc,0,0,0\n")
    truth = batch.read_truth(truth_csv)
    assert truth["b"]["right_tragus"] == [1.0, 1.0, 1.0]
    rows = [_row("a", right_tragus_x=3.0, right_tragus_y=4.0, right_tragus_z=0.0, right_tragus_flagged=True),
            _row("b", right_tragus_x=1.0, right_tragus_y=1.0, right_tragus_z=2.0, right_tragus_flagged=False),
            _row("c", status="error")]
    summary = batch.add_truth_errors(rows, truth)
    assert rows[0]["right_tragus_error_mm"] == pytest.approx(5.0)
    assert rows[1]["right_tragus_error_mm"] == pytest.approx(1.0)
    assert rows[2]["right_tragus_error_mm"] is None
    s = summary["right_tragus"]
    assert s["n"] == 2 and s["mean_mm"] == pytest.approx(3.0) and s["max_mm"] == pytest.approx(5.0)
    assert s["p95_mm"] == pytest.approx(np.percentile([5.0, 1.0], 95)) and s["flagged"] == 1
    assert summary["left_tragus"]["n"] == 0 and summary["left_tragus"]["mean_mm"] is None
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x\n1,2\n")
    with pytest.raises(ValueError, match="case"):
        batch.read_truth(bad)


def test_resume_skips_journaled_cases(tmp_path):
    """A batch killed after one case: its journal row counts as finished, the rest run (here: unreadable
    paths, which fail fast), the error rows are retried on the next run."""
    from distributed import Client, LocalCluster

    cases = [batch.Case("done", str(tmp_path / "x")), batch.Case("bad1", str(tmp_path / "missing1")),
             batch.Case("bad2", str(tmp_path / "missing2"))]
    out = tmp_path / "res.csv"
    j = batch._Journal(batch.journal_path(out))
    j.write(_row("done", right_tragus_x=1.0, seconds=42.0))
    j.close()
    seen = []
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = batch.run_batch(cases, out, client, progress=lambda st, row: seen.append((st.done, st.failed)))
        assert res["ran"] == 2 and res["skipped"] == 1 and res["failed"] == 2
        assert not batch.journal_path(out).exists()
        back = batch.read_results(out)
        assert list(back) == ["done", "bad1", "bad2"]   # the input's order
        assert back["done"]["seconds"] == 42.0 and back["bad1"]["status"] == "error"
        assert "missing1" in back["bad1"]["error"]
        assert seen[0] == (1, 0) and seen[-1] == (1, 2)
        res = batch.run_batch(cases, out, client)
        assert res["ran"] == 2 and res["skipped"] == 1   # error rows are tried again
        res = batch.run_batch(cases, out, client, detector="another")
        assert res["ran"] == 3 and res["skipped"] == 0   # another detector: nothing is finished
    text = batch.format_progress(batch.BatchProgress(total=6, done=4, failed=1, skipped=2, started=0.0))
    assert text.startswith("[") and "4/6 done, 1 failed, 2 skipped, ETA" in text
    assert math.isfinite(batch.BatchProgress(total=2, done=1, started=0.0).eta_s)
