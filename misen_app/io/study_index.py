"""The study index: imported series listed in an embedded SQLite database in the app's data folder.

One row per stack (see :class:`~misen_app.io.loader.SeriesInfo`): patient, study, series, modality,
slice count, spacing, date, where the files are, and a small PNG thumbnail of the middle slice.
No pixel data are copied: loading goes back to ``source_path``. Patient names and IDs are stored here
(the user's own data folder) and are never written to logs.

Each call opens its own connection, so the index can be used from a worker thread and the GUI thread.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np

from misen_app import paths

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS series (
    stack_id TEXT PRIMARY KEY,
    series_instance_uid TEXT NOT NULL,
    study_instance_uid TEXT,
    patient_name TEXT,
    patient_id TEXT,
    study_date TEXT,
    study_description TEXT,
    modality TEXT,
    description TEXT,
    series_number INTEGER,
    n_slices INTEGER,
    rows INTEGER,
    columns INTEGER,
    pixel_spacing TEXT,
    output_spacing TEXT,
    slice_spacing_min REAL,
    slice_spacing_max REAL,
    gantry_tilt_deg REAL,
    warnings TEXT,
    source_path TEXT,
    n_files INTEGER,
    added_at TEXT,
    thumbnail_png BLOB
);
CREATE INDEX IF NOT EXISTS series_study ON series (study_instance_uid);
"""

#: Series arriving over the network; created on first use (an index that never received stays one table).
_RECEIVING_SCHEMA = """
CREATE TABLE IF NOT EXISTS receiving (
    series_instance_uid TEXT PRIMARY KEY,
    study_instance_uid TEXT,
    n_instances INTEGER,
    folder TEXT,
    calling_aet TEXT,
    first_at TEXT,
    last_at TEXT
);
"""
#: Columns added after the first release of the table (ALTER TABLE on first use).
_RECEIVING_EXTRA = (("pid", "INTEGER"), ("host", "TEXT"), ("status", "TEXT DEFAULT 'receiving'"),
                    ("reason", "TEXT"))
#: A row of another host's listener is stale when nothing arrived for this long (we cannot see its process).
STALE_OTHER_HOST_S = 3600.0
INTERRUPTED_WARNING = ("reception was interrupted (the listener stopped after {n} image(s)): the series may be "
                       "incomplete -- ask the sender to send it again")

_COLUMNS = ("stack_id", "series_instance_uid", "study_instance_uid", "patient_name", "patient_id", "study_date",
            "study_description", "modality", "description", "series_number", "n_slices", "rows", "columns",
            "pixel_spacing", "output_spacing", "slice_spacing_min", "slice_spacing_max", "gantry_tilt_deg",
            "warnings", "source_path", "n_files", "added_at", "thumbnail_png")
_JSON_COLUMNS = ("pixel_spacing", "output_spacing", "warnings")

#: Window for thumbnails (soft tissue/brain-ish): level 40 HU, width 400 HU.
THUMB_LEVEL_HU = 40.0
THUMB_WIDTH_HU = 400.0
THUMB_MAX_PX = 128


def make_thumbnail_png(slice_hu: np.ndarray, max_px: int = THUMB_MAX_PX, level: float = THUMB_LEVEL_HU,
                       width: float = THUMB_WIDTH_HU) -> bytes:
    """PNG bytes of a windowed, downscaled 2D slice (row 0 at the top), made with OpenCV."""
    import cv2

    a = np.asarray(slice_hu, dtype=np.float32)
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"thumbnail needs a non-empty 2D slice, got shape {a.shape}")
    img = np.clip((a - (level - width / 2)) / width * 255.0, 0, 255).astype(np.uint8)
    scale = max_px / max(img.shape)
    if scale < 1:
        img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale))),
                         interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _middle_slice_hu(info) -> np.ndarray:
    from misen_app.io.loader import _output_dtype, _read_stack

    mid = info.slices[len(info.slices) // 2]
    out = np.empty((1, mid.rows, mid.columns), dtype=_output_dtype([mid]))
    failures = _read_stack([mid], out, None, None)
    if failures:
        raise ValueError(failures[0][1])
    return out[0]


class StudyIndex:
    """SQLite index of imported series, by default ``paths.data_dir() / "studies.sqlite"``."""

    def __init__(self, db_path: str | Path | None = None) -> None:
        self.db_path = Path(db_path) if db_path is not None else paths.data_dir() / "studies.sqlite"
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as con:
            con.executescript(_SCHEMA)

    def _connect(self) -> sqlite3.Connection:
        con = sqlite3.connect(self.db_path, timeout=10)
        con.row_factory = sqlite3.Row
        return con

    def add_scan(self, scan_result, thumbnails: bool = True, copy_files: bool = False,
                 done_receiving: str | None = None) -> list[str]:
        """Add (or refresh) every stack of a :class:`~misen_app.io.loader.ScanResult`; returns the stack ids.
        A thumbnail that cannot be made is left empty (the series is still indexed). Files are referenced
        where they are, unless ``copy_files`` (the user asked, e.g. for a CD): then the series' files are
        copied to ``<data folder>/dicom/<study>/<series>/`` and the index points there.
        ``done_receiving``: a series UID whose ``receiving`` row is dropped in the same transaction, so a
        reader never sees the series both filed and still arriving."""
        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        rows = []
        for info in scan_result.series:
            if info.errors:
                continue
            if copy_files:
                info = self._copy_series(info)
            thumb = None
            if thumbnails:
                try:
                    thumb = make_thumbnail_png(_middle_slice_hu(info))
                except Exception as exc:  # noqa: BLE001 - a missing thumbnail is not an import failure
                    log.warning("no thumbnail for a series: %s", type(exc).__name__)
            spacings = info.slice_spacings or [float(np.linalg.norm(info.voxel_to_lps[:3, 2]))]
            rows.append((info.stack_id, info.series_instance_uid, info.study_instance_uid, info.patient_name,
                         info.patient_id, info.study_date, info.study_description, info.modality,
                         info.description, info.series_number, info.n_slices, info.rows, info.columns,
                         json.dumps(list(info.pixel_spacing)), json.dumps(list(info.output_spacing)),
                         float(min(spacings)), float(max(spacings)), float(info.gantry_tilt_deg),
                         json.dumps(list(info.warnings)), str(info.source_path),
                         len({s.path for s in info.slices}), now, thumb))
        with self._connect() as con:
            con.executemany(f"INSERT OR REPLACE INTO series ({', '.join(_COLUMNS)}) "
                            f"VALUES ({', '.join('?' * len(_COLUMNS))})", rows)
            if done_receiving is not None:
                self._drop_receiving(con, done_receiving)
        log.info("study index: %d series added", len(rows))
        return [r[0] for r in rows]

    # --- series arriving over the network (misen_app.io.dicom_net.scp) -----------------------
    def _receiving_table(self, con) -> None:
        con.executescript(_RECEIVING_SCHEMA)
        have = {r[1] for r in con.execute("PRAGMA table_info(receiving)").fetchall()}
        for name, decl in _RECEIVING_EXTRA:
            if name not in have:
                con.execute(f"ALTER TABLE receiving ADD COLUMN {name} {decl}")

    def _drop_receiving(self, con, series_uid: str) -> None:
        self._receiving_table(con)
        con.execute("DELETE FROM receiving WHERE series_instance_uid = ?", (series_uid,))

    def mark_receiving(self, series_uid: str, study_uid: str, n_instances: int, folder, calling_aet: str = "",
                       pid: int | None = None) -> None:
        """Record that ``series_uid`` is arriving (not openable yet: it is not in ``series`` until complete),
        by the listener process ``pid`` (default: this one) on this host."""
        import socket

        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        with self._connect() as con:
            self._receiving_table(con)
            con.execute("INSERT INTO receiving (series_instance_uid, study_instance_uid, n_instances, folder, "
                        "calling_aet, first_at, last_at, pid, host, status, reason) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 'receiving', NULL) ON CONFLICT(series_instance_uid) DO "
                        "UPDATE SET n_instances = excluded.n_instances, last_at = excluded.last_at, "
                        "pid = excluded.pid, host = excluded.host, status = 'receiving', reason = NULL",
                        (series_uid, study_uid, int(n_instances), str(folder), calling_aet, now, now,
                         int(pid if pid is not None else os.getpid()), socket.gethostname()))

    def stale_receiving(self, live: set[str] | frozenset = frozenset()) -> list[dict[str, Any]]:
        """"receiving" rows whose listener is gone: its process (on this host) no longer runs, or is this
        process but the series is not in ``live`` (the series our running listeners are receiving), or an
        old row without a process, or another host's row quiet for :data:`STALE_OTHER_HOST_S`."""
        import socket

        from misen_app.io.atomic import _pid_alive

        host = socket.gethostname()
        now = _dt.datetime.now(_dt.timezone.utc)
        out = []
        for r in self.list_receiving():
            if (r.get("status") or "receiving") != "receiving":
                continue
            pid, rhost = r.get("pid"), r.get("host")
            if pid is None:
                stale = True
            elif rhost and rhost != host:
                try:
                    age = (now - _dt.datetime.fromisoformat(str(r.get("last_at")))).total_seconds()
                except (TypeError, ValueError):
                    age = float("inf")
                stale = age > STALE_OTHER_HOST_S
            elif int(pid) == os.getpid():
                stale = r["series_instance_uid"] not in live
            else:
                stale = not _pid_alive(int(pid))
            if stale:
                out.append(r)
        return out

    def settle_receiving(self, row: dict[str, Any], scan_result=None, thumbnails: bool = True) -> dict[str, Any]:
        """Settle a stale "receiving" row (:meth:`stale_receiving`): the stacks of ``scan_result`` that
        belong to its series are filed with a warning that reception was interrupted and the row is
        dropped; with nothing loadable the row stays, with status ``interrupted`` and the reason (the
        browser shows it; a new transfer of the series resets it). Returns ``{"series_instance_uid",
        "status": "filed" | "interrupted", "stack_ids", "reason"}``."""
        import dataclasses

        uid = str(row["series_instance_uid"])
        n = int(row.get("n_instances") or 0)
        warning = INTERRUPTED_WARNING.format(n=n)
        infos = [] if scan_result is None else [
            dataclasses.replace(i, warnings=list(i.warnings) + [warning])
            for i in scan_result.series if i.series_instance_uid == uid and not i.errors]
        if infos:
            ids = self.add_scan(dataclasses.replace(scan_result, series=infos), thumbnails=thumbnails,
                                done_receiving=uid)
            return {"series_instance_uid": uid, "status": "filed", "stack_ids": ids, "reason": warning}
        errors = [] if scan_result is None else [e for i in scan_result.series for e in i.errors]
        reason = (f"reception was interrupted after {n} image(s) and nothing of it can be opened"
                  + (f" ({errors[0]})" if errors else "") + ": ask the sender to send it again")
        with self._connect() as con:
            self._receiving_table(con)
            con.execute("UPDATE receiving SET status = 'interrupted', reason = ? WHERE series_instance_uid = ?",
                        (reason, uid))
        return {"series_instance_uid": uid, "status": "interrupted", "stack_ids": [], "reason": reason}

    def finish_receiving(self, series_uid: str, scan_result=None, thumbnails: bool = True) -> list[str]:
        """File a received series: add ``scan_result``'s stacks and drop the ``receiving`` row (one step
        for the browser: the series appears complete or not at all). Returns the stack ids added."""
        if scan_result is not None:
            return self.add_scan(scan_result, thumbnails=thumbnails, done_receiving=series_uid)
        with self._connect() as con:
            self._drop_receiving(con, series_uid)
        return []

    def list_receiving(self) -> list[dict[str, Any]]:
        """Series still arriving (``series_instance_uid``, ``n_instances``, ``folder``, ``last_at``, ``status``
        -- ``receiving``, or ``interrupted`` with a ``reason`` when its listener died and nothing could be
        filed -- ...)."""
        with self._connect() as con:
            if not con.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='receiving'").fetchone():
                return []
            return [dict(r) for r in con.execute("SELECT * FROM receiving ORDER BY first_at").fetchall()]

    def _copy_series(self, info):
        import dataclasses
        import shutil

        from misen_app.io.loader import scan_path

        dest = self.db_path.parent / "dicom" / _safe(info.study_instance_uid) / _safe(info.stack_id)
        dest.mkdir(parents=True, exist_ok=True)
        for k, src in enumerate(sorted({s.path for s in info.slices})):
            shutil.copy2(src, dest / f"{k:05d}_{Path(src).name}")
        copied = next((s for s in scan_path(dest).series if s.series_instance_uid == info.series_instance_uid),
                      None)
        return copied if copied is not None else dataclasses.replace(info, source_path=str(dest))

    def list_series(self) -> list[dict[str, Any]]:
        """All indexed stacks (newest study first), as dicts with the columns above (JSON columns decoded)."""
        with self._connect() as con:
            cur = con.execute(f"SELECT {', '.join(_COLUMNS)} FROM series "
                              "ORDER BY study_date DESC, study_instance_uid, series_number, stack_id")
            out = []
            for row in cur.fetchall():
                d = dict(row)
                for c in _JSON_COLUMNS:
                    d[c] = json.loads(d[c]) if d[c] else []
                out.append(d)
        return out

    def get(self, stack_id: str) -> dict[str, Any] | None:
        """One indexed stack by ``stack_id`` (or SeriesInstanceUID), or None."""
        for d in self.list_series():
            if d["stack_id"] == stack_id:
                return d
        for d in self.list_series():
            if d["series_instance_uid"] == stack_id:
                return d
        return None

    def remove(self, uid: str) -> int:
        """Remove stacks whose stack id, SeriesInstanceUID or StudyInstanceUID is ``uid``; returns how many.
        The image files themselves are never touched."""
        with self._connect() as con:
            cur = con.execute("DELETE FROM series WHERE stack_id = ? OR series_instance_uid = ? "
                              "OR study_instance_uid = ?", (uid, uid, uid))
            return int(cur.rowcount)

    def add_path(self, path, progress=None, cancel=None) -> list[str]:
        """Scan ``path`` (folder, DICOMDIR or file) and add what it holds; returns the stack ids.
        Prefer :meth:`add_scan` when a :class:`~misen_app.io.loader.ScanResult` is at hand (no second scan)."""
        from misen_app.io.loader import scan_path

        return self.add_scan(scan_path(path, progress=progress, cancel=cancel))


def _safe(uid: str) -> str:
    return "".join(ch if ch.isalnum() or ch in ".-_" else "_" for ch in uid) or "unknown"


def index_path(path, progress=None, cancel=None) -> list[str]:
    """Scan ``path`` and add its series to the default study index; returns the stack ids."""
    return StudyIndex().add_path(path, progress=progress, cancel=cancel)
