"""The minimal header reader gives the same slice records as pydicom, and defers to pydicom otherwise."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.io import loader
from misen_app.io.fast_header import read_fast_header


def _both(path):
    with open(path, "rb") as fp:
        import os

        size = os.fstat(fp.fileno()).st_size
        fast = read_fast_header(fp, size)
        slow = loader._pydicom_header(fp)
    return fast, slow


def _records(path, ds, pos, head):
    offset = pos if head[:4] == b"\xe0\x7f\x10\x00" else None
    return loader._slices_from_header(str(path), ds, offset)


GROUP_KEYS = ("StudyInstanceUID", "SeriesInstanceUID", "Modality", "SeriesDescription", "SeriesNumber",
              "StudyDate", "PatientName", "PatientID", "FrameOfReferenceUID", "SOPInstanceUID")


def _assert_same(path):
    fast, (ds, pos, head) = _both(path)
    assert fast is not None, f"fast reader declined {path}"
    fhdr, fpos = fast
    assert fpos == pos
    assert _records(path, fhdr, fpos, head) == _records(path, ds, pos, head)
    for key in GROUP_KEYS:
        assert str(loader._get(fhdr, key, "")) == str(loader._get(ds, key, "")), key


def test_same_records_as_pydicom(tmp_path, dicom_factory):
    import pydicom
    from pydicom.uid import ImplicitVRLittleEndian, RLELossless

    f = dicom_factory
    th = np.radians(10.0)
    paths = f.write_series(tmp_path / "a", f.positions_along((-1.5, 2.25, -3.0), (0, 0, 1), [0, 2, 4]),
                           iop=(1, 0, 0, 0, np.cos(th), -np.sin(th)), spacing=(0.75, 0.5))
    paths += f.write_series(tmp_path / "b", f.positions_along((0, 0, 0), (0, 0, 1), [0, 2]), compress=RLELossless,
                            rows=32, cols=32)
    ds = pydicom.dcmread(paths[0])
    ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
    ds.PatientName = "Müller^Jörg"
    ds.SpecificCharacterSet = "ISO_IR 100"
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    item = Dataset()
    item.CodeValue = "123"
    inner = Dataset()
    inner.CodeMeaning = "nested"
    item.ConceptCodeSequence = Sequence([inner])
    ds.ProcedureCodeSequence = Sequence([item, item])  # a sequence before the wanted attributes
    ds["ProcedureCodeSequence"].is_undefined_length = True  # implicit VR, undefined length
    item.is_undefined_length_sequence_item = True
    ds.save_as(tmp_path / "implicit.dcm", implicit_vr=True, little_endian=True)
    paths.append(tmp_path / "implicit.dcm")
    for p in paths:
        _assert_same(p)
    fast, _ = _both(tmp_path / "implicit.dcm")
    assert fast[0]["PatientName"] == "Müller^Jörg"


def test_undefined_length_sequences_skipped(tmp_path, dicom_factory):
    import pydicom
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    f = dicom_factory
    (path,) = f.write_series(tmp_path, [np.zeros(3)])
    ds = pydicom.dcmread(path)
    item = Dataset()
    item.CodeValue = "1"
    item.ConceptCodeSequence = Sequence([Dataset()])
    ds.ProcedureCodeSequence = Sequence([item])
    ds["ProcedureCodeSequence"].is_undefined_length = True
    ds.ProcedureCodeSequence[0].is_undefined_length_sequence_item = True
    ds.ProcedureCodeSequence[0]["ConceptCodeSequence"].is_undefined_length = True
    ds.save_as(path)
    assert b"\x08\x00\x32\x10SQ\x00\x00\xff\xff\xff\xff" in path.read_bytes()  # really undefined length
    assert b"\xfe\xff\xdd\xe0" in path.read_bytes()  # sequence delimiter written
    _assert_same(path)


@pytest.mark.parametrize("case", ["enhanced", "dicomdir", "big_endian", "no_pixels", "truncated_header"])
def test_declines_or_matches(tmp_path, dicom_factory, case):
    import pydicom

    f = dicom_factory
    if case == "enhanced":
        path = f.write_enhanced(tmp_path / "e.dcm", f.positions_along((0, 0, 0), (0, 0, 1), [0, 1]))
        assert _both(path)[0] is None  # functional groups: pydicom reads it
        return
    if case == "dicomdir":
        from pydicom.fileset import FileSet

        fs = FileSet()
        for p in f.write_series(tmp_path / "s", [np.zeros(3)]):
            fs.add(pydicom.dcmread(p))
        fs.write(tmp_path / "m")
        assert _both(tmp_path / "m" / "DICOMDIR")[0] is None
        return
    (path,) = f.write_series(tmp_path, [np.zeros(3)])
    if case == "big_endian":
        ds = pydicom.dcmread(path)
        ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.2"
        pydicom.dcmwrite(path, ds, implicit_vr=False, little_endian=False, force_encoding=True)
        with open(path, "rb") as fp:
            assert read_fast_header(fp, path.stat().st_size) is None
    elif case == "no_pixels":
        ds = pydicom.dcmread(path)
        del ds.PixelData
        ds.save_as(path)
        fast, (_, pos, head) = _both(path)
        assert fast is not None and fast[1] == pos == path.stat().st_size and head == b""
    else:
        data = path.read_bytes()
        path.write_bytes(data[:300])
        with open(path, "rb") as fp:
            assert read_fast_header(fp, 300) is None


def test_ge_files_match_pydicom(shared_data):
    folder = shared_data / "dicom" / "ge_trauma_head_gantry_tilt"
    if not folder.is_dir():
        pytest.skip("GE series not present")
    for p in sorted(folder.glob("*.dcm"))[:5]:
        _assert_same(p)
