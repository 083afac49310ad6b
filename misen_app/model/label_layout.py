"""One label-placement routine for the slice views and the 3D view (screen pixels, no Qt).

Labels of markers must not overprint each other, other markers, or the fixed texts of a view (edge
letters, corner read-outs). :func:`place_labels` puts each label at the first free spot among eight
positions around its marker (right, left, above, below, then the diagonals); when none is free it tries
rings further out and marks the label ``leader`` (the view draws a line from the label to its marker).
Crowded markers (most neighbours) are placed first, so they get the near spots. Hand-written because the
layout libraries (e.g. VTK's label placer) drop colliding labels instead of moving them -- which is how
only two of four landmark labels showed in 3D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlacedLabel:
    index: int
    x: float          # top-left corner, px
    y: float
    w: float
    h: float
    leader: bool      # drawn away from its marker: connect them with a line

    def rect(self) -> tuple[float, float, float, float]:
        return self.x, self.y, self.w, self.h


def _overlap(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    dx = min(ax + aw, bx + bw) - max(ax, bx)
    dy = min(ay + ah, by + bh) - max(ay, by)
    return dx * dy if dx > 0 and dy > 0 else 0.0


def _candidates(x, y, r, w, h, ring: int):
    g = r + 3.0 + ring * (h + 4.0)
    d = g * 0.72
    return [(x + g, y - h / 2), (x - g - w, y - h / 2), (x - w / 2, y - g - h), (x - w / 2, y + g),
            (x + d, y - d - h), (x + d, y + d), (x - d - w, y - d - h), (x - d - w, y + d)]


def place_labels(anchors, sizes, radii=None, bounds=None, obstacles=(), rings: int = 4) -> list[PlacedLabel]:
    """Positions for labels of size ``sizes[i] = (w, h)`` px next to markers at ``anchors[i] = (x, y)``
    with radius ``radii[i]`` px, inside ``bounds = (width, height)`` and clear of ``obstacles``
    (rectangles ``(x, y, w, h)``, e.g. the edge letters) and of every marker. Returns one
    :class:`PlacedLabel` per anchor, in input order."""
    a = np.asarray(anchors, float).reshape(-1, 2)
    s = np.asarray(sizes, float).reshape(-1, 2)
    n = len(a)
    r = np.full(n, 4.0) if radii is None else np.asarray(radii, float).reshape(n)
    markers = [(a[i, 0] - r[i], a[i, 1] - r[i], 2 * r[i], 2 * r[i]) for i in range(n)]
    fixed = [tuple(map(float, o)) for o in obstacles]
    placed: dict[int, PlacedLabel] = {}
    if n == 0:
        return []
    d = np.linalg.norm(a[:, None, :] - a[None, :, :], axis=-1)
    crowd = (d < 60.0).sum(axis=1)
    order = sorted(range(n), key=lambda i: (-crowd[i], a[i, 0], a[i, 1]))
    for i in order:
        w, h = s[i]
        best, best_cost = None, None
        for ring in range(rings + 1):
            for x, y in _candidates(a[i, 0], a[i, 1], r[i], w, h, ring):
                rect = (x, y, w, h)
                cost = sum(_overlap(rect, p.rect()) for p in placed.values())
                cost += sum(_overlap(rect, m) for j, m in enumerate(markers) if j != i)
                cost += sum(_overlap(rect, o) for o in fixed)
                if bounds is not None:
                    bw, bh = bounds
                    outside = w * h - _overlap(rect, (0.0, 0.0, float(bw), float(bh)))
                    cost += 4.0 * outside
                cost += 1e-3 * ring  # prefer the near ring among equals
                if best_cost is None or cost < best_cost:
                    best, best_cost = (x, y, ring), cost
                if cost < 1e-2:
                    break
            if best_cost is not None and best_cost < 1e-2:
                break
        x, y, ring = best
        placed[i] = PlacedLabel(i, float(x), float(y), float(w), float(h), ring > 0)
    return [placed[i] for i in range(n)]
