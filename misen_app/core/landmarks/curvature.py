"""Principal, mean and Gaussian curvature of a triangle mesh from the normal-cycle curvature tensor.

Cohen-Steiner & Morvan, "Restricted Delaunay triangulations and normal cycle", SoCG 2003; Alliez et al.,
"Anisotropic polygonal remeshing", ACM TOG 22(3) 2003. Thesis Eq. 4.17:

    T(v) = 1/|B| * sum_e beta(e) |e ∩ B| ē ēᵀ

with beta(e) the signed dihedral angle (positive on convex edges, atan2 form, docs/algorithms.md §1).
Thesis Eqs. 4.18-4.19: C_gaussian = k_min k_max, C_mean = (k_min + k_max) / 2.

Units and signs (our convention, used by every later step): vertices in mm, the tensor divided by the
area of B, so curvatures are in mm^-1 (Gaussian in mm^-2); faces wound outward (``core.surface``), so a
convex bump (sphere seen from outside, the tragus) has C_mean > 0 and a valley (the eyelid crease at the
medial canthus) C_mean < 0. The thesis's convention is the opposite (its canthus has "high" C_mean and
its tragus C_mean < 0), i.e. its normals pointed inward; ``candidates`` flips the signs accordingly.

Neighbourhood B. The thesis uses a Euclidean ball of radius 1/100 of the bounding-box diagonal followed
by 10-ring averaging of the tensor. Clipping every edge against a per-vertex ball is a per-vertex loop;
we instead approximate the ball by ``k_ball = ceil(r / mean edge length)`` rings, summing edge tensors
and vertex areas with the ring adjacency (A + I) (so |e ∩ B| is the half-edge length attributed to each
endpoint inside B), and then apply the 10-ring averaging as 10 passes of D^-1 (A + I). Everything is
sparse-matrix products over (n_vertices, 9) arrays; no per-vertex Python loop. Hand-written because no
installed library offers this tensor with a neighbourhood in mm (VTK's vtkCurvatures is 1-ring and gives
p99 outliers of 2.8 mm^-1 on marching-cubes spheres; libigl is not a dependency).

Eigen-decomposition: the tensor is projected on the tangent plane of the smoothed area-weighted vertex
normal n, (I - n nᵀ) T (I - n nᵀ), which fixes the ambiguous normal on cylinders and planes. Of its
eigenvalues the one whose eigenvector is closest to n is dropped; the other two are the principal
curvatures (their eigenvectors are swapped: the direction of the larger |λ| is the minimum-curvature
direction, because bending is measured across edges).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class Curvature:
    """Per-vertex curvature of a mesh (arrays of length n_vertices), mm^-1 and mm^-2, outward normals."""

    k_min: np.ndarray
    k_max: np.ndarray
    mean: np.ndarray
    gaussian: np.ndarray
    normals: np.ndarray          # (n, 3) outward unit normals (smoothed)
    dir_max: np.ndarray          # (n, 3) direction of k_max
    radius_mm: float             # neighbourhood radius used (1/100 of the bbox diagonal by default)
    ball_rings: int              # rings approximating the ball
    smoothing_rings: int         # thesis: 10-ring averaging
    mean_edge_mm: float


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) float, faces (m, 3) int) of a triangle ``pyvista.PolyData``."""
    pts = np.asarray(mesh.points, dtype=float)
    faces = np.asarray(mesh.faces)
    if faces.size == 0:
        raise ValueError("mesh has no faces")
    if faces.size % 4 or np.any(faces.reshape(-1, 4)[:, 0] != 3):
        mesh = mesh.triangulate()
        faces = np.asarray(mesh.faces)
    return pts, faces.reshape(-1, 4)[:, 1:].astype(np.int64)


def adjacency(n_vertices: int, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric binary vertex adjacency (no diagonal) from triangles."""
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    a = sp.coo_matrix((np.ones(i.size, np.float32), (i, j)), shape=(n_vertices, n_vertices)).tocsr()
    a = a + a.T
    a.data[:] = 1.0
    return a.tocsr()


def ring_smoother(adj: sp.csr_matrix) -> sp.csr_matrix:
    """Row-normalised D^-1 (A + I): one pass averages each vertex over its 1-ring and itself."""
    n = adj.shape[0]
    w = (adj + sp.identity(n, dtype=np.float32, format="csr")).tocsr()
    deg = np.asarray(w.sum(axis=1)).ravel()
    return (sp.diags(1.0 / deg) @ w).tocsr()


def smooth_rings(field: np.ndarray, smoother: sp.csr_matrix, rings: int) -> np.ndarray:
    """Apply ``rings`` passes of ``smoother`` to a per-vertex field (n,) or (n, d)."""
    out = field
    for _ in range(int(rings)):
        out = smoother @ out
    return out


def face_normals_areas(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cr = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    dbl = np.linalg.norm(cr, axis=1)
    n = cr / np.maximum(dbl, 1e-30)[:, None]
    return n, 0.5 * dbl


def edge_tensors(points: np.ndarray, faces: np.ndarray):
    """Interior edges (e, 2), their dihedral angles beta (e,) and lengths (e,).

    beta = atan2((n1 x n2) . ê, n1 . n2) for the half-edge i->j of face f1 whose twin j->i lies in f2.
    Boundary and non-manifold edges contribute nothing.
    """
    nf = faces.shape[0]
    hi = faces.ravel()                               # half-edge start, face-major
    hj = faces[:, [1, 2, 0]].ravel()                 # half-edge end
    hf = np.repeat(np.arange(nf), 3)
    n_v = points.shape[0]
    key = np.minimum(hi, hj).astype(np.int64) * n_v + np.maximum(hi, hj)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    # keep keys appearing exactly twice (manifold interior edges); their two half-edges are adjacent
    uniq_start = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]]))
    counts = np.diff(np.concatenate([uniq_start, [ks.size]]))
    start = uniq_start[counts == 2]
    h1 = order[start]
    h2 = order[start + 1]
    fn, _ = face_normals_areas(points, faces)
    i, j = hi[h1], hj[h1]
    ev = points[j] - points[i]
    length = np.linalg.norm(ev, axis=1)
    e_hat = ev / np.maximum(length, 1e-30)[:, None]
    n1, n2 = fn[hf[h1]], fn[hf[h2]]
    beta = np.arctan2(np.einsum("ij,ij->i", np.cross(n1, n2), e_hat), np.einsum("ij,ij->i", n1, n2))
    # twin half-edges must run opposite ways for consistently wound faces
    consistent = hi[h2] == j
    beta = np.where(consistent, beta, 0.0)
    return np.stack([i, j], axis=1), beta, length, e_hat


def compute_curvature(mesh, radius_mm: float | None = None, smoothing_rings: int = 10,
                      ball_rings: int | None = None) -> Curvature:
    """Curvature tensor estimate (Eq. 4.17) on an outward-wound triangle mesh in mm.

    ``radius_mm`` defaults to 1/100 of the bounding-box diagonal (thesis / Alliez et al.);
    ``smoothing_rings`` is the thesis's 10-ring averaging of the tensor.
    """
    points, faces = mesh_arrays(mesh)
    n_v = points.shape[0]
    if n_v < 4 or faces.shape[0] < 2:
        raise ValueError("mesh too small for curvature estimation")
    if radius_mm is None:
        radius_mm = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) / 100.0
    edges, beta, length, e_hat = edge_tensors(points, faces)
    mean_edge = float(np.mean(length)) if length.size else 1.0
    if ball_rings is None:
        ball_rings = max(1, int(math.ceil(radius_mm / max(mean_edge, 1e-9))))
    # per-edge tensor beta |e| ē ēᵀ, split half to each endpoint (|e ∩ B| for an endpoint's half)
    te = (beta * length)[:, None, None] * e_hat[:, :, None] * e_hat[:, None, :]
    te = te.reshape(-1, 9)
    ne = edges.shape[0]
    inc = sp.coo_matrix((np.full(2 * ne, 0.5), (edges.T.ravel(), np.tile(np.arange(ne), 2))),
                        shape=(n_v, ne)).tocsr()
    tv = inc @ te
    fn, area = face_normals_areas(points, faces)
    av = np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n_v)
    nv = np.zeros((n_v, 3))
    for c in range(3):
        np.add.at(nv, faces[:, c], fn * area[:, None])
    adj = adjacency(n_v, faces)
    ring = (adj + sp.identity(n_v, dtype=np.float32, format="csr")).tocsr()
    ring.data[:] = 1.0
    ring = ring.astype(np.float64)
    tb, ab, nb = tv, av, nv
    # (A+I) applied k times sums over a weighted k-ring ~ geodesic ball; renormalise by the ring's
    # own weight growth to keep the numbers in range (it cancels in the ratio).
    for _ in range(int(ball_rings)):
        tb = ring @ tb
        ab = ring @ ab
        nb = ring @ nb
        s = float(np.max(ab)) or 1.0
        tb, ab, nb = tb / s, ab / s, nb / s
    tensor = tb / np.maximum(ab, 1e-30)[:, None]
    smoother = ring_smoother(adj)
    tensor = smooth_rings(tensor, smoother, smoothing_rings)
    nb = smooth_rings(nb, smoother, smoothing_rings)
    normals = nb / np.maximum(np.linalg.norm(nb, axis=1), 1e-30)[:, None]
    t = tensor.reshape(-1, 3, 3)
    t = 0.5 * (t + np.transpose(t, (0, 2, 1)))
    proj = np.eye(3)[None] - normals[:, :, None] * normals[:, None, :]
    t = proj @ t @ proj
    w, v = np.linalg.eigh(t)                       # ascending eigenvalues, eigenvectors as columns
    align = np.abs(np.einsum("nij,ni->nj", v, normals))   # |cos| of each eigenvector with n
    drop = np.argmax(align, axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[drop]
    lam = np.take_along_axis(w, keep, axis=1)      # two tangential eigenvalues
    vec = np.take_along_axis(v, keep[:, None, :].repeat(3, axis=1), axis=2)
    order = np.argsort(lam, axis=1)
    lam = np.take_along_axis(lam, order, axis=1)
    vec = np.take_along_axis(vec, order[:, None, :].repeat(3, axis=1), axis=2)
    k_min, k_max = lam[:, 0], lam[:, 1]
    # the eigenvector of the larger |λ| is the minimum-curvature direction; the direction of k_max
    # is therefore the other tangential eigenvector
    big = np.abs(lam[:, 1]) >= np.abs(lam[:, 0])
    dir_max = np.where(big[:, None], vec[:, :, 0], vec[:, :, 1])
    return Curvature(k_min=k_min, k_max=k_max, mean=0.5 * (k_min + k_max), gaussian=k_min * k_max,
                     normals=normals, dir_max=dir_max, radius_mm=float(radius_mm),
                     ball_rings=int(ball_rings), smoothing_rings=int(smoothing_rings), mean_edge_mm=mean_edge)
