"""The camera grid: one live pane per :class:`~misen_app.io.cameras.base.CameraSource`.

Each pane has a worker thread (plain ``threading``; it never touches widgets) that waits for the
source's newest frame, crops it to the pane's zoom window, scales it, draws the overlays
(:func:`misen_app.core.photogrammetry.overlay.compose_pane`; optional detection, e.g. the calibration
board, also runs there) and hands the finished RGB image to the GUI thread through a queued Qt signal.
The GUI thread only paints. Per-pane status line: camera id, state, frames per second, the source's
message (e.g. "autofocus could not be locked").

Mouse: left click = pick (emits ``picked(camera_id, u, v)`` in full-resolution pixel coordinates,
OpenCV convention), wheel = zoom about the cursor, double click or right click = whole image.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import Callable

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from misen_app.core.photogrammetry.overlay import PaneOverlay, compose_pane
from misen_app.io.cameras.base import CameraSource, CameraState

STATE_COLOURS = {CameraState.RUNNING: "#7fdc7f", CameraState.STALLED: "#ffcc55", CameraState.LOST: "#ff6b6b",
                 CameraState.STOPPED: "#bbbbbb", CameraState.FINISHED: "#bbbbbb"}


def shift_overlay(ov: PaneOverlay, dx: float, dy: float) -> PaneOverlay:
    """``ov`` in the coordinates of a crop whose top-left pixel is (dx, dy)."""
    def p(q):
        return (q[0] - dx, q[1] - dy)

    return replace(ov, detections=[np.asarray(d, float) - [dx, dy] for d in ov.detections],
                   picks={k: p(v) for k, v in ov.picks.items()},
                   epipolar={k: np.asarray(v, float) - [dx, dy] for k, v in ov.epipolar.items()},
                   reprojections={k: p(v) for k, v in ov.reprojections.items()},
                   entry=None if ov.entry is None else p(ov.entry),
                   corners=None if ov.corners is None else np.asarray(ov.corners, float) - [dx, dy])


class _Bridge(QtCore.QObject):
    frame = QtCore.Signal(object, int, float)      # RGB array, frame index, timestamp


class CameraPane(QtWidgets.QWidget):
    picked = QtCore.Signal(str, float, float)

    def __init__(self, source: CameraSource, parent=None) -> None:
        super().__init__(parent)
        self.source = source
        self.camera_id = source.camera_id
        self.overlay = PaneOverlay()
        self.detector: Callable[[np.ndarray], PaneOverlay | None] | None = None
        self.detect_every = 3
        self.last_detection: PaneOverlay | None = None
        self.last_frame = None
        self.zoom: tuple[float, float, float, float] | None = None   # x0, y0, w, h in source pixels
        self._image: QtGui.QImage | None = None
        self._array = None
        self._geom = (0.0, 0.0, 1.0)     # crop x0, y0, scale (pane px per source px)
        self._times: list[float] = []
        self.frames_shown = 0
        self._stop = threading.Event()
        self._pending = threading.Event()
        self._lock = threading.Lock()
        self._bridge = _Bridge()
        self._bridge.frame.connect(self._on_frame, QtCore.Qt.ConnectionType.QueuedConnection)
        self._thread: threading.Thread | None = None
        self.setMinimumSize(160, 100)
        self.setMouseTracking(False)
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Expanding, QtWidgets.QSizePolicy.Policy.Expanding)

    # ------------------------------------------------------------------ worker
    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._work, name=f"pane-{self.camera_id}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)

    def set_overlay(self, ov: PaneOverlay) -> None:
        with self._lock:
            self.overlay = ov

    def _work(self) -> None:
        last = -1
        n = 0
        while not self._stop.is_set():
            if self._pending.is_set():          # the GUI has not painted the last one: do not queue more
                self._stop.wait(0.005)
                continue
            f = self.source.wait_frame(last, 0.2)
            if f is None:
                continue
            last = f.index
            img = f.image
            self.last_frame = f
            with self._lock:
                ov = self.overlay
                zoom = self.zoom
                size = (max(self.width(), 16), max(self.height() - 18, 16))
                det = self.detector
            if det is not None and n % self.detect_every == 0:
                try:
                    self.last_detection = det(img)
                except Exception:  # noqa: BLE001 - a failing detector only loses its overlay
                    self.last_detection = None
            n += 1
            if det is not None and self.last_detection is not None:
                ov = replace(ov, detections=list(self.last_detection.detections),
                             corners=self.last_detection.corners)
            x0 = y0 = 0.0
            if zoom is not None:
                x0, y0, zw, zh = (int(round(v)) for v in zoom)
                img = img[y0:y0 + zh, x0:x0 + zw]
                ov = shift_overlay(ov, x0, y0)
            h, w = img.shape[:2]
            s = min(size[0] / w, size[1] / h)
            rgb = compose_pane(img, size, ov)
            self._pending.set()
            self._bridge.frame.emit((rgb, (float(x0), float(y0), s)), f.index, f.timestamp_s)

    # ------------------------------------------------------------------ GUI thread
    def _on_frame(self, payload, index: int, ts: float) -> None:
        rgb, geom = payload
        self._pending.clear()
        h, w = rgb.shape[:2]
        self._array = np.ascontiguousarray(rgb)
        self._image = QtGui.QImage(self._array.data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888)
        self._geom = geom
        self._times.append(ts)           # the frames' own timestamps: a busy GUI thread does not inflate it
        self._times = [t for t in self._times if ts - t < 2.0]
        self.frames_shown += 1
        self.update()

    @property
    def fps(self) -> float:
        t = self._times
        return 0.0 if len(t) < 2 else (len(t) - 1) / max(t[-1] - t[0], 1e-6)

    def status_text(self) -> str:
        st = self.source.state
        msg = self.source.message
        return f"{self.camera_id}  {st.value}  {self.fps:.0f} fps" + (f"  - {msg}" if msg else "")

    def _offset(self) -> tuple[float, float]:
        if self._image is None:
            return 0.0, 18.0
        return (self.width() - self._image.width()) / 2.0, 18.0 + (self.height() - 18 - self._image.height()) / 2.0

    def paintEvent(self, _event) -> None:
        p = QtGui.QPainter(self)
        p.fillRect(self.rect(), QtGui.QColor("#202428"))
        if self._image is not None:
            ox, oy = self._offset()
            p.drawImage(QtCore.QPointF(ox, oy), self._image)
        st = self.source.state
        p.setPen(QtGui.QColor(STATE_COLOURS.get(st, "#ffffff")))
        p.drawText(QtCore.QRectF(4, 0, self.width() - 8, 18), QtCore.Qt.AlignmentFlag.AlignVCenter,
                   self.status_text())
        if self.overlay.alarm:
            pen = QtGui.QPen(QtGui.QColor("#ff2020"))
            pen.setWidth(6)
            p.setPen(pen)
            p.drawRect(self.rect().adjusted(3, 3, -3, -3))
        p.end()

    def widget_to_source(self, x: float, y: float) -> tuple[float, float] | None:
        if self._image is None:
            return None
        ox, oy = self._offset()
        x0, y0, s = self._geom
        px, py = x - ox, y - oy
        if not (0 <= px < self._image.width() and 0 <= py < self._image.height()):
            return None
        return x0 + (px + 0.5) / s - 0.5, y0 + (py + 0.5) / s - 0.5

    def source_to_widget(self, u: float, v: float) -> tuple[float, float]:
        ox, oy = self._offset()
        x0, y0, s = self._geom
        return ox + (u - x0 + 0.5) * s - 0.5, oy + (v - y0 + 0.5) * s - 0.5

    def mousePressEvent(self, ev: QtGui.QMouseEvent) -> None:
        if ev.button() == QtCore.Qt.MouseButton.RightButton:
            self.reset_zoom()
            return
        if ev.button() == QtCore.Qt.MouseButton.LeftButton:
            q = self.widget_to_source(ev.position().x(), ev.position().y())
            if q is not None:
                self.picked.emit(self.camera_id, float(q[0]), float(q[1]))

    def mouseDoubleClickEvent(self, _ev) -> None:
        self.reset_zoom()

    def wheelEvent(self, ev: QtGui.QWheelEvent) -> None:
        q = self.widget_to_source(ev.position().x(), ev.position().y())
        if q is not None:
            self.zoom_at(q[0], q[1], 1.25 if ev.angleDelta().y() > 0 else 0.8)

    def zoom_at(self, u: float, v: float, factor: float) -> None:
        """Zoom by ``factor`` (> 1 in) keeping source pixel (u, v) under the cursor."""
        size = self.source.resolution or (self.last_frame.size if self.last_frame else None)
        if size is None:
            return
        W, H = size
        x0, y0, w, h = self.zoom or (0.0, 0.0, float(W), float(H))
        nw, nh = max(16.0, w / factor), max(9.0, h / factor)
        if nw >= W or nh >= H:
            self.reset_zoom()
            return
        fx, fy = (u - x0) / w, (v - y0) / h
        nx, ny = min(max(u - fx * nw, 0.0), W - nw), min(max(v - fy * nh, 0.0), H - nh)
        with self._lock:
            self.zoom = (nx, ny, nw, nh)

    def reset_zoom(self) -> None:
        with self._lock:
            self.zoom = None


class CameraGrid(QtWidgets.QWidget):
    """Panes in a grid (up to 3 columns). ``picked(camera_id, u, v)`` from any pane."""

    picked = QtCore.Signal(str, float, float)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.panes: dict[str, CameraPane] = {}
        self._layout = QtWidgets.QGridLayout(self)
        self._layout.setContentsMargins(2, 2, 2, 2)
        self._layout.setSpacing(3)
        self._status_timer = QtCore.QTimer(self)
        self._status_timer.setInterval(500)
        self._status_timer.timeout.connect(self._repaint_status)

    def set_sources(self, sources: list[CameraSource]) -> None:
        self.clear()
        cols = 1 if len(sources) == 1 else 2 if len(sources) <= 4 else 3
        for i, s in enumerate(sources):
            pane = CameraPane(s, self)
            pane.picked.connect(self.picked)
            self.panes[s.camera_id] = pane
            self._layout.addWidget(pane, i // cols, i % cols)

    def start(self) -> None:
        for pane in self.panes.values():
            pane.source.start()
            pane.start()
        self._status_timer.start()

    def stop(self) -> None:
        self._status_timer.stop()
        for pane in self.panes.values():
            pane.stop()
        for pane in self.panes.values():
            pane.source.stop()

    def clear(self) -> None:
        self.stop()
        for pane in self.panes.values():
            self._layout.removeWidget(pane)
            pane.deleteLater()
        self.panes = {}

    def _repaint_status(self) -> None:
        for pane in self.panes.values():
            if pane.source.state is not CameraState.RUNNING:
                pane.update()

    def set_alarm(self, on: bool) -> None:
        for pane in self.panes.values():
            pane.set_overlay(replace(pane.overlay, alarm=on))
            pane.update()


def bench_grid(n_cameras: int = 5, size=(1280, 720), seconds: float = 4.0, window=(1500, 620),
               fps: float = 30.0) -> dict:
    """Frames painted per second per pane of a real :class:`CameraGrid` (simulated cameras), with the full
    overlay vs none, in the same run (``misen bench cameras --gui``; needs a display, e.g. Xvfb)."""
    import time as _time

    from misen_app.io.cameras.simulated import rig_sources
    from misen_app.phantoms.camera_rig import SimulatedRig
    from misen_app.pipelines.camera_bench import _overlay_for

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    rig = SimulatedRig.arc(n_cameras, size=tuple(size), seed=0)
    grid = CameraGrid()
    grid.resize(*window)
    grid.set_sources(rig_sources(rig, fps=fps))
    grid.show()
    grid.start()
    t0 = _time.monotonic()
    while any(p.frames_shown == 0 for p in grid.panes.values()) and _time.monotonic() - t0 < 300:
        app.processEvents()
        _time.sleep(0.01)
    out = {}
    for mode in ("overlays_on", "overlays_off"):
        for cid, pane in grid.panes.items():
            pane.set_overlay(_overlay_for(rig.camera(cid), rig) if mode == "overlays_on" else PaneOverlay())
        start = {cid: p.frames_shown for cid, p in grid.panes.items()}
        t0 = _time.monotonic()
        while _time.monotonic() - t0 < seconds:
            app.processEvents()
            _time.sleep(0.002)
        el = _time.monotonic() - t0
        f = {cid: (p.frames_shown - start[cid]) / el for cid, p in grid.panes.items()}
        out[mode] = {"fps_per_pane": f, "fps_per_pane_min": min(f.values()),
                     "fps_per_pane_mean": float(np.mean(list(f.values())))}
    grid.stop()
    grid.deleteLater()
    return out
