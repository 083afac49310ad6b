"""Step 5: density-based clustering of candidate vertices in mm and grouping into face/ear regions.

DBSCAN (Ester et al. 1996, sklearn) on the candidate vertices' LPS positions. The thesis used a 5 mm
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


def cluster_candidates(points_lps: np.ndarray, candidate_mask: np.ndarray, to_head, density_per_mm2: float,
                       half_width_mm: float, half_depth_mm: float, eps_mm: float = EPS_MM,
                       min_cluster_area_mm2: float = MIN_CLUSTER_AREA_MM2) -> Clustering:
    """DBSCAN of the candidate vertices, clusters below the minimum size dropped, regions assigned.

    ``to_head`` maps LPS points (n, 3) to head-frame coordinates.
    """
    from sklearn.cluster import DBSCAN

    ids = np.flatnonzero(candidate_mask)
    min_samples = max(3, int(round(np.pi * CORE_RADIUS_MM ** 2 * density_per_mm2)))
    min_size = max(5, int(round(min_cluster_area_mm2 * density_per_mm2)))
    if ids.size == 0:
        return Clustering((), eps_mm, min_samples, min_size, density_per_mm2, 0, 0)
    pts = points_lps[ids]
    labels = DBSCAN(eps=eps_mm, min_samples=min_samples).fit(pts).labels_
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
