"""Predicted-TRE maps on the fiducials' principal-axis planes (thesis Figure 18; West et al. 2001).

:func:`principal_planes` gives the three planes through the fiducial centroid spanned by pairs of the
configuration's principal axes, each matched to the nearest standard orientation (axial / coronal /
sagittal) and signed like it so the image reads in the usual display convention.
:func:`tre_plane_figure` draws the CT resliced on those planes with predicted TRE isocontours and the
fiducials' projections, as a matplotlib Figure (Agg; no GUI needed), for a report or an export.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from misen_app.core.reslice import STANDARD_AXES, plane_points, reslice_plane


@dataclass(frozen=True)
class PrincipalPlane:
    """A display plane: ``name`` (closest standard orientation), centre, screen-right ``u``, screen-down ``v``."""

    name: str
    origin_lps: np.ndarray
    u_lps: np.ndarray
    v_lps: np.ndarray


def principal_planes(fiducials) -> list[PrincipalPlane]:
    """The three principal-axis planes of a fiducial configuration (N >= 3), LPS."""
    p = np.asarray(fiducials, dtype=float).reshape(-1, 3)
    c = p.mean(axis=0)
    d = p - c
    _, vecs = np.linalg.eigh(d.T @ d)
    axes = [vecs[:, i] for i in range(3)]
    normals = {name: np.cross(u, v) for name, (u, v) in STANDARD_AXES.items()}
    planes = []
    used: set[str] = set()
    pairs = [(0, 1), (0, 2), (1, 2)]   # normal = the remaining axis
    # Greedy match of each plane normal (remaining axis) to the standard normals.
    scores = []
    for a, b in pairs:
        n = axes[3 - a - b]
        for name, sn in normals.items():
            scores.append((abs(float(n @ sn)), (a, b), name))
    for _score, (a, b), name in sorted(scores, reverse=True):
        if name in used or any(pl[0] == (a, b) for pl in planes):
            continue
        su, sv = STANDARD_AXES[name]
        ea, eb = axes[a], axes[b]
        # u: the axis closest to the standard u, signed like it; v likewise, then re-orthogonalised.
        if abs(ea @ su) >= abs(eb @ su):
            u, v = ea, eb
        else:
            u, v = eb, ea
        u = u if u @ su >= 0 else -u
        v = v if v @ sv >= 0 else -v
        planes.append(((a, b), PrincipalPlane(name, c.copy(), u, v)))
        used.add(name)
    order = {"axial": 0, "coronal": 1, "sagittal": 2}
    return [pl for _k, pl in sorted(planes, key=lambda t: order[t[1].name])]


def tre_plane_figure(model, fle_scale: float, fiducials, volume=None, levels=(1, 2, 3, 5, 10),
                     extent_mm: float = 240.0, pixel_mm: float = 1.0, window=(400.0, 40.0),
                     title: str | None = None):
    """A Figure with the predicted TRE (``model.tre_rms_mm(points, fle_scale)``) on the three principal
    planes, over the CT when ``volume`` is given (window (width, level) HU). Returns the Figure."""
    from matplotlib.figure import Figure

    planes = principal_planes(fiducials)
    fid = np.asarray(fiducials, dtype=float).reshape(-1, 3)
    n = int(round(extent_mm / pixel_mm)) + 1
    fig = Figure(figsize=(12, 4.4))
    axs = fig.subplots(1, 3)
    lv = sorted(float(x) for x in levels)
    half = (n - 1) / 2.0 * pixel_mm
    ext = (-half, half, half, -half)
    for ax, pl in zip(axs, planes):
        pts = plane_points(pl.origin_lps, pl.u_lps, pl.v_lps, (n, n), pixel_mm)
        tre = model.tre_rms_mm(pts.reshape(-1, 3), fle_scale).reshape(n, n)
        if volume is not None:
            img = reslice_plane(volume, pl.origin_lps, pl.u_lps, pl.v_lps, (n, n), pixel_mm)
            w, l = window
            ax.imshow(np.nan_to_num(img, nan=-1000.0), cmap="gray", vmin=l - w / 2, vmax=l + w / 2, extent=ext)
        else:
            ax.set_facecolor("black")
        a = np.linspace(-half, half, n)
        cs = ax.contour(a, a, tre, levels=lv, cmap="RdYlGn_r", linewidths=1.4)
        ax.clabel(cs, fmt="%g mm", fontsize=7)
        rel = fid - pl.origin_lps
        ax.plot(rel @ pl.u_lps, rel @ pl.v_lps, "o", color="#2ecc71", ms=5, mec="black")
        ax.set_xlim(-half, half)
        ax.set_ylim(half, -half)
        ax.set_title(f"{pl.name}-like principal plane", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or f"Predicted TRE (RMS) on the landmarks' principal-axis planes", fontsize=10)
    fig.tight_layout()
    return fig
