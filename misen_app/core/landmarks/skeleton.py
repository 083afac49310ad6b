"""Curve skeletons of candidate clusters: branch points and length (thesis §4.3.6).

Cao, Tagliasacchi, Olson, Zhang & Su, "Point cloud skeletons via Laplacian-based contraction",
SMI 2010. Each iteration solves the least-squares system

    [W_L L; W_H] P' = [0; W_H P]                                   (Cao et al., Eq. 1)

with L the point-cloud Laplacian of ``robust_laplacian.point_cloud_laplacian`` (Sharp & Crane 2020),
solved as the normal equations (Lᵀ W_L² L + W_H²) P' = W_H² P with scipy.sparse; W_L grows by
``s_L = 3`` per iteration (Cao's default), W_H stays 1. pc-skeletor (the packaged implementation) does
not install as published (docs/algorithms.md §4), hence this small hand-written version.

Cao's connectivity surgery is replaced by a simpler graph step: the contracted points are
grid-sampled (``node_mm``), nodes closer than 1.8 cells are linked, the minimum spanning tree is taken,
spurs shorter than ``spur_mm`` are pruned (they come from the cluster's ragged threshold boundary), and
nodes of degree >= 3 are branch points (adjacent ones merged, docs/algorithms.md §4). The length is the
total MST edge length after pruning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Skeleton:
    nodes: np.ndarray            # (n, 3) mm
    edges: np.ndarray            # (m, 2) node indices after pruning
    n_branch_points: int
    n_end_points: int
    length_mm: float
    end_points: np.ndarray       # (k, 3)


def laplacian_contraction(points: np.ndarray, iterations: int = 3, n_neighbors: int = 12,
                          s_l: float = 3.0) -> np.ndarray:
    """Contract a point cloud (n, 3) toward its curve skeleton (Cao et al. 2010)."""
    import robust_laplacian

    p = np.asarray(points, dtype=float)
    n = p.shape[0]
    if n < 8:
        return p.copy()
    centre = p.mean(axis=0)
    scale = float(np.max(np.linalg.norm(p - centre, axis=1))) or 1.0
    q = (p - centre) / scale                     # unit scale: the weights are then scale-free
    l_mat, m_mat = robust_laplacian.point_cloud_laplacian(q, mollify_factor=1e-5,
                                                         n_neighbors=min(n_neighbors, n - 1))
    mass = np.asarray(m_mat.diagonal()).ravel()
    # Cao's W_L0 = 1e-3 * sqrt(mean area): a gentle first step
    w_l = 1.0 / np.sqrt(max(float(np.mean(mass)), 1e-12)) * 1e-1
    w_h = 1.0
    ltl = (l_mat.T @ l_mat).tocsc()
    eye = sp.identity(n, format="csc")
    for _ in range(int(iterations)):
        a = (w_l ** 2) * ltl + (w_h ** 2) * eye
        q = sp.linalg.spsolve(a, (w_h ** 2) * q)
        q = np.asarray(q).reshape(n, 3)
        w_l *= s_l
    return q * scale + centre


def _prune(adj: dict[int, set[int]], pos: np.ndarray, spur_mm: float) -> None:
    changed = True
    while changed:
        changed = False
        leaves = [v for v, nb in adj.items() if len(nb) == 1]
        for leaf in leaves:
            if leaf not in adj or len(adj[leaf]) != 1:
                continue
            path = [leaf]
            prev, cur = None, leaf
            length = 0.0
            while True:
                nbs = [u for u in adj[cur] if u != prev]
                if len(adj[cur]) != 2 and cur != leaf:
                    break
                if not nbs:
                    break
                nxt = nbs[0]
                length += float(np.linalg.norm(pos[nxt] - pos[cur]))
                prev, cur = cur, nxt
                path.append(cur)
                if len(adj[cur]) != 2:
                    break
            if len(adj[cur]) >= 3 and length < spur_mm:
                for a, b in zip(path[:-1], path[1:]):
                    adj[a].discard(b)
                    adj[b].discard(a)
                for v in path[:-1]:
                    if not adj[v]:
                        del adj[v]
                changed = True


def curve_skeleton(points: np.ndarray, node_mm: float = 1.5, spur_mm: float = 4.0,
                   contract: bool = True) -> Skeleton:
    """Curve skeleton of a cluster of surface points (mm)."""
    p = np.asarray(points, dtype=float)
    if p.shape[0] < 3:
        return Skeleton(p.copy(), np.zeros((0, 2), int), 0, min(2, p.shape[0]), 0.0, p.copy())
    q = laplacian_contraction(p) if contract else p
    cells = np.floor((q - q.min(axis=0)) / node_mm).astype(np.int64)
    _, inv = np.unique(cells, axis=0, return_inverse=True)
    inv = inv.ravel()
    nn = int(inv.max()) + 1
    nodes = np.zeros((nn, 3))
    np.add.at(nodes, inv, q)
    nodes /= np.bincount(inv, minlength=nn)[:, None]
    if nn == 1:
        return Skeleton(nodes, np.zeros((0, 2), int), 0, 1, 0.0, nodes.copy())
    tree = cKDTree(nodes)
    pairs = tree.query_pairs(1.8 * node_mm, output_type="ndarray")
    if pairs.size == 0:
        d, j = tree.query(nodes, k=2)
        pairs = np.stack([np.arange(nn), j[:, 1]], axis=1)
    w = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1) + 1e-9
    g = sp.coo_matrix((w, (pairs[:, 0], pairs[:, 1])), shape=(nn, nn))
    mst = csgraph.minimum_spanning_tree(g).tocoo()
    adj: dict[int, set[int]] = {i: set() for i in range(nn)}
    for a, b in zip(mst.row, mst.col):
        adj[int(a)].add(int(b))
        adj[int(b)].add(int(a))
    _prune(adj, nodes, spur_mm)
    edges = np.array(sorted({(min(a, b), max(a, b)) for a, nb in adj.items() for b in nb}), dtype=int).reshape(-1, 2)
    length = float(np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1).sum()) if edges.size else 0.0
    deg = {v: len(nb) for v, nb in adj.items()}
    branch = [v for v, d in deg.items() if d >= 3]
    # merge adjacent branch nodes (one junction can span two grid cells)
    n_branch = 0
    if branch:
        bset = set(branch)
        seen: set[int] = set()
        for v in branch:
            if v in seen:
                continue
            n_branch += 1
            stack = [v]
            while stack:
                u = stack.pop()
                if u in seen:
                    continue
                seen.add(u)
                stack.extend(x for x in adj[u] if x in bset and x not in seen)
    ends = [v for v, d in deg.items() if d == 1]
    return Skeleton(nodes=nodes, edges=edges, n_branch_points=n_branch, n_end_points=len(ends),
                    length_mm=length, end_points=nodes[ends] if ends else np.zeros((0, 3)))
