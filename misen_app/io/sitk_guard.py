"""Sanity checks on a NIfTI/NRRD/MetaImage header before SimpleITK allocates the voxels.

:func:`check_sitk_file` reads only the header (``sitk.ImageFileReader.ReadImageInformation``) and
refuses, with the file named, before any allocation:

- anything that is not a regular file (a FIFO, /dev/zero, a directory) and files over 16 GiB;
- a header SimpleITK cannot parse (truncated, corrupted);
- a size with a zero, negative or absurd dimension, or more than :data:`MAX_VOXEL_BYTES` of voxels
  (a header claiming 65535 x 65535 x 1000 voxels is refused at once instead of allocating 8 TB);
- an uncompressed file shorter than its declared voxels (``.nii``, ``.hdr``/``.img``, raw NRRD/MHA):
  truncated data would otherwise be read as zeros or fail deep inside ITK; a compressed file whose
  declared size exceeds what the compressed bytes can hold (ratio over 1100:1, beyond deflate's limit);
- non-finite or non-positive spacing, a non-finite origin or a singular/non-finite direction matrix.

Only the header is parsed here (by SimpleITK); the checks are arithmetic on it. Written by hand because
SimpleITK has no "dry-run" limit on allocations.
"""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path

import numpy as np

MAX_VOXEL_BYTES = 4 * 1024 ** 3
MAX_FILE_BYTES = 16 * 1024 ** 3
MAX_DEFLATE_RATIO = 1100


class SitkHeaderError(ValueError):
    """A volume file refused on its header (the message names the file)."""


def _pixel_bytes(reader) -> int:
    import SimpleITK as sitk

    try:
        per = sitk.GetPixelIDValueAsString(reader.GetPixelID())
    except Exception:  # noqa: BLE001
        per = ""
    sizes = {"8-bit": 1, "16-bit": 2, "32-bit": 4, "64-bit": 8}
    b = next((v for k, v in sizes.items() if k in per), 8)
    return b * max(1, int(reader.GetNumberOfComponents()))


def _compressed(path: Path, reader) -> bool:
    name = path.name.lower()
    if name.endswith(".gz"):
        return True
    try:
        keys = {k: reader.GetMetaData(k) for k in reader.GetMetaDataKeys()}
    except Exception:  # noqa: BLE001
        keys = {}
    enc = str(keys.get("NRRD_encoding", keys.get("encoding", ""))).lower()
    if enc and enc not in ("raw",):
        return True
    if name.endswith((".mha", ".mhd")):
        try:
            head = path.read_bytes()[:4096].decode("latin-1")
        except OSError:
            head = ""
        return "compresseddata = true" in head.lower()
    if name.endswith((".nrrd", ".nhdr")) and not enc:
        try:
            head = path.read_bytes()[:4096].decode("latin-1").lower()
        except OSError:
            head = ""
        return "encoding: raw" not in head
    return False


def _data_bytes(path: Path) -> int:
    """Bytes that can hold voxels: the file itself, or its .img / detached data file."""
    name = path.name.lower()
    size = path.stat().st_size
    if name.endswith(".hdr"):
        img = path.with_suffix(".img")
        return img.stat().st_size if img.is_file() else 0
    return size


def check_sitk_file(path) -> None:
    """Raise :class:`SitkHeaderError` naming ``path`` if its header cannot be trusted (module docstring)."""
    import SimpleITK as sitk

    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as exc:
        raise SitkHeaderError(f"cannot read {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SitkHeaderError(f"{p} is not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise SitkHeaderError(f"{p} is {st.st_size / 1024 ** 3:.0f} GiB: too large to be a CT volume")
    if st.st_size == 0:
        raise SitkHeaderError(f"{p} is empty")
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(p))
    shown = sitk.ProcessObject.GetGlobalWarningDisplay()
    sitk.ProcessObject.SetGlobalWarningDisplay(False)  # ITK's warnings about a bad header go to stderr
    try:
        reader.ReadImageInformation()
    except Exception as exc:  # noqa: BLE001 - ITK raises RuntimeError with C++ text
        text = str(exc).strip().splitlines()
        reason = text[-1].strip() if text else "unreadable header"
        if len(reason) > 160:
            reason = reason[:157] + "..."
        raise SitkHeaderError(f"cannot read {p}: {reason}") from None
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(shown)
    size = [int(v) for v in reader.GetSize()]
    if not size or any(v <= 0 for v in size) or any(v > 1_000_000 for v in size):
        raise SitkHeaderError(f"{p}: the header declares an impossible size {size}")
    voxels = math.prod(size)
    nbytes = voxels * _pixel_bytes(reader)
    if nbytes > MAX_VOXEL_BYTES:
        raise SitkHeaderError(f"{p}: the header declares {' x '.join(map(str, size))} voxels "
                              f"({nbytes / 1024 ** 3:.1f} GiB), more than the {MAX_VOXEL_BYTES / 1024 ** 3:.0f} GiB "
                              "a volume may take; refused before reading")
    data = _data_bytes(p)
    if _compressed(p, reader):
        if nbytes > max(data, 1) * MAX_DEFLATE_RATIO:
            raise SitkHeaderError(f"{p}: {nbytes / 1e6:.1f} MB of voxels cannot come from {data} compressed "
                                  "bytes (corrupted header)")
    elif data < nbytes:
        raise SitkHeaderError(f"{p}: the file holds {data} bytes but its header declares {nbytes} bytes of "
                              "voxels (truncated?)")
    spacing = np.asarray(reader.GetSpacing(), float)
    origin = np.asarray(reader.GetOrigin(), float)
    direction = np.asarray(reader.GetDirection(), float)
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0) or np.any(spacing > 1e4):
        raise SitkHeaderError(f"{p}: invalid voxel spacing {spacing.tolist()}")
    if not np.all(np.isfinite(origin)) or np.any(np.abs(origin) > 1e7):
        raise SitkHeaderError(f"{p}: invalid origin {origin.tolist()}")
    n = len(size)
    if direction.size != n * n or not np.all(np.isfinite(direction)):
        raise SitkHeaderError(f"{p}: invalid direction matrix")
    if abs(float(np.linalg.det(direction.reshape(n, n)))) < 1e-6:
        raise SitkHeaderError(f"{p}: the direction matrix is singular (axes are parallel)")
