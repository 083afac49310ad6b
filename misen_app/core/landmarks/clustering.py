"""Step 5: density-based clustering of candidate vertices in mm and grouping into face/ear regions.

DBSCAN (Ester et al. 1996) on the candidate vertices' LPS positions (``dbscan_labels``: scikit-learn's
algorithm and label numbering on scipy's k-d tree and connected components; importing ``sklearn.cluster``
cost ~2.5 s CPU, a quarter of the 10-s budget of a cold ``misen landmarks`` run, see the function). The thesis used a 5 mm
radius and at least 100 vertices per cluster on 0.5 mm CT meshes (about 4-5 vertices per mm^2); we keep
the *area* those numbers imply and scale them by the measured vertex density of our mesh, so the same
rule holds at any resolution: ``min_cluster_vertices = MIN_CLUSTER_AREA_MM2 * density``. The DBSCAN
radius is 2.5 mm (thin creases are ~3 mm wide; a 5 mm ball on a strip rarely reaches the thesis's core
count) and ``min_samples`` = the vertices of a 1.5-mm-radius disc.

Grouping (thesis Fig. 39, nearest-neighbour to seeds at the extremes of the bounding box): we assign
each cluster to one of right ear, right eye, nose, left eye, left ear by its centroid in the head frame
(x lateral toward the patient's left, y posterior) with seeds at the lateral extremes for the ears and
at the front for the face, the face split at +-``NOSE_HALF_WIDTH_MM`` around the mid-sagittal plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS_MM = 2.5
CORE_RADIUS_MM = 1.5
MIN_CLUSTER_AREA_MM2 = 8.0
NOSE_HALF_WIDTH_MM = 9.0
REGIONS = ("right_ear", "right_eye", "nose", "left_eye", "left_ear")


@dataclass(frozen=True)
class Cluster:
    vertex_ids: np.ndarray       # into the mesh
    centroid_lps: np.ndarray
    centroid_head: np.ndarray
    region: str
    size: int
    extent_mm: float             # largest distance of a vertex from the centroid


@dataclass(frozen=True)
class Clustering:
    clusters: tuple[Cluster, ...]
    eps_mm: float
    min_samples: int
    min_cluster_vertices: int
    density_per_mm2: float
    n_candidates: int
    n_noise: int

    def in_region(self, region: str) -> list[Cluster]:
        return [c for c in self.clusters if c.region == region]


def vertex_density_per_mm2(mesh) -> float:
    area = float(mesh.area)
    return mesh.n_points / area if area > 0 else 1.0


def assign_region(centroid_head: np.ndarray, half_width_mm: float, half_depth_mm: float) -> str:
    """Nearest of the five seeds: ears at (+-half_width, 0), face seeds at the front (-half_depth)."""
    x, y = float(centroid_head[0]), float(centroid_head[1])
    seeds = {
        "right_ear": (-half_width_mm, 0.0),
        "left_ear": (half_width_mm, 0.0),
        "face": (0.0, -half_depth_mm),
    }
    best = min(seeds, key=lambda k: (x - seeds[k][0]) ** 2 + (y - seeds[k][1]) ** 2)
    if best != "face":
        return best
    if abs(x) <= NOSE_HALF_WIDTH_MM:
        return "nose"
    return "left_eye" if x > 0 else "right_eye"


def dbscan_labels(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (-1 noise), identical to ``sklearn.cluster.DBSCAN(eps, min_samples).fit(points).labels_``.

    The same definitions as scikit-learn's: a point's neighbourhood is every point within ``eps``
    (itself included), a core point has at least ``min_samples`` of them, clusters are the connected
    components of the core points' neighbourhood graph, numbered in the order of their lowest-index core
    point (sklearn grows clusters from the core points in index order), and a border point (not core,
    within ``eps`` of a core point) joins the lowest-numbered cluster among its core neighbours (the first
    cluster to reach it). Hand-written on ``scipy.spatial.cKDTree`` and ``scipy.sparse.csgraph`` because
    importing ``sklearn.cluster`` (which pulls ``scipy.stats``) took ~2.5 s CPU in a fresh process, longer
    than the clustering itself. ``tests/unit/test_landmark_clustering.py`` compares with sklearn."""
    import scipy.sparse as sp
    from scipy.sparse import csgraph
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float)
    n = pts.shape[0]
    labels = np.full(n, -1, np.int64)
    if n == 0:
        return labels
    pairs = cKDTree(pts).query_pairs(float(eps), output_type="ndarray")
    i, j = (pairs[:, 0], pairs[:, 1]) if pairs.size else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    count = 1 + np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    core = count >= int(min_samples)
    if not core.any():
        return labels
    cc = core[i] & core[j]
    g = sp.coo_matrix((np.ones(int(cc.sum()), np.int8), (i[cc], j[cc])), shape=(n, n))
    _, comp = csgraph.connected_components(g, directed=False)
    core_ids = np.flatnonzero(core)
    # components numbered by their lowest core index (core_ids ascending: first occurrence)
    cores_comp = comp[core_ids]
    uniq, first_at = np.unique(cores_comp, return_index=True)
    num = np.full(int(comp.max()) + 1, -1, np.int64)
    num[uniq[np.argsort(first_at)]] = np.arange(uniq.size)
    labels[core_ids] = num[cores_comp]
    # border points: the lowest-numbered cluster among their core neighbours
    big = np.iinfo(np.int64).max
    best = np.full(n, big, np.int64)
    for a, b in ((i, j), (j, i)):
        sel = core[b] & ~core[a]
        np.minimum.at(best, a[sel], labels[b[sel]])
    border = best < big
    labels[border] = best[border]
    return labels


def cluster_candidates(points_lps: np.ndarray, candidate_mask: np.ndarray, to_head, density_per_mm2: float,
                       half_width_mm: float, half_depth_mm: float, eps_mm: float = EPS_MM,
                       min_cluster_area_mm2: float = MIN_CLUSTER_AREA_MM2) -> Clustering:
    """DBSCAN of the candidate vertices, clusters below the minimum size dropped, regions assigned.

    ``to_head`` maps LPS points (n, 3) to head-frame coordinates.
    """
    ids = np.flatnonzero(candidate_mask)
    min_samples = max(3, int(round(np.pi * CORE_RADIUS_MM ** 2 * density_per_mm2)))
    min_size = max(5, int(round(min_cluster_area_mm2 * density_per_mm2)))
    if ids.size == 0:
        return Clustering((), eps_mm, min_samples, min_size, density_per_mm2, 0, 0)
    pts = points_lps[ids]
    labels = dbscan_labels(pts, eps_mm, min_samples)
    clusters = []
    for lab in np.unique(labels):
        if lab < 0:
            continue
        sel = labels == lab
        if sel.sum() < min_size:
            continue
        cp = pts[sel]
        c = cp.mean(axis=0)
        ch = to_head(c[None])[0]
        clusters.append(Cluster(vertex_ids=ids[sel], centroid_lps=c, centroid_head=ch,
                                region=assign_region(ch, half_width_mm, half_depth_mm), size=int(sel.sum()),
                                extent_mm=float(np.max(np.linalg.norm(cp - c, axis=1)))))
    clusters.sort(key=lambda c: -c.size)
    return Clustering(tuple(clusters), eps_mm, min_samples, min_size, density_per_mm2, int(ids.size),
                      int(np.sum(labels < 0)))
