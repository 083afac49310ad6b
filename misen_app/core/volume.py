"""The image volume: a 3D array plus a 4x4 voxel-to-LPS matrix (DICOM patient coordinates, mm).

Conventions (used everywhere in misen_app):

- ``array`` has shape ``(n_slices, n_rows, n_columns)``, indexed ``array[k, j, i]``.
- ``voxel_to_lps`` maps the homogeneous voxel index ``(i, j, k, 1)`` (column, row, slice) to
  ``(x, y, z, 1)`` in LPS millimetres: x toward the patient's left, y posterior, z superior.
  Its first three columns are the column, row and slice step vectors (direction times spacing);
  the fourth is the LPS position of voxel (0, 0, 0), i.e. the first slice's ImagePositionPatient.
- Values are Hounsfield units for CT (float32 or int16).

This is the same layout as ``pyvista.ImageData`` with ``array.ravel(order="C")`` as point data.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np


_SHA_GUARD = threading.Lock()


class GeometryError(ValueError):
    """A malformed voxel-to-LPS matrix or array shape."""


@dataclass
class Volume:
    """A 3D image in LPS space. ``metadata`` holds non-geometric facts (UIDs, modality, description);
    ``warnings`` what the reader noticed (gantry tilt resampled, missing slices, ...)."""

    array: np.ndarray
    voxel_to_lps: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.array = np.asarray(self.array)
        if self.array.ndim != 3:
            raise GeometryError(f"volume array must be 3D, got shape {self.array.shape}")
        m = np.asarray(self.voxel_to_lps, dtype=float)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise GeometryError("voxel_to_lps must be a finite 4x4 matrix")
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise GeometryError("voxel_to_lps last row must be [0, 0, 0, 1]")
        if abs(np.linalg.det(m[:3, :3])) < 1e-9:
            raise GeometryError("voxel_to_lps is singular (zero spacing or parallel axes)")
        self.voxel_to_lps = m

    # --- geometry -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(n_slices, n_rows, n_columns)``."""
        return tuple(int(s) for s in self.array.shape)  # type: ignore[return-value]

    @property
    def dims_ijk(self) -> tuple[int, int, int]:
        """Number of voxels along (i, j, k) = (columns, rows, slices)."""
        k, j, i = self.shape
        return (i, j, k)

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size along (i, j, k) in mm."""
        return np.linalg.norm(self.voxel_to_lps[:3, :3], axis=0)

    @property
    def origin_lps(self) -> np.ndarray:
        """LPS position (mm) of voxel (0, 0, 0)."""
        return self.voxel_to_lps[:3, 3].copy()

    @property
    def direction(self) -> np.ndarray:
        """3x3 matrix whose columns are the unit i, j, k axes in LPS."""
        return self.voxel_to_lps[:3, :3] / self.spacing

    @property
    def lps_to_voxel(self) -> np.ndarray:
        """Inverse of ``voxel_to_lps``: LPS mm -> continuous voxel index (i, j, k)."""
        return np.linalg.inv(self.voxel_to_lps)

    def voxel_to_lps_points(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel indices (N, 3) as (i, j, k) -> LPS points (N, 3)."""
        ijk = np.atleast_2d(np.asarray(ijk, dtype=float))
        return ijk @ self.voxel_to_lps[:3, :3].T + self.voxel_to_lps[:3, 3]

    def lps_to_voxel_points(self, points_lps: np.ndarray) -> np.ndarray:
        """LPS points (N, 3) -> continuous voxel indices (N, 3) as (i, j, k)."""
        p = np.atleast_2d(np.asarray(points_lps, dtype=float))
        inv = self.lps_to_voxel
        return p @ inv[:3, :3].T + inv[:3, 3]

    def corners_lps(self) -> np.ndarray:
        """The 8 corner voxel centres in LPS (8, 3)."""
        ni, nj, nk = (d - 1 for d in self.dims_ijk)
        c = np.array([[i, j, k] for i in (0, ni) for j in (0, nj) for k in (0, nk)], dtype=float)
        return self.voxel_to_lps_points(c)

    def bounds_lps(self) -> np.ndarray:
        """Axis-aligned LPS bounding box of the voxel centres, ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``."""
        c = self.corners_lps()
        return np.stack([c.min(axis=0), c.max(axis=0)])

    def center_lps(self) -> np.ndarray:
        """LPS position of the volume's centre."""
        return self.voxel_to_lps_points((np.array(self.dims_ijk, dtype=float) - 1) / 2.0)[0]

    # --- sampling -------------------------------------------------------------------------
    def sample(self, points_lps: np.ndarray, order: int = 1, outside: float = np.nan) -> np.ndarray:
        """Values at LPS points (trilinear for ``order=1``); ``outside`` beyond the voxel centres."""
        from scipy import ndimage

        ijk = self.lps_to_voxel_points(points_lps)
        dims = np.array(self.dims_ijk, dtype=float)
        tol = 1e-6
        inside = np.all((ijk >= -tol) & (ijk <= dims - 1 + tol), axis=1)
        coords = np.clip(ijk, 0, dims - 1)[:, ::-1].T  # (k, j, i) rows for map_coordinates
        a = self.array
        # 8/16-bit integers (a cached demo CT is int16) are exact in float32: ndimage reads them as they are
        # into a float32 output, the same values without copying the whole CT (0.1-0.5 s a call) to float32
        small_int = a.dtype.kind in "iu" and a.dtype.itemsize <= 2
        vals = ndimage.map_coordinates(a if small_int else a.astype(np.float32, copy=False), coords, order=order,
                                       mode="nearest", output=np.float32)
        out = vals.astype(float)
        out[~inside] = outside
        return out

    # --- identity -------------------------------------------------------------------------
    def identity_sha256(self) -> str:
        """:meth:`content_sha256`, computed once per array object and cached on the volume (about a second
        for a 512 x 512 x 300 CT: the app computes it in the loading job, off the GUI thread, and every later
        user -- a new plan, the audit log, the result identity -- reads the cache). Replacing ``array`` or
        ``voxel_to_lps`` recomputes it; an array edited in place must be replaced (or call
        :meth:`content_sha256`, which always hashes). Thread-safe: a second caller waits for the first."""
        key = (id(self.array), self.array.shape, self.array.dtype.str, self.voxel_to_lps.tobytes())
        cached = self.__dict__.get("_identity_sha")
        if cached is not None and cached[0] is self.array and cached[1] == key:
            return cached[2]
        with _SHA_GUARD:
            lock = self.__dict__.setdefault("_identity_sha_lock", threading.Lock())
        with lock:
            cached = self.__dict__.get("_identity_sha")
            if cached is not None and cached[0] is self.array and cached[1] == key:
                return cached[2]
            sha = self.content_sha256()
            self.__dict__["_identity_sha"] = (self.array, key, sha)
            return sha

    def identity_sha256_cached(self) -> bool:
        """Is :meth:`identity_sha256` known without hashing?"""
        cached = self.__dict__.get("_identity_sha")
        return (cached is not None and cached[0] is self.array
                and cached[1] == (id(self.array), self.array.shape, self.array.dtype.str, self.voxel_to_lps.tobytes()))

    def __getstate__(self):  # pickling (isolated worker processes): no lock, the cache travels
        state = dict(self.__dict__)
        state.pop("_identity_sha_lock", None)
        state.pop("_misen_display_copy", None)   # the 3D view's copy (misen_app.gui.view3d): the GUI's only
        return state

    def __setstate__(self, state):
        cached = state.get("_identity_sha")
        if cached is not None:  # id() of the unpickled array differs: re-key the cache to it
            arr = state["array"]
            if cached[0] is arr:
                state["_identity_sha"] = (arr, (id(arr),) + tuple(cached[1][1:]), cached[2])
            else:
                state.pop("_identity_sha")
        self.__dict__.update(state)

    def content_sha256(self) -> str:
        """SHA-256 over voxel values (as little-endian float32), shape and voxel_to_lps (rounded to 1e-6 mm).
        A plan stores it to refuse loading against another volume."""
        h = hashlib.sha256()
        h.update(np.asarray(self.shape, dtype="<i8").tobytes())
        h.update(np.round(self.voxel_to_lps, 6).astype("<f8").tobytes())
        a = np.ascontiguousarray(self.array, dtype="<f4")
        step = max(1, a.shape[0] // 64)
        for k0 in range(0, a.shape[0], step):
            h.update(a[k0:k0 + step].tobytes())
        return h.hexdigest()

    # --- conversions ----------------------------------------------------------------------
    def to_pyvista(self, name: str = "HU"):
        """A ``pyvista.ImageData`` with the same LPS geometry (direction matrix honoured)."""
        import pyvista as pv

        img = pv.ImageData(dimensions=self.dims_ijk, spacing=tuple(self.spacing),
                           origin=tuple(self.origin_lps))
        img.direction_matrix = self.direction
        img.point_data[name] = np.ascontiguousarray(self.array).ravel(order="C")
        img.set_active_scalars(name)
        return img

    @classmethod
    def from_spacing(cls, array: np.ndarray, spacing_ijk=(1.0, 1.0, 1.0), origin_lps=(0.0, 0.0, 0.0),
                     direction=None, **kw) -> "Volume":
        """Build from spacing (i, j, k), origin and a 3x3 direction (columns = unit i, j, k axes)."""
        d = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
        m = np.eye(4)
        m[:3, :3] = d * np.asarray(spacing_ijk, dtype=float)
        m[:3, 3] = origin_lps
        return cls(array=array, voxel_to_lps=m, **kw)
