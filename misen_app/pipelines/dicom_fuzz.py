"""Fuzzing the DICOM loader: mutate small valid CT files and check that every mutant is either loaded
or rejected with the file named, never a traceback, a hang or an unbounded allocation.

Seeds (:func:`write_seeds`): small valid CT slices written with pydicom in the encodings the loader
meets (explicit and implicit VR little endian; 16-bit signed and unsigned, 12 of 16 bits stored, 8-bit,
32-bit; RLE Lossless; JPEG 2000 Lossless; an Enhanced CT multi-frame file with functional groups).

Mutation classes (:data:`MUTATIONS`, one or two per mutant, chosen by a seeded generator):

- ``truncate``: cut the file at an offset drawn from a class: inside the preamble, inside the file
  meta, at an element boundary, inside an element header, inside a value, inside the pixel data;
- ``wrong_vr``: replace the VR of an element (explicit VR files) with another VR of the same length form;
- ``absurd_size``: Rows/Columns set to 0, 1, 65535, 32768 or swapped; BitsAllocated to 0/1/7/24/64/255;
- ``missing_tag``: delete geometry or pixel-module elements (IPP, IOP, PixelSpacing, Rows, BitsStored,
  PixelRepresentation, RescaleIntercept, ...);
- ``pixel_length``: pixel data shorter or longer than declared, or its length field changed;
- ``huge_length``: an element's length field set to 0xFFFFFFF0 / 0x7FFFFFFF / 0xFFFFFFFF;
- ``deep_sequence``: a private sequence nested 20 to 3000 levels deep inserted before the pixel data;
- ``bad_decimal``: NaN, inf, -inf, 1e308, 1e309, '', 'abc' or a wrong count in a decimal string
  (positions, orientation, spacing, rescale, slice thickness);
- ``frames``: NumberOfFrames 0, -1, 2147483647, 999999999999, 1e9 or 2;
- ``duplicate``: a wanted element repeated with a different value;
- ``bytes``: random bytes overwritten / inserted / deleted.

:func:`run_fuzz` feeds each mutant to ``scan_path`` and ``load_series`` in this process and classifies
the outcome: ``loaded``, ``rejected`` (a LoadError, or the file listed in ``skipped_files``: both name
the file) or a ``crash`` (any other exception: the test and the bench require none), an unnamed
rejection (rejected without the file named) or a ``mismatch`` (a single-frame file loaded with HU that
differ from pydicom's ``pixel_array`` with rescale, or loaded although pydicom cannot decode it): both
also failures. It records the slowest rejection (after one untimed pass over the seeds, which
imports the decoders; the 8 slowest are re-timed, best of 3, since a shared machine can deschedule a
first timing) and the peak memory of the process. ``misen bench fuzz-dicom --n 10000`` runs it.
"""

from __future__ import annotations

import io
import resource
import shutil
import struct
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from misen_app.pipelines.progress import CancelToken, ProgressFn, check_cancel, report

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
ENHANCED_CT_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"


# --------------------------------------------------------------------------------------------------
# seeds
# --------------------------------------------------------------------------------------------------
def _dataset(rows: int, cols: int, ipp, *, bits: int = 16, stored: int | None = None, signed: bool = True,
             implicit: bool = False, slope: float = 1.0, intercept: float = -1024.0, sop_class=CT_IMAGE_STORAGE):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian
    ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = "1.2.826.0.1.3680043.8.498.1"
    ds.SeriesInstanceUID = "1.2.826.0.1.3680043.8.498.2"
    ds.FrameOfReferenceUID = "1.2.826.0.1.3680043.8.498.3"
    ds.Modality = "CT"
    ds.PatientName = "FUZZ^SEED"
    ds.PatientID = "FUZZ"
    ds.SeriesNumber = 1
    ds.InstanceNumber = 1
    ds.Rows, ds.Columns = rows, cols
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = bits
    ds.BitsStored = stored or bits
    ds.HighBit = (stored or bits) - 1
    ds.PixelRepresentation = 1 if signed else 0
    ds.ImagePositionPatient = [float(v) for v in ipp]
    ds.ImageOrientationPatient = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    ds.PixelSpacing = [0.75, 0.5]
    ds.SliceThickness = 2.0
    ds.RescaleSlope = slope
    ds.RescaleIntercept = intercept
    rng = np.random.default_rng(rows * 31 + cols)
    stored_bits = stored or bits
    lo, hi = (-(2 ** (stored_bits - 1)), 2 ** (stored_bits - 1) - 1) if signed else (0, 2 ** stored_bits - 1)
    lo, hi = max(lo, -3000), min(hi, 3000)
    arr = rng.integers(lo, hi + 1, size=(rows, cols))
    ds.PixelData = arr.astype(f"<{'i' if signed else 'u'}{bits // 8}").tobytes()
    return ds


def _save(ds, path: Path) -> Path:
    ds.save_as(path, enforce_file_format=True)
    return path


def write_seeds(outdir) -> list[Path]:
    """The valid seed files (a few KB each) in ``outdir``; see the module docstring."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    from pydicom.uid import RLELossless

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    seeds = [
        _save(_dataset(16, 12, (0, 0, 0)), outdir / "s16_explicit.dcm"),
        _save(_dataset(12, 16, (1.5, -2, 3), implicit=True), outdir / "s16_implicit.dcm"),
        _save(_dataset(16, 16, (0, 0, 2), signed=False, stored=12, intercept=-1000.0), outdir / "u12.dcm"),
        _save(_dataset(8, 10, (0, 0, 4), bits=8, signed=False), outdir / "u8.dcm"),
        _save(_dataset(10, 8, (0, 0, 6), bits=32, slope=0.5, intercept=-1024.5), outdir / "s32.dcm"),
    ]
    ds = _dataset(16, 16, (0, 0, 8))
    ds.compress(RLELossless, np.frombuffer(ds.PixelData, "<i2").reshape(16, 16))
    seeds.append(_save(ds, outdir / "rle.dcm"))
    ds = _dataset(32, 32, (0, 0, 10))
    from pydicom.uid import JPEG2000Lossless

    ds.compress(JPEG2000Lossless, np.frombuffer(ds.PixelData, "<i2").reshape(32, 32))
    seeds.append(_save(ds, outdir / "j2k.dcm"))
    # Enhanced CT: 3 frames with per-frame positions and rescale.
    ds = _dataset(8, 8, (0, 0, 0), sop_class=ENHANCED_CT_STORAGE)
    for k in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "RescaleSlope",
              "RescaleIntercept", "SliceThickness"):
        delattr(ds, k)
    ds.NumberOfFrames = 3
    shared = Dataset()
    pm = Dataset()
    pm.PixelSpacing = [0.5, 0.5]
    pm.SliceThickness = 1.0
    po = Dataset()
    po.ImageOrientationPatient = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    shared.PixelMeasuresSequence = Sequence([pm])
    shared.PlaneOrientationSequence = Sequence([po])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    for f in range(3):
        fg = Dataset()
        pp = Dataset()
        pp.ImagePositionPatient = [0.0, 0.0, float(f)]
        fg.PlanePositionSequence = Sequence([pp])
        pv = Dataset()
        pv.RescaleSlope = 1.0
        pv.RescaleIntercept = -1024.0
        fg.PixelValueTransformationSequence = Sequence([pv])
        frames.append(fg)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = np.arange(3 * 64, dtype="<i2").tobytes()
    seeds.append(_save(ds, outdir / "enhanced.dcm"))
    return seeds


# --------------------------------------------------------------------------------------------------
# element table of a well-formed little-endian file (the seeds), for byte-level mutations
# --------------------------------------------------------------------------------------------------
_LONG = {b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"UC", b"UN", b"UR", b"UT"}


@dataclass(frozen=True)
class _Elem:
    offset: int  # element start
    tag: tuple[int, int]
    vr: bytes | None
    len_at: int  # offset of the length field
    len_size: int  # 2 or 4
    value_at: int
    length: int


def _elements(data: bytes, implicit_body: bool) -> list[_Elem]:
    """Top-level elements (file meta included) of a seed; sequences of undefined length end the walk."""
    out = []
    pos = 132
    n = len(data)
    while pos + 8 <= n:
        g, e = struct.unpack_from("<HH", data, pos)
        implicit = implicit_body and g != 0x0002
        if implicit:
            vr, len_at, size = None, pos + 4, 4
        else:
            vr = data[pos + 4:pos + 6]
            if vr in _LONG:
                len_at, size = pos + 8, 4
            else:
                len_at, size = pos + 6, 2
        length = int.from_bytes(data[len_at:len_at + size], "little")
        value_at = len_at + size
        out.append(_Elem(pos, (g, e), vr, len_at, size, value_at, length))
        if length == 0xFFFFFFFF:
            break
        pos = value_at + length
    return out


# --------------------------------------------------------------------------------------------------
# mutators: (data, elements, rng) -> bytes, or a dataset-level edit
# --------------------------------------------------------------------------------------------------
def _set_len(data: bytearray, el: _Elem, value: int) -> None:
    data[el.len_at:el.len_at + el.len_size] = int(value % (1 << (8 * el.len_size))).to_bytes(el.len_size, "little")


def m_truncate(data: bytes, els: list[_Elem], rng) -> bytes:
    kind = rng.integers(0, 6)
    n = len(data)
    if kind == 0:
        cut = int(rng.integers(0, 132))
    elif kind == 1:
        meta = [el for el in els if el.tag[0] == 0x0002]
        cut = int(rng.integers(132, meta[-1].value_at + meta[-1].length + 1)) if meta else 132
    elif kind == 2 and els:
        cut = els[int(rng.integers(0, len(els)))].offset
    elif kind == 3 and els:
        el = els[int(rng.integers(0, len(els)))]
        cut = int(rng.integers(el.offset + 1, el.value_at + 1))
    elif kind == 4 and els:
        el = els[int(rng.integers(0, len(els)))]
        cut = int(rng.integers(el.value_at, min(n, el.value_at + max(1, el.length)) + 1))
    else:
        pix = [el for el in els if el.tag == (0x7FE0, 0x0010)]
        start = pix[0].value_at if pix else n // 2
        cut = int(rng.integers(start, n + 1))
    return data[:max(0, min(n, cut))]


def m_wrong_vr(data: bytes, els: list[_Elem], rng) -> bytes:
    explicit = [el for el in els if el.vr is not None and el.tag[0] != 0x0002]
    if not explicit:
        return m_bytes(data, els, rng)
    el = explicit[int(rng.integers(0, len(explicit)))]
    short = [b"DS", b"IS", b"US", b"SS", b"UL", b"FL", b"FD", b"CS", b"LO", b"UI", b"AT", b"XX", b"\x00\x00"]
    long_ = [b"OB", b"OW", b"UN", b"UT", b"SQ", b"OF"]
    choices = long_ if el.vr in _LONG else short
    buf = bytearray(data)
    buf[el.offset + 4:el.offset + 6] = choices[int(rng.integers(0, len(choices)))]
    return bytes(buf)


def m_huge_length(data: bytes, els: list[_Elem], rng) -> bytes:
    if not els:
        return data
    el = els[int(rng.integers(0, len(els)))]
    buf = bytearray(data)
    big = [0xFFFFFFF0, 0x7FFFFFFF, 0xFFFFFFFF, 0xFFFE, 0xFFFF, len(data) * 3 + 1]
    _set_len(buf, el, big[int(rng.integers(0, len(big)))])
    return bytes(buf)


def m_pixel_length(data: bytes, els: list[_Elem], rng) -> bytes:
    pix = [el for el in els if el.tag == (0x7FE0, 0x0010)]
    if not pix:
        return m_truncate(data, els, rng)
    el = pix[0]
    kind = int(rng.integers(0, 4))
    buf = bytearray(data)
    if kind == 0:  # shorter than declared (the file ends early)
        return data[:len(data) - int(rng.integers(1, max(2, el.length)))]
    if kind == 1:  # longer: extra bytes and a matching length
        extra = int(rng.integers(1, 3)) * 2 * int(rng.integers(1, 64))
        _set_len(buf, el, el.length + extra)
        return bytes(buf) + bytes(extra)
    if kind == 2:  # length field smaller than the data (trailing garbage after the element)
        _set_len(buf, el, max(0, el.length - 2 * int(rng.integers(1, 64))))
        return bytes(buf)
    _set_len(buf, el, el.length * int(rng.integers(2, 5)))  # declared longer than the file
    return bytes(buf)


def m_bytes(data: bytes, els: list[_Elem], rng) -> bytes:
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        if not buf:
            break
        at = int(rng.integers(0, len(buf)))
        op = int(rng.integers(0, 3))
        chunk = rng.bytes(int(rng.integers(1, 9)))
        if op == 0:
            buf[at:at + len(chunk)] = chunk
        elif op == 1:
            buf[at:at] = chunk
        else:
            del buf[at:at + len(chunk)]
    return bytes(buf)


def _dataset_edit(fn: Callable[[Any, Any], None]) -> Callable[[bytes, list[_Elem], Any], bytes]:
    """A mutator that edits the parsed seed with pydicom and writes it back (no validation)."""
    def mutate(data: bytes, els: list[_Elem], rng) -> bytes:
        import pydicom

        ds = pydicom.dcmread(io.BytesIO(data))
        fn(ds, rng)
        out = io.BytesIO()
        ds.save_as(out, enforce_file_format=False)
        return out.getvalue()
    mutate.__name__ = fn.__name__
    return mutate


_SIZE_TAGS = ("Rows", "Columns", "BitsAllocated", "BitsStored", "HighBit", "SamplesPerPixel")


def _e_absurd_size(ds, rng) -> None:
    key = _SIZE_TAGS[int(rng.integers(0, len(_SIZE_TAGS)))]
    values = {"Rows": [0, 1, 65535, 32768, 7, 3], "Columns": [0, 1, 65535, 32768, 5],
              "BitsAllocated": [0, 1, 7, 24, 64, 255, 8, 32], "BitsStored": [0, 1, 17, 33, 65535, 8],
              "HighBit": [0, 99, 65535], "SamplesPerPixel": [0, 3, 65535]}[key]
    setattr(ds, key, values[int(rng.integers(0, len(values)))])
    if key == "Rows" and rng.integers(0, 3) == 0:
        ds.Columns = ds.Rows


_MISSING = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
            "BitsAllocated", "BitsStored", "PixelRepresentation", "SamplesPerPixel", "PhotometricInterpretation",
            "RescaleIntercept", "RescaleSlope", "SeriesInstanceUID", "SOPInstanceUID", "PixelData",
            "SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence", "NumberOfFrames")


def _e_missing_tag(ds, rng) -> None:
    present = [k for k in _MISSING if k in ds]
    for _ in range(int(rng.integers(1, 3))):
        if present:
            key = present.pop(int(rng.integers(0, len(present))))
            delattr(ds, key)


def m_deep_sequence(data: bytes, els: list[_Elem], rng) -> bytes:
    """A private sequence of undefined length nested 20..3000 levels deep, inserted after group 0008
    (written as bytes: pydicom's writer is too slow for thousands of levels)."""
    implicit = any(el.vr is None for el in els)
    depth = int(rng.choice([20, 100, 500, 3000]))
    seq_head = b"\x09\x00\x11\x10" + (b"\xff\xff\xff\xff" if implicit else b"SQ\x00\x00\xff\xff\xff\xff")
    item = b"\xfe\xff\x00\xe0\xff\xff\xff\xff"
    item_end = b"\xfe\xff\x0d\xe0\x00\x00\x00\x00"
    seq_end = b"\xfe\xff\xdd\xe0\x00\x00\x00\x00"
    leaf = b"\x09\x00\x10\x10" + (b"\x04\x00\x00\x00" if implicit else b"LO\x04\x00") + b"leaf"
    body = leaf
    for _ in range(depth):
        body = seq_head + item + body + item_end + seq_end
    body = b"\x09\x00\x12\x10" + (b"\xff\xff\xff\xff" if implicit else b"SQ\x00\x00\xff\xff\xff\xff") + \
        item + body + item_end + seq_end
    after = [el for el in els if el.tag[0] <= 0x0008]
    at = after[-1].value_at + after[-1].length if after else 132
    if rng.integers(0, 4) == 0:  # cut inside the nesting
        return data[:at] + body[:int(rng.integers(8, len(body)))]
    return data[:at] + body + data[at:]


_DECIMALS = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "RescaleSlope",
             "RescaleIntercept", "SliceThickness")
_BAD_DS = ("NaN", "nan", "inf", "-inf", "Infinity", "1e308", "1e309", "-1e308", "", "abc", "1e5", "0", "-0")


def _e_bad_decimal(ds, rng) -> None:
    from pydicom.dataelem import DataElement
    from pydicom.datadict import tag_for_keyword

    key = _DECIMALS[int(rng.integers(0, len(_DECIMALS)))]
    n = {"ImagePositionPatient": 3, "ImageOrientationPatient": 6, "PixelSpacing": 2}.get(key, 1)
    if rng.integers(0, 5) == 0:
        n = int(rng.integers(0, 8))  # a wrong count
    vals = [str(_BAD_DS[int(rng.integers(0, len(_BAD_DS)))]) if rng.integers(0, 2) else "1"
            for _ in range(max(1, n))]
    raw = "\\".join(vals).encode("ascii")
    if len(raw) % 2:
        raw += b" "
    ds[tag_for_keyword(key)] = DataElement(tag_for_keyword(key), "DS", raw, is_undefined_length=False,
                                           already_converted=False)


def _e_frames(ds, rng) -> None:
    from pydicom.dataelem import DataElement

    values = [b"0 ", b"-1", b"2147483647", b"999999999999", b"1e9 ", b"2 ", b"1.5 ", b"x "]
    raw = values[int(rng.integers(0, len(values)))]
    ds[0x00280008] = DataElement(0x00280008, "IS", raw, already_converted=False)


def m_duplicate(data: bytes, els: list[_Elem], rng) -> bytes:
    wanted = [el for el in els if el.tag in ((0x0020, 0x0032), (0x0028, 0x0010), (0x0028, 0x1052),
                                             (0x0020, 0x0037), (0x0028, 0x0030))]
    if not wanted:
        return m_bytes(data, els, rng)
    el = wanted[int(rng.integers(0, len(wanted)))]
    raw = bytearray(data[el.offset:el.value_at + el.length])
    if el.length:
        at = (el.value_at - el.offset) + int(rng.integers(0, el.length))
        raw[at] = ord("7") if raw[at] != ord("7") else ord("3")
    end = el.value_at + el.length
    return data[:end] + bytes(raw) + data[end:]


MUTATIONS: dict[str, Callable[[bytes, list[_Elem], Any], bytes]] = {
    "truncate": m_truncate,
    "wrong_vr": m_wrong_vr,
    "absurd_size": _dataset_edit(_e_absurd_size),
    "missing_tag": _dataset_edit(_e_missing_tag),
    "pixel_length": m_pixel_length,
    "huge_length": m_huge_length,
    "deep_sequence": m_deep_sequence,
    "bad_decimal": _dataset_edit(_e_bad_decimal),
    "frames": _dataset_edit(_e_frames),
    "duplicate": m_duplicate,
    "bytes": m_bytes,
}


def mutate(seed: bytes, implicit: bool, rng, classes: list[str] | None = None) -> tuple[bytes, list[str]]:
    """One mutant of ``seed``: one or two mutation classes (drawn from ``classes`` or all). Returns
    (bytes, classes applied). A dataset-level edit that pydicom cannot apply falls back to byte edits."""
    names = list(classes or MUTATIONS)
    applied = []
    data = seed
    for _ in range(1 if rng.integers(0, 3) else 2):
        name = names[int(rng.integers(0, len(names)))]
        try:
            data = MUTATIONS[name](data, _elements(data, implicit), rng)
        except Exception:  # noqa: BLE001 - a prior mutation broke what this one parses: mutate bytes
            name = "bytes"
            data = m_bytes(data, [], rng)
        applied.append(name)
    return data, applied


# --------------------------------------------------------------------------------------------------
# runner
# --------------------------------------------------------------------------------------------------
@dataclass
class FuzzResult:
    files_tried: int = 0
    loaded: int = 0
    rejected: int = 0
    crashes: list[dict] = field(default_factory=list)
    unnamed_rejections: list[dict] = field(default_factory=list)
    mismatches: list[dict] = field(default_factory=list)
    by_class: dict[str, dict[str, int]] = field(default_factory=dict)
    slowest_rejection_s: float = 0.0  # re-timed, best of 3 (see run_fuzz)
    slowest_rejection_first_s: float = 0.0  # as first measured in the run
    slowest_rejection: dict = field(default_factory=dict)
    slowest_any_s: float = 0.0
    seconds: float = 0.0
    peak_rss_mb: float = 0.0

    def to_dict(self) -> dict:
        return {"files_tried": self.files_tried, "loaded": self.loaded, "rejected": self.rejected,
                "crashes": len(self.crashes), "crash_examples": self.crashes[:5],
                "unnamed_rejections": len(self.unnamed_rejections),
                "unnamed_examples": self.unnamed_rejections[:5],
                "mismatches_with_pydicom": len(self.mismatches), "mismatch_examples": self.mismatches[:5],
                "by_class": self.by_class,
                "slowest_rejection_s": self.slowest_rejection_s, "slowest_rejection": self.slowest_rejection,
                "slowest_rejection_first_run_s": self.slowest_rejection_first_s,
                "slowest_file_s": self.slowest_any_s, "seconds": self.seconds, "peak_rss_mb": self.peak_rss_mb}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def pydicom_hu(path) -> np.ndarray | None:
    """pydicom's reading of a single-frame file: ``pixel_array`` with its Modality LUT (rescale) applied,
    float64; None if pydicom cannot decode it."""
    import warnings

    import pydicom

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = pydicom.dcmread(path, force=True)
            arr = np.asarray(ds.pixel_array, dtype=np.float64)
            slope, inter = ds.get("RescaleSlope"), ds.get("RescaleIntercept")
            if slope is None or inter is None:
                return arr  # pydicom's apply_rescale also needs both
            return arr * float(slope) + float(inter)
    except Exception:  # noqa: BLE001 - pydicom refuses the file
        return None


def compare_with_pydicom(path, scan) -> str:
    """'' if every single-frame slice the loader accepted from ``path`` has the HU pydicom gives, else
    what differs. (Multi-frame files are compared by the corpus test's own reader.)"""
    from misen_app.io.loader import load_series

    for info in scan.series:
        if info.errors or info.n_slices != 1 or info.slices[0].frame is not None:
            continue
        ours = load_series(info).array[0].astype(np.float64)
        ref = pydicom_hu(info.slices[0].path)
        if ref is None:
            return "loaded a file pydicom cannot decode"
        if ref.shape != ours.shape:
            return f"shape {ours.shape} vs pydicom {ref.shape}"
        diff = float(np.max(np.abs(ours - ref))) if ours.size else 0.0
        tol = 1e-3 * max(1.0, float(np.max(np.abs(ref))))
        if not diff <= tol:
            return f"max |HU difference| {diff:g} against pydicom"
    return ""


def check_one(path: Path) -> tuple[str, str]:
    """Scan and load one file: ('loaded' | 'rejected' | 'unnamed' | 'crash', detail)."""
    from misen_app.io.loader import LoadError, load_series, scan_path

    name = str(path)
    try:
        scan = scan_path(path)
        loaded = 0
        errors = []
        for info in scan.series:
            if info.errors:
                errors.append("; ".join(info.errors))
                continue
            try:
                vol = load_series(info)
                if not np.all(np.isfinite(vol.array)) and vol.array.dtype.kind == "f":
                    return "crash", "non-finite HU in a loaded volume"
                loaded += 1
            except LoadError as exc:
                errors.append(str(exc))
        if loaded:
            mismatch = compare_with_pydicom(path, scan)
            return ("mismatch", mismatch) if mismatch else ("loaded", "")
        named = any(s.path.startswith(name) for s in scan.skipped_files) or any(name in e for e in errors)
        detail = "; ".join([s.reason for s in scan.skipped_files][:2] + errors[:1])
        return ("rejected" if named else "unnamed"), detail
    except LoadError as exc:
        return ("rejected" if name in str(exc) or path.name in str(exc) else "unnamed"), str(exc)
    except Exception as exc:  # noqa: BLE001 - this is what the fuzzing looks for
        return "crash", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"


def run_fuzz(n: int = 10000, seed: int = 0, workdir=None, classes: list[str] | None = None,
             progress: ProgressFn | None = None, cancel: CancelToken | None = None) -> FuzzResult:
    """Write ``n`` mutants one at a time to a temporary folder and check each (see the module docstring)."""
    import pydicom

    rng = np.random.default_rng(seed)
    tmp = Path(tempfile.mkdtemp(prefix="misen-fuzz-", dir=workdir))
    res = FuzzResult()
    t_start = time.perf_counter()
    try:
        seed_paths = write_seeds(tmp / "seeds")
        seeds = []
        for p in seed_paths:
            data = p.read_bytes()
            implicit = str(pydicom.dcmread(p, stop_before_pixels=True).file_meta.TransferSyntaxUID) == \
                "1.2.840.10008.1.2"
            seeds.append((p.name, data, implicit))
        for p in seed_paths:  # warm-up (imports of the decoders), not counted
            check_one(p)
        case_dir = tmp / "case"
        case_dir.mkdir()
        slow: list[tuple[float, int, bytes, dict]] = []
        for i in range(n):
            if i % 50 == 0:
                check_cancel(cancel)
                report(progress, i / max(1, n), f"fuzzing {i}/{n}")
            name, data, implicit = seeds[int(rng.integers(0, len(seeds)))]
            mutant, applied = mutate(data, implicit, rng, classes)
            path = case_dir / f"m{i:06d}_{name}"
            path.write_bytes(mutant)
            t0 = time.perf_counter()
            outcome, detail = check_one(path)
            dt = time.perf_counter() - t0
            res.files_tried += 1
            res.slowest_any_s = max(res.slowest_any_s, dt)
            for cls in applied:
                bucket = res.by_class.setdefault(cls, {"tried": 0, "loaded": 0, "rejected": 0, "failures": 0})
                bucket["tried"] += 1
                bucket["loaded" if outcome == "loaded" else "rejected" if outcome == "rejected" else "failures"] += 1
            record = {"index": i, "seed": name, "mutations": applied, "detail": detail[:600]}
            if outcome == "loaded":
                res.loaded += 1
            elif outcome == "rejected":
                res.rejected += 1
                res.slowest_rejection_first_s = max(res.slowest_rejection_first_s, dt)
                slow.append((dt, i, mutant, record))
                slow.sort(key=lambda t: -t[0])
                del slow[8:]
            elif outcome == "unnamed":
                res.unnamed_rejections.append(record)
            elif outcome == "mismatch":
                res.mismatches.append(record)
            else:
                res.crashes.append(record)
                keep = tmp.parent / f"misen-fuzz-crash-{i:06d}.dcm" if workdir else None
                if keep is not None:
                    shutil.copy(path, keep)
            path.unlink()
        # The slowest rejections again, best of 3 each: on a shared machine a first timing can include
        # a descheduled process; the re-timed figure is what the file itself costs.
        for _, i, mutant, record in slow:
            path = case_dir / f"retime_{i:06d}.dcm"
            path.write_bytes(mutant)
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                check_one(path)
                best = min(best, time.perf_counter() - t0)
            path.unlink()
            if best > res.slowest_rejection_s:
                res.slowest_rejection_s = best
                res.slowest_rejection = {**record, "seconds": best}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res.seconds = time.perf_counter() - t_start
    res.peak_rss_mb = _peak_rss_mb()
    report(progress, 1.0, "done")
    return res
