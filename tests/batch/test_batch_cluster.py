"""``misen batch landmarks`` as a user runs it: 6 generated head phantoms (small: 96x96 at 2.5 mm, a
120-mm slab, so landmarks are flagged -- the batch mechanics are what is tested) plus one unreadable case,
on a local Dask cluster and on a scheduler + worker started here by hand on 127.0.0.1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from misen_app.pipelines import batch

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
N_CASES = 6


def _env(tmp: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["MISEN_DATA_DIR"] = str(tmp / "data")
    return env


def _misen(tmp: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "misen_app", *args], capture_output=True, text=True,
                          env=_env(tmp), timeout=timeout)


@pytest.fixture(scope="module")
def database(tmp_path_factory):
    """``db/case00..case05`` (phantom folders: dicom/ + ground_truth.json), ``db/zz_broken`` (not DICOM)."""
    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom, write_head_phantom

    tmp = tmp_path_factory.mktemp("batch")
    db = tmp / "db"
    for i in range(N_CASES):
        ph = generate_head_phantom(HeadPhantomParams(seed=i, rows=96, columns=96, spacing_mm=2.5, noise_hu=4.0,
                                                     yaw_deg=4.0 * i - 10.0, scan_range=(-45.0, 75.0)))
        write_head_phantom(ph, db / f"case{i:02d}")
    broken = db / "zz_broken"
    broken.mkdir()
    (broken / "IM0001.dcm").write_bytes(b"\x00" * 64 + b"garbage, not a DICOM file")
    return tmp


def test_local_cluster_rows_errors_truth_and_rerun(database):
    tmp = database
    truth = tmp / "truth.csv"
    r = _misen(tmp, "batch", "truth", str(tmp / "db"), "--out", str(truth), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["cases"] == N_CASES

    out = tmp / "local.csv"
    r = _misen(tmp, "batch", "landmarks", str(tmp / "db"), "--out", str(out), "--workers", "2",
               "--truth", str(truth), "--json")
    assert r.returncode == 0, r.stderr
    payload = json.loads(r.stdout)
    assert payload["cases"] == N_CASES + 1 and payload["ran"] == N_CASES + 1 and payload["failed"] == 1
    assert len(payload["workers"]) == 2 and payload["dashboard"].startswith("http")
    assert "dashboard" in r.stderr and f"{N_CASES}/{N_CASES + 1} done, 1 failed" in r.stderr  # the progress bar

    rows = batch.read_results(out)
    assert sorted(rows) == [f"case{i:02d}" for i in range(N_CASES)] + ["zz_broken"]
    bad = rows["zz_broken"]
    assert bad["status"] == "error" and "zz_broken" in bad["error"] and "DICOM" in bad["error"]
    gt = batch.read_truth(truth)
    for i in range(N_CASES):
        row = rows[f"case{i:02d}"]
        assert row["status"] in ("ok", "partial"), row["error"]
        assert row["worker"] in payload["workers"]
        assert row["seconds"] > 0 and row["peak_mb"] > 50 and len(row["content_sha256"]) == 64
        for name in batch.landmark_names():
            if row[f"{name}_x"] is None:
                assert name in row["error"]     # a missing landmark says why
                continue
            p = np.array([row[f"{name}_{a}"] for a in "xyz"])
            err = np.linalg.norm(p - np.asarray(gt[f"case{i:02d}"][name]))
            assert row[f"{name}_error_mm"] == pytest.approx(err, abs=2e-3)
            assert row[f"{name}_flagged"] is True     # 2.5-mm slices: every landmark flagged
    summary = payload["summary"]
    for name, s in summary.items():
        errs = [rows[c][f"{name}_error_mm"] for c in rows if rows[c].get(f"{name}_error_mm") is not None]
        assert s["n"] == len(errs)
        if errs:
            assert s["mean_mm"] == pytest.approx(np.mean(errs), abs=1e-3)
            assert s["max_mm"] == pytest.approx(max(errs), abs=1e-3)
            assert s["mean_mm"] <= s["p95_mm"] <= s["max_mm"] + 1e-9
    assert sum(s["n"] for s in summary.values()) >= N_CASES  # the finder found something in most cases

    before = out.read_text()
    r = _misen(tmp, "batch", "landmarks", str(tmp / "db"), "--out", str(out), "--workers", "1",
               "--truth", str(truth), "--json")
    assert r.returncode == 0, r.stderr
    again = json.loads(r.stdout)
    assert again["skipped"] == N_CASES and again["ran"] == 1 and again["failed"] == 1   # only the error row
    lines_before = {ln.split(",", 1)[0]: ln for ln in before.splitlines()}
    lines_after = {ln.split(",", 1)[0]: ln for ln in out.read_text().splitlines()}
    for i in range(N_CASES):
        assert lines_after[f"case{i:02d}"] == lines_before[f"case{i:02d}"]   # finished rows untouched


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size > 0:
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args} exited with {proc.returncode}")
        time.sleep(0.2)
    raise TimeoutError(f"{path} not written in {timeout} s")


def test_existing_scheduler_and_worker_on_localhost(database):
    """`dask scheduler` and `dask worker` started as a user would; INPUT a text file of paths; Parquet out."""
    from distributed import Client

    tmp = database
    sched_file = tmp / "scheduler.json"
    env = _env(tmp)
    dask = [sys.executable, "-m", "dask"]
    procs = []
    try:
        sched = subprocess.Popen([*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(sched_file)], env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        procs.append(sched)
        _wait_for(sched_file, sched)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen([*dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                                   "--name", "by-hand", "--memory-limit", "3GiB", "--no-dashboard",
                                   "--host", "127.0.0.1", "--death-timeout", "60"],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(worker)
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=90)
            [(worker_address, info)] = client.scheduler_info()["workers"].items()
            assert info["name"] == "by-hand"

        listing = tmp / "cases.txt"
        listing.write_text("\n".join(f"db/case{i:02d}" for i in range(N_CASES)) + "\n")
        out = tmp / "remote.parquet"
        r = _misen(tmp, "batch", "landmarks", str(listing), "--out", str(out), "--scheduler", address, "--json")
        assert r.returncode == 0, r.stderr
        payload = json.loads(r.stdout)
        assert payload["scheduler"] == address and payload["workers"] == [worker_address]
        import pyarrow.parquet as pq

        table = pq.read_table(out)
        assert table.num_rows == N_CASES
        assert table.column_names[:3] == ["case", "status", "error"]
        assert set(table.column("worker").to_pylist()) == {worker_address}
        assert set(table.column("status").to_pylist()) <= {"ok", "partial"}
        assert str(table.schema.field("right_tragus_flagged").type) == "bool"
        # the same positions as the local cluster gave for these cases (same code, same data)
        local = batch.read_results(tmp / "local.csv") if (tmp / "local.csv").exists() else {}
        for rec in table.to_pylist():
            if rec["case"] in local and rec["right_tragus_x"] is not None:
                assert rec["right_tragus_x"] == pytest.approx(local[rec["case"]]["right_tragus_x"], abs=1e-6)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

