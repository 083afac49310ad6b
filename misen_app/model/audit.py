"""Append-only audit log: one JSON line per event, chained by SHA-256, so a removed or edited line is detected.

Each line is a JSON object with sorted keys::

    {"seq": 12, "at": "2026-12-17T07:01:02.123+00:00", "who": "login", "host": "ws-3", "event": "plan_saved",
     "prev_sha256": "<SHA-256 of the previous line's bytes>", "fields": {...}, "sha256": "<SHA-256 of this
     line's canonical JSON without the sha256 key>"}

``prev_sha256`` of the first line is 64 zeros. :func:`verify` recomputes both hashes for every line and
checks ``seq`` counts up from 1, so an edited line breaks its own ``sha256`` (or, if the editor recomputed
it, the next line's ``prev_sha256``), and a removed line breaks the next line's ``prev_sha256`` and the
``seq`` count. Removing or rewriting the *last* lines is caught by the head file ``LOG.head`` (written
atomically after each append: number of lines and hash of the last line); ``verify`` compares it.

Write order (so that a crash is never read as tampering): the head is first rewritten with the append
announced (``"pending": {"seq": N, "line": "<the exact line>"}``), then the line is appended and
fsync'ed, then the head is rewritten without ``pending``. A crash at any point leaves either the old
state, or the announced line wholly or partly (a prefix, no newline) at the end of the log with the head
still announcing it: :func:`verify` reports that as an *interrupted append* (``interrupted`` in its
result, ``ok`` stays true), distinct from tampering; any other difference from the head is still a
problem. The next :func:`record` settles it (a torn prefix is cut off, a complete announced line is
kept) before appending.

Events recorded by the app (``fields`` never carry patient names or IDs: keys such as ``patient_name``,
``patient_id``, ``mrn`` are refused): ``plan_saved`` (plan file name, plan id, volume SHA-256, series UID, trajectory names),
``landmark_validated`` / ``landmark_corrected`` / ``landmark_unvalidated`` (name, position, volume
SHA-256), ``registration`` (matrix, fiducial names, FRE, volume SHA-256), ``override`` (what was
overridden and why; recorded by the areas that allow overrides through :func:`record`),
``dicom_received`` and ``export_deidentified``. Call :func:`record` from anywhere (no Qt);
:func:`watch_case` subscribes to a :class:`~misen_app.model.case.CaseModel` so landmark edits and new
registrations are logged with the checksum of the volume they apply to.

Appends take an exclusive ``fcntl`` lock (POSIX), so several processes can share one log. The log lives in
``<data folder>/audit/audit.jsonl`` (``MISEN_AUDIT_LOG`` overrides). A failure to write the log is
logged as a warning and never interrupts the user's work (``record`` returns None).
"""

from __future__ import annotations

import datetime as _dt
import getpass
import hashlib
import json
import logging
import os
import re
import socket
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

GENESIS = "0" * 64
#: Field names that would carry patient identity (``ct_to_patient`` is a frame name and is fine).
_PATIENT_KEY = re.compile(r"patient_?(name|id|birth|address|phone)|^(name|mrn|birth_?date)$", re.IGNORECASE)
_lock = threading.Lock()


def log_path() -> Path:
    override = os.environ.get("MISEN_AUDIT_LOG")
    if override:
        return Path(override)
    from misen_app import paths

    return paths.data_dir() / "audit" / "audit.jsonl"


def _head_path(path: Path) -> Path:
    return path.with_name(path.name + ".head")


def login_name() -> str:
    """The OS login name of the person at the machine ("unknown" where there is none), for audit records."""
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001 - containers without a login name
        return "unknown"


def _canonical(entry: dict) -> bytes:
    return json.dumps(entry, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def _jsonable(v: Any) -> Any:
    """numpy values, paths and tuples into JSON values; non-finite floats become null."""
    import math

    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, set)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        return _jsonable(v.tolist())
    if isinstance(v, bool) or v is None or isinstance(v, (int, str)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    return str(v)


def _last_line(fh) -> bytes | None:
    """The last non-empty line of an open binary file (read backwards in blocks)."""
    fh.seek(0, os.SEEK_END)
    end = fh.tell()
    if end == 0:
        return None
    block, data, pos = 4096, b"", end
    while pos > 0:
        step = min(block, pos)
        pos -= step
        fh.seek(pos)
        data = fh.read(step) + data
        stripped = data.rstrip(b"\n")
        if b"\n" in stripped:
            return stripped.rsplit(b"\n", 1)[1]
    return data.rstrip(b"\n") or None


def record(event: str, path: str | os.PathLike | None = None, **fields: Any) -> dict | None:
    """Append one event (see the module docstring); returns the entry written, or None if it failed."""
    bad = [k for k in fields if _PATIENT_KEY.search(k)]
    if bad:
        raise ValueError(f"audit fields may not carry patient data ({', '.join(bad)})")
    target = Path(path) if path is not None else log_path()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with _lock, open(target, "a+b") as fh:
            _flock(fh)
            try:
                _drop_torn_tail(fh, target)
                last = _last_line(fh)
                seq, prev = 1, GENESIS
                if last is not None:
                    prev = hashlib.sha256(last).hexdigest()
                    try:
                        seq = int(json.loads(last).get("seq", 0)) + 1
                    except (ValueError, AttributeError):
                        seq = 0  # a damaged last line: keep appending, verify will report it
                entry = {"seq": seq, "at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
                         "who": login_name(), "host": socket.gethostname(), "event": str(event),
                         "prev_sha256": prev, "fields": _jsonable(fields)}
                entry["sha256"] = hashlib.sha256(_canonical(entry)).hexdigest()
                line = _canonical(entry)
                from misen_app.io.atomic import atomic_write_text

                head = _head_path(target)
                # 1. announce the append (a crash from here on reads as an interrupted append)
                atomic_write_text(head, json.dumps(
                    {"lines": seq - 1, "last_sha256": None if last is None else prev,
                     "pending": {"seq": seq, "line": line.decode("ascii")}}) + "\n")
                _crash_point("announced")
                # 2. the line itself
                fh.seek(0, os.SEEK_END)
                fh.write(line + b"\n")
                fh.flush()
                os.fsync(fh.fileno())
                _crash_point("appended")
                # 3. the head without the announcement
                atomic_write_text(head, json.dumps(
                    {"lines": seq, "last_sha256": hashlib.sha256(line).hexdigest()}) + "\n")
            finally:
                _funlock(fh)
        return entry
    except (OSError, ValueError, TypeError) as exc:
        log.warning("audit log not written (%s): %s", target.name, exc)
        return None


def _crash_point(name: str) -> None:
    """Tests simulate a crash between the steps of an append (``MISEN_AUDIT_CRASH_AT=announced|appended``
    kills the process there with SIGKILL). Does nothing otherwise."""
    if os.environ.get("MISEN_AUDIT_CRASH_AT") == name:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _drop_torn_tail(fh, target: Path) -> None:
    """A crash in the middle of an append leaves a line without its newline: that write never completed
    (the head file was not updated), so it is cut off before appending."""
    fh.seek(0, os.SEEK_END)
    end = fh.tell()
    if end == 0:
        return
    fh.seek(end - 1)
    if fh.read(1) == b"\n":
        return
    pos = end
    while pos > 0:
        step = min(4096, pos)
        pos -= step
        fh.seek(pos)
        chunk = fh.read(step)
        i = chunk.rfind(b"\n")
        if i >= 0:
            fh.truncate(pos + i + 1)
            break
    else:
        fh.truncate(0)
    log.warning("audit log %s: an incomplete last line (interrupted write) was removed", target.name)


def _flock(fh) -> None:
    try:
        import fcntl

        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
    except ImportError:  # Windows: the thread lock only
        pass


def _funlock(fh) -> None:
    try:
        import fcntl

        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
    except ImportError:
        pass


@dataclass
class VerifyResult:
    path: str
    lines: int = 0
    ok: bool = True
    problems: list[dict] = field(default_factory=list)
    head_checked: bool = False
    #: an append interrupted by a crash (not tampering): {"line", "state", "detail"}, or None
    interrupted: dict | None = None

    def add(self, line: int, problem: str) -> None:
        self.ok = False
        self.problems.append({"line": line, "problem": problem})

    def to_dict(self) -> dict:
        return {"path": self.path, "lines": self.lines, "ok": self.ok, "problems": self.problems,
                "head_checked": self.head_checked, "interrupted": self.interrupted}


def verify(path: str | os.PathLike | None = None) -> VerifyResult:
    """Check the hash chain, the sequence numbers and the head file of an audit log."""
    target = Path(path) if path is not None else log_path()
    res = VerifyResult(str(target))
    try:
        raw = target.read_bytes()
    except OSError as exc:
        res.add(0, f"cannot read the log: {exc.strerror or exc}")
        return res
    head = _head_path(target)
    head_data, head_error = None, None
    if head.is_file():
        try:
            head_data = json.loads(head.read_text(encoding="utf-8"))
            if not isinstance(head_data, dict):
                raise ValueError
        except (OSError, ValueError):
            head_data, head_error = None, True
    pending = head_data.get("pending") if isinstance(head_data, dict) else None
    pending_line = (pending.get("line").encode("ascii", "replace")
                    if isinstance(pending, dict) and isinstance(pending.get("line"), str) else None)
    lines = raw.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    elif raw:
        torn = lines.pop()
        if pending_line is not None and pending_line.startswith(torn) and torn != pending_line:
            res.interrupted = {"line": len(lines) + 1, "state": "torn",
                               "detail": f"an append was interrupted: {len(torn)} of {len(pending_line) + 1} "
                                         "bytes of the announced line were written (a crash, not tampering; "
                                         "the next write removes them)"}
        else:
            lines.append(torn)
            res.add(len(lines), "the last line is incomplete (no newline): truncated or edited")
    prev = GENESIS
    expected_seq = 1
    for n, line in enumerate(lines, start=1):
        res.lines = n
        try:
            entry = json.loads(line)
            if not isinstance(entry, dict):
                raise ValueError
        except ValueError:
            res.add(n, "not a JSON object (edited or corrupted)")
            prev = hashlib.sha256(line).hexdigest()
            expected_seq += 1
            continue
        if entry.get("prev_sha256") != prev:
            res.add(n, "prev_sha256 does not match the previous line: a line before it was removed or edited")
        body = {k: v for k, v in entry.items() if k != "sha256"}
        try:
            own = hashlib.sha256(_canonical(body)).hexdigest()
        except (TypeError, ValueError):
            own = None
        if entry.get("sha256") != own:
            res.add(n, "its sha256 does not match its content: the line was edited")
        else:
            try:
                rewritten = _canonical(entry) != line
            except (TypeError, ValueError):
                rewritten = True
            if rewritten:
                res.add(n, "the line is not byte-for-byte as written (reformatted or edited)")
        if entry.get("seq") != expected_seq:
            res.add(n, f"sequence number {entry.get('seq')!r}, expected {expected_seq}: lines removed or reordered")
        expected_seq = (entry.get("seq") if isinstance(entry.get("seq"), int) else expected_seq) + 1
        prev = hashlib.sha256(line).hexdigest()
    if head_error:
        res.head_checked = True
        res.add(0, f"the head file {head.name} is unreadable")
    elif head_data is not None:
        res.head_checked = True
        h = head_data
        try:
            if (pending_line is not None and res.interrupted is None and lines
                    and int(h.get("lines", -1)) == len(lines) - 1 and lines[-1] == pending_line):
                res.interrupted = {"line": len(lines), "state": "written",
                                   "detail": "an append was interrupted after its line was written and before "
                                             "the head file was updated (a crash, not tampering; the line is "
                                             "intact and chained)"}
                h = {"lines": len(lines), "last_sha256": hashlib.sha256(lines[-1]).hexdigest()}
            elif pending_line is not None and res.interrupted is None and int(h.get("lines", -1)) == len(lines):
                res.interrupted = {"line": len(lines) + 1, "state": "announced",
                                   "detail": "an append was interrupted before its line was written (a crash, "
                                             "not tampering; nothing is missing)"}
            if int(h.get("lines", -1)) != len(lines):
                res.add(len(lines), f"the log has {len(lines)} lines but {h.get('lines')} were written: "
                                    "lines at the end were removed or added")
            elif lines and h.get("last_sha256") != hashlib.sha256(lines[-1]).hexdigest():
                res.add(len(lines), "the last line differs from the one written: it was edited")
        except (ValueError, TypeError, AttributeError):
            res.add(0, f"the head file {head.name} is unreadable")
    return res


# --- hooks on the case model ---------------------------------------------------------------------

_LANDMARK_EVENTS = {"validated": "landmark_validated", "corrected": "landmark_corrected",
                    "auto": "landmark_unvalidated"}


class CaseAuditor:
    """Logs landmark edits and registrations of a case with the checksum of its volume (see module doc)."""

    def __init__(self, case) -> None:
        self.case = case
        self._sha: tuple[int, str] | None = None
        self._watched = None
        self._last_reg = None
        case.landmarks_changed.connect(self._on_landmarks_replaced)
        case.registration_changed.connect(self._on_registration)
        self._on_landmarks_replaced()

    def volume_sha256(self) -> str | None:
        vol = self.case.volume
        if vol is None:
            return None
        if self._sha is None or self._sha[0] != id(vol):
            self._sha = (id(vol), vol.identity_sha256() if hasattr(vol, "identity_sha256") else vol.content_sha256())
        return self._sha[1]

    def _on_landmarks_replaced(self, *args) -> None:
        lms = self.case.landmarks
        if lms is self._watched:
            return
        if self._watched is not None:
            self._watched.changed.disconnect(self._on_landmark_edit)
        self._watched = lms
        if lms is not None and hasattr(lms, "changed"):
            lms.changed.connect(self._on_landmark_edit)

    def _on_landmark_edit(self, names=(), *args) -> None:
        lms = self._watched
        if lms is None:
            return
        for name in names or ():
            try:
                e = lms.get(name)
            except Exception:  # noqa: BLE001 - removed by an undo
                continue
            event = _LANDMARK_EVENTS.get(getattr(e, "status", ""), "landmark_changed")
            pos = getattr(e, "position_lps", None)
            record(event, landmark=name, status=getattr(e, "status", None),
                   position_lps=None if pos is None else [float(v) for v in pos], by=getattr(e, "who", None),
                   volume_sha256=self.volume_sha256())

    def _on_registration(self, *args) -> None:
        """A new or changed CT-to-patient transform (an edit that leaves it unchanged is not logged)."""
        import numpy as np

        reg = self.case.registration
        if reg is None:
            return
        m = getattr(reg, "ct_to_patient", None)
        if m is None:
            m = getattr(reg, "matrix", None)
        if m is None:
            return
        m = np.asarray(m, dtype=float)
        if m.shape != (4, 4) or (self._last_reg is not None and np.allclose(m, self._last_reg, atol=1e-9)):
            return
        self._last_reg = m.copy()
        ids = getattr(reg, "fiducial_ids", None)
        ids = ids() if callable(ids) else (ids or getattr(reg, "fiducial_names", None) or [])
        fre = getattr(reg, "fre_rms_mm", None)
        if fre is None:
            fre = getattr(reg, "fre_mm", None)
        record("registration", ct_to_patient=m.tolist(), fiducials=[str(v) for v in ids],
               fre_rms_mm=float(fre) if isinstance(fre, (int, float)) else None,
               volume_sha256=self.volume_sha256())


def watch_case(case) -> CaseAuditor:
    """Log landmark validations/corrections and registrations of ``case`` from now on."""
    return CaseAuditor(case)
