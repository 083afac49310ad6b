"""Safety of a trajectory: clearance of the instrument tube from critical structures, and the motor strip.

Critical structures are a boolean mask on the volume's voxel grid (a threshold segmentation such as
contrast-filled vessels, a painted region, or labels of the phantom's label volume). The clearance is
sampled trilinearly along the path from the distance (mm) of the voxel centres around each point to the
nearest critical voxel centre: the values of the Euclidean distance transform of the mask's complement
(``scipy.ndimage.distance_transform_edt`` with the voxel spacing). The transform of the whole CT cost
26-29 s CPU once per mask on the demo head (512 x 512 x 425); only the few voxels around the path are ever
read, so :class:`NearestCritical` gives those same values where they are asked for: a k-d tree
(``scipy.spatial.cKDTree``) over the mask's boundary voxels -- the nearest critical voxel centre to any
voxel centre outside the mask has a face-neighbour outside the mask (a step from it toward the point
shortens every non-zero axis gap, which on the grid is at least one voxel), so the boundary suffices and
the answer is exact. It is built once per mask (in the job that makes the mask; ~0.5 s on the demo head:
``misen bench kocher --critical`` and ``misen bench planning-clearance`` measure both ways in one run).
:func:`distance_map_mm` (the whole transform, cached by the mask's hash) stays for what needs a full map.
The clearance of the instrument is ``distance - half a voxel - instrument radius``: the half voxel moves
the measurement from the critical voxel's centre to its face, the radius from the axis to the tube's wall.
Negative clearance means the tube intersects the structure.

Thesis 2.3.1.1: "The entry site must [be] at least 1 cm anterior to the coronal suture to avoid the motor
strip." :func:`motor_strip_check` measures the entry's distance anterior to a user-marked coronal suture
(points along it, a plane fitted through them) along the head's anterior axis.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from misen_app.core.volume import Volume
from misen_app.core.planning.trajectory import Trajectory

DEFAULT_MARGIN_MM = 3.0
MOTOR_STRIP_MARGIN_MM = 10.0


class SafetyError(ValueError):
    """A critical-structure mask that does not fit the volume, or an empty/invalid suture."""


_EDT_CACHE: "OrderedDict[str, np.ndarray]" = OrderedDict()
_EDT_LOCK = threading.Lock()
_EDT_CACHE_SIZE = 4


def _edt_key(mask: np.ndarray, spacing_kji: tuple[float, ...]) -> str:
    h = hashlib.sha1()
    h.update(np.asarray(mask.shape, dtype="<i8").tobytes())
    h.update(np.asarray(spacing_kji, dtype="<f8").tobytes())
    h.update(np.packbits(mask, axis=None).tobytes())
    return h.hexdigest()


def distance_map_mm(mask: np.ndarray, spacing_kji) -> np.ndarray:
    """Distance (mm, float32) from every voxel centre to the nearest ``True`` voxel centre (0 inside).
    Cached by mask content and spacing; an empty mask gives +inf everywhere."""
    mask = np.asarray(mask, dtype=bool)
    spacing_kji = tuple(float(s) for s in spacing_kji)
    key = _edt_key(mask, spacing_kji)
    with _EDT_LOCK:
        if key in _EDT_CACHE:
            _EDT_CACHE.move_to_end(key)
            return _EDT_CACHE[key]
    if not mask.any():
        dist = np.full(mask.shape, np.inf, dtype=np.float32)
    else:
        from scipy import ndimage

        dist = ndimage.distance_transform_edt(~mask, sampling=spacing_kji).astype(np.float32)
    dist.setflags(write=False)
    with _EDT_LOCK:
        _EDT_CACHE[key] = dist
        while len(_EDT_CACHE) > _EDT_CACHE_SIZE:
            _EDT_CACHE.popitem(last=False)
    return dist


class NearestCritical:
    """The distance (mm) from voxel centres to the nearest ``True`` voxel centre of ``mask`` -- the values
    of :func:`distance_map_mm` (0 inside, +inf for an empty mask), computed only where asked (module
    docstring). Picklable: a worker process builds it and hands it over."""

    def __init__(self, mask: np.ndarray, spacing_kji) -> None:
        from scipy import ndimage
        from scipy.spatial import cKDTree

        mask = np.asarray(mask, dtype=bool)
        self.shape = mask.shape
        self.spacing_kji = np.asarray([float(s) for s in spacing_kji])
        self._mask = mask
        idx = np.argwhere(mask)
        self.tree = None
        if len(idx):
            lo = np.maximum(idx.min(axis=0) - 1, 0)
            hi = np.minimum(idx.max(axis=0) + 2, mask.shape)
            box = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
            # face-neighbours only (the default structure); the CT's own border is no outside
            edge = box & ~ndimage.binary_erosion(box, border_value=1)
            self.tree = cKDTree((np.argwhere(edge) + lo) * self.spacing_kji)

    def at_voxels(self, kji: np.ndarray) -> np.ndarray:
        """Distance (mm, float32 as the transform's map) at integer voxel indices ``kji`` (n x 3)."""
        kji = np.asarray(kji, dtype=np.intp).reshape(-1, 3)
        if self.tree is None:
            return np.full(len(kji), np.inf, dtype=np.float32)
        d, _ = self.tree.query(kji * self.spacing_kji)
        d = d.astype(np.float32)
        d[self._mask[kji[:, 0], kji[:, 1], kji[:, 2]]] = 0.0
        return d

    def interpolate(self, coords_kji: np.ndarray) -> np.ndarray:
        """Trilinear interpolation of the distances at fractional voxel positions inside the grid (n x 3),
        as ``ndimage.map_coordinates(distance map, order=1, mode="nearest")`` does on the full map (a
        non-empty mask: an empty one has no finite distance to interpolate)."""
        c = np.asarray(coords_kji, dtype=float).reshape(-1, 3)
        dims = np.asarray(self.shape)
        base = np.clip(np.floor(c).astype(np.intp), 0, np.maximum(dims - 2, 0))
        frac = np.clip(c - base, 0.0, 1.0)
        frac[:, dims < 2] = 0.0
        corners = np.array([[a, b, g] for a in (0, 1) for b in (0, 1) for g in (0, 1)])
        vox = np.minimum(base[:, None, :] + corners[None], dims - 1)          # n x 8 x 3
        flat = np.ravel_multi_index(vox.reshape(-1, 3).T, self.shape)
        uniq, inv = np.unique(flat, return_inverse=True)
        vals = self.at_voxels(np.column_stack(np.unravel_index(uniq, self.shape)))[inv].reshape(-1, 8)
        w = np.where(corners[None], frac[:, None, :], 1.0 - frac[:, None, :]).prod(axis=2)   # n x 8
        return (w * vals).sum(axis=1)


@dataclass
class CriticalStructures:
    """A critical-structure mask (``mask[k, j, i]``, same shape as ``volume.array``) with a name and the
    volume geometry it lives on. ``description`` says how it was made (for reports)."""

    volume: Volume
    mask: np.ndarray
    name: str = "critical"
    description: str = ""

    def __post_init__(self) -> None:
        self.mask = np.asarray(self.mask, dtype=bool)
        if self.mask.shape != self.volume.shape:
            raise SafetyError(f"critical mask shape {self.mask.shape} does not match the volume "
                              f"{self.volume.shape}")

    @property
    def voxel_count(self) -> int:
        return int(self.mask.sum())

    def nearest(self) -> NearestCritical:
        """The :class:`NearestCritical` of the mask, built once per mask object (replace ``mask`` rather
        than editing it in place, as for a volume's array); :meth:`use_nearest` hands over one built
        elsewhere (a worker process)."""
        cached = self.__dict__.get("_nearest")
        if cached is not None and cached[0] is self.mask:
            return cached[1]
        sp = self.volume.spacing  # (i, j, k)
        near = NearestCritical(self.mask, (sp[2], sp[1], sp[0]))
        self.__dict__["_nearest"] = (self.mask, near)
        return near

    def use_nearest(self, near: NearestCritical) -> None:
        """Use ``near`` (built from this mask, e.g. by the job that made it) for the distance queries."""
        if tuple(near.shape) != tuple(self.mask.shape):
            raise SafetyError(f"distance index shape {near.shape} does not match the mask {self.mask.shape}")
        self.__dict__["_nearest"] = (self.mask, near)

    def distance_map(self) -> np.ndarray:
        """:func:`distance_map_mm` of the whole mask (the full transform: seconds to half a minute on a CT;
        the clearance does not need it), looked up once per mask object: the cache's key hashes the whole
        mask (~25 ms for a 512 x 512 x 425 CT)."""
        cached = self.__dict__.get("_distance_map")
        if cached is not None and cached[0] is self.mask:
            return cached[1]
        sp = self.volume.spacing  # (i, j, k)
        dist = distance_map_mm(self.mask, (sp[2], sp[1], sp[0]))
        self.__dict__["_distance_map"] = (self.mask, dist, bool(self.mask.any()))
        return dist

    def _has_voxels(self) -> bool:
        cached = self.__dict__.get("_distance_map")
        return cached[2] if cached is not None and cached[0] is self.mask else bool(self.mask.any())

    def distance_mm(self, points_lps) -> np.ndarray:
        """Distance (mm) from LPS points to the nearest critical voxel's face (>= 0; 0 inside)."""
        return self._distance_mm(points_lps, full_map=False)

    def distance_mm_from_map(self, points_lps) -> np.ndarray:
        """:meth:`distance_mm` sampled from the full distance map (:meth:`distance_map`): the former way,
        the reference the benchmarks and tests compare with."""
        return self._distance_mm(points_lps, full_map=True)

    def _distance_mm(self, points_lps, full_map: bool) -> np.ndarray:
        ijk = self.volume.lps_to_voxel_points(points_lps)
        dims = np.array(self.volume.dims_ijk, dtype=float)
        inside = np.all((ijk >= -0.5) & (ijk <= dims - 0.5), axis=1)
        coords = np.clip(ijk, 0, dims - 1)[:, ::-1]
        if full_map:
            dist = self.distance_map()
            if not self._has_voxels():
                return np.full(len(np.atleast_2d(points_lps)), np.inf)
            from scipy import ndimage

            d = ndimage.map_coordinates(dist, coords.T, order=1, mode="nearest").astype(float)
        else:
            near = self.nearest()
            if near.tree is None:
                return np.full(len(np.atleast_2d(points_lps)), np.inf)
            d = near.interpolate(coords)
        half_voxel = 0.5 * float(np.min(self.volume.spacing))
        d = np.maximum(d - half_voxel, 0.0)
        # Outside the grid the mask says nothing: add the distance to the grid (a lower bound stays valid).
        out = ~inside
        if out.any():
            gap = np.linalg.norm((ijk[out] - np.clip(ijk[out], 0, dims - 1)) * self.volume.spacing, axis=1)
            d[out] = d[out] + gap
        return d


class FullMapCriticalStructures(CriticalStructures):
    """:class:`CriticalStructures` whose distances come from the whole distance transform
    (:meth:`~CriticalStructures.distance_mm_from_map`): the former way, the benchmarks' reference."""

    def distance_mm(self, points_lps) -> np.ndarray:
        return self.distance_mm_from_map(points_lps)


@dataclass(frozen=True)
class ClearanceProfile:
    """Clearance of the instrument tube along the path: ``s_mm`` from the entry, ``clearance_mm`` (tube
    wall to the nearest critical voxel; < 0 = intersecting), the minimum and where it is, and the
    warnings (below ``margin_mm``)."""

    s_mm: np.ndarray
    clearance_mm: np.ndarray
    min_clearance_mm: float
    min_at_s_mm: float
    min_at_lps: np.ndarray
    margin_mm: float
    structure: str
    warnings: tuple[str, ...]


def clearance_profile(traj: Trajectory, critical: CriticalStructures, *, margin_mm: float = DEFAULT_MARGIN_MM,
                      step_mm: float = 0.5) -> ClearanceProfile:
    """Minimum distance between the tube of the instrument radius and the critical structures, along
    the path entry -> target, with a warning when it falls below ``margin_mm``."""
    if not np.isfinite(margin_mm) or margin_mm < 0:
        raise SafetyError(f"safety margin must be >= 0 mm, got {margin_mm}")
    s, pts = traj.sample_path(step_mm)
    clear = critical.distance_mm(pts) - traj.radius_mm
    i = int(np.argmin(clear))
    m = float(clear[i])
    warnings: list[str] = []
    if m < 0:
        warnings.append(f"trajectory {traj.name!r} passes through {critical.name} "
                        f"({-m:.1f} mm overlap at {s[i]:.1f} mm from the entry)")
    elif m < margin_mm:
        warnings.append(f"trajectory {traj.name!r} passes {m:.1f} mm from {critical.name} at "
                        f"{s[i]:.1f} mm from the entry (margin {margin_mm:.1f} mm)")
    return ClearanceProfile(s, clear, m, float(s[i]), pts[i], float(margin_mm), critical.name, tuple(warnings))


# --- building masks ----------------------------------------------------------------------------

def intracranial_mask(volume: Volume, bone_hu: float = 300.0, erode_mm: float = 2.0) -> np.ndarray:
    """Voxels inside the skull: the bone mask (closed by 2 voxels) has its holes filled slice by slice along each of the three
    array axes (a slice where the skull is a closed ring encloses the brain; near the skull base and the
    foramen magnum only some orientations close, so the union is taken), minus the bone, eroded by
    ``erode_mm`` to drop the partial-volume rim at the inner table."""
    from scipy import ndimage

    bone = volume.array >= bone_hu
    # Close gaps of up to ~2 voxels (thin temporal squama, partial volume) so the rings are closed.
    closed = ndimage.binary_closing(bone, iterations=2, border_value=0) | bone
    filled = np.zeros_like(bone)
    for axis in range(3):
        b = np.moveaxis(closed, axis, 0)
        f = np.moveaxis(filled, axis, 0)
        for k in range(b.shape[0]):
            if b[k].any():
                f[k] |= ndimage.binary_fill_holes(b[k])
    inside = filled & ~closed
    if erode_mm > 0:
        r = max(1, int(round(erode_mm / float(np.min(volume.spacing)))))
        inside = ndimage.binary_erosion(inside, iterations=r)
    return inside


def threshold_mask(volume: Volume, low_hu: float, high_hu: float | None = None, *,
                   inside_skull: bool = True) -> np.ndarray:
    """Critical voxels by threshold (e.g. contrast-filled vessels: ``low_hu`` ~ 150), restricted to the
    intracranial space so that skull and its partial-volume rim are not flagged."""
    a = volume.array
    m = a >= low_hu
    if high_hu is not None:
        m &= a <= high_hu
    if inside_skull:
        m &= intracranial_mask(volume)
    return m


def label_mask(labels: np.ndarray, values) -> np.ndarray:
    """Critical voxels from a label volume: voxels whose label is in ``values``."""
    vals = [int(v) for v in values]
    if not vals:
        raise SafetyError("no label values chosen as critical")
    return np.isin(np.asarray(labels), vals)


def critical_from_labels(volume: Volume, labels: np.ndarray, label_names: dict[int, str] | None,
                         names=None) -> CriticalStructures:
    """Critical structures from a label volume: the labels named in ``names`` (names or numbers), by
    default every label whose name mentions a vessel, artery, vein or sinus (all non-zero labels when
    there are no names)."""
    labels = np.asarray(labels)
    label_names = {int(k): str(v) for k, v in (label_names or {}).items()}
    if names:
        by_name = {v.lower(): k for k, v in label_names.items()}
        values = []
        for n in names:
            n = str(n).strip()
            if n.lstrip("-").isdigit():
                values.append(int(n))
            elif n.lower() in by_name:
                values.append(by_name[n.lower()])
            else:
                raise SafetyError(f"unknown label {n!r}; known: {sorted(label_names.values())}")
    elif label_names:
        keys = ("vessel", "arter", "vein", "sinus", "venous")
        values = [k for k, v in label_names.items() if any(w in v.lower() for w in keys)]
        if not values:
            raise SafetyError(f"no vessel-like label among {sorted(label_names.values())}; name the labels")
    else:
        values = [int(v) for v in np.unique(labels) if v != 0]
    chosen = ", ".join(label_names.get(v, str(v)) for v in values)
    return CriticalStructures(volume, label_mask(labels, values), name=chosen or "labels",
                              description=f"labels {chosen}")


# --- motor strip -------------------------------------------------------------------------------

@dataclass(frozen=True)
class MotorStripCheck:
    """Distance of the entry anterior to the coronal suture (mm; negative = behind it) and a warning
    when it is less than ``margin_mm`` (thesis 2.3.1.1: at least 1 cm anterior)."""

    anterior_mm: float
    margin_mm: float
    warnings: tuple[str, ...]


def motor_strip_check(entry_lps, suture_points_lps, anterior_axis_lps=(0.0, -1.0, 0.0), *,
                      margin_mm: float = MOTOR_STRIP_MARGIN_MM) -> MotorStripCheck:
    """Signed distance of ``entry_lps`` anterior to the coronal suture marked by ``suture_points_lps``.

    With one or two points the suture is the plane through their mean perpendicular to the anterior
    axis; with three or more a least-squares plane is fitted (SVD) and oriented with the anterior axis
    (its normal is used when it is within 45 deg of the axis, else the axis, since a marked suture that
    runs front-to-back is not a coronal suture)."""
    e = np.asarray(entry_lps, dtype=float).reshape(3)
    pts = np.atleast_2d(np.asarray(suture_points_lps, dtype=float))
    if pts.size == 0 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise SafetyError("the coronal suture needs at least one finite LPS point")
    a = np.asarray(anterior_axis_lps, dtype=float)
    a = a / np.linalg.norm(a)
    c = pts.mean(axis=0)
    n = a
    if len(pts) >= 3:
        _, sv, vt = np.linalg.svd(pts - c)
        cand = vt[2]
        if sv[1] > 1e-6:
            if cand @ a < 0:
                cand = -cand
            if cand @ a > np.cos(np.radians(45)):
                n = cand
    # The entry's distance anterior: in front of the suture plane along its normal.
    anterior = float((e - c) @ n)
    warnings = ()
    if anterior < margin_mm:
        if anterior < 0:
            warnings = (f"entry lies {-anterior:.1f} mm behind the coronal suture (motor strip; keep at "
                        f"least {margin_mm:.0f} mm anterior)",)
        else:
            warnings = (f"entry lies only {anterior:.1f} mm anterior to the coronal suture (motor strip; "
                        f"keep at least {margin_mm:.0f} mm anterior)",)
    return MotorStripCheck(anterior, float(margin_mm), warnings)
