"""Write a :class:`~misen_app.core.volume.Volume` (HU) as a CT DICOM series, one file per slice.

The files are plain "CT Image Storage" objects (explicit VR little endian, uncompressed, int16 pixel
data with RescaleSlope/RescaleIntercept), with ImagePositionPatient / ImageOrientationPatient taken
from ``volume.voxel_to_lps`` (column step -> first IOP triplet, row step -> second), so any reader that
follows DICOM patient coordinates (SimpleITK, pydicom-based loaders) reconstructs the same LPS geometry.
pydicom does the encoding; only the mapping Volume -> tags is written here.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any

import numpy as np

from misen_app.pipelines.progress import CancelToken, ProgressFn, check_cancel, report

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"


class DicomWriteError(ValueError):
    """The volume cannot be written as a DICOM series (bad geometry, values out of range)."""


def write_ct_series(volume, outdir, patient_name: str = "PHANTOM^HEAD", patient_id: str = "PHANTOM0001",
                    series_description: str = "MISEN digital phantom", study_description: str = "MISEN phantom",
                    slice_thickness_mm: float | None = None, rescale_intercept: float = -1024.0,
                    rescale_slope: float = 1.0, series_number: int = 1, study_instance_uid: str | None = None,
                    series_instance_uid: str | None = None, frame_of_reference_uid: str | None = None,
                    extra_tags: dict[str, Any] | None = None, progress: ProgressFn | None = None,
                    cancel: CancelToken | None = None) -> list[Path]:
    """Write ``volume`` (HU, ``array[k, j, i]``) to ``outdir`` as ``slice_0000.dcm`` ... and return the paths.

    ``slice_thickness_mm`` defaults to the slice spacing. Values are stored as
    ``round((HU - intercept) / slope)`` in int16; values outside the int16 range raise
    :class:`DicomWriteError`. ``extra_tags`` maps pydicom keywords to values added to every slice.
    """
    import pydicom
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    m = np.asarray(volume.voxel_to_lps, dtype=float)
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    if np.any(spacing <= 0):
        raise DicomWriteError("volume has zero spacing")
    col_dir, row_dir, slice_dir = (m[:3, a] / spacing[a] for a in range(3))
    if abs(float(col_dir @ row_dir)) > 1e-4:
        raise DicomWriteError("row and column axes are not orthogonal; DICOM cannot express this")
    normal = np.cross(col_dir, row_dir)
    if abs(abs(float(normal @ slice_dir)) - 1.0) > 1e-4:
        raise DicomWriteError("slice axis is not perpendicular to the image plane (sheared volume)")
    if rescale_slope <= 0:
        raise DicomWriteError("rescale_slope must be positive")
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    arr = np.asarray(volume.array)
    n_slices, n_rows, n_cols = arr.shape
    thickness = float(slice_thickness_mm) if slice_thickness_mm else float(spacing[2])

    study_uid = study_instance_uid or generate_uid()
    series_uid = series_instance_uid or generate_uid()
    for_uid = frame_of_reference_uid or generate_uid()
    now = _dt.datetime.now()
    date, time = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    iop = [float(v) for v in (*col_dir, *row_dir)]
    paths: list[Path] = []
    for k in range(n_slices):
        check_cancel(cancel)
        hu = np.asarray(arr[k], dtype=np.float64)
        stored = np.round((hu - rescale_intercept) / rescale_slope)
        if stored.size and (stored.min() < -32768 or stored.max() > 32767):
            raise DicomWriteError(f"slice {k}: values do not fit int16 with slope {rescale_slope} "
                                  f"and intercept {rescale_intercept}")
        stored = stored.astype(np.int16)
        sop_uid = generate_uid()
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
        meta.MediaStorageSOPInstanceUID = sop_uid
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        meta.ImplementationClassUID = pydicom.uid.PYDICOM_IMPLEMENTATION_UID
        path = outdir / f"slice_{k:04d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = CT_IMAGE_STORAGE
        ds.SOPInstanceUID = sop_uid
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = for_uid
        ds.Modality = "CT"
        ds.Manufacturer = "MISEN Planner"
        ds.ManufacturerModelName = "digital phantom"
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
        ds.PatientName = patient_name
        ds.PatientID = patient_id
        ds.PatientBirthDate = ""
        ds.PatientSex = "O"
        ds.PatientPosition = "HFS"
        ds.StudyDate = ds.SeriesDate = ds.ContentDate = date
        ds.StudyTime = ds.SeriesTime = ds.ContentTime = time
        ds.AccessionNumber = ""
        ds.ReferringPhysicianName = ""
        ds.StudyID = "1"
        ds.StudyDescription = study_description
        ds.SeriesDescription = series_description
        ds.SeriesNumber = int(series_number)
        ds.InstanceNumber = k + 1
        ds.BodyPartExamined = "HEAD"
        ds.KVP = "120"
        ds.ConvolutionKernel = "STANDARD"
        ds.GantryDetectorTilt = "0"
        ipp = m[:3, :3] @ np.array([0.0, 0.0, float(k)]) + m[:3, 3]
        ds.ImagePositionPatient = [float(f"{v:.6f}") for v in ipp]
        ds.ImageOrientationPatient = [float(f"{v:.8f}") for v in iop]
        ds.SliceLocation = float(f"{float(ipp @ normal):.6f}")
        ds.PixelSpacing = [float(f"{spacing[1]:.6f}"), float(f"{spacing[0]:.6f}")]  # row, column spacing
        ds.SliceThickness = float(f"{thickness:.6f}")
        ds.SpacingBetweenSlices = float(f"{spacing[2]:.6f}")
        ds.Rows, ds.Columns = int(n_rows), int(n_cols)
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 1
        ds.RescaleIntercept = float(rescale_intercept)
        ds.RescaleSlope = float(rescale_slope)
        ds.RescaleType = "HU"
        ds.WindowCenter = 40
        ds.WindowWidth = 400
        for key, value in (extra_tags or {}).items():
            setattr(ds, key, value)
        ds.PixelData = np.ascontiguousarray(stored).tobytes()
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
        if k % 16 == 0:
            report(progress, (k + 1) / n_slices, "writing DICOM slices")
    report(progress, 1.0, "DICOM series written")
    return paths
