"""A minimal DICOM header reader for the scan of plain little-endian image files.

Why hand-written: pydicom's general parser builds an element object per attribute and converts values
on access, about 1 ms per CT file in Python; scanning a 300-slice series that way costs more than
SimpleITK/GDCM's whole load. The scan needs about 30 attributes. This reader walks the elements of a
Part 10 file (preamble + "DICM", explicit VR little-endian file meta; data set explicit or implicit VR
little endian, PS3.5 section 7.1), keeps the wanted ones, skips the rest (sequences included, also of
undefined length, PS3.5 section 7.5) and stops at the pixel data, like ``stop_before_pixels``.

It returns None for anything else (no "DICM", big endian, deflate, character sets other than ASCII /
Latin-1 / UTF-8, enhanced multi-frame functional groups, DICOMDIR, malformed or cut elements, a wanted
attribute written with another VR than the standard's, e.g. Rows as DS): the caller then uses pydicom,
which also produces the error message for broken files (top-level elements out of order: pydicom too).
A wanted attribute that appears twice (two ImagePositionPatient elements, say), or sequences nested
more than MAX_SEQUENCE_DEPTH levels, raise :class:`MalformedHeader` and the file is refused: pydicom
would keep one of the two values silently, or recurse thousands of levels.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Any

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_TAG = struct.Struct("<HH")

IMPLICIT_LE = "1.2.840.10008.1.2"
EXPLICIT_LE = "1.2.840.10008.1.2.1"
#: Transfer syntaxes whose data set is explicit VR little endian (all but implicit, big endian, deflate).
_EXPLICIT_BAD = {"1.2.840.10008.1.2.2", "1.2.840.10008.1.2.1.99"}

_LONG_VRS = {b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"UC", b"UN", b"UR", b"UT"}
_ALL_VRS = _LONG_VRS | {b"AE", b"AS", b"AT", b"CS", b"DA", b"DS", b"DT", b"FL", b"FD", b"IS", b"LO", b"LT",
                        b"PN", b"SH", b"SL", b"SS", b"ST", b"SV", b"TM", b"UI", b"UL", b"US", b"UV"}

#: The VRs a wanted attribute may have in an explicit VR file (PS3.6); another VR -> pydicom decides.
_TEXT_VRS = {b"AE", b"AS", b"CS", b"DA", b"DT", b"LO", b"LT", b"PN", b"SH", b"ST", b"TM", b"UC", b"UI", b"UR",
             b"UT"}
_KIND_VRS = {"str": _TEXT_VRS, "strs": {b"DS"}, "ds": {b"DS"}, "is": {b"IS"}, "us": {b"US"}}

# (group, element) -> (keyword, kind): kind "str", "strs" (multi-valued decimal), "ds", "is", "us"
WANTED: dict[tuple[int, int], tuple[str, str]] = {
    (0x0008, 0x0005): ("SpecificCharacterSet", "str"),
    (0x0008, 0x0016): ("SOPClassUID", "str"),
    (0x0008, 0x0018): ("SOPInstanceUID", "str"),
    (0x0008, 0x0020): ("StudyDate", "str"),
    (0x0008, 0x0060): ("Modality", "str"),
    (0x0008, 0x1030): ("StudyDescription", "str"),
    (0x0008, 0x103E): ("SeriesDescription", "str"),
    (0x0010, 0x0010): ("PatientName", "str"),
    (0x0010, 0x0020): ("PatientID", "str"),
    (0x0018, 0x0050): ("SliceThickness", "ds"),
    (0x0018, 0x1164): ("ImagerPixelSpacing", "strs"),
    (0x0020, 0x000D): ("StudyInstanceUID", "str"),
    (0x0020, 0x000E): ("SeriesInstanceUID", "str"),
    (0x0020, 0x0011): ("SeriesNumber", "is"),
    (0x0020, 0x0013): ("InstanceNumber", "is"),
    (0x0020, 0x0032): ("ImagePositionPatient", "strs"),
    (0x0020, 0x0037): ("ImageOrientationPatient", "strs"),
    (0x0020, 0x0052): ("FrameOfReferenceUID", "str"),
    (0x0028, 0x0002): ("SamplesPerPixel", "us"),
    (0x0028, 0x0004): ("PhotometricInterpretation", "str"),
    (0x0028, 0x0008): ("NumberOfFrames", "is"),
    (0x0028, 0x0010): ("Rows", "us"),
    (0x0028, 0x0011): ("Columns", "us"),
    (0x0028, 0x0030): ("PixelSpacing", "strs"),
    (0x0028, 0x0100): ("BitsAllocated", "us"),
    (0x0028, 0x0101): ("BitsStored", "us"),
    (0x0028, 0x0102): ("HighBit", "us"),
    (0x0028, 0x0103): ("PixelRepresentation", "us"),
    (0x0028, 0x1052): ("RescaleIntercept", "ds"),
    (0x0028, 0x1053): ("RescaleSlope", "ds"),
    (0x3004, 0x000C): ("GridFrameOffsetVector", "strs"),
}
#: Attributes that need the full parser (functional groups, DICOMDIR records).
_FALLBACK = {(0x5200, 0x9229), (0x5200, 0x9230), (0x0004, 0x1220)}
_PIXEL_TAGS = {(0x7FE0, 0x0010), (0x7FE0, 0x0008), (0x7FE0, 0x0009)}
_CHARSETS = {"", "ISO_IR 6", "ISO_IR 100", "ISO_IR 192"}


class _Unsupported(Exception):
    """The file needs the full parser."""


#: Deeper nesting than this refuses the file (real objects nest a few levels; pydicom would recurse
#: thousands of levels before its RecursionError).
MAX_SEQUENCE_DEPTH = 64


class MalformedHeader(ValueError):
    """The data set is broken in a way pydicom would accept silently (repeated or unordered tags)."""


class _NeedMore(Exception):
    """The buffer ended inside an element."""


class FastHeader(dict):
    """Wanted attributes by keyword (``.get`` like a pydicom Dataset), plus ``file_meta``."""

    file_meta: Any
    original_encoding: tuple[bool, bool]


def _skip_undefined(buf: bytes, pos: int, implicit: bool, depth: int = 0) -> int:
    """Skip a sequence of undefined length starting at its first item; returns the position after the
    sequence delimitation item."""
    if depth > MAX_SEQUENCE_DEPTH:
        raise MalformedHeader(f"sequences nested more than {MAX_SEQUENCE_DEPTH} levels deep")
    n = len(buf)
    while True:
        if pos + 8 > n:
            raise _NeedMore
        g, e = _TAG.unpack_from(buf, pos)
        length = _U32.unpack_from(buf, pos + 4)[0]
        pos += 8
        if (g, e) == (0xFFFE, 0xE0DD):  # sequence delimitation
            return pos
        if (g, e) != (0xFFFE, 0xE000):
            raise _Unsupported("malformed sequence")
        if length != 0xFFFFFFFF:
            pos += length
            continue
        pos = _walk(buf, pos, implicit, depth + 1, None, item=True)


def _walk(buf: bytes, pos: int, implicit: bool, depth: int, out: dict | None, item: bool = False,
          whole_file: bool = False) -> int:
    """Walk elements from ``pos``; store wanted raw values in ``out`` (top level only). Returns the
    position of the pixel data tag (top level; the file size if the data set ends without one) or the
    position after the item delimiter (inside an item)."""
    n = len(buf)
    last = (-1, -1)
    while True:
        if out is not None and whole_file and pos == n:
            return n  # a data set without pixel data
        if pos + 8 > n:
            if whole_file and pos < n:
                raise _Unsupported("data set ends inside an element")
            raise _NeedMore
        g, e = _TAG.unpack_from(buf, pos)
        if item and (g, e) == (0xFFFE, 0xE00D):  # item delimitation
            return pos + 8
        if out is not None and (g, e) in _PIXEL_TAGS:
            return pos
        if out is not None and (g, e) in _FALLBACK:
            raise _Unsupported("functional groups or directory records")
        if g == 0xFFFE:
            raise _Unsupported("unexpected delimiter")
        if out is not None:
            if (g, e) in out:
                raise MalformedHeader(f"element ({g:04X},{e:04X}) appears twice in the data set")
            if (g, e) <= last:
                raise _Unsupported("elements out of order")
            last = (g, e)
        if implicit:
            vr = None
            length = _U32.unpack_from(buf, pos + 4)[0]
            pos += 8
        else:
            vr = buf[pos + 4:pos + 6]
            if vr in _LONG_VRS:
                if pos + 12 > n:
                    raise _NeedMore
                length = _U32.unpack_from(buf, pos + 8)[0]
                pos += 12
            elif vr in _ALL_VRS:
                length = _U16.unpack_from(buf, pos + 6)[0]
                pos += 8
            else:
                raise _Unsupported(f"unknown VR {vr!r}")
        if length == 0xFFFFFFFF:
            if vr not in (None, b"SQ", b"UN"):
                raise _Unsupported("undefined length on a non-sequence")
            pos = _skip_undefined(buf, pos, implicit if vr != b"UN" else True, depth)
            continue
        if out is not None and (g, e) in WANTED:
            if pos + length > n:
                raise _NeedMore
            allowed = _KIND_VRS[WANTED[(g, e)][1]]
            if vr is not None and allowed is not None and vr not in allowed:
                raise _Unsupported(f"({g:04X},{e:04X}) with VR {vr!r}")
            out[(g, e)] = buf[pos:pos + length]
        pos += length


def _decode(raw: bytes, kind: str, encoding: str) -> Any:
    if kind == "us":
        if len(raw) != 2:
            raise _Unsupported("US value of other than 2 bytes")
        return _U16.unpack_from(raw, 0)[0]
    text = raw.decode(encoding).strip("\x00 ")
    if kind == "str":
        return text
    if kind == "strs":
        return [float(v) for v in text.split("\\") if v.strip()] if text else None
    if not text:
        return None
    if kind == "ds":
        return float(text)
    f = float(text)  # IS
    if f != int(f):
        raise _Unsupported("IS value is not an integer")  # pydicom's value, then the loader refuses it
    return int(f)


def read_fast_header(fp, size: int) -> tuple[FastHeader, int] | None:
    """Parse the header of the open file ``fp`` (``size`` bytes). Returns (header, position of the pixel
    data tag or ``size`` if there is none) or None when the full parser is needed."""
    chunk = 16384
    while True:
        fp.seek(0)
        buf = fp.read(min(size, chunk))
        try:
            return _parse(buf, size)
        except MalformedHeader:
            raise
        except _NeedMore:
            if len(buf) >= size or chunk >= (8 << 20):
                return None  # cut inside the header: pydicom reports it
            chunk *= 4
        except (_Unsupported, struct.error, UnicodeDecodeError, ValueError):
            return None


def _parse(buf: bytes, size: int) -> tuple[FastHeader, int]:
    if len(buf) < 132 or buf[128:132] != b"DICM":
        raise _Unsupported("no DICM prefix")
    pos = 132
    ts = None
    while True:  # file meta: explicit VR little endian, group 0002
        if pos + 8 > len(buf):
            raise _NeedMore
        g, e = _TAG.unpack_from(buf, pos)
        if g != 0x0002:
            break
        vr = buf[pos + 4:pos + 6]
        if vr in _LONG_VRS:
            length = _U32.unpack_from(buf, pos + 8)[0]
            pos += 12
        elif vr in _ALL_VRS:
            length = _U16.unpack_from(buf, pos + 6)[0]
            pos += 8
        else:
            raise _Unsupported("file meta not in explicit VR")
        if e == 0x0010:
            ts = buf[pos:pos + length].decode("ascii").strip("\x00 ")
        pos += length
    if ts is None or ts in _EXPLICIT_BAD:
        raise _Unsupported("transfer syntax")
    implicit = ts == IMPLICIT_LE
    raw: dict = {}
    whole = len(buf) >= size
    try:
        end = _walk(buf, pos, implicit, 0, raw, whole_file=whole)
    except _NeedMore:
        if whole:
            raise _Unsupported("cut element") from None
        raise
    charset = raw.get((0x0008, 0x0005), b"").decode("ascii").strip("\x00 ")
    if charset not in _CHARSETS:
        raise _Unsupported("character set")
    encoding = "utf-8" if charset == "ISO_IR 192" else "latin-1"
    hdr = FastHeader()
    for tag, value in raw.items():
        keyword, kind = WANTED[tag]
        decoded = _decode(value, kind, encoding)
        if decoded is not None and decoded != "":
            hdr[keyword] = decoded
    hdr.file_meta = SimpleNamespace(TransferSyntaxUID=ts)
    hdr.original_encoding = (implicit, True)
    return hdr, end
