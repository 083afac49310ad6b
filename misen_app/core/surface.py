"""Iso-surfaces of a CT volume in LPS millimetres with outward-oriented triangles.

``extract_isosurface`` runs VTK's flying edges (Schroeder et al. 2015) on ``Volume.to_pyvista()``, so
the direction matrix and spacing are honoured and the vertices come out in LPS mm. VTK's SMP backend is
switched to ``STDThread`` (about 2.5x faster than the wheel's sequential default on 2 cores).

Winding (see ``docs/algorithms.md`` §2): the sign of the triangle normals depends on the extractor and
on the handedness of ``voxel_to_lps`` (a left-handed voxel grid flips it). We therefore never trust the
extractor: the orientation is decided from the image itself. At a sample of faces the HU value is read
a little way along +n and -n; for a bright object (HU above ``level_hu`` inside) an outward normal points
to the lower value. If most faces disagree, all faces are flipped. This works for open surfaces (head
cut by the scan range), where the signed-volume test is unreliable.

The result has point data ``"Normals"`` (outward unit vertex normals) and a field-data entry
``"level_hu"``.
"""

from __future__ import annotations

import numpy as np

from misen_app.core.volume import Volume


class SurfaceError(ValueError):
    """No surface could be extracted (empty mask, level outside the data range, ...)."""


_SMP_SET = False


def _set_smp_backend() -> None:
    global _SMP_SET
    if _SMP_SET:
        return
    try:
        # vtkmodules, not ``import vtk``: the latter loads every VTK module (~1.3 s CPU on a cold process)
        from vtkmodules.vtkCommonCore import vtkSMPTools

        vtkSMPTools.SetBackend("STDThread")
    except Exception:  # noqa: BLE001 - an older VTK without the backend keeps its default
        pass
    _SMP_SET = True


def _downsampled(volume: Volume, step: int, array: np.ndarray) -> Volume:
    if step == 1:
        return Volume(array=array, voxel_to_lps=volume.voxel_to_lps)
    m = volume.voxel_to_lps.copy()
    m[:3, :3] = m[:3, :3] * step
    return Volume(array=array[::step, ::step, ::step], voxel_to_lps=m)


def _largest_region(mesh):
    """The largest connected region of a triangle ``PolyData`` (unused points left in; ``clean`` drops
    them). ``vtkPolyDataConnectivityFilter`` copies the region's cells in their input order, as pyvista's
    ``connectivity("largest")`` ends up doing after a second, labelling pass over its output (4-5x the CPU:
    0.37 vs 0.08 s on a 100k-vertex skin); after ``clean`` the meshes are identical
    (``tests/unit/test_surface.py``)."""
    import pyvista as pv
    from vtkmodules.vtkFiltersCore import vtkPolyDataConnectivityFilter

    alg = vtkPolyDataConnectivityFilter()
    alg.SetInputData(mesh)
    alg.SetExtractionModeToLargestRegion()
    alg.Update()
    return pv.wrap(alg.GetOutput())


def orient_outward(mesh, volume: Volume, level_hu: float, n_samples: int = 2000,
                   probe_mm: float | None = None, seed: int = 0):
    """Flip ``mesh``'s faces if their normals point into the bright side of ``volume``.

    Returns ``(mesh, fraction_outward_before)``. ``probe_mm`` defaults to one voxel (the largest spacing).
    """
    import pyvista as pv

    if mesh.n_cells == 0:
        return mesh, 1.0
    probe = float(probe_mm if probe_mm is not None else np.max(volume.spacing))
    rng = np.random.default_rng(seed)
    n_cells = mesh.n_cells
    idx = rng.choice(n_cells, size=min(n_samples, n_cells), replace=False)
    faces = mesh.faces.reshape(-1, 4)[idx, 1:]
    pts = np.asarray(mesh.points)
    a, b, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    n = n[ok] / norm[ok, None]
    centre = ((a + b + c) / 3.0)[ok]
    outside = volume.sample(centre + probe * n, outside=np.nan)
    inside = volume.sample(centre - probe * n, outside=np.nan)
    valid = np.isfinite(outside) & np.isfinite(inside) & (outside != inside)
    if not np.any(valid):
        return mesh, 1.0
    frac_out = float(np.mean(outside[valid] < inside[valid]))
    if frac_out < 0.5:
        mesh = pv.PolyData(mesh.points.copy(), faces=mesh.faces.reshape(-1, 4)[:, [0, 1, 3, 2]].ravel())
    return mesh, frac_out


def extract_isosurface(volume: Volume, level_hu: float, mask: np.ndarray | None = None, step: int = 1,
                       smooth: int = 0, decimate: float = 0.0, largest: bool = False,
                       fill_value: float | None = None):
    """Triangulated iso-surface of ``volume`` at ``level_hu`` as ``pyvista.PolyData`` in LPS mm.

    Parameters
    ----------
    volume : the CT (HU).
    level_hu : iso-value; the object is the region with HU above it.
    mask : optional boolean array (same shape as ``volume.array``); voxels outside are set to
        ``fill_value`` (default: the volume minimum), so only the masked object produces a surface.
    step : take every ``step``-th voxel along each axis before contouring (coarser, faster).
    smooth : iterations of windowed-sinc smoothing (``vtkWindowedSincPolyDataFilter``, pass band 0.1),
        0 = none. It barely shrinks the surface, unlike Laplacian smoothing.
    decimate : target reduction in [0, 1) for quadric decimation, 0 = none.
    largest : keep only the largest connected surface.

    Returns a triangle mesh whose triangles wind counter-clockwise seen from outside (normals point
    from high HU to low HU), with point data ``"Normals"``.
    """
    import pyvista as pv

    if not isinstance(volume, Volume):
        raise TypeError("volume must be a misen_app.core.volume.Volume")
    step = int(step)
    if step < 1:
        raise ValueError("step must be >= 1")
    if not 0.0 <= float(decimate) < 1.0:
        raise ValueError("decimate must be in [0, 1)")
    arr = volume.array
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != arr.shape:
            raise ValueError(f"mask shape {mask.shape} != volume shape {arr.shape}")
        if not mask.any():
            raise SurfaceError("mask is empty")
        fv = float(np.min(arr)) if fill_value is None else float(fill_value)
        arr = np.where(mask, arr, np.asarray(fv, dtype=arr.dtype))
    lo, hi = float(np.min(arr)), float(np.max(arr))
    if not lo < level_hu < hi:
        raise SurfaceError(f"iso-level {level_hu} HU is outside the data range [{lo}, {hi}]")
    _set_smp_backend()
    sub = _downsampled(volume, step, arr)
    img = sub.to_pyvista()
    mesh = img.contour([float(level_hu)], scalars="HU", method="flying_edges")
    if mesh.n_cells == 0:
        raise SurfaceError("the iso-surface is empty")
    mesh = mesh.triangulate()
    if largest:
        mesh = _largest_region(mesh)
    mesh = pv.PolyData(mesh.points.astype(float), faces=mesh.faces)
    if decimate > 0:
        mesh = mesh.decimate(float(decimate))
    if smooth > 0:
        mesh = mesh.smooth_taubin(n_iter=int(smooth), pass_band=0.1)
    mesh = mesh.clean()
    mesh = pv.PolyData(np.asarray(mesh.points, dtype=float), faces=mesh.faces)
    mesh, _ = orient_outward(mesh, sub, level_hu)
    mesh = mesh.compute_normals(cell_normals=False, point_normals=True, consistent_normals=False,
                                auto_orient_normals=False, split_vertices=False)
    mesh.field_data["level_hu"] = np.array([float(level_hu)])
    return mesh


def signed_volume_mm3(mesh) -> float:
    """Signed enclosed volume sum(x0 . (x1 x x2)) / 6; positive for an outward-wound closed surface."""
    f = mesh.faces.reshape(-1, 4)[:, 1:]
    p = np.asarray(mesh.points)
    return float(np.einsum("ij,ij->i", p[f[:, 0]], np.cross(p[f[:, 1]], p[f[:, 2]])).sum() / 6.0)
