"""Storage SCP (and Verification SCP) that files received instances into the study index.

Each C-STORE is written as received (``event.encoded_dataset()``: the bytes the sender sent, with a file
meta header) to ``<storage>/.incoming/`` and renamed into ``<storage>/<study>/<series>/<sop>.dcm``, so the
series folder only ever holds complete files. The series is then "receiving" (a row of the study index's
``receiving`` table with the instance count). When no instance of it has arrived for ``quiet_seconds``,
the folder is scanned (:func:`misen_app.io.loader.scan_path`) and filed into the study index in one step
(:meth:`~misen_app.io.study_index.StudyIndex.finish_receiving`). :meth:`StorageSCP.flush` files every
pending series at once (a C-MOVE that has completed needs no quiet period).

A listener killed in the middle of a series (SIGKILL, power cut) leaves its "receiving" row behind.
When a listener starts, its filing thread first settles such stale rows (rows of a process that no longer
runs: :meth:`~misen_app.io.study_index.StudyIndex.stale_receiving`): what arrived is filed, with a warning
that reception was interrupted and the series may be incomplete; a series of which nothing can be opened
is marked ``interrupted`` with the reason. :attr:`StorageSCP.settled` lists what was done.

Callers: with an allowed list (``AET@HOST``, host ``*`` for any), an association whose calling AE title
and source address match no entry is rejected (A-ASSOCIATE-RJ, rejected-permanent, "calling AE title not
recognised") in an ``EVT_REQUESTED`` handler, before anything is negotiated. An empty list accepts
everyone (the receive-from-anyone set-up of a stand-alone workstation).

Logs carry counts and the calling AE, never patient names or IDs.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)

#: The running listeners of this process (their pending series are not stale).
_running: "weakref.WeakSet[StorageSCP]" = weakref.WeakSet()

#: Status codes (PS3.4 Annex B)
STATUS_SUCCESS = 0x0000
STATUS_OUT_OF_RESOURCES = 0xA700
STATUS_CANNOT_UNDERSTAND = 0xC000


def _safe(uid: str) -> str:
    return "".join(ch if ch.isalnum() or ch in ".-_" else "_" for ch in str(uid))[:96] or "unknown"


@dataclass
class _Pending:
    series_uid: str
    study_uid: str
    folder: Path
    calling_aet: str
    n: int = 0
    last: float = field(default_factory=time.monotonic)
    last_index_update: float = 0.0


class StorageSCP:
    """A Verification + Storage SCP. ``start()`` returns once the port is bound; ``stop()`` shuts down.

    ``on_filed(series_uid, stack_ids)`` is called (from the filing thread) when a series is filed.
    """

    def __init__(self, aet: str = "MISEN", port: int = 11112, bind: str = "0.0.0.0", allowed=(),
                 storage_dir=None, index=None, quiet_seconds: float = 3.0,
                 on_filed: Callable[[str, list[str]], None] | None = None, thumbnails: bool = True) -> None:
        from misen_app.io.dicom_net.settings import Caller, check_aet, check_port

        self.aet = check_aet(aet)
        self.port = check_port(port) if port else 0
        self.bind = bind
        self.allowed = [c if isinstance(c, Caller) else Caller.parse(str(c)) for c in allowed]
        self._allowed_addr = [(c.aet, c.addresses()) for c in self.allowed]
        if storage_dir is None:
            from misen_app.io.dicom_net.settings import NetworkSettings

            storage_dir = NetworkSettings().storage_path()
        self.storage = Path(storage_dir)
        self._index = index
        self.quiet_seconds = float(quiet_seconds)
        self.on_filed = on_filed
        self.thumbnails = thumbnails
        self._pending: dict[str, _Pending] = {}
        self._lock = threading.Lock()
        self._file_lock = threading.Lock()
        self._stop = threading.Event()
        self._server = None
        self._ae = None
        self._thread: threading.Thread | None = None
        self.received = 0
        self.refused: list[tuple[str, str]] = []
        self.filed: dict[str, list[str]] = {}
        #: stale "receiving" rows settled at start: [{"series_instance_uid", "status", "stack_ids", "reason"}]
        self.settled: list[dict] = []
        self.settling_done = threading.Event()

    @property
    def index(self):
        if self._index is None:
            from misen_app.io.study_index import StudyIndex

            self._index = StudyIndex()
        return self._index

    # --- server -----------------------------------------------------------------------------------
    def start(self) -> "StorageSCP":
        from pynetdicom import AE, ALL_TRANSFER_SYNTAXES, StoragePresentationContexts, evt
        from pynetdicom.sop_class import Verification

        self.storage.mkdir(parents=True, exist_ok=True)
        (self.storage / ".incoming").mkdir(exist_ok=True)
        ae = AE(ae_title=self.aet)
        ae.add_supported_context(Verification)
        for cx in StoragePresentationContexts:
            ae.add_supported_context(cx.abstract_syntax, ALL_TRANSFER_SYNTAXES)
        ae.maximum_associations = 16
        ae.network_timeout = 30
        ae.acse_timeout = 30
        ae.dimse_timeout = 60
        handlers = [(evt.EVT_REQUESTED, self._on_requested), (evt.EVT_C_STORE, self._on_store),
                    (evt.EVT_C_ECHO, lambda event: STATUS_SUCCESS)]
        self._server = ae.start_server((self.bind, self.port), block=False, evt_handlers=handlers)
        self._ae = ae
        self.port = int(self._server.server_address[1])
        _running.add(self)
        self._thread = threading.Thread(target=self._filing_loop, name="misen-scp-filing", daemon=True)
        self._thread.start()
        log.info("storage SCP %s listening on port %d", self.aet, self.port)
        return self

    def stop(self) -> None:
        """Stop accepting, file what is pending, stop the filing thread."""
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.flush()
        _running.discard(self)

    def __enter__(self) -> "StorageSCP":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- handlers ---------------------------------------------------------------------------------
    def is_allowed(self, calling_aet: str, address: str) -> bool:
        if not self.allowed:
            return True
        for aet, addrs in self._allowed_addr:
            if aet == calling_aet and (addrs is None or address in addrs):
                return True
        return False

    def _on_requested(self, event) -> None:
        assoc = event.assoc
        calling = str(assoc.requestor.primitive.calling_ae_title).strip()
        address = str(assoc.requestor.address)
        if not self.is_allowed(calling, address):
            self.refused.append((calling, address))
            log.warning("refused an association from %s at %s (not an allowed caller)", calling, address)
            assoc.acse.send_reject(0x01, 0x01, 0x03)  # rejected-permanent, service-user, calling AE unknown
            assoc.kill()  # waits until the DUL has sent the A-ASSOCIATE-RJ (as pynetdicom's own rejections do)

    def _on_store(self, event) -> int:
        try:
            ds = event.dataset
            sop = str(ds.SOPInstanceUID)
            series = str(ds.get("SeriesInstanceUID", "") or "unknown-series")
            study = str(ds.get("StudyInstanceUID", "") or "unknown-study")
        except Exception:  # noqa: BLE001 - a dataset we cannot decode
            log.warning("C-STORE with an undecodable dataset refused")
            return STATUS_CANNOT_UNDERSTAND
        folder = self.storage / _safe(study) / _safe(series)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = self.storage / ".incoming" / f"{uuid.uuid4().hex}.part"
            with open(tmp, "wb") as fh:
                fh.write(event.encoded_dataset())
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, folder / f"{_safe(sop)}.dcm")
        except OSError as exc:
            log.warning("could not store a received instance: %s", exc.strerror or exc)
            return STATUS_OUT_OF_RESOURCES
        calling = str(event.assoc.requestor.ae_title).strip()
        update = None
        with self._lock:
            self.received += 1
            p = self._pending.get(series)
            if p is None:
                p = self._pending[series] = _Pending(series, study, folder, calling)
            p.n += 1
            p.last = time.monotonic()
            if p.last - p.last_index_update > 0.5 or p.n == 1:
                p.last_index_update = p.last
                update = (series, study, p.n, folder, calling)
        if update is not None:
            try:
                self.index.mark_receiving(*update)
            except Exception:  # noqa: BLE001 - the state row is a convenience; the file is stored
                log.warning("could not mark a series as receiving", exc_info=True)
        return STATUS_SUCCESS

    # --- filing -----------------------------------------------------------------------------------
    def pending(self) -> list[str]:
        with self._lock:
            return list(self._pending)

    def settle_stale(self) -> list[dict]:
        """Settle the "receiving" rows left by a listener that died (see the module docstring)."""
        from misen_app.io.loader import scan_path

        live: set[str] = set()
        for scp in list(_running):
            live.update(scp.pending())
        out = []
        try:
            stale = self.index.stale_receiving(live)
        except Exception as exc:  # noqa: BLE001 - never stop the listener for this
            log.warning("could not read the receiving series: %s", type(exc).__name__)
            return out
        for row in stale:
            uid = str(row["series_instance_uid"])
            with self._file_lock:
                if uid in self.pending():
                    continue  # it is arriving again right now
                try:
                    folder = Path(str(row.get("folder") or ""))
                    scan = scan_path(folder) if row.get("folder") and folder.is_dir() else None
                except Exception as exc:  # noqa: BLE001 - nothing loadable: marked interrupted
                    log.info("stale receiving series not scannable: %s", type(exc).__name__)
                    scan = None
                try:
                    res = self.index.settle_receiving(row, scan, thumbnails=self.thumbnails)
                except Exception as exc:  # noqa: BLE001
                    log.warning("settling an interrupted series failed: %s", type(exc).__name__)
                    continue
            out.append(res)
            log.warning("a series left 'receiving' by a stopped listener (%d image(s) from %s) was settled: %s",
                        int(row.get("n_instances") or 0), row.get("calling_aet") or "?", res["status"])
            try:
                from misen_app.model import audit

                audit.record("dicom_received", series_uid=uid, instances=int(row.get("n_instances") or 0),
                             calling_aet=row.get("calling_aet"), stacks=res["stack_ids"], interrupted=True)
            except ValueError:
                pass
            if res["status"] == "filed" and self.on_filed is not None:
                try:
                    self.on_filed(uid, res["stack_ids"])
                except Exception:  # noqa: BLE001
                    log.exception("on_filed callback failed")
        self.settled.extend(out)
        return out

    def _filing_loop(self) -> None:
        try:
            self.settle_stale()
        finally:
            self.settling_done.set()
        while not self._stop.wait(0.2):
            now = time.monotonic()
            with self._lock:
                quiet = [s for s, p in self._pending.items() if now - p.last >= self.quiet_seconds]
            for s in quiet:
                self._file(s)

    def flush(self) -> dict[str, list[str]]:
        """File every pending series now; returns {series_uid: stack ids}."""
        out = {}
        for s in self.pending():
            out[s] = self._file(s)
        return out

    def _file(self, series_uid: str) -> list[str]:
        from misen_app.io.loader import scan_path

        with self._file_lock:
            with self._lock:
                p = self._pending.pop(series_uid, None)
            if p is None:
                return self.filed.get(series_uid, [])
            try:
                scan = scan_path(p.folder)
                ids = self.index.finish_receiving(series_uid, scan, thumbnails=self.thumbnails)
            except Exception as exc:  # noqa: BLE001 - keep serving; the files stay on disk
                log.warning("filing a received series failed: %s", type(exc).__name__)
                return []
            self.filed[series_uid] = ids
            log.info("filed a received series: %d instance(s) from %s, %d stack(s)", p.n, p.calling_aet, len(ids))
            try:
                from misen_app.model import audit

                audit.record("dicom_received", series_uid=series_uid, instances=p.n, calling_aet=p.calling_aet,
                             stacks=ids)
            except ValueError:
                pass
            if self.on_filed is not None:
                try:
                    self.on_filed(series_uid, ids)
                except Exception:  # noqa: BLE001
                    log.exception("on_filed callback failed")
            return ids
