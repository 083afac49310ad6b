"""Query/Retrieve SCU: C-ECHO, C-FIND (patient, study, series), C-MOVE to our Storage SCP and C-GET.

Every call opens one association, bounded by ``timeout`` seconds for connection, ACSE and each DIMSE
response, and raises :class:`DicomNetError` with a readable reason (peer not listening, association
rejected, status code) -- never a pynetdicom traceback. Retrieves report progress from the pending
responses' sub-operation counts (``completed / (completed + remaining)``) and honour a
:class:`~misen_app.pipelines.progress.CancelToken` by sending C-CANCEL and waiting for the final
response (the peer stops, what arrived is kept).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from misen_app.pipelines.progress import CancelToken, Cancelled, ProgressFn, report

log = logging.getLogger(__name__)

FIND_KEYS = {
    "patient": ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "NumberOfPatientRelatedStudies"),
    "study": ("PatientName", "PatientID", "StudyInstanceUID", "StudyDate", "StudyTime", "StudyDescription",
              "AccessionNumber", "ModalitiesInStudy", "NumberOfStudyRelatedSeries",
              "NumberOfStudyRelatedInstances"),
    "series": ("PatientID", "StudyInstanceUID", "SeriesInstanceUID", "Modality", "SeriesNumber",
               "SeriesDescription", "NumberOfSeriesRelatedInstances", "BodyPartExamined"),
}

_SNAKE = {"StudyInstanceUID": "study_instance_uid", "SeriesInstanceUID": "series_instance_uid",
          "PatientID": "patient_id", "PatientName": "patient_name", "Modality": "modality",
          "StudyDate": "study_date", "StudyDescription": "study_description",
          "SeriesDescription": "description", "NumberOfSeriesRelatedInstances": "n_instances"}


class DicomNetError(ConnectionError):
    """A network operation that failed, with the reason."""


@dataclass
class RetrieveResult:
    method: str
    study_uid: str
    series_uid: str | None
    status: int | None = None
    completed: int = 0
    failed: int = 0
    warning: int = 0
    cancelled: bool = False
    received: int = 0
    indexed: dict[str, list[str]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"method": self.method, "study_uid": self.study_uid, "series_uid": self.series_uid,
                "status": None if self.status is None else f"0x{self.status:04X}", "completed": self.completed,
                "failed": self.failed, "warning": self.warning, "cancelled": self.cancelled,
                "received": self.received,
                "series": [{"series_instance_uid": s, "stack_ids": ids} for s, ids in self.indexed.items()]}


def _ae(calling_aet: str, timeout: float):
    from pynetdicom import AE

    from misen_app.io.dicom_net.settings import check_aet

    ae = AE(ae_title=check_aet(calling_aet))
    ae.acse_timeout = timeout
    ae.dimse_timeout = timeout
    ae.network_timeout = timeout
    ae.connection_timeout = timeout
    return ae


def _associate(ae, host: str, port: int, called_aet: str, **kw):
    from misen_app.io.dicom_net.settings import check_aet, check_port

    assoc = ae.associate(str(host), check_port(port), ae_title=check_aet(called_aet), **kw)
    if assoc.is_established:
        return assoc
    if assoc.is_rejected:
        raise DicomNetError(f"{called_aet} at {host}:{port} rejected the association (our AE title "
                            f"{ae.ae_title!r} is probably not allowed there)")
    if assoc.is_aborted and _listening(host, port, ae.connection_timeout or 5):
        raise DicomNetError(f"{called_aet} at {host}:{port} aborted the association")
    raise DicomNetError(f"no DICOM node answered at {host}:{port} (not listening, or blocked)")


def _listening(host: str, port: int, timeout: float) -> bool:
    import socket

    try:
        with socket.create_connection((host, int(port)), timeout=min(float(timeout), 5.0)):
            return True
    except OSError:
        return False


def echo(host: str, port: int, called_aet: str, calling_aet: str = "MISEN", timeout: float = 10.0) -> dict:
    """C-ECHO; returns ``{"ok", "status", "seconds"}`` or raises :class:`DicomNetError`."""
    from pynetdicom.sop_class import Verification

    ae = _ae(calling_aet, timeout)
    ae.add_requested_context(Verification)
    t0 = time.perf_counter()
    assoc = _associate(ae, host, port, called_aet)
    try:
        status = assoc.send_c_echo()
    finally:
        assoc.release()
    if not status or "Status" not in status:
        raise DicomNetError(f"{called_aet} at {host}:{port} sent no C-ECHO response")
    code = int(status.Status)
    return {"ok": code == 0, "status": f"0x{code:04X}", "seconds": round(time.perf_counter() - t0, 4),
            "host": host, "port": int(port), "called_aet": called_aet}


def _ident(ds, keys) -> dict:
    out = {}
    for k in keys + ("QueryRetrieveLevel",):
        if k in ds:
            v = ds.get(k)
            if v is None:
                v = ""
            elif k in ("NumberOfPatientRelatedStudies", "NumberOfStudyRelatedSeries",
                       "NumberOfStudyRelatedInstances", "NumberOfSeriesRelatedInstances", "SeriesNumber"):
                try:
                    v = int(v) if str(v).strip() else None
                except (TypeError, ValueError):
                    v = None
            elif isinstance(v, (list, tuple)) or type(v).__name__ == "MultiValue":
                v = "\\".join(str(x) for x in v)
            else:
                v = str(v)
            out[k] = v
            if k in _SNAKE:
                out[_SNAKE[k]] = v
    return out


def find(host: str, port: int, called_aet: str, level: str = "study", patient_id: str | None = None,
         study_uid: str | None = None, calling_aet: str = "MISEN", timeout: float = 10.0,
         extra: dict | None = None, cancel: CancelToken | None = None) -> list[dict]:
    """C-FIND at ``level`` (patient, study or series; series needs ``study_uid`` or finds in all studies).
    Returns one dict per match with the DICOM keywords of :data:`FIND_KEYS` (plus snake_case aliases)."""
    from pydicom.dataset import Dataset
    from pynetdicom.sop_class import (PatientRootQueryRetrieveInformationModelFind,
                                      StudyRootQueryRetrieveInformationModelFind)

    level = level.lower()
    if level not in FIND_KEYS:
        raise DicomNetError(f"unknown query level {level!r} (patient, study or series)")
    model = PatientRootQueryRetrieveInformationModelFind if level == "patient" else \
        StudyRootQueryRetrieveInformationModelFind
    ae = _ae(calling_aet, timeout)
    ae.add_requested_context(model)
    q = Dataset()
    q.QueryRetrieveLevel = level.upper()
    for k in FIND_KEYS[level]:
        setattr(q, k, "")
    if patient_id:
        q.PatientID = patient_id
    if study_uid and level != "patient":
        q.StudyInstanceUID = study_uid
    for k, v in (extra or {}).items():
        setattr(q, k, v)
    assoc = _associate(ae, host, port, called_aet)
    results = []
    try:
        for status, ident in assoc.send_c_find(q, model):
            if cancel is not None and cancel.cancelled:
                assoc.abort()
                raise Cancelled()
            if not status or "Status" not in status:
                raise DicomNetError(f"{called_aet} at {host}:{port}: no response to C-FIND (timed out)")
            code = int(status.Status)
            if code in (0xFF00, 0xFF01) and ident is not None:
                results.append(_ident(ident, FIND_KEYS[level]))
            elif code == 0x0000:
                break
            elif code == 0xFE00:
                break
            else:
                raise DicomNetError(f"C-FIND failed at {called_aet}: status 0x{code:04X}")
    finally:
        if assoc.is_established:
            assoc.release()
    return results


def _retrieve_ident(study_uid: str, series_uid: str | None):
    from pydicom.dataset import Dataset

    if not study_uid:
        raise DicomNetError("a retrieve needs --study UID")
    q = Dataset()
    q.QueryRetrieveLevel = "SERIES" if series_uid else "STUDY"
    q.StudyInstanceUID = study_uid
    if series_uid:
        q.SeriesInstanceUID = series_uid
    return q


def _run_retrieve(assoc, responses, res: RetrieveResult, model, progress, cancel, called_aet) -> None:
    cancelled_sent = False
    for status, _ident in responses:
        if not status or "Status" not in status:
            raise DicomNetError(f"{called_aet}: no response to C-{res.method.upper()} (the peer aborted or timed out)")
        code = int(status.Status)
        done = int(status.get("NumberOfCompletedSuboperations", 0) or 0)
        left = int(status.get("NumberOfRemainingSuboperations", 0) or 0)
        res.completed = done
        res.failed = int(status.get("NumberOfFailedSuboperations", 0) or 0)
        res.warning = int(status.get("NumberOfWarningSuboperations", 0) or 0)
        if code == 0xFF00:
            total = done + left + res.failed + res.warning
            report(progress, (done + res.failed + res.warning) / total if total else 0.0,
                   f"retrieving: {done} of {total} received")
            if cancel is not None and cancel.cancelled and not cancelled_sent:
                cx = next(c for c in assoc.accepted_contexts if c.abstract_syntax == model)
                assoc.send_c_cancel(1, cx.context_id)
                cancelled_sent = True
            continue
        res.status = code
        if code == 0xFE00 or cancelled_sent:
            res.cancelled = True
        break


def retrieve(host: str, port: int, called_aet: str, study_uid: str, series_uid: str | None = None,
             method: str = "move", calling_aet: str = "MISEN", scp=None, storage_dir=None, index=None,
             timeout: float = 30.0, progress: ProgressFn | None = None,
             cancel: CancelToken | None = None) -> RetrieveResult:
    """Retrieve a study (or one series) into the study index.

    ``move``: C-MOVE with our AE title as the destination; the peer must know our AE title, host and port,
    and ``scp`` (a started :class:`~misen_app.io.dicom_net.scp.StorageSCP`) receives. ``get``: C-GET; the
    instances arrive on the same association and are filed here. Either way the received series are filed
    into the study index when the retrieve has completed."""
    method = method.lower()
    if method not in ("move", "get"):
        raise DicomNetError(f"unknown retrieve method {method!r} (move or get)")
    res = RetrieveResult(method, study_uid, series_uid)
    q = _retrieve_ident(study_uid, series_uid)
    report(progress, 0.0, f"C-{method.upper()} from {called_aet}")
    if method == "move":
        if scp is None:
            raise DicomNetError("C-MOVE needs our storage SCP running to receive the images")
        from pynetdicom.sop_class import StudyRootQueryRetrieveInformationModelMove as model

        ae = _ae(calling_aet, timeout)
        ae.add_requested_context(model)
        before = scp.received
        assoc = _associate(ae, host, port, called_aet)
        try:
            _run_retrieve(assoc, assoc.send_c_move(q, scp.aet, model), res, model, progress, cancel, called_aet)
        finally:
            if assoc.is_established:
                assoc.release()
        res.indexed = scp.flush()
        res.received = scp.received - before
    else:
        res = _retrieve_get(host, port, called_aet, q, res, calling_aet, storage_dir, index, timeout, progress,
                            cancel)
    if res.status not in (0x0000, 0xB000, 0xFE00, None) and not res.completed:
        raise DicomNetError(f"C-{method.upper()} failed at {called_aet}: status 0x{res.status:04X}"
                            + (f" (is our AE title {scp.aet!r} known to the peer as a move destination, "
                               "with this host and port?)" if method == "move" else ""))
    report(progress, 1.0, f"retrieved {res.completed} instance(s)")
    return res


_GET_STORAGE = ("CTImageStorage", "EnhancedCTImageStorage", "LegacyConvertedEnhancedCTImageStorage",
                "MRImageStorage", "EnhancedMRImageStorage", "SecondaryCaptureImageStorage",
                "PositronEmissionTomographyImageStorage", "NuclearMedicineImageStorage",
                "XRayAngiographicImageStorage", "DigitalXRayImageStorageForPresentation",
                "ComputedRadiographyImageStorage", "SegmentationStorage", "RTStructureSetStorage",
                "SpatialRegistrationStorage", "GrayscaleSoftcopyPresentationStateStorage",
                "EncapsulatedPDFStorage", "BasicTextSRStorage", "EnhancedSRStorage", "ComprehensiveSRStorage",
                "KeyObjectSelectionDocumentStorage", "UltrasoundImageStorage", "UltrasoundMultiFrameImageStorage")


def _retrieve_get(host, port, called_aet, q, res, calling_aet, storage_dir, index, timeout, progress, cancel):
    import pynetdicom.sop_class as sc
    from pydicom.uid import (ExplicitVRLittleEndian, ImplicitVRLittleEndian, JPEG2000Lossless,
                             JPEGBaseline8Bit, JPEGLosslessSV1, RLELossless)
    from pynetdicom import build_role, evt
    from pynetdicom.sop_class import StudyRootQueryRetrieveInformationModelGet as model

    from misen_app.io.dicom_net.scp import StorageSCP

    # a receiver that is not listening: it only files what arrives on our association
    sink = StorageSCP(aet=calling_aet, port=0, storage_dir=storage_dir, index=index, quiet_seconds=1e9)
    sink.storage.mkdir(parents=True, exist_ok=True)
    (sink.storage / ".incoming").mkdir(exist_ok=True)
    ae = _ae(calling_aet, timeout)
    ae.add_requested_context(model)
    roles = []
    ts = [ExplicitVRLittleEndian, ImplicitVRLittleEndian, JPEGLosslessSV1, JPEGBaseline8Bit, JPEG2000Lossless,
          RLELossless]
    for name in _GET_STORAGE:
        uid = getattr(sc, name, None)
        if uid is None:
            continue
        ae.add_requested_context(uid, ts)
        roles.append(build_role(uid, scp_role=True))
    assoc = _associate(ae, host, port, called_aet, ext_neg=roles,
                       evt_handlers=[(evt.EVT_C_STORE, sink._on_store)])
    try:
        _run_retrieve(assoc, assoc.send_c_get(q, model), res, model, progress, cancel, called_aet)
    finally:
        if assoc.is_established:
            assoc.release()
    res.received = sink.received
    res.indexed = sink.flush()
    return res
