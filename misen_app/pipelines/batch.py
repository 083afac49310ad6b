"""Landmarks over a whole CT database on a Dask cluster (thesis 7.2 future work). No Qt.

``run_batch`` sends one task per case (:func:`run_case`: load the CT, run a landmark detector, return one
flat row) to a ``distributed`` cluster -- a ``LocalCluster`` of N one-thread worker processes with a
memory limit each, or the user's scheduler (``dask scheduler`` + ``dask worker`` by hand, dask-jobqueue
on SLURM, Kubernetes). Dask does the scheduling, retries of lost workers, memory limits and the
dashboard; what is written here is only what it does not do for this job:

- the case list (:func:`discover_cases`): sub-folders / image files of a folder, or a text file of paths;
- one row per case whatever happens (a case that fails is a row with its error, never a failed batch);
- resumable results: every finished row is appended to a journal next to ``--out`` as it arrives
  (``RESULTS.csv.journal.csv``), so a killed batch keeps its finished cases; the final file is written
  atomically; a rerun with the same ``--out`` skips the cases already done by the same detector on the
  same path (error rows are retried);
- ground-truth errors (``--truth``) with a per-landmark summary (mean, 95th percentile, max);
- peak memory per case: the worker process's RSS sampled every 20 ms while the case runs (``ru_maxrss``
  would be the lifetime peak of a worker that has run many cases).

Columns (a contract): ``case, status, error``, then ``<landmark>_x/_y/_z/_confidence/_flagged`` for
:data:`misen_app.core.landmarks.LANDMARK_NAMES`, then ``seconds, peak_mb, worker`` (the Dask worker
address), then extras (``detector, path, n_found, n_flagged, content_sha256`` -- the identity of the volume
the landmarks belong to -- and ``cpu_seconds``, the worker process's CPU time for the case) and, with ground truth, ``<landmark>_error_mm``. ``status``: ``ok`` (all four
found), ``partial`` (some missing, reasons in ``error``) or ``error``.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

LANDMARK_FIELDS = ("x", "y", "z", "confidence", "flagged")
IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".dcm")
FINISHED = ("ok", "partial")


def landmark_names() -> tuple[str, ...]:
    from misen_app.core.landmarks import LANDMARK_NAMES

    return tuple(LANDMARK_NAMES)


def columns(truth: bool = False) -> list[str]:
    """The result columns in order (see the module docstring)."""
    cols = ["case", "status", "error"]
    for n in landmark_names():
        cols += [f"{n}_{f}" for f in LANDMARK_FIELDS]
    cols += ["seconds", "peak_mb", "worker", "detector", "path", "n_found", "n_flagged", "content_sha256", "cpu_seconds"]
    if truth:
        cols += [f"{n}_error_mm" for n in landmark_names()]
    return cols


@dataclass(frozen=True)
class Case:
    name: str
    path: str


class BatchInputError(ValueError):
    """INPUT is neither a folder of CT series nor a readable list of paths."""


def _is_image_file(p: Path) -> bool:
    name = p.name.lower()
    return any(name.endswith(s) for s in IMAGE_SUFFIXES)


def _case_name(p: Path) -> str:
    name = p.name
    for s in sorted(IMAGE_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(s) and len(name) > len(s):
            return name[: -len(s)]
    return name


def _unique(cases: list[Case]) -> list[Case]:
    seen: dict[str, int] = {}
    out = []
    for c in cases:
        n = seen.get(c.name, 0)
        seen[c.name] = n + 1
        out.append(c if n == 0 else Case(f"{c.name}_{n + 1}", c.path))
    return out


def discover_cases(input_path: str | os.PathLike) -> list[Case]:
    """The cases of INPUT: a folder's sub-folders (DICOM series) and image files (NIfTI/NRRD/MHA), sorted
    by name, hidden entries skipped; or a text file with one path per line (``#`` comments, blank lines
    skipped; relative paths are relative to the file). Case names are the folder/file names (made unique)."""
    p = Path(input_path)
    if not p.exists():
        raise BatchInputError(f"{p}: no such folder or file")
    if p.is_dir():
        entries = sorted((e for e in p.iterdir() if not e.name.startswith(".")), key=lambda e: e.name)
        cases = [Case(_case_name(e), str(e)) for e in entries if e.is_dir() or (e.is_file() and _is_image_file(e))]
        if not cases:
            raise BatchInputError(f"{p}: no sub-folders or image files (NIfTI/NRRD/MHA) to process")
        return _unique(cases)
    if _is_image_file(p):
        raise BatchInputError(f"{p}: an image, not a folder of cases or a list of paths")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchInputError(f"{p}: cannot read the list of paths ({exc})") from None
    cases = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        q = Path(line).expanduser()
        if not q.is_absolute():
            q = (p.parent / q).resolve()
        cases.append(Case(_case_name(q), str(q)))
    if not cases:
        raise BatchInputError(f"{p}: the list of paths is empty")
    return _unique(cases)


class _PeakRss:
    """Peak resident memory (MB) of this process while the block runs, sampled every ``interval_s``."""

    def __init__(self, interval_s: float = 0.02) -> None:
        self.interval_s = interval_s
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096

    def _rss_mb(self) -> float:
        try:
            with open("/proc/self/statm", "rb") as f:
                return int(f.read().split()[1]) * self._page / 2**20
        except OSError:  # not Linux: psutil (installed with distributed)
            import psutil

            return psutil.Process().memory_info().rss / 2**20

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.peak_mb = max(self.peak_mb, self._rss_mb())

    def __enter__(self) -> "_PeakRss":
        self.peak_mb = self._rss_mb()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, self._rss_mb())


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except Exception:  # noqa: BLE001 - not on a Dask worker (run in-process)
        return "local"


def _error_text(exc: BaseException) -> str:
    msg = str(exc).strip().replace("\n", " ")
    if isinstance(exc, (ValueError, OSError)) and msg:
        return msg
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def run_case(case: Case, detector: str | None = None) -> dict[str, Any]:
    """Load ``case.path`` and find its landmarks with ``detector`` (``None``: the built-in finder). Never
    raises: a failure is a row with ``status="error"`` and the message (no traceback, no patient data)."""
    row: dict[str, Any] = {c: None for c in columns()}
    row.update(case=case.name, path=case.path, detector=detector or "builtin", worker=_worker_address())
    t0 = time.perf_counter()
    c0 = time.process_time()
    with _PeakRss() as mem:
        try:
            from misen_app.core.landmarks import LandmarkResult
            from misen_app.io.loader import load_volume
            from misen_app.plugins import landmark_detector

            detect = landmark_detector(detector)
            volume = load_volume(case.path)
            res = detect(volume)
            if not isinstance(res, LandmarkResult):
                raise TypeError(f"detector {detector!r} returned {type(res).__name__}, not a LandmarkResult")
            row["content_sha256"] = volume.content_sha256()
            for name in landmark_names():
                lm = res.landmarks.get(name)
                if lm is None:
                    continue
                x, y, z = (float(v) for v in lm.position_lps)
                row.update({f"{name}_x": x, f"{name}_y": y, f"{name}_z": z,
                            f"{name}_confidence": float(lm.confidence), f"{name}_flagged": bool(lm.flagged)})
            row["n_found"] = len(res.landmarks)
            row["n_flagged"] = sum(bool(lm.flagged) for lm in res.landmarks.values())
            row["status"] = "ok" if not res.missing else "partial"
            row["error"] = "; ".join(f"{n}: {r}" for n, r in res.missing.items()) or ""
        except Exception as exc:  # noqa: BLE001 - one bad case is a row, never a failed batch
            row["status"] = "error"
            row["error"] = _error_text(exc)
    row["seconds"] = round(time.perf_counter() - t0, 3)
    row["cpu_seconds"] = round(time.process_time() - c0, 3)   # < seconds: the case waited for a CPU or for I/O
    row["peak_mb"] = round(mem.peak_mb, 1)
    return row


# --------------------------------------------------------------------------------------------------
# results files
# --------------------------------------------------------------------------------------------------
def journal_path(out: str | os.PathLike) -> Path:
    return Path(str(out) + ".journal.csv")


_TEXT_COLUMNS = ("case", "status", "error", "worker", "detector", "path", "content_sha256")
_INT_COLUMNS = ("n_found", "n_flagged")


def _typed(col: str, v: Any) -> Any:
    """A cell read from CSV/Parquet -> None, bool, int, float or str (as :func:`run_case` makes them)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if col in _TEXT_COLUMNS:
        return str(v)
    if isinstance(v, str):
        if v == "":
            return None
        if col.endswith("_flagged") and col not in _INT_COLUMNS:
            return v.strip().lower() in ("true", "1")
        try:
            return int(v) if col in _INT_COLUMNS else float(v)
        except ValueError:
            return v
    return v


def _read_table(path: Path) -> list[dict[str, Any]]:
    if str(path).lower().endswith(".parquet"):
        import pyarrow.parquet as pq

        recs = pq.read_table(path).to_pylist()
    else:
        import csv

        with open(path, newline="", encoding="utf-8") as f:
            recs = list(csv.DictReader(f))
    return [{k: _typed(k, v) for k, v in r.items() if k is not None} for r in recs]


def read_results(out: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Rows already in ``out`` and its journal, by case (the journal's later rows win)."""
    rows: dict[str, dict[str, Any]] = {}
    for path in (Path(out), journal_path(out)):
        if not path.exists() or path.stat().st_size == 0:
            continue
        try:
            recs = _read_table(path)
        except Exception as exc:  # noqa: BLE001
            raise ValueError(f"{path}: cannot read the earlier results ({_error_text(exc)}); "
                             f"move it away to start afresh") from None
        if recs and ("case" not in recs[0] or "status" not in recs[0]):
            raise ValueError(f"{path}: not a results file of misen batch (no case/status columns)")
        for rec in recs:
            rows[str(rec["case"])] = rec
    return rows


class _Journal:
    """Append-only CSV of finished rows (flushed per row): what survives a killed batch."""

    def __init__(self, path: Path) -> None:
        import csv

        self.path = path
        new = not path.exists() or path.stat().st_size == 0
        self._f = open(path, "a", newline="", encoding="utf-8")
        self._w = csv.DictWriter(self._f, fieldnames=columns(), extrasaction="ignore")
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: ("" if v is None else v) for k, v in row.items()})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _arrow_type(col: str):
    import pyarrow as pa

    if col in _TEXT_COLUMNS:
        return pa.string()
    if col in _INT_COLUMNS:
        return pa.int64()
    if col.endswith("_flagged"):
        return pa.bool_()
    return pa.float64()


def write_results(out: str | os.PathLike, rows: list[dict[str, Any]], truth: bool = False) -> Path:
    """Write ``rows`` to ``out`` atomically: Parquet (pyarrow, typed columns) if it ends in ``.parquet``,
    else CSV (empty cell = no value)."""
    out = Path(out)
    cols = columns(truth)
    tmp = out.with_name(f".{out.name}.tmp")
    if out.name.lower().endswith(".parquet"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({c: pa.array([_typed(c, r.get(c)) for r in rows], type=_arrow_type(c)) for c in cols})
        pq.write_table(table, tmp)
    else:
        import csv

        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})
    os.replace(tmp, out)
    return out


# --------------------------------------------------------------------------------------------------
# ground truth
# --------------------------------------------------------------------------------------------------
def read_truth(path: str | os.PathLike) -> dict[str, dict[str, list[float]]]:
    """``TRUTH.csv``: a ``case`` column and ``<landmark>_x/_y/_z`` (LPS mm) for any of the landmarks.
    Returns ``{case: {landmark: [x, y, z]}}``."""
    import csv

    p = Path(path)
    try:
        with open(p, newline="", encoding="utf-8") as f:
            recs = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{p}: cannot read the ground truth ({_error_text(exc)})") from None
    header = set(recs[0]) if recs else set()
    if "case" not in header:
        raise ValueError(f"{p}: ground truth needs a 'case' column and <landmark>_x/_y/_z columns")
    names = [n for n in landmark_names() if all(f"{n}_{a}" in header for a in "xyz")]
    if not names:
        raise ValueError(f"{p}: no <landmark>_x/_y/_z columns for any of {', '.join(landmark_names())}")
    out: dict[str, dict[str, list[float]]] = {}
    for i, rec in enumerate(recs, start=2):
        pts = {}
        for n in names:
            raw = [rec[f"{n}_{a}"] for a in "xyz"]
            if any(v is None or v.strip() == "" for v in raw):
                continue
            try:
                pts[n] = [float(v) for v in raw]
            except ValueError:
                raise ValueError(f"{p}, line {i}: {n} is not three numbers: {raw}") from None
        out[str(rec["case"])] = pts
    return out


def write_phantom_truth(cases: Iterable[Case], out: str | os.PathLike) -> int:
    """A TRUTH.csv from the ``ground_truth.json`` that ``misen phantom head`` writes next to each case's
    ``dicom/`` folder (in the case folder, or beside an image file). Returns the number of cases found."""
    import csv
    import json

    rows = []
    for c in cases:
        p = Path(c.path)
        for cand in (p / "ground_truth.json", p.parent / "ground_truth.json"):
            if cand.is_file():
                lms = json.loads(cand.read_text())["landmarks"]
                row = {"case": c.name}
                for n in landmark_names():
                    if n in lms:
                        row.update({f"{n}_{a}": float(v) for a, v in zip("xyz", lms[n])})
                rows.append(row)
                break
    fields = ["case"] + [f"{n}_{a}" for n in landmark_names() for a in "xyz"]
    tmp = Path(out).with_name(f".{Path(out).name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out)
    return len(rows)


def add_truth_errors(rows: list[dict[str, Any]], truth: dict[str, dict[str, list[float]]]) -> dict[str, Any]:
    """Add ``<landmark>_error_mm`` (distance to the truth, LPS mm) to each row in place; return the summary
    ``{landmark: {n, mean_mm, p95_mm, max_mm, flagged, missing}}`` over the cases that have truth."""
    import numpy as np

    errs: dict[str, list[float]] = {n: [] for n in landmark_names()}
    missing = {n: 0 for n in landmark_names()}
    flagged = {n: 0 for n in landmark_names()}
    for row in rows:
        t = truth.get(str(row["case"]), {})
        for n in landmark_names():
            row[f"{n}_error_mm"] = None
            if n not in t or row.get("status") not in FINISHED:
                continue
            x = row.get(f"{n}_x")
            if x is None or (isinstance(x, float) and math.isnan(x)):
                missing[n] += 1
                continue
            e = float(np.linalg.norm(np.array([row[f"{n}_{a}"] for a in "xyz"], float) - np.asarray(t[n])))
            row[f"{n}_error_mm"] = round(e, 3)
            errs[n].append(e)
            flagged[n] += int(str(row.get(f"{n}_flagged")).lower() in ("true", "1"))
    summary = {}
    for n, e in errs.items():
        a = np.asarray(e, float)
        summary[n] = {"n": int(a.size), "mean_mm": float(a.mean()) if a.size else None,
                      "p95_mm": float(np.percentile(a, 95)) if a.size else None,
                      "max_mm": float(a.max()) if a.size else None, "flagged": flagged[n], "missing": missing[n]}
    return summary


# --------------------------------------------------------------------------------------------------
# the batch
# --------------------------------------------------------------------------------------------------
@dataclass
class BatchProgress:
    total: int
    done: int = 0
    failed: int = 0
    skipped: int = 0
    started: float = 0.0

    @property
    def eta_s(self) -> float | None:
        ran = self.done + self.failed - self.skipped
        if ran <= 0:
            return None
        rate = ran / max(1e-9, time.monotonic() - self.started)
        return (self.total - self.done - self.failed) / rate


ProgressCallback = Callable[[BatchProgress, dict[str, Any] | None], None]


def start_client(scheduler: str | None = None, workers: int = 2, memory_limit: str = "auto",
                 dashboard_address: str = ":0"):
    """A ``distributed.Client``: to ``scheduler`` (``tcp://HOST:PORT`` or a scheduler JSON file) if given, else
    to a new ``LocalCluster`` of ``workers`` processes, one thread each, ``memory_limit`` each. The caller
    closes both (``client.close()``, then ``client.cluster.close()`` for a local cluster)."""
    from distributed import Client, LocalCluster

    if scheduler:
        if scheduler.endswith(".json") and Path(scheduler).is_file():
            return Client(scheduler_file=scheduler, timeout="20s")
        return Client(scheduler, timeout="20s")
    cluster = LocalCluster(n_workers=max(1, int(workers)), threads_per_worker=1, processes=True,
                           memory_limit=memory_limit, dashboard_address=dashboard_address,
                           host="127.0.0.1")
    return Client(cluster)


def run_batch(cases: list[Case], out: str | os.PathLike, client, detector: str | None = None,
              truth: dict[str, dict[str, list[float]]] | None = None,
              progress: ProgressCallback | None = None) -> dict[str, Any]:
    """Run the unfinished ``cases`` on ``client``, one task each, and write ``out``. Returns
    ``{"out", "rows", "ran", "skipped", "failed", "summary", "seconds"}`` (``summary`` with ``truth``)."""
    from distributed import as_completed

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    earlier = read_results(out)
    names = {c.name for c in cases}
    want = detector or "builtin"

    def finished(c: Case) -> bool:  # done before, by the same detector, on the same path
        r = earlier.get(c.name, {})
        return (str(r.get("status")) in FINISHED and (r.get("detector") or "builtin") == want
                and (not r.get("path") or r.get("path") == c.path))

    todo = [c for c in cases if not finished(c)]
    state = BatchProgress(total=len(cases), skipped=len(cases) - len(todo), started=time.monotonic())
    state.done = state.skipped
    results: dict[str, dict[str, Any]] = {k: v for k, v in earlier.items() if k in names}
    t0 = time.perf_counter()
    journal = _Journal(journal_path(out))
    try:
        if progress:
            progress(state, None)
        futures = [client.submit(run_case, c, detector, key=f"misen-landmarks-{i}-{c.name}-{time.time_ns()}",
                                 pure=False) for i, c in enumerate(todo)]
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - the worker died (memory limit, killed) or cannot run
                # the task (misen_app not installed there): still a row
                case = todo[futures.index(fut)]
                row = {c: None for c in columns()}
                row.update(case=case.name, path=case.path, detector=detector or "builtin", status="error",
                           error=f"the cluster could not run this case: {_error_text(exc)}")
            results[str(row["case"])] = row
            journal.write(row)
            if row["status"] == "error":
                state.failed += 1
            else:
                state.done += 1
            if progress:
                progress(state, row)
    finally:
        journal.close()
    rows = [results[c.name] for c in cases if c.name in results]
    summary = add_truth_errors(rows, truth) if truth else None
    write_results(out, rows, truth=bool(truth))
    journal_path(out).unlink(missing_ok=True)
    return {"out": str(out), "rows": rows, "ran": len(todo), "skipped": state.skipped,
            "failed": sum(r.get("status") == "error" for r in rows), "summary": summary,
            "seconds": time.perf_counter() - t0}


def format_progress(state: BatchProgress, width: int = 30) -> str:
    """``[#######.......]  4/6 done, 1 failed, 2 skipped, ETA 0:12``"""
    finished = state.done + state.failed
    frac = finished / state.total if state.total else 1.0
    filled = int(round(frac * width))
    eta = state.eta_s
    eta_txt = "--:--" if eta is None else f"{int(eta // 60)}:{int(eta % 60):02d}"
    skipped = f", {state.skipped} skipped" if state.skipped else ""
    return (f"[{'#' * filled}{'.' * (width - filled)}] {state.done}/{state.total} done, {state.failed} failed"
            f"{skipped}, ETA {eta_txt}")
