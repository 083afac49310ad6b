"""Small synthetic DICOM series written with pydicom, one per geometry case.

Slice pixel values come from a known function of the LPS position (``field``), so a correctly
reconstructed volume reproduces the function at any LPS point (a linear function exactly, because
trilinear interpolation is exact for it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
ENHANCED_CT_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"

SLOPE = 0.5
INTERCEPT = -1024.0


def linear_field(p: np.ndarray) -> np.ndarray:
    """A linear HU function of LPS mm (distinct gradient along x, y, z)."""
    p = np.atleast_2d(p)
    return 3.0 * p[:, 0] - 2.0 * p[:, 1] + 5.0 * p[:, 2] + 40.0


@dataclass
class SliceSpec:
    position: np.ndarray  # IPP, LPS mm
    instance_number: int


def slice_points(ipp, iop, spacing, rows, cols) -> np.ndarray:
    """LPS centres of all pixels of a slice, shape (rows, cols, 3)."""
    r = np.asarray(iop[:3], float)
    c = np.asarray(iop[3:], float)
    jj, ii = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return (np.asarray(ipp, float)[None, None] + ii[..., None] * spacing[1] * r
            + jj[..., None] * spacing[0] * c)


def _base_dataset(sop_class: str, series_uid: str, study_uid: str, rows: int, cols: int, **kw):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    sop = generate_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = sop
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.FrameOfReferenceUID = kw.get("for_uid") or generate_uid()
    ds.Modality = "CT"
    ds.PatientName = kw.get("patient_name", "TEST^PATIENT")
    ds.PatientID = "ID0001"
    ds.StudyDate = "20261213"
    ds.StudyTime = "120000"
    ds.StudyID = "1"
    ds.AccessionNumber = ""
    ds.SeriesDescription = kw.get("description", "test series")
    ds.SeriesNumber = kw.get("series_number", 1)
    ds.Rows = rows
    ds.Columns = cols
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1
    return ds


def write_series(outdir: Path, positions, iop=(1, 0, 0, 0, 1, 0), spacing=(1.0, 1.0), rows=12, cols=10,
                 field: Callable[[np.ndarray], np.ndarray] = linear_field, series_uid: str | None = None,
                 study_uid: str | None = None, instance_numbers=None, names=None, description="test series",
                 series_number=1, compress: str | None = None) -> list[Path]:
    """One CT file per IPP in ``positions``. Returns the file paths (in ``positions`` order)."""
    from pydicom.uid import generate_uid

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    study_uid = study_uid or generate_uid()
    paths = []
    for k, ipp in enumerate(positions):
        ds = _base_dataset(CT_IMAGE_STORAGE, series_uid, study_uid, rows, cols, description=description,
                           series_number=series_number)
        ds.ImagePositionPatient = [float(v) for v in ipp]
        ds.ImageOrientationPatient = [float(v) for v in iop]
        ds.PixelSpacing = [float(spacing[0]), float(spacing[1])]
        ds.SliceThickness = 1.0
        ds.InstanceNumber = int(instance_numbers[k]) if instance_numbers is not None else k + 1
        ds.RescaleSlope = SLOPE
        ds.RescaleIntercept = INTERCEPT
        hu = field(slice_points(ipp, iop, spacing, rows, cols).reshape(-1, 3)).reshape(rows, cols)
        stored = np.round((hu - INTERCEPT) / SLOPE).astype(np.int16)
        ds.PixelData = stored.tobytes()
        if compress is not None:
            ds.compress(compress, stored)
        name = names[k] if names is not None else f"im{k:04d}.dcm"
        path = outdir / name
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths


def write_enhanced(path: Path, positions, iop=(1, 0, 0, 0, 1, 0), spacing=(1.0, 1.0), rows=12, cols=10,
                   field=linear_field, frame_order=None) -> Path:
    """An Enhanced CT file with per-frame PlanePosition and PixelValueTransformation functional groups."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    from pydicom.uid import generate_uid

    ds = _base_dataset(ENHANCED_CT_STORAGE, generate_uid(), generate_uid(), rows, cols)
    order = list(frame_order) if frame_order is not None else list(range(len(positions)))
    ds.NumberOfFrames = len(order)
    shared = Dataset()
    pm = Dataset()
    pm.PixelSpacing = [float(spacing[0]), float(spacing[1])]
    pm.SliceThickness = 1.0
    shared.PixelMeasuresSequence = Sequence([pm])
    po = Dataset()
    po.ImageOrientationPatient = [float(v) for v in iop]
    shared.PlaneOrientationSequence = Sequence([po])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    per_frame = []
    for f, k in enumerate(order):
        ipp = positions[k]
        slope, inter = (1.0, -1000.0) if f % 2 else (SLOPE, INTERCEPT)  # per-frame rescale differs
        fg = Dataset()
        pp = Dataset()
        pp.ImagePositionPatient = [float(v) for v in ipp]
        fg.PlanePositionSequence = Sequence([pp])
        pv = Dataset()
        pv.RescaleSlope = slope
        pv.RescaleIntercept = inter
        pv.RescaleType = "HU"
        fg.PixelValueTransformationSequence = Sequence([pv])
        per_frame.append(fg)
        hu = field(slice_points(ipp, iop, spacing, rows, cols).reshape(-1, 3)).reshape(rows, cols)
        frames.append(np.round((hu - inter) / slope).astype(np.int16))
    ds.PerFrameFunctionalGroupsSequence = Sequence(per_frame)
    ds.PixelData = np.stack(frames).tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


def positions_along(origin, direction, offsets) -> list[np.ndarray]:
    o = np.asarray(origin, float)
    d = np.asarray(direction, float)
    return [o + float(t) * d for t in offsets]


def rotation(axis, angle_deg) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    th = np.radians(angle_deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


@pytest.fixture
def dicom_factory():
    """Namespace of the writers above, for the tests."""
    import types

    return types.SimpleNamespace(write_series=write_series, write_enhanced=write_enhanced,
                                 positions_along=positions_along, rotation=rotation,
                                 slice_points=slice_points, linear_field=linear_field,
                                 SLOPE=SLOPE, INTERCEPT=INTERCEPT)
