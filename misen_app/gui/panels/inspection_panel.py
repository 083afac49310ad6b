"""Live inspection pane (thesis Chapters 5-6): any camera source, the region of interest and the detected
features (incision line points, inscribed circle, burr-hole circle) over the newest frame, the verdict
with its confidence and the camera/frame it came from, and the supervisory state machine
(incision -> retraction -> drilling -> dura -> instrument insertion) with simulated encoder/force
inputs, retry, abort and a manual override that needs a reason and is audited.

Frames are polled from the source on a timer; each inspection runs on a worker thread (one at a time,
newer frames are skipped while one runs), so the GUI never waits for it.
"""

from __future__ import annotations

import getpass
import logging
from typing import Any

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from misen_app.core.inspection.live import InspectionContext, inspect_frame
from misen_app.core.inspection.verdict import Verdict
from misen_app.model.gating import STEPS, VISION_ACTION, GatingError, GatingMachine, StepState

log = logging.getLogger(__name__)

ACTION_LABELS = {"incision": "Skin incision", "retraction": "Retraction", "burrhole": "Burr hole"}
STATE_COLOURS = {StepState.LOCKED: "#888888", StepState.READY: "#1f5fbf", StepState.RUNNING: "#b07000",
                 StepState.AWAITING: "#b07000", StepState.CONFIRMED: "#1a7f37", StepState.FAILED: "#c62828",
                 StepState.OVERRIDDEN: "#8e24aa"}


class _Signals(QtCore.QObject):
    done = QtCore.Signal(object)
    failed = QtCore.Signal(str)


class _InspectRunnable(QtCore.QRunnable):
    def __init__(self, action: str, frame: Any, ctx: InspectionContext, signals: _Signals) -> None:
        super().__init__()
        self.action, self.frame, self.ctx, self.signals = action, frame, ctx, signals
        self.setAutoDelete(True)

    def run(self) -> None:  # worker thread: no widgets here
        try:
            v = inspect_frame(self.action, self.frame, self.ctx)
        except Exception as exc:  # noqa: BLE001 - reported in the pane
            self.signals.failed.emit(f"{type(exc).__name__}: {exc}" if not isinstance(exc, ValueError) else str(exc))
        else:
            self.signals.done.emit(v)


class FrameView(QtWidgets.QLabel):
    """The newest frame with the overlay of the last verdict, scaled to the widget."""

    def __init__(self) -> None:
        super().__init__()
        self.setMinimumSize(320, 240)
        self.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self.setStyleSheet("background:#202020; color:#bbbbbb")
        self.setText("no camera")
        self.image: np.ndarray | None = None
        self.overlay: dict = {}
        self.verdict_complete: bool | None = None

    def set_frame(self, image: np.ndarray) -> None:
        self.image = image
        self._redraw()

    def set_overlay(self, overlay: dict, complete: bool | None) -> None:
        self.overlay = overlay or {}
        self.verdict_complete = complete
        self._redraw()

    def render_pixmap(self) -> QtGui.QPixmap | None:
        if self.image is None:
            return None
        img = np.ascontiguousarray(self.image[..., ::-1]) if self.image.ndim == 3 else self.image
        h, w = img.shape[:2]
        fmt = QtGui.QImage.Format.Format_RGB888 if img.ndim == 3 else QtGui.QImage.Format.Format_Grayscale8
        qimg = QtGui.QImage(img.data, w, h, img.strides[0], fmt).copy()
        p = QtGui.QPainter(qimg)
        p.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        col = QtGui.QColor("#00e676" if self.verdict_complete else "#ff5252")
        ov = self.overlay
        if ov.get("roi_line"):
            (x0, y0), (x1, y1) = ov["roi_line"]
            p.setPen(QtGui.QPen(QtGui.QColor(255, 215, 0, 160), 1, QtCore.Qt.PenStyle.DashLine))
            p.drawLine(QtCore.QPointF(x0, y0), QtCore.QPointF(x1, y1))
        for x, y in ov.get("segments", []):
            p.setPen(QtGui.QPen(QtGui.QColor(80, 200, 255), 1))
            p.drawEllipse(QtCore.QPointF(x, y), 2.0, 2.0)
        p.setPen(QtGui.QPen(col, 2))
        for x, y in ov.get("line_points", []):
            p.drawLine(QtCore.QPointF(x - 4, y), QtCore.QPointF(x + 4, y))
            p.drawLine(QtCore.QPointF(x, y - 4), QtCore.QPointF(x, y + 4))
        for key in ("inscribed_circle", "burrhole_circle"):
            c = ov.get(key)
            if c:
                (cx, cy), r = c["center_px"], c["radius_px"]
                p.drawEllipse(QtCore.QPointF(cx, cy), r, r)
                p.drawLine(QtCore.QPointF(cx - 3, cy), QtCore.QPointF(cx + 3, cy))
        p.end()
        return QtGui.QPixmap.fromImage(qimg)

    def _redraw(self) -> None:
        pm = self.render_pixmap()
        if pm is None:
            return
        self.setPixmap(pm.scaled(self.size(), QtCore.Qt.AspectRatioMode.KeepAspectRatio,
                                 QtCore.Qt.TransformationMode.SmoothTransformation))

    def resizeEvent(self, event) -> None:  # noqa: N802 - Qt API
        super().resizeEvent(event)
        self._redraw()


class InspectionPanel(QtWidgets.QWidget):
    panel_title = "Inspection"

    def __init__(self, window: Any = None, source: Any = None,
                 sensors_present: tuple[str, ...] = ("vision", "encoder", "force")) -> None:
        super().__init__()
        self.window = window
        self.source = None
        self.context = InspectionContext()
        self.last_verdict: Verdict | None = None
        self.last_error: str | None = None
        self._busy = False
        self._last_index = -1
        self._pool = QtCore.QThreadPool(self)
        self._pool.setMaxThreadCount(1)
        self._signals = _Signals(self)
        self._signals.done.connect(self._on_verdict, QtCore.Qt.ConnectionType.QueuedConnection)
        self._signals.failed.connect(self._on_failed, QtCore.Qt.ConnectionType.QueuedConnection)
        self.machine = GatingMachine(sensors_present)
        self.machine.changed.connect(lambda *_: QtCore.QTimer.singleShot(0, self._refresh_steps))
        self._build()
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(80)
        self._timer.timeout.connect(self._poll)
        if source is not None:
            self.set_source(source)
        self._refresh_steps()

    # ------------------------------------------------------------------------------ layout
    def _build(self) -> None:
        lay = QtWidgets.QVBoxLayout(self)
        src = QtWidgets.QHBoxLayout()
        self.source_label = QtWidgets.QLabel("Camera: none")
        self.sim_button = QtWidgets.QPushButton("Simulated camera")
        self.sim_button.setToolTip("a generated surgical scene with live sensor noise")
        self.sim_button.clicked.connect(self.use_simulated_camera)
        self.folder_button = QtWidgets.QPushButton("Image folder…")
        self.folder_button.clicked.connect(self._choose_folder)
        src.addWidget(self.source_label, 1)
        src.addWidget(self.sim_button)
        src.addWidget(self.folder_button)
        lay.addLayout(src)

        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("Inspect:"))
        self.action_combo = QtWidgets.QComboBox()
        for a, label in ACTION_LABELS.items():
            self.action_combo.addItem(label, a)
        row.addWidget(self.action_combo, 1)
        self.live_check = QtWidgets.QCheckBox("Live")
        self.live_check.setChecked(True)
        self.live_check.setToolTip("inspect every new frame (off: only on request)")
        row.addWidget(self.live_check)
        self.inspect_button = QtWidgets.QPushButton("Inspect now")
        self.inspect_button.clicked.connect(lambda: self.inspect_latest(force=True))
        row.addWidget(self.inspect_button)
        lay.addLayout(row)

        roi = QtWidgets.QHBoxLayout()
        roi.addWidget(QtWidgets.QLabel("Incision start"))
        self.start_edit = QtWidgets.QLineEdit()
        self.start_edit.setPlaceholderText("x,y px")
        roi.addWidget(self.start_edit)
        roi.addWidget(QtWidgets.QLabel("end"))
        self.end_edit = QtWidgets.QLineEdit()
        self.end_edit.setPlaceholderText("x,y px")
        roi.addWidget(self.end_edit)
        self.before_button = QtWidgets.QPushButton("Frame = before")
        self.before_button.setToolTip("keep the current frame as the image before the cut (differencing)")
        self.before_button.clicked.connect(self._capture_before)
        roi.addWidget(self.before_button)
        lay.addLayout(roi)

        self.view = FrameView()
        lay.addWidget(self.view, 1)
        self.verdict_label = QtWidgets.QLabel("Verdict: –")
        f = self.verdict_label.font()
        f.setPointSize(f.pointSize() + 2)
        f.setBold(True)
        self.verdict_label.setFont(f)
        lay.addWidget(self.verdict_label)
        self.reason_label = QtWidgets.QLabel("")
        self.reason_label.setWordWrap(True)
        lay.addWidget(self.reason_label)

        box = QtWidgets.QGroupBox("Supervisory gating (a step starts only when every sensor confirmed the last)")
        bl = QtWidgets.QVBoxLayout(box)
        self.steps_table = QtWidgets.QTableWidget(len(STEPS), 3)
        self.steps_table.setHorizontalHeaderLabels(["Step", "State", "Sensors"])
        self.steps_table.verticalHeader().setVisible(False)
        self.steps_table.horizontalHeader().setStretchLastSection(True)
        self.steps_table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.steps_table.setMinimumHeight(170)
        bl.addWidget(self.steps_table)
        b1 = QtWidgets.QHBoxLayout()
        self.start_button = QtWidgets.QPushButton("Start step")
        self.start_button.clicked.connect(self.start_current)
        self.finish_button = QtWidgets.QPushButton("Robot: done")
        self.finish_button.clicked.connect(self.finish_current)
        self.vision_button = QtWidgets.QPushButton("Use verdict")
        self.vision_button.setToolTip("report the last vision verdict (with its camera/frame) for this step")
        self.vision_button.clicked.connect(self.report_vision)
        for b in (self.start_button, self.finish_button, self.vision_button):
            b1.addWidget(b)
        bl.addLayout(b1)
        b2 = QtWidgets.QHBoxLayout()
        self.encoder_check = QtWidgets.QCheckBox("encoder OK")
        self.force_check = QtWidgets.QCheckBox("force OK")
        self.sensor_button = QtWidgets.QPushButton("Report encoder/force")
        self.sensor_button.setToolTip("simulated robot sensors: report the ticked ones complete, the others not")
        self.sensor_button.clicked.connect(self.report_robot_sensors)
        for wdg in (self.encoder_check, self.force_check, self.sensor_button):
            b2.addWidget(wdg)
        bl.addLayout(b2)
        b3 = QtWidgets.QHBoxLayout()
        self.retry_button = QtWidgets.QPushButton("Retry")
        self.retry_button.clicked.connect(self.retry_current)
        self.abort_button = QtWidgets.QPushButton("Abort")
        self.abort_button.clicked.connect(lambda: self.abort_current("aborted by the operator"))
        self.override_button = QtWidgets.QPushButton("Override…")
        self.override_button.setToolTip("confirm the step by hand: needs a reason; written to the audit log")
        self.override_button.clicked.connect(self._override_dialog)
        for b in (self.retry_button, self.abort_button, self.override_button):
            b3.addWidget(b)
        bl.addLayout(b3)
        self.gating_label = QtWidgets.QLabel("")
        self.gating_label.setWordWrap(True)
        bl.addWidget(self.gating_label)
        lay.addWidget(box)

    # ------------------------------------------------------------------------------ sources
    def set_source(self, source: Any) -> None:
        if self.source is not None and self.source is not source:
            try:
                self.source.stop()
            except Exception:  # noqa: BLE001
                log.exception("stopping the previous camera failed")
        self.source = source
        self.machine.camera_ids = (str(source.camera_id),)
        self._last_index = -1
        source.start()
        self.source_label.setText(f"Camera: {source.camera_id}")
        self._timer.start()

    def use_simulated_camera(self) -> Any:
        from misen_app.phantoms.surgical_images import SimulatedSurgicalCamera

        cam = SimulatedSurgicalCamera()
        self.set_source(cam)
        self.show_scene(self.current_action(), True)
        return cam

    def show_scene(self, action: str, complete: bool, level: int = 0, seed: int = 0) -> None:
        """Simulated camera only: show a generated scene and take the robot's context from it."""
        if not hasattr(self.source, "set_scene"):
            raise ValueError("the current camera is not simulated")
        info = self.source.set_scene(action, complete, level, seed)
        self.set_action(action)
        if action == "incision":
            self.start_edit.setText("%.1f,%.1f" % info["incision_start"])
            self.end_edit.setText("%.1f,%.1f" % info["incision_end"])
            self.context.before = info["before"]
            self.context.lit_top, self.context.lit_bottom = info["lit_top"], info["lit_bottom"]
        else:
            self.context.lit_top = self.context.lit_bottom = None
        if action == "retraction":
            self.context.incision_angle_deg = info["incision_angle_deg"]
            self.context.prong_spacing_mm = info["prong_spacing_mm"]
            self.context.planned_diameter_mm = info["planned_diameter_mm"]
        self._last_index = -1

    def _choose_folder(self) -> None:
        from misen_app.io.cameras import ImageFolderSource

        d = QtWidgets.QFileDialog.getExistingDirectory(self, "Folder of camera images")
        if d:
            self.set_source(ImageFolderSource(d, loop=True, fps=2.0))

    def _capture_before(self) -> None:
        if self.view.image is None:
            self._say("no frame yet", "warning")
            return
        self.context.before = self.view.image.copy()
        self._say("before-image captured")

    # ------------------------------------------------------------------------------ inspection
    def current_action(self) -> str:
        return str(self.action_combo.currentData())

    def set_action(self, action: str) -> None:
        i = self.action_combo.findData(action)
        if i >= 0:
            self.action_combo.setCurrentIndex(i)

    def _parse_xy(self, text: str):
        from misen_app.cli.inspection_cmds import parse_xy

        return parse_xy(text) if text.strip() else None

    def _poll(self) -> None:
        if self.source is None:
            return
        f = self.source.read_latest()
        if f is None or f.index == self._last_index:
            return
        self._last_index = f.index
        self.view.set_frame(f.image)
        if self.live_check.isChecked():
            self.inspect_latest()

    def inspect_latest(self, force: bool = False) -> bool:
        """Start an inspection of the newest frame on the worker (False if one is running or no frame)."""
        if self.source is None or self._busy:
            return False
        f = self.source.read_latest()
        if f is None:
            return False
        try:
            self.context.incision_start = self._parse_xy(self.start_edit.text())
            self.context.incision_end = self._parse_xy(self.end_edit.text())
        except ValueError as exc:
            self._on_failed(str(exc))
            return False
        self._busy = True
        self._pool.start(_InspectRunnable(self.current_action(), f, self.context, self._signals))
        return True

    def _on_verdict(self, v: Verdict) -> None:
        self._busy = False
        self.last_verdict, self.last_error = v, None
        self.view.set_overlay(v.details.get("overlay", {}), v.complete)
        txt = "COMPLETE" if v.complete else "INCOMPLETE"
        colour = "#1a7f37" if v.complete else "#c62828"
        self.verdict_label.setText(f"{ACTION_LABELS[v.action]}: {txt}  (confidence {v.confidence:.2f})")
        self.verdict_label.setStyleSheet(f"color:{colour}")
        src = v.source
        where = f"camera {src.get('camera_id')} frame {src.get('frame_index')}"
        reason = v.details.get("reason", "")
        warn = "".join(f"  ⚠ {w}" for w in v.warnings)
        self.reason_label.setText(f"{reason} — {where}, {v.details.get('elapsed_ms', 0):.0f} ms{warn}")

    def _on_failed(self, message: str) -> None:
        self._busy = False
        self.last_error = message
        self.verdict_label.setText("Verdict: –")
        self.verdict_label.setStyleSheet("")
        self.reason_label.setText(f"cannot inspect: {message}")

    def wait_idle(self, timeout_ms: int = 10000) -> bool:
        """Tests: wait for the running inspection and process its result."""
        ok = self._pool.waitForDone(timeout_ms)
        QtCore.QCoreApplication.processEvents()
        QtCore.QCoreApplication.processEvents()
        return ok and not self._busy

    # ------------------------------------------------------------------------------ gating
    def _say(self, message: str, level: str = "info") -> None:
        self.gating_label.setText(message)
        if self.window is not None and hasattr(self.window, "notify") and level != "info":
            self.window.notify(message, level)

    def _step_name(self) -> str | None:
        cur = self.machine.current
        return cur.name if cur else None

    def _guard(self, fn, *a) -> bool:
        try:
            fn(*a)
        except GatingError as exc:
            self._say(str(exc), "warning")
            return False
        self._refresh_steps()
        return True

    def start_current(self) -> bool:
        name = self._step_name()
        if name is None:
            return False
        ok = self._guard(self.machine.start, name)
        if ok and name in VISION_ACTION:
            self.set_action(VISION_ACTION[name])
        return ok

    def finish_current(self) -> bool:
        name = self._step_name()
        return name is not None and self._guard(self.machine.finish, name)

    def report_vision(self) -> bool:
        name = self._step_name()
        v = self.last_verdict
        if name is None:
            return False
        if v is None:
            self._say("no vision verdict yet", "warning")
            return False
        if VISION_ACTION.get(name) != v.action:
            self._say(f"the last verdict is for {v.action}, not for {name}", "warning")
            return False
        return self._guard(self.machine.report_verdict, name, v)

    def report_robot_sensors(self) -> bool:
        name = self._step_name()
        if name is None:
            return False
        st = self.machine.step(name)
        ok = True
        for sensor, box in (("encoder", self.encoder_check), ("force", self.force_check)):
            if sensor in st.sensors:
                ok &= self._guard(self.machine.report, name, sensor, box.isChecked(), "simulated")
        return ok

    def retry_current(self) -> bool:
        name = self._step_name()
        return name is not None and self._guard(self.machine.retry, name)

    def abort_current(self, reason: str) -> bool:
        name = self._step_name()
        return name is not None and self._guard(self.machine.abort, name, reason)

    def override_current(self, reason: str, user: str | None = None) -> bool:
        name = self._step_name()
        if name is None:
            return False
        return self._guard(self.machine.override, name, reason, user or _user())

    def _override_dialog(self) -> None:
        name = self._step_name()
        if name is None:
            return
        reason, ok = QtWidgets.QInputDialog.getText(self, "Manual override",
                                                    f"Why is '{name}' confirmed without the sensors?")
        if ok:
            self.override_current(reason)

    def _refresh_steps(self) -> None:
        cur = self.machine.current
        for i, st in enumerate(self.machine.steps):
            items = [st.name.replace("_", " "), st.state.value,
                     ", ".join(f"{s}{'✓' if s in st.reports and st.reports[s].complete else '✗' if s in st.reports else '…'}"
                               for s in st.sensors)]
            for j, t in enumerate(items):
                it = QtWidgets.QTableWidgetItem(t)
                if j == 1:
                    it.setForeground(QtGui.QBrush(QtGui.QColor(STATE_COLOURS[st.state])))
                if cur is not None and st.name == cur.name:
                    f = it.font()
                    f.setBold(True)
                    it.setFont(f)
                self.steps_table.setItem(i, j, it)
        state = cur.state if cur else None
        self.start_button.setEnabled(state is StepState.READY)
        self.finish_button.setEnabled(state is StepState.RUNNING)
        self.vision_button.setEnabled(state in (StepState.AWAITING, StepState.FAILED) and cur.name in VISION_ACTION
                                      and "vision" in cur.sensors)
        self.sensor_button.setEnabled(state in (StepState.AWAITING, StepState.FAILED))
        self.retry_button.setEnabled(state is StepState.FAILED)
        self.abort_button.setEnabled(state in (StepState.RUNNING, StepState.AWAITING))
        self.override_button.setEnabled(state in (StepState.AWAITING, StepState.FAILED, StepState.RUNNING))
        if cur is None:
            self.gating_label.setText("All steps done.")

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt API
        self.shutdown()
        super().closeEvent(event)

    def shutdown(self) -> None:
        self._timer.stop()
        if self.source is not None:
            try:
                self.source.stop()
            except Exception:  # noqa: BLE001
                pass
        self._pool.waitForDone(5000)


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001
        return "operator"


def create_panel(window) -> QtWidgets.QWidget:
    return InspectionPanel(window)
