"""Pane overlays drawn with OpenCV on the image itself (no Qt): detections, picks, epipolar curves,
reprojections (AR check) and the movement alarm border. The camera grid draws them on its worker
thread, so the GUI thread only shows finished images (and ``misen bench cameras`` measures exactly this).
Colours are BGR."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PICK = (40, 220, 40)
DETECT = (255, 200, 0)
EPI = (0, 200, 255)
REPROJ = (255, 60, 255)
ENTRY = (0, 140, 255)
ALARM = (0, 0, 255)


@dataclass
class PaneOverlay:
    """What to draw on one pane (pixel coordinates of the full-resolution image)."""

    detections: list[np.ndarray] = field(default_factory=list)      # polygons / point sets (n, 2)
    corners: np.ndarray | None = None                               # detected board corners (n, 2)
    picks: dict[str, tuple[float, float]] = field(default_factory=dict)
    epipolar: dict[str, np.ndarray] = field(default_factory=dict)   # name -> curve (m, 2)
    reprojections: dict[str, tuple[float, float]] = field(default_factory=dict)
    entry: tuple[float, float] | None = None
    alarm: bool = False
    status: str = ""
    labels: bool = True


def draw_overlay(image: np.ndarray, ov: PaneOverlay, scale: float = 1.0) -> np.ndarray:
    """Draw ``ov`` onto ``image`` (modified in place and returned). ``scale``: image pixels per
    original pixel (the pane may be a downscaled copy)."""
    import cv2

    h, w = image.shape[:2]
    th = max(1, int(round(2 * min(1.0, scale * 1.5))))
    sh = 4  # fixed-point shift for sub-pixel drawing

    def pt(p):
        return (int(round((p[0] + 0.5) * scale * (1 << sh) - 0.5 * (1 << sh))),
                int(round((p[1] + 0.5) * scale * (1 << sh) - 0.5 * (1 << sh))))

    for poly in ov.detections:
        poly = np.asarray(poly, float)
        if len(poly) >= 3:
            q = np.array([pt(p) for p in poly], np.int32).reshape(-1, 1, 2)
            cv2.polylines(image, [q], True, DETECT, th, cv2.LINE_AA, sh)
        else:
            for p in poly:
                cv2.circle(image, pt(p), 3 << sh, DETECT, th, cv2.LINE_AA, sh)
    if ov.corners is not None and len(ov.corners):
        for p in np.asarray(ov.corners, float):
            cv2.circle(image, pt(p), 3 << sh, DETECT, 1, cv2.LINE_AA, sh)
    for name, curve in ov.epipolar.items():
        # keep the part near the pane and at most 16 vertices (the curve is nearly straight; thick
        # anti-aliased polylines cost per segment: 200 segments took ~7 ms a frame)
        curve = (np.asarray(curve, float) + 0.5) * scale - 0.5       # pane pixels (as pt())
        if len(curve) < 2:
            continue
        near = (curve[:, 0] > -w) & (curve[:, 0] < 2 * w) & (curve[:, 1] > -h) & (curve[:, 1] < 2 * h)
        idx = np.nonzero(near)[0]
        if len(idx) < 2:
            continue
        curve = curve[idx[0]:idx[-1] + 1]
        if len(curve) > 16:
            curve = curve[np.linspace(0, len(curve) - 1, 16).round().astype(int)]
        q = np.round(curve * (1 << sh)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(image, [q], False, EPI, th, cv2.LINE_AA, sh)
    for name, p in ov.reprojections.items():
        c = pt(p)
        r = 7 << sh
        cv2.line(image, (c[0] - r, c[1]), (c[0] + r, c[1]), REPROJ, th, cv2.LINE_AA, sh)
        cv2.line(image, (c[0], c[1] - r), (c[0], c[1] + r), REPROJ, th, cv2.LINE_AA, sh)
    if ov.entry is not None:
        cv2.drawMarker(image, (int(ov.entry[0] * scale), int(ov.entry[1] * scale)), ENTRY, cv2.MARKER_DIAMOND,
                       14, th, cv2.LINE_AA)
    for name, p in ov.picks.items():
        c = pt(p)
        cv2.circle(image, c, 5 << sh, PICK, th, cv2.LINE_AA, sh)
        if ov.labels:
            cv2.putText(image, name, (c[0] // (1 << sh) + 7, c[1] // (1 << sh) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4, PICK, 1, cv2.LINE_AA)
    if ov.alarm:
        b = max(4, int(min(h, w) * 0.02))
        cv2.rectangle(image, (0, 0), (w - 1, h - 1), ALARM, b)
    if ov.status:
        cv2.putText(image, ov.status, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def epipolar_overlays(cameras, picks: dict[str, dict[str, tuple[float, float]]], target: str
                      ) -> dict[str, np.ndarray]:
    """Epipolar curves in camera ``target`` of every pick already made in the other cameras
    (``picks``: ``{point: {camera_id: (u, v)}}``), keyed ``"point@camera"``."""
    by_id = {c.id: c for c in cameras}
    cam = by_id[target]
    out = {}
    for name, views in picks.items():
        if target in views:
            continue
        for cid, uv in views.items():
            if cid in by_id and cid != target:
                curve = by_id[cid].epipolar_curve(cam, uv)
                if len(curve):
                    keep = cam.in_image(curve, -200)
                    out[f"{name}@{cid}"] = curve[keep]
    return out


def compose_pane(image: np.ndarray, pane_size: tuple[int, int], ov: PaneOverlay | None) -> np.ndarray:
    """The pane image: ``image`` scaled to fit ``pane_size`` (w, h), overlays drawn at pane resolution,
    returned RGB (what a QImage wants). The camera grid's worker thread calls this for every frame."""
    import cv2

    h, w = image.shape[:2]
    pw, ph = pane_size
    s = min(pw / w, ph / h)
    size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
    small = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR if s > 0.5 else cv2.INTER_NEAREST)
    if small.ndim == 2:
        small = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    if ov is not None:
        draw_overlay(small, ov, scale=s)
    return cv2.cvtColor(small, cv2.COLOR_BGR2RGB)
