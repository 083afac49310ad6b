"""De-identification on export: DICOM PS3.15 Basic Application Confidentiality Profile, with the options
*Retain Longitudinal Temporal Information with Modified Dates* and consistent pseudonyms.

Which attribute gets which action comes from the standard's Table E.1-1, as transcribed by the
``dicom-anonymizer`` package (KitwareMedical, ``dicomfields_2026c``: D, Z, X, U and the combined
X/Z, X/D, Z/D, X/Z/D, X/Z/U* categories, including the masked curve/overlay groups). The actions are ours,
because the package's own actions are not consistent across runs (random UIDs) and blank dates instead
of shifting them:

- **U** (UIDs): ``2.25.<128-bit integer from HMAC-SHA256(secret, UID)>`` -- the same source UID always
  gives the same new UID (across files, series and runs with the same secret), so a study stays a study,
  references stay valid and geometry (Frame of Reference) stays shared. File meta's
  MediaStorageSOPInstanceUID follows the SOPInstanceUID.
- **Dates** (DA, DT in any D/Z category): shifted back by a whole number of days derived from the
  patient (HMAC of PatientID/PatientName), 1-11 years, the same for every file of that patient, so
  intervals between studies survive; PatientBirthDate is emptied. Times (TM) become ``000000``.
- **PatientName / PatientID**: the pseudonyms ``ANON^<10 hex>`` / ``MISEN-<10 hex>`` (HMAC of the
  patient), so two exports of one patient still match and different patients stay apart.
- **D** (other): a dummy of the VR (``ANON`` text, 0 numbers); **Z**: empty; **X**: removed; sequences in
  X/Z/U*: kept with their content de-identified by the same rules (recursively).
- Private tags (odd groups) are removed everywhere, as are curve (50xx) and overlay (60xx) groups.
- **Burned-in annotation**: an instance with BurnedInAnnotation ``YES`` is not exported (its pixels may
  show the name) and is listed in ``refused`` with the reason; ``allow_burned_in=True`` overrides.
- PatientIdentityRemoved ``YES``, DeidentificationMethod and DeidentificationMethodCodeSequence
  (DCM 113100 Basic profile, 113107 modified dates) are set.

The secret is 32 random bytes in ``<data folder>/deidentify.key`` (mode 0600), created on first use; keep
it to re-identify consistently, delete it to break every link to earlier exports.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import hmac
import logging
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

_DB = "dicomfields_2026c"
_cache: dict[str, Any] = {}


def _rules():
    """Tag -> category, and the masked patterns, from the PS3.15 table of dicom-anonymizer."""
    if "rules" in _cache:
        return _cache["rules"]
    from dicomanonymizer.dicomfields_selector import dicom_anonymization_database_selector

    db = dicom_anonymization_database_selector(_DB)
    exact: dict[int, str] = {}
    masked: list[tuple[int, int, int, int, str]] = []
    for cat in ("D_TAGS", "Z_TAGS", "X_TAGS", "U_TAGS", "Z_D_TAGS", "X_Z_TAGS", "X_D_TAGS", "X_Z_D_TAGS",
                "X_Z_U_STAR_TAGS"):
        for t in db[cat]:
            name = cat[:-5]
            if len(t) == 2:
                exact[(t[0] << 16) | t[1]] = name
            else:
                masked.append((t[0], t[1], t[2], t[3], name))
    _cache["rules"] = (exact, masked)
    return exact, masked


def secret_key(path: Path | None = None) -> bytes:
    from misen_app import paths

    p = path or paths.data_dir() / "deidentify.key"
    try:
        key = p.read_bytes()
        if len(key) >= 16:
            return key
    except OSError:
        pass
    key = secrets.token_bytes(32)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key)
    return key


@dataclass
class Deidentifier:
    """Stateless apart from the key: the same input gives the same output."""

    key: bytes = field(default_factory=secret_key)
    allow_burned_in: bool = False

    def _h(self, kind: str, value: str) -> bytes:
        return hmac.new(self.key, f"{kind}:{value}".encode("utf-8", "replace"), hashlib.sha256).digest()

    def uid(self, uid: str) -> str:
        uid = str(uid).strip().rstrip("\0")
        if not uid:
            return ""
        return "2.25." + str(int.from_bytes(self._h("uid", uid)[:16], "big"))

    def patient_key(self, ds) -> str:
        return str(ds.get("PatientID", "") or "") + "|" + str(ds.get("PatientName", "") or "")

    def day_shift(self, patient_key: str) -> int:
        return 365 + int.from_bytes(self._h("days", patient_key)[:4], "big") % 3650

    def pseudonyms(self, patient_key: str) -> tuple[str, str]:
        h = self._h("patient", patient_key).hex()[:10].upper()
        return f"ANON^{h}", f"MISEN-{h}"

    # --- dates ----------------------------------------------------------------------------------
    @staticmethod
    def _shift_da(value: str, days: int) -> str:
        v = value.strip()
        if "-" in v:  # a range
            return "-".join(Deidentifier._shift_da(p, days) if p else "" for p in v.split("-"))
        try:
            d = _dt.datetime.strptime(v[:8], "%Y%m%d").date()
        except ValueError:
            return ""
        return (d - _dt.timedelta(days=days)).strftime("%Y%m%d")

    @staticmethod
    def _shift_dt(value: str, days: int) -> str:
        v = value.strip()
        if len(v) < 8:
            return ""
        head = Deidentifier._shift_da(v[:8], days)
        return head + "000000" if head else ""

    # --- datasets -------------------------------------------------------------------------------
    def deidentify(self, ds) -> None:
        """De-identify ``ds`` (a pydicom Dataset or FileDataset) in place."""
        from pydicom.dataset import Dataset
        from pydicom.sequence import Sequence

        pkey = self.patient_key(ds)
        days = self.day_shift(pkey)
        name, pid = self.pseudonyms(pkey)
        ds.remove_private_tags()
        self._walk(ds, days)
        ds.PatientName = name
        ds.PatientID = pid
        ds.PatientIdentityRemoved = "YES"
        ds.DeidentificationMethod = "PS3.15 Basic Profile, modified dates (MISEN)"
        codes = Sequence()
        for value, meaning in (("113100", "Basic Application Confidentiality Profile"),
                               ("113107", "Retain Longitudinal Temporal Information Modified Dates Option")):
            item = Dataset()
            item.CodeValue, item.CodingSchemeDesignator, item.CodeMeaning = value, "DCM", meaning
            codes.append(item)
        ds.DeidentificationMethodCodeSequence = codes
        ds.LongitudinalTemporalInformationModified = "MODIFIED"
        meta = getattr(ds, "file_meta", None)
        if meta is not None:
            for tag in (0x00020016, 0x00020017, 0x00020018, 0x00020100, 0x00020102):  # sender AE, signatures
                if tag in meta:
                    del meta[tag]
            if "SOPInstanceUID" in ds:
                meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID

    def _category(self, tag: int) -> str | None:
        exact, masked = _rules()
        cat = exact.get(tag)
        if cat is not None:
            return cat
        g, e = tag >> 16, tag & 0xFFFF
        for mg, me, gm, em, name in masked:
            if (g & gm) == mg and (e & em) == me:
                return name
        if 0x5000 <= g <= 0x50FF or 0x6000 <= g <= 0x60FF:
            return "X"
        return None

    def _walk(self, ds, days: int) -> None:
        for elem in list(ds):
            tag = int(elem.tag)
            if tag in (0x00100010, 0x00100020):  # name and ID: pseudonyms set afterwards
                continue
            cat = self._category(tag)
            vr = elem.VR
            if vr == "SQ":
                if cat in ("X", "X_D", "X_Z", "X_Z_D") and cat != "X_Z_U_STAR":
                    del ds[elem.tag]
                    continue
                if cat == "Z":
                    elem.value = []
                    continue
                for item in elem.value or []:
                    self._walk(item, days)
                continue
            if cat is None:
                continue
            if cat == "U" or (cat == "X_Z_U_STAR" and vr == "UI"):
                elem.value = ([self.uid(v) for v in elem.value] if elem.VM > 1 else self.uid(elem.value)) \
                    if elem.value not in (None, "") else elem.value
                continue
            if cat == "X":
                del ds[elem.tag]
                continue
            if tag == 0x00100030:  # PatientBirthDate
                elem.value = ""
                continue
            if vr in ("DA", "DT"):
                shift = self._shift_da if vr == "DA" else self._shift_dt
                vals = list(elem.value) if elem.VM > 1 else [elem.value]
                new = [shift(str(v), days) for v in vals if v not in (None, "")]
                elem.value = (new if len(new) > 1 else (new[0] if new else ""))
                continue
            if vr == "TM":
                elem.value = "000000" if elem.value not in (None, "") else ""
                continue
            if cat in ("X_D", "X_Z", "X_Z_D", "X_Z_U_STAR"):
                del ds[elem.tag]  # type 3 in the IODs we export: removal is allowed and safest
                continue
            if cat in ("Z", "Z_D"):
                _empty(elem)
                continue
            _dummy(elem)  # D


def _empty(elem) -> None:
    if elem.VR in ("US", "SS", "UL", "SL", "FL", "FD", "UV", "SV"):
        elem.value = 0
    elif elem.VR in ("OB", "OW", "OF", "OD", "OL", "OV", "UN"):
        elem.value = b""
    else:
        elem.value = ""


def _dummy(elem) -> None:
    if elem.VR in ("US", "SS", "UL", "SL", "FL", "FD", "UV", "SV"):
        elem.value = 0
    elif elem.VR in ("DS", "IS"):
        elem.value = "0"
    elif elem.VR in ("OB", "OW", "OF", "OD", "OL", "OV", "UN"):
        elem.value = b""
    elif elem.VR == "AS":
        elem.value = "000Y"
    elif elem.VR == "UI":
        elem.value = ""
    elif elem.VR == "PN":
        elem.value = "ANON"
    else:
        elem.value = "ANON"


@dataclass
class ExportResult:
    outdir: str
    written: list[str] = field(default_factory=list)
    refused: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"outdir": self.outdir, "n_written": len(self.written), "written": self.written,
                "refused": self.refused, "skipped": self.skipped}


MAX_FILE_BYTES = 2 * 1024 ** 3


def export_deidentified(src, outdir, allow_burned_in: bool = False, key: bytes | None = None,
                        progress=None, cancel=None) -> ExportResult:
    """De-identify every DICOM file under ``src`` (file or folder) into ``outdir/<series>/<instance>.dcm``.
    Non-DICOM and unreadable files are listed in ``skipped`` (by path, with the reason); instances with
    burned-in annotation are listed in ``refused``. Source files are never modified."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    from misen_app.pipelines.progress import check_cancel, report

    src, out = Path(src), Path(outdir)
    if not src.exists():
        raise FileNotFoundError(f"{src} does not exist")
    files = [src] if src.is_file() else sorted(p for p in src.rglob("*") if p.is_file() and not p.is_symlink())
    if out.resolve() == src.resolve():
        raise ValueError("the output folder must differ from the source")
    out.mkdir(parents=True, exist_ok=True)
    deid = Deidentifier(key=key or secret_key(), allow_burned_in=allow_burned_in)
    res = ExportResult(str(out))
    for n, path in enumerate(files):
        check_cancel(cancel)
        if out.resolve() in path.resolve().parents:
            continue
        try:
            if path.stat().st_size > MAX_FILE_BYTES:
                res.skipped.append({"path": str(path), "reason": "larger than 2 GiB"})
                continue
            ds = pydicom.dcmread(path)
        except (InvalidDicomError, OSError, ValueError, EOFError, KeyError, TypeError) as exc:
            res.skipped.append({"path": str(path), "reason": f"not a readable DICOM file ({type(exc).__name__})"})
            continue
        if path.name == "DICOMDIR" or "PixelData" not in ds and "SOPInstanceUID" not in ds:
            res.skipped.append({"path": str(path), "reason": "not an image instance"})
            continue
        if str(ds.get("BurnedInAnnotation", "")).upper() == "YES" and not allow_burned_in:
            res.refused.append({"path": str(path), "reason": "BurnedInAnnotation is YES: the pixels may show "
                                                           "identifying text; not exported"})
            continue
        try:
            deid.deidentify(ds)
            series = ds.get("SeriesInstanceUID", "") or "unknown"
            dest = out / series / f"{ds.get('SOPInstanceUID', '') or f'instance{n}'}.dcm"
            dest.parent.mkdir(parents=True, exist_ok=True)
            ds.save_as(dest, enforce_file_format=False)
        except Exception as exc:  # noqa: BLE001 - one bad file does not stop the export; it is named
            res.skipped.append({"path": str(path), "reason": f"cannot de-identify ({type(exc).__name__})"})
            continue
        res.written.append(str(dest))
        report(progress, (n + 1) / max(1, len(files)), "de-identifying")
    try:
        from misen_app.model import audit

        audit.record("export_deidentified", n_written=len(res.written), n_refused=len(res.refused),
                     outdir=str(out))
    except ValueError:
        pass
    return res
