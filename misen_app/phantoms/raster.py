"""Block-sparse rasterisation of layered implicit surfaces into a CT volume with partial-volume effects.

A phantom is a list of *fields* (signed distance functions of head coordinates, mm, negative inside)
and an ordered list of *layers* ("paint region ``field < -depth`` with ``hu`` and ``label``"); a
later layer overrides an earlier one where it is present. Rasterising into a scanner grid:

1. The grid is cut into cubic blocks of ``block`` voxels. Every field is evaluated at the block
   centres only. As the fields are distance bounds, ``|f(centre)| > margin`` (half the block diagonal
   times a safety factor plus the ramp) proves the block lies wholly inside or outside that layer.
2. Per block, the last layer that covers the block completely fixes a constant; only blocks where a
   later layer has a boundary ("mixed" blocks, a few percent of the volume) are evaluated per voxel.
3. Partial volume: per voxel the occupancy of a layer is the fraction of the voxel's box inside the
   surface, approximated analytically from the signed distance: ``o = clip(1/2 - f / w, 0, 1)`` with
   ``w`` the extent of the voxel box along the surface normal times ``ramp`` (2: a slightly wider
   edge, like a CT's point spread, avoids terracing of isosurfaces). ``w`` comes from the field's
   finite-difference gradient per voxel, ``w = ramp * |(h_i df/di, h_j df/dj, h_k df/dk)|``, which
   also normalises CSG results that are distance *bounds* with ``|grad f| != 1`` (subtractions, blends),
   so ``f / |grad f|`` acts as the distance (``normalise_gradient=False``: ``w = ramp * spacing``). A layer blends
   ``v <- v + o (hu - v)``; the label is the layer's wherever ``o >= 1/2``.
   Alternatively ``supersampling = n`` averages hard occupancies at ``n^3`` sub-voxel points (the
   slow reference path used by ``misen bench phantom``).

This is hand-written because no library rasterises CSG distance fields with anti-aliasing into an
arbitrary oblique grid; the result agrees with supersampling to a few HU (see tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from misen_app.pipelines.progress import CancelToken, ProgressFn, check_cancel, report

FieldFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Layer:
    """Paint ``hu``/``label`` where ``sign * fields[field](p) + depth < 0`` (``depth`` mm below that
    surface; ``sign = -1`` paints the outside of the field's surface, reusing its evaluation)."""

    name: str
    label: int
    hu: float
    field: str
    depth: float = 0.0
    sign: float = 1.0
    solid: bool = False     # occupancy 1 across the whole edge ramp; a later ``sign=-1`` layer of the
    #                         same field then applies the partial volume once (no double blending)


@dataclass(frozen=True)
class RasterStats:
    n_blocks: int
    n_mixed_blocks: int
    field_voxel_evaluations: dict
    field_seconds: dict


def _voxel_offsets(block: int) -> np.ndarray:
    """(block^3, 3) offsets (i, j, k) inside a block, in (k, j, i) C order."""
    r = np.arange(block)
    kk, jj, ii = np.meshgrid(r, r, r, indexing="ij")
    return np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1).astype(np.float64)


def _block_centre_values(fields, layers, used_fields, A, B, nb, h, lipschitz, pad):
    """Each field at every block centre, evaluated coarse-to-fine: on blocks of ``2B`` voxels first;
    only where a coarse block is near one of the field's surfaces are its eight sub-blocks evaluated
    (elsewhere the coarse value classifies the sub-blocks correctly, as the coarse block is wholly
    inside or outside)."""
    nbk, nbj, nbi = nb
    step, org = A[:3, :3], A[:3, 3]
    C = 2
    nck, ncj, nci = -(-nbk // C), -(-nbj // C), -(-nbi // C)
    ck, cj, ci = np.meshgrid(np.arange(nck), np.arange(ncj), np.arange(nci), indexing="ij")
    cidx = np.stack([ci.ravel(), cj.ravel(), ck.ravel()], axis=1).astype(np.float64) * (C * B)
    cc = (cidx + (C * B - 1) / 2.0) @ step.T + org
    margin_c = lipschitz * 0.5 * float(np.sqrt(np.sum((C * B * h) ** 2))) + pad
    bk, bj, bi = np.meshgrid(np.arange(nbk), np.arange(nbj), np.arange(nbi), indexing="ij")
    parent = ((bk // C) * ncj + (bj // C)) * nci + (bi // C)
    parent = parent.ravel()
    fidx = np.stack([bi.ravel(), bj.ravel(), bk.ravel()], axis=1).astype(np.float64) * B
    fc = (fidx + (B - 1) / 2.0) @ step.T + org
    out = {}
    for name in used_fields:
        fn = fields[name]
        cv = np.asarray(fn(*(cc[:, a].astype(np.float32) for a in range(3))), dtype=np.float32)
        near = np.zeros(len(cv), dtype=bool)
        for ly in layers:
            if ly.field == name:
                near |= np.abs(np.float32(ly.sign) * cv + np.float32(ly.depth)) <= margin_c
        vals = cv[parent].copy()
        sel = np.flatnonzero(near[parent])
        if len(sel):
            vals[sel] = np.asarray(fn(*(fc[sel, a].astype(np.float32) for a in range(3))), dtype=np.float32)
        out[name] = vals
    return out


def rasterize(fields: dict[str, FieldFn], layers: Sequence[Layer], voxel_to_head: np.ndarray,
              shape_kji: tuple[int, int, int], *, background_hu: float = -1000.0, background_label: int = 0,
              block: int = 8, supersampling: int = 1, lipschitz: float = 1.15, ramp: float = 2.0,
              normalise_gradient: bool = True,
              progress: ProgressFn | None = None, cancel: CancelToken | None = None,
              ) -> tuple[np.ndarray, np.ndarray, RasterStats]:
    """Rasterise ``layers`` into a ``shape_kji`` float32 HU array and a uint8 label array.

    ``voxel_to_head`` (4x4) maps voxel index (i, j, k, 1) to head coordinates (mm), the frame the
    fields are written in.
    """
    K, J, I = (int(s) for s in shape_kji)
    B = int(block)
    if B < 2:
        raise ValueError("block must be >= 2 voxels")
    ss = max(1, int(supersampling))
    A = np.asarray(voxel_to_head, dtype=np.float64)
    step = A[:3, :3]                      # columns: head-frame step of i, j, k
    h = np.linalg.norm(step, axis=0)      # voxel size along i, j, k
    nbk, nbj, nbi = -(-K // B), -(-J // B), -(-I // B)
    nblocks = nbk * nbj * nbi
    bk, bj, bi = np.meshgrid(np.arange(nbk), np.arange(nbj), np.arange(nbi), indexing="ij")
    bidx = np.stack([bi.ravel(), bj.ravel(), bk.ravel()], axis=1).astype(np.float64) * B  # block origins ijk
    half_diag = 0.5 * float(np.sqrt(np.sum((B * h) ** 2)))
    anisotropic = float(h.max() / h.min()) > 1.05
    w_iso = float(h.mean()) * ramp
    w_max = float(np.sqrt(np.sum(h ** 2))) * ramp
    margin = lipschitz * half_diag + 0.5 * w_max + 0.25

    used_fields = sorted({ly.field for ly in layers})
    centre_vals = _block_centre_values(fields, layers, used_fields, A, B, (nbk, nbj, nbi), h, lipschitz,
                                       0.5 * w_max + 0.25)
    report(progress, 0.03, "classifying blocks")
    check_cancel(cancel)

    nl = len(layers)
    inside = np.zeros((nl, nblocks), dtype=bool)
    boundary = np.zeros((nl, nblocks), dtype=bool)
    for li, ly in enumerate(layers):
        v = np.float32(ly.sign) * centre_vals[ly.field] + np.float32(ly.depth - (w_max if ly.solid else 0.0))
        inside[li] = v < -margin
        boundary[li] = np.abs(v) <= margin
    # last layer covering each block completely (-1 = none)
    top = np.full(nblocks, -1, dtype=np.int64)
    for li in range(nl):
        top[inside[li]] = li
    hu_table = np.array([background_hu] + [ly.hu for ly in layers], dtype=np.float32)
    lab_table = np.array([background_label] + [ly.label for ly in layers], dtype=np.uint8)
    const_hu = hu_table[top + 1]
    const_lab = lab_table[top + 1]
    active = boundary & (np.arange(nl)[:, None] > top[None, :])
    mixed = np.flatnonzero(active.any(axis=0))
    n_mixed = len(mixed)
    pos_in_mixed = np.full(nblocks, -1, dtype=np.int64)
    pos_in_mixed[mixed] = np.arange(n_mixed)
    nvox = B ** 3
    fine = np.repeat(const_hu[mixed][:, None], nvox, axis=1) if n_mixed else np.zeros((0, nvox), np.float32)
    fine_lab = np.repeat(const_lab[mixed][:, None], nvox, axis=1) if n_mixed else np.zeros((0, nvox), np.uint8)
    offsets = _voxel_offsets(B)
    org_blocks = (bidx @ step.T + A[:3, 3]).astype(np.float32)          # head coords of block voxel 0
    d_head = (offsets @ step.T).T.astype(np.float32)                     # (3, B^3) in-block offsets

    if ss > 1:
        sub = (np.arange(ss) + 0.5) / ss - 0.5
        sk, sj, si = np.meshgrid(sub, sub, sub, indexing="ij")
        sub_offsets = np.stack([si.ravel(), sj.ravel(), sk.ravel()], axis=1)
    else:
        sub_offsets = np.zeros((1, 3))
    label_pass = int(np.argmin(np.linalg.norm(sub_offsets, axis=1)))

    # which mixed blocks each field must be evaluated on
    field_blocks: dict[str, np.ndarray] = {}
    for name in used_fields:
        sel = np.zeros(nblocks, dtype=bool)
        for li, ly in enumerate(layers):
            if ly.field == name:
                sel |= active[li]
        field_blocks[name] = np.flatnonzero(sel)
    evals = {name: int(len(b) * nvox * len(sub_offsets)) for name, b in field_blocks.items()}
    total_work = max(1, sum(evals.values()))
    done_work = 0
    last_use = {ly.field: li for li, ly in enumerate(layers)}

    import time as _time

    field_seconds = {name: 0.0 for name in used_fields}
    acc = np.zeros_like(fine) if ss > 1 else None
    for pi, so in enumerate(sub_offsets):
        cur = fine.copy() if ss > 1 else fine
        cur_lab = fine_lab.copy() if ss > 1 else fine_lab
        cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for li, ly in enumerate(layers):
            check_cancel(cancel)
            blocks_l = np.flatnonzero(active[li])
            if len(blocks_l) == 0:
                continue
            if ly.field not in cache:
                fb = field_blocks[ly.field]
                vals = np.empty((len(fb), nvox), dtype=np.float32)
                chunk = max(1, 2_000_000 // nvox)
                fn = fields[ly.field]
                for c0 in range(0, len(fb), chunk):
                    check_cancel(cancel)
                    cb = fb[c0:c0 + chunk]
                    base = org_blocks[cb]
                    px = base[:, 0:1] + (d_head[0] + np.float32(so @ step[0]))[None, :]
                    py = base[:, 1:2] + (d_head[1] + np.float32(so @ step[1]))[None, :]
                    pz = base[:, 2:3] + (d_head[2] + np.float32(so @ step[2]))[None, :]
                    px, py, pz = px.ravel(), py.ravel(), pz.ravel()
                    t_f = _time.perf_counter()
                    vals[c0:c0 + len(cb)] = np.asarray(fn(px, py, pz), dtype=np.float32).reshape(len(cb), nvox)
                    field_seconds[ly.field] += _time.perf_counter() - t_f
                    done_work += len(cb) * nvox
                    report(progress, 0.05 + 0.9 * done_work / total_work, f"evaluating {ly.field}")
                if ss == 1 and (anisotropic or normalise_gradient):
                    v4 = vals.reshape(-1, B, B, B)
                    gk, gj, gi = np.gradient(v4, axis=(1, 2, 3), edge_order=2 if B >= 3 else 1)
                    w = np.sqrt(gk * gk + gj * gj + gi * gi).reshape(len(fb), nvox) * np.float32(ramp)
                    np.maximum(w, np.float32(1e-3), out=w)
                else:
                    w = None
                pos = np.full(nblocks, -1, dtype=np.int64)
                pos[fb] = np.arange(len(fb))
                cache[ly.field] = (vals, pos, w)
            vals, pos, w = cache[ly.field]
            rows = pos[blocks_l]
            whole = len(rows) == len(vals)        # the layer uses every block of its field (in order)
            f = vals * np.float32(ly.sign) if whole else vals[rows] * np.float32(ly.sign)
            if ly.depth:
                f += np.float32(ly.depth)
            shift = np.float32(1.0 if ly.solid else 0.0)
            if ss > 1:
                o = (f < 0).astype(np.float32) if not ly.solid else (f < np.float32(0.5 * w_max)).astype(np.float32)
            elif w is None:
                o = np.clip(0.5 + shift - f / np.float32(w_iso), 0.0, 1.0)
            else:
                o = np.clip(0.5 + shift - f / (w if whole else w[rows]), 0.0, 1.0)
            mrows = pos_in_mixed[blocks_l]
            c = cur[mrows]
            c += o * (np.float32(ly.hu) - c)
            cur[mrows] = c
            del c
            if ss == 1 or pi == label_pass:
                lab = cur_lab[mrows]
                lab[(f < 0) if ly.solid else (o >= 0.5)] = ly.label
                cur_lab[mrows] = lab
            if last_use[ly.field] == li:
                del cache[ly.field]
        if ss > 1:
            acc += cur
            if pi == label_pass:
                fine_lab = cur_lab
    if ss > 1:
        fine = acc / np.float32(len(sub_offsets))

    report(progress, 0.96, "assembling volume")
    # write straight into the (padded) output through a block-ordered view: no transposed copies
    Kp, Jp, Ip = nbk * B, nbj * B, nbi * B
    hu = np.empty((Kp, Jp, Ip), dtype=np.float32)
    labels = np.empty((Kp, Jp, Ip), dtype=np.uint8)
    mk, mj, mi = np.unravel_index(mixed, (nbk, nbj, nbi))
    for arr, const, data in ((hu, const_hu, fine), (labels, const_lab, fine_lab)):
        view = arr.reshape(nbk, B, nbj, B, nbi, B).transpose(0, 2, 4, 1, 3, 5)
        view[...] = const.reshape(nbk, nbj, nbi, 1, 1, 1)
        if n_mixed:
            view[mk, mj, mi] = data.reshape(n_mixed, B, B, B)
    del fine, fine_lab
    if (Kp, Jp, Ip) != (K, J, I):
        hu = np.ascontiguousarray(hu[:K, :J, :I])
        labels = np.ascontiguousarray(labels[:K, :J, :I])
    stats = RasterStats(n_blocks=int(nblocks), n_mixed_blocks=int(n_mixed), field_voxel_evaluations=evals,
                        field_seconds=field_seconds)
    return hu, labels, stats
