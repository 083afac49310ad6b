"""`misen export --deidentify`: PS3.15 Basic profile. Every output tag is read and none of the source's
identifying values survive; UIDs are remapped consistently, dates shifted by one offset per patient,
private tags dropped, burned-in annotation refused; the geometry and HU are untouched."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset
from pydicom.sequence import Sequence

from misen_app.core.volume import Volume
from misen_app.io.dicom_writer import write_ct_series

IDENT = {
    "PatientName": "SMITHERSON^JOHANNA^Q", "PatientID": "MRN99887766", "PatientBirthDate": "19610203",
    "OtherPatientIDs": "ALTID55544", "InstitutionName": "St Elsewhere General Hospital",
    "InstitutionAddress": "12 Quarry Road, Lowtown", "ReferringPhysicianName": "HOUSE^GREGORY",
    "PerformingPhysicianName": "QUINN^MICHAELA", "OperatorsName": "TECHNICIAN^TOM", "AccessionNumber": "ACC20240117",
    "StationName": "CTSCANNER07", "DeviceSerialNumber": "SN-4455-XYZ", "StudyID": "STUDY8841",
    "PatientAddress": "221B Baker Street", "PatientTelephoneNumbers": "0123456789",
    "ImageComments": "patient Smitherson moved", "StudyDescription": "HEAD TRAUMA SMITHERSON",
    "RequestingPhysician": "WELBY^MARCUS", "InstitutionalDepartmentName": "Neuro ER",
}
DATE = "20240117"


def _series(tmp_path, name="src", patient=IDENT, burned=None, n=3, study_uid=None):
    k, j, i = np.indices((n, 16, 16))
    vol = Volume.from_spacing((-1000 + 5 * i + 9 * j + 50 * k).astype(np.float32), (0.7, 0.7, 2.0), (-5, -6, 30))
    extra = {key: v for key, v in patient.items() if key not in ("PatientName", "PatientID")}
    if burned:
        extra["BurnedInAnnotation"] = burned
    files = write_ct_series(vol, tmp_path / name, patient_name=patient["PatientName"],
                            patient_id=patient["PatientID"], extra_tags=extra, study_instance_uid=study_uid)
    for f in files:  # dates, a private block, a nested sequence carrying identifiers
        ds = pydicom.dcmread(f)
        ds.StudyDate = ds.SeriesDate = ds.AcquisitionDate = ds.ContentDate = DATE
        ds.StudyTime = "101112"
        block = ds.private_block(0x0011, "ACME SCANNER", create=True)
        block.add_new(0x01, "LO", patient["PatientName"])
        block.add_new(0x02, "LO", "secret private note")
        item = Dataset()
        item.RequestedProcedureID = "RPID777"
        item.RequestingPhysician = "NESTED^DOCTOR"
        item.StudyInstanceUID = ds.StudyInstanceUID
        ds.RequestAttributesSequence = Sequence([item])
        ref = Dataset()
        ref.ReferencedSOPClassUID = ds.SOPClassUID
        ref.ReferencedSOPInstanceUID = ds.SOPInstanceUID
        ds.ReferencedImageSequence = Sequence([ref])
        ds.save_as(f)
    return vol, files


def _all_values(ds, out=None):
    """Every value of every element, recursively (file meta included), as strings."""
    out = [] if out is None else out
    for elem in ds.iterall():
        if elem.VR == "SQ":
            continue
        v = elem.value
        if isinstance(v, (bytes, bytearray)):
            out.append(bytes(v[:4096]).decode("latin-1"))
        elif isinstance(v, (list, tuple)) or type(v).__name__ == "MultiValue":
            out.extend(str(x) for x in v)
        else:
            out.append(str(v))
    return out


def test_no_identifying_value_survives_and_consistency(tmp_path, capsys):
    from misen_app.cli import main

    vol, files = _series(tmp_path)
    src = [pydicom.dcmread(f) for f in files]
    identifying = set(IDENT.values()) | {"SMITHERSON", "JOHANNA", DATE, "101112", "RPID777", "NESTED^DOCTOR",
                                         "secret private note", "ACME SCANNER"}
    for ds in src:
        identifying |= {str(ds.StudyInstanceUID), str(ds.SeriesInstanceUID), str(ds.SOPInstanceUID),
                        str(ds.FrameOfReferenceUID)}
    assert main(["export", "--deidentify", str(tmp_path / "src"), str(tmp_path / "out"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n_written"] == 3 and not res["refused"]
    outs = [pydicom.dcmread(p) for p in res["written"]]
    for ds in outs:
        values = _all_values(ds) + _all_values(ds.file_meta)
        leaks = [v for v in values for s in identifying if s and s.lower() in v.lower()]
        assert not leaks, leaks
        assert not any(e.tag.is_private for e in ds.iterall())
        assert ds.PatientIdentityRemoved == "YES"
        assert "113100" in [c.CodeValue for c in ds.DeidentificationMethodCodeSequence]
        assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
        assert "RequestAttributesSequence" not in ds  # X in Table E.1-1
        assert ds.ReferencedImageSequence[0].ReferencedSOPInstanceUID == ds.SOPInstanceUID
    # UIDs: one new study, one series, one frame of reference, distinct instances
    assert len({d.StudyInstanceUID for d in outs}) == 1 and len({d.SeriesInstanceUID for d in outs}) == 1
    assert len({d.FrameOfReferenceUID for d in outs}) == 1 and len({d.SOPInstanceUID for d in outs}) == 3
    # dates: shifted back by the same whole number of days
    shift = dt.date(2024, 1, 17) - dt.datetime.strptime(outs[0].StudyDate, "%Y%m%d").date()
    assert 365 <= shift.days <= 4015
    assert all(d.StudyDate == d.SeriesDate == outs[0].StudyDate for d in outs)
    assert outs[0].PatientName != IDENT["PatientName"] and str(outs[0].PatientID).startswith("MISEN-")
    # the images are untouched: same geometry and HU
    from misen_app.io.loader import load_volume

    back = load_volume(tmp_path / "out")
    np.testing.assert_allclose(back.voxel_to_lps, vol.voxel_to_lps, atol=1e-4)
    np.testing.assert_array_equal(back.array, vol.array)


def test_consistent_across_exports_and_patients(tmp_path):
    from misen_app.io.deidentify import export_deidentified

    key = b"k" * 32
    _, a_files = _series(tmp_path, "a", n=2)
    study = str(pydicom.dcmread(a_files[0]).StudyInstanceUID)
    _series(tmp_path, "a2", n=2, study_uid=study)  # a second series of the same study, exported separately
    other = dict(IDENT, PatientName="OTHER^PERSON", PatientID="MRN-OTHER")
    _series(tmp_path, "b", patient=other, n=2)
    ra = export_deidentified(tmp_path / "a", tmp_path / "oa", key=key)
    ra2 = export_deidentified(tmp_path / "a2", tmp_path / "oa2", key=key)
    rb = export_deidentified(tmp_path / "b", tmp_path / "ob", key=key)
    da, da2, db = (pydicom.dcmread(r.written[0]) for r in (ra, ra2, rb))
    assert da.StudyInstanceUID == da2.StudyInstanceUID and da.SeriesInstanceUID != da2.SeriesInstanceUID
    assert da.PatientID == da2.PatientID and da.StudyDate == da2.StudyDate
    assert db.PatientID != da.PatientID
    again = export_deidentified(tmp_path / "a", tmp_path / "oa3", key=key)
    assert pydicom.dcmread(again.written[0]).SOPInstanceUID in {pydicom.dcmread(p).SOPInstanceUID for p in ra.written}


def test_burned_in_annotation_is_honoured(tmp_path):
    from misen_app.io.deidentify import export_deidentified

    _series(tmp_path, "burn", burned="YES", n=2)
    (tmp_path / "burn" / "notes.txt").write_text("not dicom")
    res = export_deidentified(tmp_path / "burn", tmp_path / "o", key=b"x" * 32)
    assert res.written == [] and len(res.refused) == 2 and "BurnedInAnnotation" in res.refused[0]["reason"]
    assert [s["path"].endswith("notes.txt") for s in res.skipped] == [True]
    res = export_deidentified(tmp_path / "burn", tmp_path / "o2", key=b"x" * 32, allow_burned_in=True)
    assert len(res.written) == 2


def test_screenshot_window_title_and_logs_carry_no_patient_data(tmp_path, caplog):
    """The index and the loader log nothing identifying; the window title is built from the series
    description and geometry only (checked on the title string the main window would set)."""
    import logging

    from misen_app.io.loader import load_volume, scan_path
    from misen_app.io.study_index import StudyIndex

    _series(tmp_path, "s", n=2)
    with caplog.at_level(logging.DEBUG):
        scan = scan_path(tmp_path / "s")
        StudyIndex(tmp_path / "i.sqlite").add_scan(scan)
        vol = load_volume(tmp_path / "s")
    text = caplog.text
    assert "SMITHERSON" not in text and IDENT["PatientID"] not in text
    assert vol.metadata.get("description", "") and "SMITHERSON" not in vol.metadata.get("description", "")
    with pytest.raises(ValueError, match="patient"):
        from misen_app.model import audit

        audit.record("x", path=tmp_path / "a.jsonl", patient_id="MRN")
