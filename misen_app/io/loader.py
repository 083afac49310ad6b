"""Import CT studies: DICOM folders (recursive), DICOMDIR, single and multi-frame files, and
NIfTI/NRRD/MetaImage volumes, into :class:`~misen_app.core.volume.Volume` (HU, voxel-to-LPS).

Two steps:

- :func:`scan_path` reads headers only (``stop_before_pixels``), groups files by study and series,
  splits a series with mixed image sizes/orientations into sub-stacks, sorts slices by their position
  projected on the slice normal (never by file name or InstanceNumber), and plans the geometry:
  slice spacings, gaps, duplicates, gantry tilt, the output grid (``shape``, ``voxel_to_lps``).
  Every file it cannot use is listed in ``skipped_files`` with the reason; nothing raises.
- :func:`load_volume` / :func:`load_series` read the pixels (a thread pool; uncompressed slices are
  read straight into a preallocated array, compressed ones through pydicom's pixel handlers,
  i.e. pylibjpeg / GDCM), convert to HU with RescaleSlope/Intercept, and, when the slices do not form
  a regular orthogonal grid (gantry tilt, non-uniform spacing, missing slices), resample them onto one.

Geometry (DICOM PS3.3 C.7.6.2.1.1, Image Plane Module): a pixel (i, j) of a slice
lies at ``IPP + i * dc * r + j * dr * c`` with r, c the two ImageOrientationPatient triplets and
PixelSpacing = [dr, dc]. The slice normal is ``n = r x c``; slices are ordered by ``IPP . n``.
The *stacking direction* s is the line through the slice positions. With gantry tilt s is not parallel
to n, so stacking the slices with a step along n would shear the anatomy (the error "a naive loader"
makes). The regular output grid here has its third axis along s and its first two orthogonal to s
(``e1`` = r made orthogonal to s, ``e2 = s x e1``); each output voxel is placed at its LPS position,
located in the original slices (solve ``P = IPP0 + i dc r + j dr c + t s`` for i, j, t) and
interpolated trilinearly: bilinearly in-plane and linearly between the two neighbouring slices along s.
The row spacing of the output is ``dr * (c . e2)`` so that output rows coincide with original rows:
a point on an original slice is then reproduced exactly up to the interpolation along s.

Along s the output step is the regular slice spacing (halved for tilted stacks). Output voxels up to one
step beyond the outer slices hold the edge slice's values; farther out, the stack's minimum (air).

Measured on the real GE series in ``tests/io/test_ge_gantry_tilt.py`` (18.5 deg, 4/7 mm): HU at points on
the original slices are reproduced with a median error of 0.5 HU (3 HU on points inside the head),
against a median of 61 HU and a mean of ~360 HU in the head for a shear-ignoring stack.

Bad input (issues 14 and 15): never a traceback, a hang or a plausible wrong volume. What the loader does
for each kind of damage (``misen bench fuzz-dicom`` and ``tests/io/test_dicom_fuzz.py`` mutate valid
files in these classes; ``tests/io/test_bad_input.py`` has one test per reported case):

- *Not a regular file* (FIFO, a link to /dev/zero or /dev/urandom, a socket), an empty file or one over
  ``MAX_FILE_BYTES``: listed in ``skipped_files`` by ``os.stat`` before it is opened.
- *Truncation* anywhere: a cut preamble or meta is "not a DICOM file" / "corrupt DICOM file"; a cut
  header element is pydicom's error; cut pixel data is "truncated pixel data (n of m bytes)". A file
  without preamble is parsed with pydicom's ``force`` only if it starts like an ACR-NEMA data set
  (so a 2 GiB sparse file of zeros is refused after reading 132 bytes).
- *Wrong VRs*: the fast header reader hands any wanted attribute with a non-standard VR (Rows as DS)
  to pydicom, which reads it by its VR; values that are then not numbers are refused by name.
- *Absurd sizes*: Rows/Columns 0 are skipped; more than ``MAX_SLICE_PIXELS`` (16384^2), NumberOfFrames
  beyond ``MAX_FRAMES`` or non-integer, or frames x pixels over ``MAX_FILE_PIXEL_BYTES`` are refused from
  the header before any allocation (65535x65535x1000 takes a millisecond); BitsAllocated other than
  8/16/32, BitsStored > BitsAllocated are refused. The output grid is capped (``MAX_OUTPUT_VOXELS``,
  at most 8 x the slices + 64 when resampling) and ``load_series`` checks the memory it needs
  against MemAvailable before allocating.
- *Missing tags*: no IPP/IOP: skipped as "not a slice of a 3D stack"; a missing pixel-module attribute
  (SamplesPerPixel, BitsAllocated, BitsStored, PixelRepresentation, PhotometricInterpretation) refuses
  the file (pydicom refuses it too; a default of unsigned would give 0..65535 HU); no PixelSpacing:
  1 mm assumed with a warning; RescaleSlope without RescaleIntercept (or the reverse) refuses the file;
  a slice without rescale in a series whose other slices have one is excluded by name.
- *Pixel data shorter or longer than declared* (native syntaxes): refused ("pixel data is n bytes,
  the header declares m"), one pad byte allowed; encapsulated data under a native syntax and a pixel
  element whose VR is not OB/OW are refused. Compressed data whose first fragment is not a codestream
  of its syntax is refused at the scan; one that fails to decode is left out at load with a warning
  naming the file (GDCM, which aborts the process on some corrupt JPEG 2000, runs only in a child
  process and only for syntaxes no other decoder handles).
- *Huge element lengths*: pydicom defers values over 64 KiB instead of reading them; lengths past the
  end of the file are "corrupt DICOM file"; the fast reader never reads past 8 MiB of header.
- *Deep sequences*: more than 64 levels refuse the file (fast reader); pydicom's RecursionError becomes
  "sequences nested too deep" for that file.
- *NaN/inf/absurd decimals*: IPP/IOP/PixelSpacing that are not finite numbers of the right count, or
  beyond 100 m (``MAX_COORD_MM``: 1e308, 1 km), PixelSpacing below 1 micrometre, RescaleSlope NaN/inf/0
  or beyond 1e4, RescaleIntercept NaN/inf or beyond 1e6: the file is refused, by name.
- *Repeated elements*: a wanted attribute present twice (two ImagePositionPatient) refuses the file, and
  so do elements after the pixel data (which the header scan never sees but pydicom's decoder uses).
- *Inconsistent positions within a series* (:func:`_partition_stack`): slices off the robust stack line
  (RANSAC over slice pairs, tolerance half a pixel) or detached from the stack by more than
  ``GAP_FACTOR`` regular steps and ``GAP_MIN_MM`` are excluded and named (e.g. one slice moved 500 mm
  along its normal or 100 mm sideways); a second copy of the series (the same InstanceNumbers at
  overlapping positions) or a second parallel line of 3+ slices becomes its own stack (``uid#2``).
  The remaining slices load exactly as if the excluded files were absent.

Every accepted file decodes to the HU pydicom's ``pixel_array`` with rescale gives
(``tests/io/test_decode_corpus.py``; the fuzz run checks every loaded single-frame mutant too).

Why hand-written: SimpleITK/GDCM's series reader assumes a regular stack (the first slice's orientation
and one average spacing along its normal: a tilted series comes out sheared, a series with gaps or a
change of spacing distorted; it only warns),
pydicom reads single files only, and dicom2nifti/dcm2niix write files rather than returning arrays
with per-file diagnostics. The reader here uses pydicom for parsing and decoding.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from misen_app.core.volume import Volume
from misen_app.pipelines.progress import CancelToken, ProgressFn, check_cancel, report, sub_progress

log = logging.getLogger(__name__)

#: File suffixes read with SimpleITK instead of pydicom.
SITK_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".hdr")

#: Transfer syntaxes whose pixel data can be read straight from the file (little endian, not deflated,
#: not encapsulated).
_RAW_SYNTAXES = {"1.2.840.10008.1.2", "1.2.840.10008.1.2.1"}

_PIXEL_TAGS_LE = (b"\xe0\x7f\x10\x00", b"\xe0\x7f\x08\x00", b"\xe0\x7f\x09\x00")

#: Slices closer than this along the normal (mm) are duplicates.
DUPLICATE_TOL_MM = 0.01
#: Relative and absolute tolerance for "uniform" slice spacing.
SPACING_RTOL = 0.01
SPACING_ATOL_MM = 0.01
#: Tilt below this (degrees) is treated as none.
TILT_TOL_DEG = 0.05

# Sanity limits, checked on the header before anything is allocated (see "Bad input" above).
#: Largest image read: 16384 x 16384 pixels (512 MiB as int16); a 32768x32768 or 65535x65535 header is refused.
MAX_SLICE_PIXELS = 16384 * 16384
MAX_SLICE_PIXELS_TEXT = "16384x16384 pixels"
#: Largest NumberOfFrames accepted in one file.
MAX_FRAMES = 20000
#: Largest pixel data one file may declare (frames x rows x columns x bytes).
MAX_FILE_PIXEL_BYTES = 4 << 30
#: Largest file read (a 2 GiB sparse file of zeros is refused by its header, larger ones unread).
MAX_FILE_BYTES = 8 << 30
#: |coordinate| beyond this (mm, i.e. 100 m) is not a patient position (1e308, 1 km typos).
MAX_COORD_MM = 1e5
#: Smallest pixel spacing / slice thickness accepted (mm).
MIN_SPACING_MM = 1e-3
#: |RescaleSlope| and |RescaleIntercept| beyond these are not HU (float32 would overflow to inf).
MAX_RESCALE_SLOPE = 1e4
MAX_RESCALE_INTERCEPT = 1e6
#: Largest output volume (voxels); 2^31 is 8 GiB as float32.
MAX_OUTPUT_VOXELS = 1 << 31


class LoadError(ValueError):
    """Nothing loadable at the given path, or the requested series is not there."""


# --------------------------------------------------------------------------------------------------
# scan result data
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SkippedFile:
    """A file (or frame) the scan could not use, and why. ``series_uid``: the SeriesInstanceUID its header
    names ("" none), None when its header was not read; ``not_a_file``: it was not opened (a pipe, a device,
    too large, not stat-able): a file of no series. The study index counts a skipped file against a series
    from these, without reading the header again."""

    path: str
    reason: str
    series_uid: str | None = None
    not_a_file: bool = False


@dataclass(frozen=True)
class SliceInfo:
    """One 2D image: a single-frame file or one frame of a multi-frame file. LPS mm."""

    path: str
    frame: int | None
    sop_instance_uid: str
    instance_number: int | None
    position_lps: tuple[float, float, float]
    orientation: tuple[float, float, float, float, float, float]
    pixel_spacing: tuple[float, float]  # (row spacing dr, column spacing dc), mm
    rows: int
    columns: int
    slope: float
    intercept: float
    bits_allocated: int
    bits_stored: int
    pixel_representation: int
    samples_per_pixel: int
    transfer_syntax: str
    pixel_offset: int | None  # byte offset of the (7FE0,0010) element for raw little-endian data
    slice_thickness: float | None
    number_of_frames: int = 1
    spacing_known: bool = True
    slope_present: bool = True
    intercept_present: bool = True


@dataclass
class SeriesInfo:
    """One stack of parallel images of one series, sorted along the slice normal, with its geometry plan.

    ``voxel_to_lps`` maps the output voxel index (i, j, k, 1) of the volume :func:`load_series` will
    return to LPS mm; ``shape`` is its ``(n_slices, rows, columns)``. ``resample`` says whether the
    slices are resampled (tilt, non-uniform spacing, gaps) or stacked as they are.
    """

    series_instance_uid: str
    stack_id: str
    study_instance_uid: str
    modality: str
    description: str
    series_number: int | None
    study_date: str
    study_description: str
    patient_name: str
    patient_id: str
    frame_of_reference_uid: str
    source_path: str
    slices: list[SliceInfo]
    rows: int = 0
    columns: int = 0
    pixel_spacing: tuple[float, float] = (1.0, 1.0)
    orientation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    stacking_direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    slice_positions: list[float] = field(default_factory=list)
    slice_spacings: list[float] = field(default_factory=list)
    uniform_spacing: bool = True
    gantry_tilt_deg: float = 0.0
    missing_slices: int = 0
    duplicates: list[SkippedFile] = field(default_factory=list)
    resample: bool = False
    shape: tuple[int, int, int] = (0, 0, 0)
    voxel_to_lps: np.ndarray = field(default_factory=lambda: np.eye(4))
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def n_slices(self) -> int:
        return len(self.slices)

    @property
    def output_spacing(self) -> tuple[float, float, float]:
        """Voxel size along (i, j, k) of the output volume, mm."""
        return tuple(float(v) for v in np.linalg.norm(self.voxel_to_lps[:3, :3], axis=0))  # type: ignore

    def to_dict(self) -> dict[str, Any]:
        """The ``misen info`` record (no patient name or ID)."""
        return {
            "series_instance_uid": self.series_instance_uid,
            "stack_id": self.stack_id,
            "study_instance_uid": self.study_instance_uid,
            "modality": self.modality,
            "description": self.description,
            "series_number": self.series_number,
            "study_date": self.study_date,
            "n_slices": self.n_slices,
            "rows": self.rows,
            "columns": self.columns,
            "pixel_spacing": list(self.pixel_spacing),
            "image_orientation": list(self.orientation),
            "slice_normal": list(self.normal),
            "stacking_direction": list(self.stacking_direction),
            "slice_positions": list(self.slice_positions),
            "slice_spacings": list(self.slice_spacings),
            "uniform_spacing": bool(self.uniform_spacing),
            "missing_slices": int(self.missing_slices),
            "gantry_tilt_deg": float(self.gantry_tilt_deg),
            "resampled": bool(self.resample),
            "shape": list(self.shape),
            "output_spacing": list(self.output_spacing),
            "voxel_to_lps": self.voxel_to_lps.tolist(),
            "source_path": self.source_path,
            "files": sorted({s.path for s in self.slices}),
            "warnings": list(self.warnings),
            "errors": list(self.errors),
        }


@dataclass
class ScanResult:
    """What :func:`scan_path` found: loadable stacks (largest first) and unusable files."""

    path: str
    series: list[SeriesInfo] = field(default_factory=list)
    skipped_files: list[SkippedFile] = field(default_factory=list)

    def find(self, series_uid: str | None = None) -> SeriesInfo:
        """The stack with this ``stack_id`` or SeriesInstanceUID (its largest stack), or the largest
        stack overall when ``series_uid`` is None. Raises :class:`LoadError`."""
        if not self.series:
            reasons = "; ".join(f"{Path(s.path).name}: {s.reason}" for s in self.skipped_files[:5])
            raise LoadError(f"no loadable image series in {self.path}" + (f" ({reasons})" if reasons else ""))
        if series_uid is None:
            loadable = [s for s in self.series if not s.errors]
            if not loadable:
                raise LoadError(f"no loadable image series in {self.path} ({'; '.join(self.series[0].errors)})")
            return loadable[0]
        for s in self.series:
            if s.stack_id == series_uid:
                return s
        for s in self.series:
            if s.series_instance_uid == series_uid:
                return s
        known = ", ".join(s.stack_id for s in self.series)
        raise LoadError(f"series {series_uid} not found in {self.path} (found: {known})")

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "series": [s.to_dict() for s in self.series],
            "skipped_files": [{"path": s.path, "reason": s.reason} for s in self.skipped_files],
        }


# --------------------------------------------------------------------------------------------------
# header reading
# --------------------------------------------------------------------------------------------------
def _is_sitk_path(path: Path) -> bool:
    name = path.name.lower()
    return any(name.endswith(s) for s in SITK_SUFFIXES)


def _float_list(value, n: int) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        vals = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    if len(vals) != n or not all(np.isfinite(vals)):
        return None
    return vals


def _get(ds, name, default=None):
    try:
        value = ds.get(name, default)
    except Exception:  # noqa: BLE001 - a malformed element is treated as absent
        return default
    return default if value is None or value == "" else value


def _first_item(ds, seq_name):
    seq = _get(ds, seq_name)
    if seq is None:
        return None
    try:
        return seq[0] if len(seq) else None
    except (TypeError, IndexError):
        return None


def _fg_value(frame_fg, shared_fg, seq_name: str, attr: str):
    """An attribute from a functional-group sequence: per-frame first, then shared."""
    for fg in (frame_fg, shared_fg):
        if fg is None:
            continue
        item = _first_item(fg, seq_name)
        if item is not None:
            v = _get(item, attr)
            if v is not None:
                return v
    return None


def _transfer_syntax(ds) -> str:
    """The file's transfer syntax UID; for files without one, the encoding pydicom found."""
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    if ts:
        return str(ts)
    implicit, little = getattr(ds, "original_encoding", (True, True))
    if not little:
        return "1.2.840.10008.1.2.2"
    return "1.2.840.10008.1.2" if implicit or implicit is None else "1.2.840.10008.1.2.1"


def _plausible_headerless(first: bytes) -> bool:
    """Whether a file without preamble/"DICM" may be an old ACR-NEMA style data set: it starts with an
    element of group 0000, 0002 or 0008 with a sane length. Anything else (zeros, text, random bytes)
    is refused before pydicom's forced parse, which would otherwise walk a 2 GiB file of zeros element
    by element."""
    if len(first) < 8 or not any(first):
        return False
    group, elem = int.from_bytes(first[0:2], "little"), int.from_bytes(first[2:4], "little")
    if group not in (0x0000, 0x0002, 0x0008):
        return False
    vr = first[4:6]
    if vr.isalpha() and vr.isupper():  # explicit VR
        length = int.from_bytes(first[6:8], "little") if vr not in (b"OB", b"OW", b"SQ", b"UN", b"UT") else 0
    else:
        length = int.from_bytes(first[4:8], "little")
    if group == 0x0000 and elem == 0x0000 and length != 4:
        return False
    return length < (1 << 20) or length == 0xFFFFFFFF


def _pydicom_header(fp) -> tuple[Any, int, bytes]:
    """pydicom's header parse of an open file: (dataset, position after the header, next 12 bytes).
    Values longer than 64 KiB are deferred (never read): a header claiming a 4 GB element costs nothing."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    fp.seek(0)
    start = fp.read(132)
    fp.seek(0)
    try:
        ds = pydicom.dcmread(fp, stop_before_pixels=True, defer_size=1 << 16)
    except InvalidDicomError:
        # No preamble/"DICM" (old ACR-NEMA style files): accept only if it parses as an image header.
        if not _plausible_headerless(start[:8]):
            raise InvalidDicomError("not a DICOM file") from None
        fp.seek(0)
        try:
            ds = pydicom.dcmread(fp, stop_before_pixels=True, force=True, defer_size=1 << 16)
            looks_like_image = "Rows" in ds and "Columns" in ds and ("SOPClassUID" in ds or "Modality" in ds)
        except Exception:  # noqa: BLE001 - not DICOM at all
            looks_like_image = False
        if not looks_like_image:
            raise InvalidDicomError("not a DICOM file") from None
    pos = fp.tell()
    return ds, pos, fp.read(12)


@dataclass(frozen=True)
class _PixelElement:
    """Where the pixel data element of a file is (raw little-endian syntaxes only) and its length."""

    has_pixels: bool
    offset: int | None = None  # byte offset of the (7FE0,0010) element header
    length: int | None = None  # value length (0xFFFFFFFF: encapsulated)
    problem: str | None = None


def _read_header(path: str) -> tuple[Any, _PixelElement]:
    """Header dataset and the pixel data element of a file. One open per file. Plain little-endian
    files go through :mod:`misen_app.io.fast_header`, everything else through pydicom."""
    from misen_app.io.fast_header import read_fast_header

    with open(path, "rb") as fp:
        size = os.fstat(fp.fileno()).st_size
        fast = read_fast_header(fp, size)
        if fast is not None:
            ds, pos = fast
            fp.seek(pos)
            head = fp.read(12)
        else:
            fp.seek(128)
            if fp.read(4) == b"DICM":
                # A Part 10 file must name its transfer syntax: checked on the file meta alone, before
                # pydicom parses (and guesses the encoding of) the whole data set.
                from pydicom.filereader import read_file_meta_info

                try:
                    meta = read_file_meta_info(path)
                except Exception:  # noqa: BLE001 - pydicom's full parse below names the problem
                    meta = None
                if meta is not None and not meta.get("TransferSyntaxUID"):
                    from pydicom.dataset import Dataset

                    return Dataset(), _PixelElement(True, None, None,
                                                    "file meta without a TransferSyntaxUID (corrupt header)")
            ds, pos, head = _pydicom_header(fp)
            if not getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None):
                fp.seek(128)
                if fp.read(4) == b"DICM":
                    return ds, _PixelElement(True, None, None, "file meta without a TransferSyntaxUID (corrupt header)")
        ts = _transfer_syntax(ds)
        # Deflated data sets are parsed from an inflated copy: the file position says nothing; assume pixels.
        has_pixels = len(head) >= 4 or ts == "1.2.840.10008.1.2.1.99"
        if has_pixels and ts not in _RAW_SYNTAXES and head[:4] == _PIXEL_TAGS_LE[0] and \
                head[8:12] == b"\xff\xff\xff\xff":
            fp.seek(pos + 12)
            problem = _fragment_problem(fp.read(4096), ts) or _after_pixels_problem(fp, pos + 12, size, True)
            if problem is not None:
                return ds, _PixelElement(True, None, None, problem)
    if not (has_pixels and ts in _RAW_SYNTAXES and head[:4] == _PIXEL_TAGS_LE[0]):
        return ds, _PixelElement(has_pixels)
    implicit = ts == "1.2.840.10008.1.2"
    if len(head) < (8 if implicit else 12):
        return ds, _PixelElement(True, pos, None, "truncated pixel data (element header cut)")
    if not implicit and head[4:6] not in (b"OB", b"OW"):
        return ds, _PixelElement(True, pos, None, f"pixel data element with VR {head[4:6]!r} (not OB/OW)")
    length = int.from_bytes(head[4:8] if implicit else head[8:12], "little")
    start = pos + (8 if implicit else 12)
    problem = None
    if length != 0xFFFFFFFF and start + length > size:
        problem = f"truncated pixel data ({size - start} of {length} bytes)"
    elif length != 0xFFFFFFFF:
        with open(path, "rb") as fp:
            problem = _after_pixels_problem(fp, start + length, size, False)
    return ds, _PixelElement(True, pos, length, problem)


def _after_pixels_problem(fp, at: int, size: int, encapsulated: bool) -> str | None:
    """Pixel Data is the last element of an image (only trailing padding (FFFC,FFFC) or a digital
    signature (FFFA,FFFA) may follow, PS3.5 7.1 / PS3.3 C.12.1). Attributes after it are invisible to a
    header scan that stops at the pixels but used by pydicom's decoder (NumberOfFrames, RescaleSlope
    after the pixels): such a file is refused. ``at`` is where the pixel value starts (encapsulated:
    its items are walked to the sequence delimiter) or ends."""
    if encapsulated:
        for _ in range(200_000):
            fp.seek(at)
            item = fp.read(8)
            if len(item) < 8:
                return "encapsulated pixel data without its end (truncated)"
            tag, length = item[:4], int.from_bytes(item[4:8], "little")
            at += 8
            if tag == b"\xfe\xff\xdd\xe0":
                break
            if tag != b"\xfe\xff\x00\xe0" or length == 0xFFFFFFFF:
                return "encapsulated pixel data with a malformed item"
            at += length
        else:
            return "encapsulated pixel data with too many items"
    if at >= size:
        return None
    fp.seek(at)
    head = fp.read(4)
    group = int.from_bytes(head[:2], "little") if len(head) >= 2 else 0xFFFF
    if group < 0xFFFA:
        return f"{size - at} bytes of other elements after the pixel data (malformed file)"
    return None


def _fragment_problem(data: bytes, ts: str) -> str | None:
    """A cheap check of encapsulated pixel data (PS3.5 A.4): the basic offset table item, then a first
    fragment starting the way its transfer syntax's codestream must (JPEG: SOI marker; JPEG 2000: SOC
    marker or the JP2 signature box; RLE: a 64-byte header of 1..15 segments). Garbage is refused at the
    scan, by name, instead of failing at load time inside a decoder."""
    if len(data) < 16 or data[:4] != b"\xfe\xff\x00\xe0":
        return "encapsulated pixel data without its offset table item (corrupt)"
    bot = int.from_bytes(data[4:8], "little")
    at = 8 + bot
    if len(data) < at + 12:
        return None  # a long offset table: the decoder will tell
    if data[at:at + 4] != b"\xfe\xff\x00\xe0":
        return "encapsulated pixel data without a fragment item (corrupt)"
    frag = data[at + 8:at + 8 + 16]
    family = ("JPEG 2000" if ts in _J2K_SYNTAXES else "JPEG" if ts.startswith("1.2.840.10008.1.2.4.") else
              "RLE" if ts == "1.2.840.10008.1.2.5" else None)
    if family == "JPEG 2000":
        ok = frag[:2] == b"\xff\x4f" or frag[:12] == b"\x00\x00\x00\x0cjP  \r\n\x87\n"
    elif family == "JPEG":
        ok = frag[:2] == b"\xff\xd8"
    elif family == "RLE":
        ok = len(frag) >= 4 and 1 <= int.from_bytes(frag[:4], "little") <= 15
    else:
        return None
    return None if ok else f"compressed pixel data is not a {family} codestream (garbage fragment)"


_J2K_SYNTAXES = {"1.2.840.10008.1.2.4.90", "1.2.840.10008.1.2.4.91", "1.2.840.10008.1.2.4.92",
                 "1.2.840.10008.1.2.4.93", "1.2.840.10008.1.2.4.201", "1.2.840.10008.1.2.4.202",
                 "1.2.840.10008.1.2.4.203"}


class _BadFile(ValueError):
    """A header value that makes the file unusable (the message names the attribute)."""


def _int_attr(ds, name: str, default: int | None = None, lo: int = 0, hi: int = 1 << 31) -> int | None:
    """An integer attribute, checked against [lo, hi]; ``default`` when absent. Raises _BadFile."""
    value = _get(ds, name)
    if value is None:
        return default
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise _BadFile(f"{name} is not a number ({str(value)[:40]!r})") from None
    if not np.isfinite(f) or f != int(f):
        raise _BadFile(f"{name} is not an integer ({str(value)[:40]!r})")
    if not lo <= f <= hi:
        raise _BadFile(f"{name} {int(f)} out of range ({lo}..{hi})")
    return int(f)


def _rescale_attr(ds, name: str) -> float | None:
    """RescaleSlope/RescaleIntercept: None when absent; raises _BadFile for NaN, inf or a zero slope."""
    value = _get(ds, name)
    if value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise _BadFile(f"{name} is not a number ({str(value)[:40]!r})") from None
    if not np.isfinite(f):
        raise _BadFile(f"{name} is {f} (not a finite number)")
    if name == "RescaleSlope" and f == 0:
        raise _BadFile("RescaleSlope is 0 (every pixel would have the same value)")
    if abs(f) > (MAX_RESCALE_SLOPE if name == "RescaleSlope" else MAX_RESCALE_INTERCEPT):
        raise _BadFile(f"{name} {f:g} is out of range")
    return f


def _rescale_pair(slope: float | None, inter: float | None, where: str = "") -> None:
    """RescaleSlope and RescaleIntercept come together (PS3.3 C.11.1: both Type 1 in the Modality LUT);
    one without the other is refused (pydicom would ignore the lone value, a default would guess)."""
    if (slope is None) != (inter is None):
        have, lack = ("RescaleSlope", "RescaleIntercept") if inter is None else ("RescaleIntercept", "RescaleSlope")
        raise _BadFile(f"{have} without {lack}{where}")


def _geometry_attr(ds_or_item, name: str, n: int, value=None) -> tuple[float, ...] | None:
    """A position/orientation/spacing: None when absent, raises _BadFile when present but unusable
    (wrong count, not numbers, not finite, |coordinate| beyond MAX_COORD_MM)."""
    if value is None:
        value = _get(ds_or_item, name)
    if value is None:
        return None
    vals = _float_list(value, n)
    if vals is None:
        raise _BadFile(f"{name} is not {n} finite numbers ({str(value)[:60]})")
    if max(abs(v) for v in vals) > MAX_COORD_MM:
        raise _BadFile(f"{name} {list(vals)} is out of range (more than {MAX_COORD_MM / 1000:g} m)")
    return vals


def _slices_from_header(path: str, ds, pixel) -> tuple[list[SliceInfo], list[SkippedFile]]:
    """SliceInfo records (one per frame) of an image file, or skip reasons.

    ``pixel`` is a :class:`_PixelElement` (or, for callers of the old signature, the byte offset of
    the raw pixel data element or None)."""
    try:
        return _slices_checked(path, ds, pixel if isinstance(pixel, _PixelElement) else
                               _PixelElement(True, pixel, None))
    except _BadFile as exc:
        return [], [SkippedFile(path, str(exc))]


def _slices_checked(path: str, ds, pixel: _PixelElement) -> tuple[list[SliceInfo], list[SkippedFile]]:
    ts = _transfer_syntax(ds)
    if _get(ds, "Rows") is None or _get(ds, "Columns") is None:
        return [], [SkippedFile(path, "no image size (Rows/Columns missing)")]
    rows = _int_attr(ds, "Rows", 0, 0, 65535)
    cols = _int_attr(ds, "Columns", 0, 0, 65535)
    if rows <= 0 or cols <= 0:
        return [], [SkippedFile(path, f"no image size (Rows {rows}, Columns {cols})")]
    if rows * cols > MAX_SLICE_PIXELS:
        raise _BadFile(f"image of {rows}x{cols} pixels is larger than the {MAX_SLICE_PIXELS_TEXT} "
                       "this app reads (refused before reading any pixels)")
    spp = _int_attr(ds, "SamplesPerPixel", None, 1, 4)
    if spp is not None and spp != 1:
        return [], [SkippedFile(path, f"colour image (SamplesPerPixel={spp}), not a CT/MR slice")]
    missing = [k for k in ("SamplesPerPixel", "BitsAllocated", "BitsStored", "PixelRepresentation",
                           "PhotometricInterpretation") if _get(ds, k) is None]
    if missing:
        raise _BadFile(f"required image attribute(s) missing: {', '.join(missing)}")
    photometric = str(_get(ds, "PhotometricInterpretation", "")).strip().upper()
    if photometric not in ("MONOCHROME1", "MONOCHROME2"):
        return [], [SkippedFile(path, f"PhotometricInterpretation {photometric[:20]!r}, not a grey-scale slice")]
    bits_alloc = _int_attr(ds, "BitsAllocated", 16, 1, 64)
    if bits_alloc not in (8, 16, 32):
        raise _BadFile(f"BitsAllocated {bits_alloc} not supported for CT/MR slices (8, 16 or 32)")
    bits_stored = _int_attr(ds, "BitsStored", bits_alloc, 1, 64)
    if bits_stored > bits_alloc:
        raise _BadFile(f"BitsStored {bits_stored} is more than BitsAllocated {bits_alloc}")
    pixrep = _int_attr(ds, "PixelRepresentation", 0, 0, 1)
    n_frames = _int_attr(ds, "NumberOfFrames", 1, 1, MAX_FRAMES)
    frame_bytes = rows * cols * bits_alloc // 8
    if n_frames * frame_bytes > MAX_FILE_PIXEL_BYTES:
        raise _BadFile(f"NumberOfFrames {n_frames} of {rows}x{cols} would need "
                       f"{n_frames * frame_bytes / 2**30:.1f} GiB (refused before reading any pixels)")
    if pixel.offset is not None and pixel.length is not None:
        if pixel.length == 0xFFFFFFFF:
            raise _BadFile("encapsulated (compressed) pixel data under an uncompressed transfer syntax")
        expected = n_frames * frame_bytes
        if pixel.length not in (expected, expected + 1):
            raise _BadFile(f"pixel data is {pixel.length} bytes, the header declares {expected} "
                           f"({n_frames} frame(s) of {rows}x{cols} at {bits_alloc} bits)")
    sop = str(_get(ds, "SOPInstanceUID", path))
    inst = _get(ds, "InstanceNumber")
    try:
        inst = int(inst) if inst is not None else None
    except (TypeError, ValueError, OverflowError):
        inst = None

    top_ipp = _geometry_attr(ds, "ImagePositionPatient", 3)
    top_iop = _geometry_attr(ds, "ImageOrientationPatient", 6)
    top_ps = _geometry_attr(ds, "PixelSpacing", 2)
    if top_ps is not None and (min(top_ps) < MIN_SPACING_MM or max(top_ps) > 1000):
        raise _BadFile(f"PixelSpacing {list(top_ps)} is not a size from {MIN_SPACING_MM} mm to 1 m")
    top_slope = _rescale_attr(ds, "RescaleSlope")
    top_inter = _rescale_attr(ds, "RescaleIntercept")
    if _get(ds, "PerFrameFunctionalGroupsSequence") is None:
        _rescale_pair(top_slope, top_inter)
    thick = _get(ds, "SliceThickness")
    try:
        thick = float(thick) if thick is not None else None
        if thick is not None and not np.isfinite(thick):
            thick = None
    except (TypeError, ValueError):
        thick = None

    shared = _first_item(ds, "SharedFunctionalGroupsSequence")
    per_frame = _get(ds, "PerFrameFunctionalGroupsSequence")
    out: list[SliceInfo] = []
    skipped: list[SkippedFile] = []
    common = dict(path=path, sop_instance_uid=sop, instance_number=inst, rows=rows, columns=cols,
                  bits_allocated=bits_alloc, bits_stored=bits_stored, pixel_representation=pixrep,
                  samples_per_pixel=1, transfer_syntax=ts, number_of_frames=n_frames)

    if n_frames > 1 or per_frame is not None:
        # Multi-frame (enhanced) image: geometry and rescale per frame from the functional groups
        # (PS3.3 C.7.6.16), falling back to the top level and to GridFrameOffsetVector.
        grid = _get(ds, "GridFrameOffsetVector")
        n_groups = None
        if per_frame is not None:
            try:
                n_groups = len(per_frame)
            except TypeError:
                n_groups = 0
            if n_groups != n_frames:
                raise _BadFile(f"NumberOfFrames {n_frames} but {n_groups} per-frame functional group item(s)")
        if grid is not None:
            try:
                grid = [float(v) for v in (grid if not isinstance(grid, (int, float)) else [grid])]
            except (TypeError, ValueError):
                raise _BadFile("GridFrameOffsetVector is not numbers") from None
            if len(grid) != n_frames:
                raise _BadFile(f"NumberOfFrames {n_frames} but {len(grid)} GridFrameOffsetVector value(s)")
        for f in range(n_frames):
            fg = per_frame[f] if per_frame is not None else None
            try:
                ipp = _geometry_attr(None, "ImagePositionPatient", 3,
                                     _fg_value(fg, shared, "PlanePositionSequence", "ImagePositionPatient"))
                iop = _geometry_attr(None, "ImageOrientationPatient", 6,
                                     _fg_value(fg, shared, "PlaneOrientationSequence", "ImageOrientationPatient"))
                ps = _geometry_attr(None, "PixelSpacing", 2,
                                    _fg_value(fg, shared, "PixelMeasuresSequence", "PixelSpacing"))
                if ps is not None and (min(ps) < MIN_SPACING_MM or max(ps) > 1000):
                    raise _BadFile(f"PixelSpacing {list(ps)} is not a size from {MIN_SPACING_MM} mm to 1 m")
                slope = _fg_value(fg, shared, "PixelValueTransformationSequence", "RescaleSlope")
                inter = _fg_value(fg, shared, "PixelValueTransformationSequence", "RescaleIntercept")
                slope = _rescale_attr({"RescaleSlope": slope}, "RescaleSlope") if slope is not None else top_slope
                inter = _rescale_attr({"RescaleIntercept": inter}, "RescaleIntercept") if inter is not None \
                    else top_inter
                _rescale_pair(slope, inter, " (functional groups)")
            except _BadFile as exc:
                skipped.append(SkippedFile(f"{path}#frame{f}", str(exc)))
                continue
            th = _fg_value(fg, shared, "PixelMeasuresSequence", "SliceThickness")
            iop = iop or top_iop
            ps = ps or top_ps
            if ipp is None and top_ipp is not None and iop is not None and grid is not None:
                n = np.cross(iop[:3], iop[3:])
                ipp = tuple(float(v) for v in np.asarray(top_ipp) + float(grid[f]) * n)
            if ipp is None or iop is None:
                skipped.append(SkippedFile(f"{path}#frame{f}", "frame without ImagePositionPatient/"
                                           "ImageOrientationPatient (not part of a 3D stack)"))
                continue
            try:
                th = float(th) if th is not None else thick
            except (TypeError, ValueError):
                th = thick
            out.append(SliceInfo(frame=f, position_lps=ipp, orientation=iop,
                                 pixel_spacing=ps or (1.0, 1.0), spacing_known=ps is not None,
                                 slope=1.0 if slope is None else slope,
                                 intercept=0.0 if inter is None else inter,
                                 slope_present=slope is not None, intercept_present=inter is not None,
                                 pixel_offset=None, slice_thickness=th, **common))
        return out, skipped

    if top_ipp is None or top_iop is None:
        return [], [SkippedFile(path, "no ImagePositionPatient/ImageOrientationPatient "
                                      "(not a slice of a 3D stack, e.g. a localizer or screenshot)")]
    if top_ps is None:
        try:
            top_ps = _geometry_attr(ds, "ImagerPixelSpacing", 2)
        except _BadFile:
            top_ps = None
        if top_ps is not None and (min(top_ps) < MIN_SPACING_MM or max(top_ps) > 1000):
            top_ps = None
    # The raw fast path reads only what it can read exactly like pydicom: a monochrome single frame of
    # 8/16/32 bits whose element length matches the header; anything else is decoded by pydicom.
    raw_ok = pixel.offset is not None and pixel.length is not None and pixel.length != 0xFFFFFFFF
    return [SliceInfo(frame=None, position_lps=top_ipp, orientation=top_iop,
                      pixel_spacing=top_ps or (1.0, 1.0), spacing_known=top_ps is not None,
                      slope=1.0 if top_slope is None else top_slope,
                      intercept=0.0 if top_inter is None else top_inter,
                      slope_present=top_slope is not None, intercept_present=top_inter is not None,
                      pixel_offset=pixel.offset if raw_ok else None, slice_thickness=thick, **common)], skipped


@dataclass
class _FileScan:
    path: str
    ds: Any = None
    slices: list[SliceInfo] = field(default_factory=list)
    skipped: list[SkippedFile] = field(default_factory=list)
    ignore: bool = False


def _regular_file_problem(path: str) -> str | None:
    """Why ``path`` is not read (FIFO, device, socket, empty, too large), or None for a regular file."""
    import stat

    try:
        st = os.stat(path)  # follows links: a link to /dev/zero is a character device
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    if stat.S_ISFIFO(st.st_mode):
        return "not a regular file (named pipe); not read"
    if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode):
        return "not a regular file (device); not read"
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file; not read"
    if st.st_size == 0:
        return "empty file"
    if st.st_size > MAX_FILE_BYTES:
        return f"file of {st.st_size / 2**30:.1f} GiB is larger than the {MAX_FILE_BYTES / 2**30:g} GiB read"
    return None


def _scan_file(path: str) -> _FileScan:
    """What one file holds: its slices, or why (each part of) it was skipped, naming the series its header
    names when the header was read (:class:`SkippedFile`)."""
    res = _scan_one_file(path)
    if res.ds is not None and res.skipped:
        try:
            uid = str(_get(res.ds, "SeriesInstanceUID", "") or "")
        except Exception:  # noqa: BLE001 - a UID that cannot be read: the file counts by its folder
            uid = None
        res.skipped = [s if s.series_uid is not None else replace(s, series_uid=uid) for s in res.skipped]
    return res


def _scan_one_file(path: str) -> _FileScan:
    from pydicom.errors import InvalidDicomError

    from misen_app.io.fast_header import MalformedHeader

    res = _FileScan(path)
    problem = _regular_file_problem(path)
    if problem is not None:
        res.skipped.append(SkippedFile(path, problem, not_a_file=problem != "empty file"))
        return res
    try:
        with _quiet_pydicom():
            ds, pixel = _read_header(path)
    except InvalidDicomError:
        res.skipped.append(SkippedFile(path, "not a DICOM file"))
        return res
    except MalformedHeader as exc:
        res.skipped.append(SkippedFile(path, f"malformed DICOM header ({exc})"))
        return res
    except RecursionError:
        res.skipped.append(SkippedFile(path, "corrupt DICOM file (sequences nested too deep)"))
        return res
    except Exception as exc:  # noqa: BLE001 - any parse failure is reported, never raised
        res.skipped.append(SkippedFile(path, f"corrupt DICOM file ({type(exc).__name__}: {str(exc)[:200]})"))
        return res
    if _get(ds, "DirectoryRecordSequence") is not None:
        res.ignore = True  # a DICOMDIR index found in a folder: its images are scanned directly
        return res
    res.ds = ds
    if not pixel.has_pixels:
        modality = _get(ds, "Modality", "?")
        res.skipped.append(SkippedFile(path, f"no pixel data (modality {modality})"))
        return res
    if pixel.problem is not None:
        res.skipped.append(SkippedFile(path, pixel.problem))
        return res
    try:
        with _quiet_pydicom():
            res.slices, skipped = _slices_from_header(path, ds, pixel)
        res.skipped.extend(skipped)
    except RecursionError:
        res.skipped.append(SkippedFile(path, "corrupt DICOM file (sequences nested too deep)"))
    except Exception as exc:  # noqa: BLE001
        res.skipped.append(SkippedFile(path, f"malformed image header ({type(exc).__name__}: {str(exc)[:200]})"))
    return res


_PYDICOM_QUIET = False


def _quiet_pydicom():
    """Silence pydicom's own warnings (invalid DS values, excess pixel bytes, ...) once per process:
    the loader reports every problem itself, once, by file, in ``skipped_files`` or the series warnings.
    (A process-wide filter rather than ``warnings.catch_warnings``, which is not thread-safe.)"""
    global _PYDICOM_QUIET
    if not _PYDICOM_QUIET:
        import warnings

        warnings.filterwarnings("ignore", module=r"pydicom(\..*)?$")
        logging.getLogger("pydicom").setLevel(logging.CRITICAL)  # decoders log failures with tracebacks
        _PYDICOM_QUIET = True
    return contextlib.nullcontext()


def _dicomdir_files(path: Path) -> tuple[list[str], list[SkippedFile]]:
    """Image files referenced by a DICOMDIR (PS3.10 file-set), and the missing or refused ones.

    A reference that leaves the DICOMDIR's folder (``..``, an absolute path, a link out) is refused. A
    DICOMDIR that does not parse to its end (truncated) raises: the caller then scans its folder."""
    import pydicom

    with _quiet_pydicom():
        ds = pydicom.dcmread(str(path))
    size = path.stat().st_size
    records = _get(ds, "DirectoryRecordSequence", []) or []
    # A cut DICOMDIR parses without error up to the cut: every record offset it declares (PS3.10 8.5:
    # next record, lower-level entity, last root record) must lie inside the file.
    offsets = [_get(ds, "OffsetOfTheFirstDirectoryRecordOfTheRootDirectoryEntity"),
               _get(ds, "OffsetOfTheLastDirectoryRecordOfTheRootDirectoryEntity")]
    for rec in records:
        offsets += [_get(rec, "OffsetOfTheNextDirectoryRecord"),
                    _get(rec, "OffsetOfReferencedLowerLevelDirectoryEntity")]
    beyond = [int(o) for o in offsets if isinstance(o, int) and int(o) >= size]
    if beyond:
        raise ValueError(f"truncated DICOMDIR (records declared up to byte {max(beyond)} of a {size}-byte file)")
    root = path.parent.resolve()
    files: list[str] = []
    missing: list[SkippedFile] = []
    for rec in records:
        ref = _get(rec, "ReferencedFileID")
        if ref is None:
            continue
        parts = [ref] if isinstance(ref, str) else [str(p) for p in ref]
        parts = [p.replace("\\", "/") for p in parts]
        f = root.joinpath(*parts)
        if any(p in ("..", "") or p.startswith("/") for part in parts for p in part.split("/")) or \
                not _inside(f, root):
            missing.append(SkippedFile(str(f), "DICOMDIR reference outside the DICOMDIR's folder; refused"))
            continue
        if not f.is_file():
            # File IDs are upper case on ISO 9660 media; try a case-insensitive match.
            alt = _case_insensitive(root, parts)
            if alt is None:
                missing.append(SkippedFile(str(f), "referenced by DICOMDIR but missing"))
                continue
            f = alt
        if not _inside(f, root):
            missing.append(SkippedFile(str(f), "DICOMDIR reference outside the DICOMDIR's folder; refused"))
            continue
        files.append(str(f))
    return files, missing


def _inside(f: Path, root: Path) -> bool:
    try:
        f.resolve().relative_to(root)
        return True
    except (ValueError, OSError, RuntimeError):
        return False


def _case_insensitive(root: Path, parts: list[str]) -> Path | None:
    cur = root
    for p in parts:
        try:
            match = [c for c in cur.iterdir() if c.name.lower() == p.lower()]
        except OSError:
            return None
        if not match:
            return None
        cur = match[0]
    return cur if cur.is_file() else None


def _list_files(path: Path) -> list[str]:
    out = []
    for dirpath, dirnames, filenames in os.walk(path):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if name.startswith("."):
                continue
            out.append(os.path.join(dirpath, name))
    return out


def _is_dicomdir(path: Path) -> bool:
    if path.name.upper() == "DICOMDIR":
        return True
    return False


# --------------------------------------------------------------------------------------------------
# grouping and geometry
# --------------------------------------------------------------------------------------------------
def _same_stack(a: SliceInfo, b: SliceInfo) -> bool:
    """Same image size, orientation (within 1e-3 per direction cosine) and pixel spacing (within 1e-3 mm)."""
    return (a.rows == b.rows and a.columns == b.columns
            and max(abs(x - y) for x, y in zip(a.orientation, b.orientation)) < 1e-3
            and max(abs(x - y) for x, y in zip(a.pixel_spacing, b.pixel_spacing)) < 1e-3)


def _split_stacks(slices: list[SliceInfo]) -> list[list[SliceInfo]]:
    """Slices of one series grouped into stacks of parallel, equal-size images; largest first."""
    stacks: list[list[SliceInfo]] = []
    for sl in slices:
        for st in stacks:
            if _same_stack(st[0], sl):
                st.append(sl)
                break
        else:
            stacks.append([sl])
    return sorted(stacks, key=len, reverse=True)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def _regular_step(steps: np.ndarray) -> float:
    """The regular slice step of a stack: the median of the steps that are not gaps or outliers."""
    med = float(np.median(steps))
    ok = steps[(steps >= 0.5 * med) & (steps <= 1.5 * med)]
    return float(np.median(ok)) if ok.size else med


def _count_missing(steps: np.ndarray) -> int:
    """Slices missing in gaps: a step more than 1.5x the typical step of its neighbours (up to 3 each
    side) stands for ``round(step / local) - 1`` missing slices. A change of slice spacing is not a gap."""
    missing = 0
    for k, st in enumerate(steps):
        nb = np.concatenate([steps[max(0, k - 3):k], steps[k + 1:k + 4]])
        if nb.size == 0:
            continue
        local = float(np.median(nb))
        if local > 0 and st > 1.5 * local:
            missing += max(0, int(round(st / local)) - 1)
    return missing


#: A stack is cut where consecutive slices are farther apart than both of these (times the regular step / mm).
GAP_FACTOR = 10.0
GAP_MIN_MM = 30.0
#: A part of a series split off (second copy, detached run of slices) is kept as a stack from this size on;
#: smaller parts are excluded and named as outlier slices.
MIN_SPLIT_STACK = 3


def _where(sl: SliceInfo) -> str:
    return sl.path + (f"#frame{sl.frame}" if sl.frame is not None else "")


def _line_tolerance(slices: list[SliceInfo]) -> float:
    """Largest in-plane distance (mm) of a slice position from the stack line still taken as on it:
    half a pixel, at least 0.2 mm (positions are written with ~0.01 mm precision)."""
    return max(0.2, 0.5 * min(slices[0].pixel_spacing))


def _frame_axes(sl: SliceInfo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r = _unit(np.asarray(sl.orientation[:3], float))
    c = _unit(np.asarray(sl.orientation[3:], float))
    return r, c, _unit(np.cross(r, c))


def _fit_line(d: np.ndarray, u: np.ndarray, tol: float) -> np.ndarray:
    """Inlier mask of the best stack line ``u = a + b d`` through slice positions (``d`` along the
    normal, ``u`` the two in-plane coordinates), found by RANSAC over pairs of slices (all pairs up to
    64 slices, else 512 random and spread pairs; ``|b| <= 1``, i.e. tilt up to 45 deg) and refined by
    least squares on the inliers. Most inliers wins, then the smaller residual sum."""
    m = len(d)
    if m <= 2:
        if m == 2 and abs(d[1] - d[0]) > DUPLICATE_TOL_MM and \
                np.linalg.norm(u[1] - u[0]) <= abs(d[1] - d[0]) + tol:
            return np.ones(m, bool)
        if m == 2 and np.linalg.norm(u[1] - u[0]) <= tol:
            return np.ones(m, bool)
        mask = np.zeros(m, bool)
        mask[0] = True
        return mask
    if m <= 64:
        pi, pj = np.triu_indices(m, 1)
    else:
        rng = np.random.default_rng(0)
        order = np.argsort(d, kind="stable")
        half = m // 2
        spread = (order[:half], order[half:2 * half])  # pairs half a stack apart: accurate slopes
        pi = np.concatenate([spread[0][:256], rng.integers(0, m, 512)])
        pj = np.concatenate([spread[1][:256], rng.integers(0, m, 512)])
    dd = d[pj] - d[pi]
    ok = np.abs(dd) > DUPLICATE_TOL_MM
    b = np.zeros((len(pi), 2))
    b[ok] = (u[pj][ok] - u[pi][ok]) / dd[ok, None]
    ok &= np.linalg.norm(b, axis=1) <= 1.0
    if not ok.any():
        # All slices at one height (or side by side): the largest group at one in-plane place.
        near = np.linalg.norm(u[:, None, :] - u[None, :, :], axis=2) <= tol
        return near[int(np.argmax(near.sum(axis=1)))]
    pi, b = pi[ok], b[ok]
    a = u[pi] - b * d[pi, None]
    best_mask, best_score = None, None
    for start in range(0, len(pi), 256):  # chunks bound memory: 256 x m x 2
        sl = slice(start, start + 256)
        res = np.linalg.norm(u[None, :, :] - a[sl, None, :] - b[sl, None, :] * d[None, :, None], axis=2)
        count = (res <= tol).sum(axis=1)
        cost = np.minimum(res, tol).sum(axis=1)
        k = int(np.lexsort((cost, -count))[0])
        score = (int(count[k]), -float(cost[k]))
        if best_score is None or score > best_score:
            best_score, best_mask = score, res[k] <= tol
    mask = best_mask
    # Refine on the inliers (least squares), then re-select.
    if len(np.unique(np.round(d[mask], 3))) >= 2:
        A = np.stack([np.ones(int(mask.sum())), d[mask]], axis=1)
        coef = np.linalg.lstsq(A, u[mask], rcond=None)[0]
        if np.linalg.norm(coef[1]) <= 1.0:
            res = np.linalg.norm(u - coef[0] - np.outer(d, coef[1]), axis=1)
            refined = res <= tol
            if refined.sum() >= mask.sum():
                mask = refined
    return mask


def _split_copies(slices: list[SliceInfo], d: np.ndarray, u: np.ndarray, tol: float) -> list[list[int]] | None:
    """Indices of the copies in a series holding the same slices (InstanceNumbers) more than once at
    different, overlapping positions (a second copy of the series shifted under the same UID), or None."""
    from collections import Counter, defaultdict

    inst = [s.instance_number for s in slices]
    if any(v is None for v in inst):
        return None
    cnt = Counter(inst)
    m = max(cnt.values())
    if m < 2 or m > 8 or len(cnt) < MIN_SPLIT_STACK:
        return None
    if sum(1 for v in cnt.values() if v == m) < 0.8 * len(cnt):
        return None
    members: dict[int, list[int]] = defaultdict(list)
    for k, v in enumerate(inst):
        members[v].append(k)
    differ = 0
    copies: list[list[int]] = [[] for _ in range(m)]
    for v, ks in members.items():
        ks.sort(key=lambda k: (round(float(d[k]), 3), round(float(u[k, 0]), 3), round(float(u[k, 1]), 3),
                               slices[k].path))
        pts = np.column_stack([d[ks], u[ks]])
        if len(ks) > 1 and np.max(np.linalg.norm(pts[1:] - pts[0], axis=1)) > tol:
            differ += 1
        for rank, k in enumerate(ks):
            copies[rank].append(k)
    if differ < 0.8 * len(members):
        return None  # the same images at the same places: plain duplicates
    # Copies one after the other along the stack are one acquisition with restarting numbers: no split.
    ranges = sorted((float(d[c].min()), float(d[c].max())) for c in copies)
    steps = np.diff(np.sort(d))
    step = _regular_step(steps[steps > DUPLICATE_TOL_MM]) if np.any(steps > DUPLICATE_TOL_MM) else 0.0
    overlap = any(ranges[i + 1][0] < ranges[i][1] - 0.5 * step for i in range(len(ranges) - 1))
    same_line = True
    for c in copies:
        if not _fit_line(d[c], u[c], tol).all():
            same_line = False
    if not overlap and same_line:
        return None
    return [c for c in copies if c]


def _partition_stack(slices: list[SliceInfo]) -> tuple[list[list[SliceInfo]], list[SkippedFile], list[str]]:
    """Split one stack of parallel equal-size images into sound stacks and outlier slices.

    Steps (each part named in the notes, each outlier in the skipped list with its reason):
    rescale consistency (slices lacking a RescaleIntercept/Slope that the others have are excluded),
    copies (:func:`_split_copies`), then repeatedly the best stack line (:func:`_fit_line`): slices
    off every line are excluded; then each line is cut at gaps larger than ``GAP_FACTOR`` regular steps
    and ``GAP_MIN_MM``. Parts of at least ``MIN_SPLIT_STACK`` slices become stacks, smaller ones outliers.
    Returns (stacks, largest first; excluded slices; notes for the series warnings)."""
    skipped: list[SkippedFile] = []
    notes: list[str] = []
    for attr, name, default in (("intercept_present", "RescaleIntercept", 0), ("slope_present", "RescaleSlope", 1)):
        have = [getattr(s, attr) for s in slices]
        if any(have) and not all(have):
            for s in slices:
                if not getattr(s, attr):
                    skipped.append(SkippedFile(_where(s), f"no {name} while the other slices of the series have "
                                                          f"one (a default of {default} would be wrong); excluded"))
            slices = [s for s in slices if getattr(s, attr)]
            notes.append(f"{len(have) - len(slices)} slice(s) without {name} excluded (the others have one)")
    if len(slices) < 2:
        return [slices] if slices else [], skipped, notes
    r, c, n = _frame_axes(slices[0])
    pos = np.array([s.position_lps for s in slices], float)
    d = pos @ n
    u = np.stack([pos @ r, pos @ c], axis=1)
    tol = _line_tolerance(slices)

    groups: list[list[int]]
    copies = _split_copies(slices, d, u, tol)
    if copies is not None:
        groups = copies
        notes.append(f"series holds {len(copies)} copies of its slices (each InstanceNumber {len(copies)} times, "
                     "at different positions): split into separate stacks")
    else:
        groups = [list(range(len(slices)))]

    lines: list[list[int]] = []
    outliers: dict[int, str] = {}
    for g in groups:
        remaining = np.array(g, int)
        first = True
        while remaining.size:
            mask = _fit_line(d[remaining], u[remaining], tol)
            inl = remaining[mask]
            if first and len(inl) == 1 and remaining.size > 1:
                lines.append(list(remaining))  # no two slices form a stack: _plan_geometry says why
                remaining = remaining[:0]
                break
            if first or len(inl) >= MIN_SPLIT_STACK:
                lines.append(list(inl))
                remaining = remaining[~mask]
                first = False
                continue
            break
        if remaining.size and lines:
            main = lines[-1] if len(lines) == 1 else max(lines, key=len)
            A = np.stack([np.ones(len(main)), d[main]], axis=1)
            coef = np.linalg.lstsq(A, u[main], rcond=None)[0] if len(main) >= 2 else np.array([u[main[0]], [0, 0]])
            for k in remaining:
                off = float(np.linalg.norm(u[k] - coef[0] - coef[1] * d[k]))
                outliers[int(k)] = (f"position {off:.1f} mm off the line of the other slices' positions; "
                                    "excluded (it would distort the whole stack)")

    parts: list[list[int]] = []
    for line in lines:
        order = sorted(line, key=lambda k: d[k])
        dd = d[order]
        steps = np.diff(dd)
        real = steps[steps > DUPLICATE_TOL_MM]
        if real.size == 0:
            parts.append(order)
            continue
        reg = _regular_step(real)
        cut = max(GAP_FACTOR * reg, GAP_MIN_MM)
        pieces, cur = [], [order[0]]
        for k, st in zip(order[1:], steps):
            if st > cut:
                pieces.append(cur)
                cur = []
            cur.append(k)
        pieces.append(cur)
        if len(pieces) == 1:
            parts.append(order)
            continue
        biggest = max(pieces, key=len)
        lo, hi = float(d[biggest[0]]), float(d[biggest[-1]])
        for piece in pieces:
            if piece is biggest or len(piece) >= MIN_SPLIT_STACK:
                parts.append(piece)
                if piece is not biggest:
                    notes.append(f"{len(piece)} slice(s) {min(abs(d[piece[0]] - hi), abs(d[piece[-1]] - lo)):.0f} mm "
                                 "away from the rest along the normal: a separate stack")
            else:
                for k in piece:
                    far = min(abs(float(d[k]) - hi), abs(float(d[k]) - lo))
                    outliers[int(k)] = (f"position {far:.0f} mm from the other slices along the slice normal "
                                        f"(regular step {reg:.3g} mm); excluded")
    if outliers:
        notes.append(f"{len(outliers)} slice(s) with an inconsistent ImagePositionPatient excluded: "
                     + ", ".join(Path(slices[k].path).name for k in sorted(outliers)[:6])
                     + (" ..." if len(outliers) > 6 else ""))
        skipped.extend(SkippedFile(_where(slices[k]), why) for k, why in sorted(outliers.items()))
    if len(parts) > 1:
        notes.append(f"slice positions form {len(parts)} separate stacks (sizes "
                     f"{', '.join(str(len(p)) for p in sorted(parts, key=len, reverse=True))})")
    parts.sort(key=len, reverse=True)
    return [[slices[k] for k in p] for p in parts], skipped, notes


def _plan_geometry(info: SeriesInfo) -> None:
    """Sort, de-duplicate and check the slices of ``info``; set its output grid (in place)."""
    s0 = info.slices[0]
    r_raw, c_raw = np.asarray(s0.orientation[:3], float), np.asarray(s0.orientation[3:], float)
    if min(np.linalg.norm(r_raw), np.linalg.norm(c_raw)) < 0.5 or \
            np.linalg.norm(np.cross(_unit(r_raw), _unit(c_raw))) < 0.5:
        raise ValueError(f"degenerate ImageOrientationPatient {list(s0.orientation)}")
    r, c = _unit(r_raw), _unit(c_raw)
    n = _unit(np.cross(r, c))
    dr, dc = (float(v) for v in s0.pixel_spacing)
    if dr <= 0 or dc <= 0:
        raise ValueError(f"non-positive PixelSpacing {list(s0.pixel_spacing)}")
    info.rows, info.columns = s0.rows, s0.columns
    info.pixel_spacing = (dr, dc)
    info.orientation = tuple(float(v) for v in s0.orientation)
    info.normal = tuple(float(v) for v in n)

    if not s0.spacing_known:
        info.warnings.append("no PixelSpacing in the files: 1 mm pixels assumed (distances are not reliable)")
    if abs(float(np.dot(r, c))) > 1e-3:
        info.warnings.append(f"ImageOrientationPatient axes are not orthogonal (r.c = {np.dot(r, c):.4f})")

    # Sort by position along the normal; ties by InstanceNumber, then file name.
    pos = np.array([s.position_lps for s in info.slices], float)
    d = pos @ n
    order = sorted(range(len(info.slices)), key=lambda k: (d[k], info.slices[k].instance_number or 0,
                                                           info.slices[k].path, info.slices[k].frame or 0))
    slices = [info.slices[k] for k in order]
    pos = pos[order]
    d = d[order]

    # Duplicates: same position (and same in-plane offset) as the previous kept slice.
    keep = [0]
    for k in range(1, len(slices)):
        if abs(d[k] - d[keep[-1]]) < DUPLICATE_TOL_MM:
            # (in-plane shifts beyond half a pixel were split off by _partition_stack, unless no two
            # slices of the stack form a line at all: images side by side)
            shift = float(np.linalg.norm(pos[k] - pos[keep[-1]]))
            if shift > 2 * _line_tolerance(slices):
                raise ValueError(f"slice positions do not form a stack: images at the same height are shifted "
                                 f"{shift:.1f} mm within the image plane")
            first = slices[keep[-1]]
            same = "same SOPInstanceUID" if slices[k].sop_instance_uid == first.sop_instance_uid else \
                "different image at the same position"
            ref = Path(first.path).name + (f"#frame{first.frame}" if first.frame is not None else "")
            where = slices[k].path + (f"#frame{slices[k].frame}" if slices[k].frame is not None else "")
            info.duplicates.append(SkippedFile(where, f"duplicate slice at {d[k]:.2f} mm along the normal "
                                                      f"({same} as {ref}); kept the first"))
        else:
            keep.append(k)
    if info.duplicates:
        info.warnings.append(f"{len(info.duplicates)} duplicate slice(s) at the same position ignored")
    slices = [slices[k] for k in keep]
    pos = pos[keep]
    d = d[keep]
    info.slices = slices
    info.slice_positions = [float(v) for v in d]
    nk = len(slices)

    if nk == 1:
        step = float(slices[0].slice_thickness or 1.0)
        if not MIN_SPACING_MM <= step <= 1000:
            step = 1.0
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r * dc, c * dr, n * step, pos[0]
        info.voxel_to_lps = m
        info.shape = (1, s0.rows, s0.columns)
        info.stacking_direction = info.normal
        info.warnings.append(f"single slice: slice spacing set to {step:g} mm (SliceThickness)")
        return

    # Stacking direction: the line through the slice positions (first to last), pointing along +n.
    s = _unit(pos[-1] - pos[0])
    if float(np.dot(s, n)) < 0:
        s = -s
    info.stacking_direction = tuple(float(v) for v in s)
    t = (pos - pos[0]) @ s  # slice positions along s, increasing
    resid = np.linalg.norm((pos - pos[0]) - np.outer(t, s), axis=1)
    if resid.max() > 0.05:
        info.warnings.append(f"slice positions are not on one line (max deviation {resid.max():.2f} mm); "
                             "positions projected on the stacking direction")
    cos_tilt = float(np.clip(np.dot(s, n), -1.0, 1.0))
    tilt = float(np.degrees(np.arccos(cos_tilt)))
    if tilt > 45.0:
        raise ValueError(f"slice positions do not form a stack: they move {tilt:.0f} deg away from the slice "
                         "normal (images side by side, not one above the other)")
    info.gantry_tilt_deg = tilt if tilt > TILT_TOL_DEG else 0.0

    steps = np.diff(d)
    info.slice_spacings = [float(v) for v in steps]
    reg = _regular_step(steps)
    uniform = bool(np.all(np.abs(steps - reg) <= SPACING_ATOL_MM + SPACING_RTOL * reg))
    info.uniform_spacing = uniform
    if not uniform:
        info.missing_slices = _count_missing(steps)
        distinct = sorted({round(float(v), 2) for v in steps})
        shown = ", ".join(f"{v:g}" for v in distinct[:6]) + (", ..." if len(distinct) > 6 else "")
        msg = f"non-uniform slice spacing ({shown} mm along the normal)"
        if info.missing_slices:
            msg += f"; about {info.missing_slices} missing slice(s)"
        info.warnings.append(msg)
    if info.gantry_tilt_deg:
        info.warnings.append(f"gantry tilt {info.gantry_tilt_deg:.2f} deg (slice normal not parallel to the "
                             "stacking direction)")

    if not info.gantry_tilt_deg and uniform:
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r * dc, c * dr, n * reg, pos[0]
        info.voxel_to_lps = m
        info.shape = (nk, s0.rows, s0.columns)
        info.resample = False
        _check_output_size(info)
        return

    # Output grid: third axis along s, first two orthogonal to s (see the module docstring).
    e1 = _unit(r - np.dot(r, s) * s)
    e2 = _unit(np.cross(s, e1))
    # The regular step measured along s; halved for tilted stacks, whose original slices cut the output
    # slices obliquely: a point on an original slice is then at most a quarter step from an output
    # sample, which halves the error of interpolating twice (measured on the GE tilt series: median
    # error in the head 6.9 HU with the full step, 3.6 HU with half).
    step_s = reg / cos_tilt / (2.0 if info.gantry_tilt_deg else 1.0)
    d1 = dc
    d2 = dr * abs(float(np.dot(c, e2))) or dr
    basis = np.stack([e1, e2, s], axis=1)
    corners = np.array([i * dc * r + j * dr * c + tt * s for i in (0, s0.columns - 1)
                        for j in (0, s0.rows - 1) for tt in (t[0], t[-1])])
    proj = corners @ basis  # coordinates along e1, e2, s relative to IPP0
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    steps3 = np.array([d1, d2, step_s])
    dims = np.ceil((hi - lo) / steps3 - 1e-6).astype(int) + 1  # cover the whole slab
    m = np.eye(4)
    m[:3, :3] = basis * steps3
    m[:3, 3] = pos[0] + basis @ lo
    info.voxel_to_lps = m
    info.shape = (int(dims[2]), int(dims[1]), int(dims[0]))
    info.resample = True
    _check_output_size(info)
    why = []
    if info.gantry_tilt_deg:
        why.append(f"gantry tilt {info.gantry_tilt_deg:.2f} deg")
    if not uniform:
        why.append("non-uniform slice spacing")
    info.warnings.append(f"resampled onto an orthogonal grid along the stacking direction ({' and '.join(why)}): "
                         f"{info.shape[0]} slices of {step_s:.3g} mm; each voxel at its true LPS position")


def _check_output_size(info: SeriesInfo) -> None:
    """Refuse an output grid larger than MAX_OUTPUT_VOXELS or far more slices than the files hold
    (positions that survived the outlier checks but still spread the stack absurdly)."""
    nvox = int(np.prod(np.asarray(info.shape, dtype=np.int64)))
    if nvox > MAX_OUTPUT_VOXELS:
        raise ValueError(f"output grid {tuple(info.shape)} ({nvox * 4 / 2**30:.1f} GiB as float32) is larger than "
                         f"{MAX_OUTPUT_VOXELS} voxels")
    if info.resample and info.shape[0] > 8 * len(info.slices) + 64:
        raise ValueError(f"resampling {len(info.slices)} slices would build {info.shape[0]} output slices: the "
                         "slice positions are too far apart for one stack")


def _group(file_scans: Iterable[_FileScan], root: str) -> tuple[list[SeriesInfo], list[SkippedFile]]:
    groups: dict[tuple[str, str], list[tuple[_FileScan, SliceInfo]]] = {}
    skipped: list[SkippedFile] = []
    for fs in file_scans:
        skipped.extend(fs.skipped)
        for sl in fs.slices:
            ds = fs.ds
            key = (str(_get(ds, "StudyInstanceUID", "")), str(_get(ds, "SeriesInstanceUID", "") or fs.path))
            groups.setdefault(key, []).append((fs, sl))

    series: list[SeriesInfo] = []
    for (study_uid, series_uid), members in groups.items():
        by_kind = _split_stacks([sl for _, sl in members])
        ds = members[0][0].ds
        split_msg = None
        if len(by_kind) > 1:
            desc = "; ".join(f"{len(st)} x {st[0].rows}x{st[0].columns}, orientation "
                             f"{tuple(round(v, 2) for v in st[0].orientation)}" for st in by_kind)
            split_msg = f"series with mixed image sizes/orientations split into {len(by_kind)} stacks ({desc})"
        ordered: list[list[SliceInfo]] = []
        part_notes: list[list[str]] = []
        for st in by_kind:
            try:
                parts, excluded, notes = _partition_stack(st)
            except Exception as exc:  # noqa: BLE001 - never lose the stack to a bug in the outlier search
                log.warning("outlier search failed: %s", exc)
                parts, excluded, notes = [st], [], []
            skipped.extend(excluded)
            for p in parts:
                ordered.append(p)
                part_notes.append(notes)
        rank = sorted(range(len(ordered)), key=lambda i: -len(ordered[i]))
        ordered, part_notes = [ordered[i] for i in rank], [part_notes[i] for i in rank]
        for idx, sl_list in enumerate(ordered):
            paths = sorted({s.path for s in sl_list})
            try:
                src = os.path.commonpath(paths) if len(paths) > 1 else os.path.dirname(paths[0])
            except ValueError:
                src = root
            sn = _get(ds, "SeriesNumber")
            try:
                sn = int(sn) if sn is not None else None
            except (TypeError, ValueError):
                sn = None
            info = SeriesInfo(
                series_instance_uid=series_uid,
                stack_id=series_uid if idx == 0 else f"{series_uid}#{idx + 1}",
                study_instance_uid=study_uid,
                modality=str(_get(ds, "Modality", "")),
                description=str(_get(ds, "SeriesDescription", "")),
                series_number=sn,
                study_date=str(_get(ds, "StudyDate", "")),
                study_description=str(_get(ds, "StudyDescription", "")),
                patient_name=str(_get(ds, "PatientName", "")),
                patient_id=str(_get(ds, "PatientID", "")),
                frame_of_reference_uid=str(_get(ds, "FrameOfReferenceUID", "")),
                source_path=src,
                slices=list(sl_list),
            )
            info.warnings.extend(part_notes[idx])
            if split_msg:
                info.warnings.append(split_msg)
            if idx > 0:
                names = [Path(p).name for p in paths]
                shown = ", ".join(names[:8]) + (f", ... ({len(names)} files)" if len(names) > 8 else "")
                info.warnings.append(f"stack {idx + 1} of the series (not the main stack): {shown}")
            try:
                _plan_geometry(info)
            except Exception as exc:  # noqa: BLE001 - a broken stack is reported, not raised
                info.errors.append(f"geometry could not be computed ({exc})")
                info.rows, info.columns = sl_list[0].rows, sl_list[0].columns
                skipped.extend(SkippedFile(s.path, f"series {series_uid}: {exc}") for s in sl_list)
                series.append(info)
                continue
            skipped.extend(info.duplicates)
            series.append(info)
    series.sort(key=lambda s: (-s.n_slices, s.study_instance_uid, s.series_number or 0, s.stack_id))
    return series, skipped


def scan_path(path: str | os.PathLike, progress: ProgressFn | None = None,
              cancel: CancelToken | None = None) -> ScanResult:
    """Scan a folder (recursively), a DICOMDIR or a single file (headers only). Never raises for bad
    files: they are listed in ``skipped_files``. Raises :class:`LoadError` only if ``path`` does not exist,
    and :class:`~misen_app.pipelines.progress.Cancelled` if cancelled."""
    p = Path(path)
    if not p.exists():
        raise LoadError(f"no such file or folder: {p}")
    result = ScanResult(path=str(p))
    report(progress, 0.0, "listing files")
    pre_skipped: list[SkippedFile] = []
    if p.is_dir():
        files = _list_files(p)
    elif _is_dicomdir(p):
        try:
            files, pre_skipped = _dicomdir_files(p)
        except Exception as exc:  # noqa: BLE001 - a broken index: read the folder itself instead
            files = [f for f in _list_files(p.parent) if Path(f).name.upper() != "DICOMDIR"]
            pre_skipped = [SkippedFile(str(p), f"unreadable DICOMDIR ({type(exc).__name__}: {str(exc)[:200]}); "
                                               f"scanned its folder instead ({len(files)} files)")]
    else:
        files = [str(p)]
    check_cancel(cancel)

    scans: list[_FileScan] = []
    n = max(1, len(files))
    # Header parsing holds the GIL; a few threads only overlap the file reads.
    with ThreadPoolExecutor(max_workers=min(4, _n_workers())) as pool:
        for k, fs in enumerate(pool.map(_scan_file, files)):
            scans.append(fs)
            if k % 16 == 0:
                if cancel is not None and cancel.cancelled:
                    pool.shutdown(wait=True, cancel_futures=True)  # drop the queued files, then raise
                    check_cancel(cancel)
                report(progress, 0.9 * (k + 1) / n, f"reading headers {k + 1}/{len(files)}")
    check_cancel(cancel)
    series, skipped = _group([s for s in scans if not s.ignore], str(p))
    result.series = series
    result.skipped_files = pre_skipped + skipped
    report(progress, 1.0, f"found {len(series)} series")
    log.info("scanned %d files: %d series, %d skipped", len(files), len(series), len(result.skipped_files))
    return result


def _n_workers() -> int:
    return max(2, min(8, (os.cpu_count() or 2) * 2))


# --------------------------------------------------------------------------------------------------
# pixel loading
# --------------------------------------------------------------------------------------------------
def _output_dtype(slices: list[SliceInfo]) -> np.dtype:
    """int16 when every slice's HU are integers within int16 range, else float32."""
    for s in slices:
        if s.slope != 1.0 or s.intercept != round(s.intercept) or s.bits_allocated not in (8, 16):
            return np.dtype(np.float32)
        if s.pixel_representation == 1:
            lo, hi = -(2 ** (s.bits_stored - 1)), 2 ** (s.bits_stored - 1) - 1
        else:
            lo, hi = 0, 2 ** s.bits_stored - 1
        if lo + s.intercept < -32768 or hi + s.intercept > 32767:
            return np.dtype(np.float32)
    return np.dtype(np.int16)


def _raw_dtype(s: SliceInfo) -> np.dtype:
    """The stored pixel type (PS3.5 8.1.1: little endian, signed when PixelRepresentation is 1)."""
    kind = "i" if s.pixel_representation else "u"
    return np.dtype(f"<{kind}{s.bits_allocated // 8}")


def _fix_bits(arr: np.ndarray, s: SliceInfo) -> np.ndarray:
    """Mask unused high bits / sign-extend when BitsStored < BitsAllocated (PS3.5 8.1.1), as pydicom does."""
    if s.bits_stored >= s.bits_allocated:
        return arr
    if s.pixel_representation:
        shift = s.bits_allocated - s.bits_stored
        wide = arr.astype(np.int64) << shift
        wide = wide.astype(arr.dtype)
        return (wide >> shift).astype(arr.dtype)
    return arr & np.array((1 << s.bits_stored) - 1, dtype=arr.dtype)


def _read_raw_into(s: SliceInfo, out: np.ndarray) -> bool:
    """Read an uncompressed little-endian single-frame slice straight from the file into ``out`` (HU).
    False if the fast path does not apply (the caller then decodes with pydicom). The scan admitted the
    slice only if its pixel element length equals Rows x Columns x BitsAllocated/8 (+1 pad byte)."""
    if s.pixel_offset is None or s.frame is not None or s.number_of_frames != 1 or sys.byteorder != "little" \
            or s.bits_allocated not in (8, 16, 32):
        return False
    raw_dtype = _raw_dtype(s)
    nbytes = s.rows * s.columns * raw_dtype.itemsize
    implicit = s.transfer_syntax == "1.2.840.10008.1.2"
    with open(s.path, "rb") as fp:
        fp.seek(s.pixel_offset)
        head = fp.read(8 if implicit else 12)
        if head[:4] != _PIXEL_TAGS_LE[0] or len(head) < (8 if implicit else 12):
            raise OSError("pixel data element moved since the scan")
        length = int.from_bytes(head[4:8] if implicit else head[8:12], "little")
        if length not in (nbytes, nbytes + 1):
            raise OSError(f"pixel data is {length} bytes, expected {nbytes}")
        if out.dtype == np.int16 and raw_dtype.itemsize == 2 and (s.pixel_representation or s.bits_stored <= 15):
            buf = out.reshape(-1).view(np.uint8)
            if fp.readinto(memoryview(buf)) != nbytes:
                raise OSError("short read of pixel data")
            raw = out.view(raw_dtype)
            if s.bits_stored < s.bits_allocated:
                raw[...] = _fix_bits(raw, s)
            if s.intercept:
                out += np.int16(s.intercept)
            return True
        data = fp.read(nbytes)
    if len(data) != nbytes:
        raise OSError("short read of pixel data")
    raw = _fix_bits(np.frombuffer(data, dtype=raw_dtype).reshape(s.rows, s.columns), s)
    _rescale_into(raw, s, out)
    return True


def _rescale_into(raw: np.ndarray, s: SliceInfo, out: np.ndarray) -> None:
    """``out = raw * slope + intercept`` (float32 output: in float64 then rounded once, as pydicom's
    ``apply_rescale``; int16 output: integer arithmetic, the values were checked to fit)."""
    if out.dtype == np.float32:
        if raw.dtype.itemsize >= 4:
            out[...] = raw.astype(np.float64) * s.slope + s.intercept
        else:
            np.multiply(raw, np.float32(s.slope), out=out, casting="unsafe")
            out += np.float32(s.intercept)
    else:
        np.add(raw, np.int32(int(s.intercept)), out=out, casting="unsafe")


def _decode_file(path: str) -> np.ndarray:
    """All frames of a file via pydicom's pixel handlers (compressed syntaxes: pylibjpeg / GDCM / RLE)."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    _quiet_pydicom()
    try:
        ds = pydicom.dcmread(path)
    except InvalidDicomError:
        ds = pydicom.dcmread(path, force=True)  # accepted as an image header during the scan
    if "PixelData" not in ds:
        raise ValueError("no pixel data")
    if "TransferSyntaxUID" not in ds.file_meta:
        from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian

        ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian if ds.original_encoding[0] else ExplicitVRLittleEndian
    ts = ds.file_meta.TransferSyntaxUID
    if not ts.is_compressed:
        return ds.pixel_array
    # Compressed: pydicom's plugins in turn except GDCM, which aborts the whole process (an uncaught C++
    # exception) on some corrupt JPEG 2000 fragments; the others raise. GDCM runs only when it is the
    # only decoder for the syntax, and then in a child process.
    from pydicom.pixels import get_decoder

    plugins = [name for name in get_decoder(ts).available_plugins]
    errors = []
    for name in plugins:
        if name == "gdcm":
            continue
        try:
            ds.pixel_array_options(decoding_plugin=name)
            return ds.pixel_array
        except Exception as exc:  # noqa: BLE001 - try the next plugin
            lines = [ln.strip(" :") for ln in str(exc).splitlines() if ln.strip(" :")]
            errors.append(f"{name}: {lines[-1][:120] if lines else type(exc).__name__}")
    if plugins == ["gdcm"]:  # the only decoder for this syntax; else the others' verdict stands
        try:
            return _decode_in_child(path)
        except Exception as exc:  # noqa: BLE001
            errors.append(f"gdcm: {exc}")
    raise ValueError(f"cannot decode {ts.name} pixel data ({'; '.join(errors) or 'no decoder available'})")


def _decode_in_child(path: str, timeout_s: float = 120.0) -> np.ndarray:
    """``pixel_array`` with pydicom's GDCM plugin in a separate Python process (see :func:`_decode_file`)."""
    import subprocess
    import tempfile

    code = ("import sys, numpy, pydicom\n"
            "ds = pydicom.dcmread(sys.argv[1])\n"
            "ds.pixel_array_options(decoding_plugin='gdcm')\n"
            "numpy.save(sys.argv[2], ds.pixel_array)\n")
    with tempfile.TemporaryDirectory(prefix="misen-decode-") as tmp:
        out = os.path.join(tmp, "a.npy")
        try:
            r = subprocess.run([sys.executable, "-c", code, path, out], capture_output=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise ValueError(f"decoder did not finish in {timeout_s:g} s") from None
        if r.returncode != 0 or not os.path.exists(out):
            last = (r.stderr.decode("utf-8", "replace").strip().splitlines() or [""])[-1][:200]
            raise ValueError(f"decoder failed (exit status {r.returncode}{': ' + last if last else ''})")
        return np.load(out, allow_pickle=False)


def _read_stack(slices: list[SliceInfo], out: np.ndarray, progress: ProgressFn | None,
                cancel: CancelToken | None) -> list[tuple[int, str]]:
    """Fill ``out[k]`` with slice k (HU). Returns (index, reason) for the slices that failed."""
    failures: list[tuple[int, str]] = []
    # Multi-frame files are decoded once and distributed to their frames.
    by_file: dict[str, list[int]] = {}
    single: list[int] = []
    for k, s in enumerate(slices):
        if s.frame is not None:
            by_file.setdefault(s.path, []).append(k)
        else:
            single.append(k)

    def _one(k: int) -> tuple[int, str | None]:
        if cancel is not None and cancel.cancelled:
            return k, "cancelled"
        s = slices[k]
        try:
            if not _read_raw_into(s, out[k]):
                arr = _decode_file(s.path)
                if arr.ndim != 2 or arr.shape != (s.rows, s.columns):
                    raise ValueError(f"decoded pixel array has shape {arr.shape}")
                _rescale_into(arr, s, out[k])
            return k, None
        except Exception as exc:  # noqa: BLE001 - reported per file
            return k, f"{type(exc).__name__}: {exc}"

    def _multi(path: str) -> list[tuple[int, str | None]]:
        idx = by_file[path]
        try:
            arr = _decode_file(path)
            if arr.ndim == 2:
                arr = arr[None]
            res = []
            for k in idx:
                s = slices[k]
                if s.frame >= arr.shape[0] or arr.shape[1:] != (s.rows, s.columns):
                    res.append((k, f"frame {s.frame} missing from decoded array {arr.shape}"))
                    continue
                _rescale_into(arr[s.frame], s, out[k])
                res.append((k, None))
            return res
        except Exception as exc:  # noqa: BLE001
            return [(k, f"{type(exc).__name__}: {exc}") for k in idx]

    total = max(1, len(slices))
    done = 0
    with ThreadPoolExecutor(max_workers=_n_workers()) as pool:
        futures = [pool.submit(_multi, f) for f in by_file]
        for k, err in pool.map(_one, single):
            done += 1
            if err:
                failures.append((k, err))
            if done % 8 == 0:
                report(progress, done / total, f"reading slices {done}/{total}")
                if cancel is not None and cancel.cancelled:
                    pool.shutdown(wait=True, cancel_futures=True)
                    check_cancel(cancel)
        for fut in futures:
            for k, err in fut.result():
                done += 1
                if err:
                    failures.append((k, err))
            report(progress, done / total, f"reading frames {done}/{total}")
    check_cancel(cancel)
    return failures


def _resample(stack: np.ndarray, info: SeriesInfo, progress: ProgressFn | None,
              cancel: CancelToken | None) -> np.ndarray:
    """Resample the sorted original slices onto ``info``'s output grid (see the module docstring)."""
    s0 = info.slices[0]
    r = _unit(np.asarray(s0.orientation[:3], float))
    c = _unit(np.asarray(s0.orientation[3:], float))
    s = np.asarray(info.stacking_direction, float)
    dr, dc = info.pixel_spacing
    pos = np.array([sl.position_lps for sl in info.slices], float)
    t_k = (pos - pos[0]) @ s
    # Original continuous coordinates (i, j, t) of an LPS point P: P - IPP0 = [dc r, dr c, s] (i, j, t).
    orig = np.stack([r * dc, c * dr, s], axis=1)
    to_orig = np.linalg.inv(orig) @ info.voxel_to_lps[:3, :]  # (3, 4): output (i', j', k', 1) -> (i, j, t)
    to_orig[:, 3] -= np.linalg.inv(orig) @ pos[0]
    nk, nj, ni = info.shape
    out = np.empty(info.shape, dtype=np.float32)
    fill = float(stack.min()) if stack.size else 0.0
    n_orig = stack.shape[0]
    k_index = np.arange(n_orig, dtype=float)
    # Output voxels up to one output step beyond the first/last slice (and half a pixel beyond the image
    # edge) take the nearest edge value, so that points on the outer slices are interpolated from data
    # on both sides; farther out they get the fill value (the stack's minimum, i.e. air/padding).
    margin_t = float(np.linalg.norm(info.voxel_to_lps[:3, 2])) * (1 + 1e-6)
    tol = 0.5

    # Fast path (gantry tilt about the row axis, gaps): output columns and rows coincide with original
    # ones (i = i' + a, j = j' + b with integers a, b), so only the interpolation along s remains:
    # a gather of the two neighbouring slices per output voxel.
    a_ij = to_orig[:2, :3]
    off = to_orig[:2, 3]
    if np.allclose(a_ij, [[1, 0, 0], [0, 1, 0]], atol=1e-6) and np.allclose(off, np.round(off), atol=1e-4):
        oi, oj = (int(v) for v in np.round(off))
        i_src = np.arange(ni) + oi
        j_src = np.arange(nj) + oj
        ok_i = (i_src >= 0) & (i_src < s0.columns)
        ok_j = (j_src >= 0) & (j_src < s0.rows)
        i_cl = np.clip(i_src, 0, s0.columns - 1)[None, :]
        j_cl = np.clip(j_src, 0, s0.rows - 1)[:, None]
        ok_ij = ok_j[:, None] & ok_i[None, :]
        ti, tj, tk, t0 = to_orig[2]
        use_i = abs(ti) > 1e-12
        ii = np.arange(ni, dtype=float)[None, :] if use_i else np.zeros((1, 1))
        jj = np.arange(nj, dtype=float)[:, None]
        for k in range(nk):
            if k % 8 == 0:
                check_cancel(cancel)
                report(progress, k / nk, f"resampling {k}/{nk}")
            t_o = ti * ii + tj * jj + tk * k + t0  # (nj, 1) or (nj, ni)
            kf = np.interp(t_o, t_k, k_index)
            k0 = np.minimum(np.floor(kf).astype(np.intp), max(n_orig - 2, 0))
            w = (kf - k0).astype(np.float32)
            k1 = np.minimum(k0 + 1, n_orig - 1)
            v0 = stack[k0, j_cl, i_cl].astype(np.float32)
            v1 = stack[k1, j_cl, i_cl].astype(np.float32)
            vals = v0 + w * (v1 - v0)
            inside = ok_ij & (t_o >= t_k[0] - margin_t) & (t_o <= t_k[-1] + margin_t)
            vals[~inside] = fill
            out[k] = vals
        report(progress, 1.0, "resampled")
        return out

    # General case (any shear): trilinear interpolation in the original (slice, row, column) index space.
    from scipy import ndimage

    jj, ii = np.meshgrid(np.arange(nj, dtype=float), np.arange(ni, dtype=float), indexing="ij")
    base = to_orig[:, 0, None, None] * ii + to_orig[:, 1, None, None] * jj + to_orig[:, 3, None, None]
    src = stack if stack.dtype == np.float32 else stack.astype(np.float32)
    for k in range(nk):
        if k % 4 == 0:
            check_cancel(cancel)
            report(progress, k / nk, f"resampling {k}/{nk}")
        coords = base + to_orig[:, 2, None, None] * k
        i_o, j_o, t_o = coords
        kf = np.interp(t_o, t_k, k_index)
        inside = ((t_o >= t_k[0] - margin_t) & (t_o <= t_k[-1] + margin_t) & (i_o >= -tol)
                  & (i_o <= s0.columns - 1 + tol)
                  & (j_o >= -tol) & (j_o <= s0.rows - 1 + tol))
        vals = ndimage.map_coordinates(src, [kf.ravel(), np.clip(j_o, 0, s0.rows - 1).ravel(),
                                             np.clip(i_o, 0, s0.columns - 1).ravel()],
                                       order=1, mode="nearest", prefilter=False).reshape(nj, ni)
        vals[~inside] = fill
        out[k] = vals
    report(progress, 1.0, "resampled")
    return out


def _available_memory_bytes() -> int | None:
    """MemAvailable from /proc/meminfo (Linux), else None (no check)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def load_series(info: SeriesInfo, progress: ProgressFn | None = None,
                cancel: CancelToken | None = None) -> Volume:
    """Read the pixels of a scanned stack into a :class:`Volume` (HU) on ``info``'s output grid."""
    if info.errors:
        raise LoadError(f"series {info.stack_id} cannot be loaded: {'; '.join(info.errors)}")
    slices = info.slices
    nk = len(slices)
    dtype = _output_dtype(slices)
    warnings = list(info.warnings)
    read_prog = sub_progress(progress, 0.0, 0.8 if info.resample else 1.0)
    # Preallocated, filled slice by slice: peak memory is the volume plus a few slices in flight.
    need = nk * info.rows * info.columns * dtype.itemsize
    if info.resample:
        need += int(np.prod(np.asarray(info.shape, dtype=np.int64))) * 4
    avail = _available_memory_bytes()
    if avail is not None and need > avail:
        raise LoadError(f"series {info.stack_id} in {info.source_path} needs {need / 2**30:.1f} GiB of memory, "
                        f"{avail / 2**30:.1f} GiB are available")
    stack = np.empty((nk, info.rows, info.columns), dtype=dtype)
    failures = _read_stack(slices, stack, read_prog, cancel)
    if failures:
        bad = {k for k, _ in failures}
        for k, why in failures:
            warnings.append(f"slice {slices[k].path}: pixel data unreadable ({why[:300]}); left out")
        good = [k for k in range(nk) if k not in bad]
        if not good:
            k0, why0 = failures[0]
            raise LoadError(f"no slice of series {info.stack_id} could be decoded ({slices[k0].path}: {why0[:300]})")
        replanned = SeriesInfo(**{**info.__dict__, "slices": [slices[k] for k in good], "warnings": [],
                                  "duplicates": [], "errors": []})
        _plan_geometry(replanned)
        warnings.extend(w for w in replanned.warnings if w not in warnings)
        stack = stack[good]
        info = replanned
    check_cancel(cancel)
    if info.resample:
        array = _resample(stack, info, sub_progress(progress, 0.8, 1.0), cancel)
        del stack
    else:
        array = stack
    metadata = {
        "source": "dicom",
        "source_path": info.source_path,
        "series_instance_uid": info.series_instance_uid,
        "stack_id": info.stack_id,
        "study_instance_uid": info.study_instance_uid,
        "frame_of_reference_uid": info.frame_of_reference_uid,
        "modality": info.modality,
        "description": info.description,
        "series_number": info.series_number,
        "study_date": info.study_date,
        "study_description": info.study_description,
        "patient_name": info.patient_name,  # for display only; never log it
        "patient_id": info.patient_id,
        "n_slices": info.n_slices,
        "slice_positions": list(info.slice_positions),
        "slice_spacings": list(info.slice_spacings),
        "uniform_spacing": info.uniform_spacing,
        "gantry_tilt_deg": info.gantry_tilt_deg,
        "resampled": info.resample,
        "original_pixel_spacing": list(info.pixel_spacing),
        "original_orientation": list(info.orientation),
    }
    report(progress, 1.0, "loaded")
    return Volume(array=array, voxel_to_lps=info.voxel_to_lps.copy(), metadata=metadata, warnings=warnings)


def load_volume(path: str | os.PathLike, series_uid: str | None = None, progress: ProgressFn | None = None,
                cancel: CancelToken | None = None) -> Volume:
    """Load a CT/MR volume (HU for CT) from a DICOM folder, DICOMDIR, DICOM file or NIfTI/NRRD/MetaImage.

    ``series_uid`` picks a series (SeriesInstanceUID or a ``stack_id`` from :func:`scan_path`); by default
    the stack with the most slices. Raises :class:`LoadError` if nothing can be loaded.
    """
    p = Path(path)
    if p.is_file() and _is_sitk_path(p):
        return load_sitk(p, progress=progress, cancel=cancel)
    if p.is_file():
        from misen_app.plugins import reader_for

        reader = reader_for(p)  # a plugin's reader for this suffix (misen_app.plugins, kind "readers")
        if reader is not None:
            return reader(p, progress=progress, cancel=cancel)
    scan = scan_path(p, progress=sub_progress(progress, 0.0, 0.15), cancel=cancel)
    info = scan.find(series_uid)
    vol = load_series(info, progress=sub_progress(progress, 0.15, 1.0), cancel=cancel)
    others = [s for s in scan.series if s is not info]
    if series_uid is None and others:
        vol.warnings.append(f"{len(scan.series)} series found; loaded the largest ({info.stack_id}, "
                            f"{info.n_slices} slices)")
    if scan.skipped_files:
        vol.metadata["skipped_files"] = [{"path": s.path, "reason": s.reason} for s in scan.skipped_files]
    return vol


# --------------------------------------------------------------------------------------------------
# NIfTI / NRRD / MetaImage
# --------------------------------------------------------------------------------------------------
def load_sitk(path: str | os.PathLike, progress: ProgressFn | None = None,
              cancel: CancelToken | None = None) -> Volume:
    """Read a NIfTI/NRRD/MetaImage volume with SimpleITK.

    ITK's physical space is LPS (it converts NIfTI's RAS on reading), its direction matrix has the unit
    index axes as columns, and ``GetArrayFromImage`` returns ``array[k, j, i]``, so
    ``voxel_to_lps = [D @ diag(spacing) | origin]`` directly.
    """
    import SimpleITK as sitk

    from misen_app.io.sitk_guard import SitkHeaderError, check_sitk_file

    report(progress, 0.0, "reading")
    check_cancel(cancel)
    try:
        check_sitk_file(path)  # refuses absurd or truncated headers before anything is allocated
    except SitkHeaderError as exc:
        raise LoadError(str(exc)) from None
    try:
        img = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise LoadError(f"cannot read {path}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else exc}") \
            from None
    warnings: list[str] = []
    if img.GetDimension() == 4:
        size = list(img.GetSize())
        warnings.append(f"4D image ({size[3]} volumes): loaded the first")
        size[3] = 0
        img = sitk.Extract(img, size, [0, 0, 0, 0])
    if img.GetDimension() == 2:
        img = sitk.JoinSeries(img)
        warnings.append("2D image loaded as a single slice")
    if img.GetDimension() != 3:
        raise LoadError(f"{path}: {img.GetDimension()}D images are not supported")
    if img.GetNumberOfComponentsPerPixel() > 1:
        warnings.append(f"{img.GetNumberOfComponentsPerPixel()} components per voxel: loaded the first")
        img = sitk.VectorIndexSelectionCast(img, 0)
    check_cancel(cancel)
    array = sitk.GetArrayFromImage(img)
    if array.dtype not in (np.int16, np.float32):
        if np.issubdtype(array.dtype, np.integer) and array.size and \
                array.min() >= -32768 and array.max() <= 32767:
            array = array.astype(np.int16)
        else:
            array = array.astype(np.float32)
    d = np.asarray(img.GetDirection(), float).reshape(3, 3)
    m = np.eye(4)
    m[:3, :3] = d * np.asarray(img.GetSpacing(), float)
    m[:3, 3] = img.GetOrigin()
    p = Path(path)
    metadata = {"source": "sitk", "source_path": str(p), "description": p.name, "modality": "",
                "series_instance_uid": "", "stack_id": str(p)}
    report(progress, 1.0, "loaded")
    return Volume(array=array, voxel_to_lps=m, metadata=metadata, warnings=warnings)
