"""The calibration wizard: live board detection in every pane, "Capture" of simultaneous views, per-camera
view counts and coverage maps with an "enough views" signal, then the calibration (off the GUI thread,
:func:`misen_app.core.photogrammetry.calibrate.calibrate_from_images`) with per-view errors, rejected views
and a save button (the calibration JSON contract).

On the simulated rig (whose panes show the head), "Add simulated board views" renders realistic ChArUco
views through the rig's cameras instead of capturing them.
"""

from __future__ import annotations

import logging

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from misen_app.core.photogrammetry.boards import DICTIONARIES, BoardSpec
from misen_app.core.photogrammetry.calibrate import COVERAGE_GRID, ENOUGH_VIEWS, coverage_map
from misen_app.core.photogrammetry.overlay import PaneOverlay

log = logging.getLogger(__name__)


def coverage_pixmap(cov: np.ndarray, width: int = 96) -> QtGui.QPixmap:
    gy, gx = cov.shape
    cell = max(4, width // gx)
    img = QtGui.QImage(gx * cell, gy * cell, QtGui.QImage.Format.Format_RGB32)
    p = QtGui.QPainter(img)
    for j in range(gy):
        for i in range(gx):
            n = int(cov[j, i])
            c = QtGui.QColor("#3a3f44") if n == 0 else QtGui.QColor.fromHsv(120, 200, min(255, 90 + 15 * n))
            p.fillRect(i * cell, j * cell, cell - 1, cell - 1, c)
    p.end()
    return QtGui.QPixmap.fromImage(img)


class CalibrationWizard(QtWidgets.QDialog):
    calibrated = QtCore.Signal(object)     # list[CameraModel]

    def __init__(self, panel, sources, rig=None) -> None:
        super().__init__(panel)
        self.setWindowTitle("Camera calibration")
        self.panel = panel
        self.sources = list(sources)
        self.rig = rig
        self.views: dict[str, dict[str, np.ndarray]] = {s.camera_id: {} for s in self.sources}
        self.detections: dict[str, dict[str, object]] = {s.camera_id: {} for s in self.sources}
        self.result = None
        self._n = 0
        self._build()
        self.resize(760, 520)
        self._install_detectors()
        self._update_table()

    def _build(self) -> None:
        lay = QtWidgets.QVBoxLayout(self)
        form = QtWidgets.QHBoxLayout()
        self.kind = QtWidgets.QComboBox()
        self.kind.addItems(["charuco", "chessboard"])
        self.squares = QtWidgets.QLineEdit("7x5")
        self.square_mm = QtWidgets.QDoubleSpinBox()
        self.square_mm.setRange(1, 500)
        self.square_mm.setValue(30.0)
        self.square_mm.setSuffix(" mm")
        self.marker_mm = QtWidgets.QDoubleSpinBox()
        self.marker_mm.setRange(1, 500)
        self.marker_mm.setValue(22.0)
        self.marker_mm.setSuffix(" mm marker")
        self.dictionary = QtWidgets.QComboBox()
        self.dictionary.addItems(DICTIONARIES)
        self.dictionary.setCurrentText("DICT_5X5_100")
        self.legacy = QtWidgets.QCheckBox("legacy layout")
        self.legacy.setToolTip("Boards printed with OpenCV < 4.6 (setLegacyPattern(True)); the default is the "
                               "current layout")
        for w in (self.kind, self.squares, self.square_mm, self.marker_mm, self.dictionary, self.legacy):
            form.addWidget(w)
        lay.addLayout(form)
        self.table = QtWidgets.QTableWidget(0, 5)
        self.table.setHorizontalHeaderLabels(["Camera", "Views", "Coverage", "RMS px", "Rejected"])
        self.table.verticalHeader().setVisible(False)
        self.table.verticalHeader().setDefaultSectionSize(52)
        self.table.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        lay.addWidget(self.table, 1)
        self.enough = QtWidgets.QLabel("")
        self.enough.setWordWrap(True)
        lay.addWidget(self.enough)
        row = QtWidgets.QHBoxLayout()
        self.btn_capture = QtWidgets.QPushButton("Capture")
        self.btn_sim = QtWidgets.QPushButton("Add simulated board views")
        self.btn_sim.setEnabled(self.rig is not None)
        self.btn_cal = QtWidgets.QPushButton("Calibrate")
        self.btn_save = QtWidgets.QPushButton("Save…")
        self.btn_use = QtWidgets.QPushButton("Use")
        for b in (self.btn_capture, self.btn_sim, self.btn_cal, self.btn_save, self.btn_use):
            row.addWidget(b)
        lay.addLayout(row)
        self.btn_capture.clicked.connect(self.capture)
        self.btn_sim.clicked.connect(lambda: self.add_simulated_views(12))
        self.btn_cal.clicked.connect(self.run_calibration)
        self.btn_save.clicked.connect(self.save_dialog)
        self.btn_use.clicked.connect(self.use)
        for w in (self.kind, self.dictionary):
            w.currentTextChanged.connect(lambda _t: self._install_detectors())
        self.squares.editingFinished.connect(self._install_detectors)

    def board(self) -> BoardSpec:
        return BoardSpec(self.kind.currentText(), BoardSpec.parse_squares(self.squares.text()),
                         float(self.square_mm.value()), float(self.marker_mm.value()),
                         self.dictionary.currentText(), legacy=self.legacy.isChecked())

    def _install_detectors(self) -> None:
        """Live detection overlay in the camera panes (runs on the pane workers)."""
        try:
            board = self.board()
        except ValueError as exc:
            self.enough.setText(str(exc))
            return

        def det(img, board=board):
            d = board.detect(img)
            return PaneOverlay(corners=None if d is None else d.image_points,
                               status="board: " + ("not found" if d is None else f"{len(d)} corners"))

        for pane in self.panel.grid.panes.values():
            pane.detector = det

    def done(self, r) -> None:  # noqa: D401 - QDialog override: remove the detectors
        for pane in self.panel.grid.panes.values():
            pane.detector = None
        super().done(r)

    def capture(self) -> int:
        """Take the newest frame of every camera as one simultaneous view; returns the cameras that saw the board."""
        key = f"view{self._n:03d}"
        self._n += 1
        board = self.board()
        seen = 0
        for s in self.sources:
            f = s.read_latest()
            if f is None:
                continue
            d = board.detect(f.image)
            if d is not None:
                self.views[s.camera_id][key] = f.image.copy()
                self.detections[s.camera_id][key] = d
                seen += 1
        self._update_table()
        return seen

    def add_simulated_views(self, n: int = 12, size_views: int | None = None) -> None:
        board = self.board()
        imgs = self.rig.calibration_images(board, n_views=n, seed=self._n + 7, solo_views=size_views or 6)
        self._n += n
        for cid, views in imgs.items():
            for k, img in views.items():
                key = f"sim{self._n}_{k}"
                self.views.setdefault(cid, {})[key] = img
                self.detections.setdefault(cid, {})[key] = board.detect(img)
        self._update_table()

    def _update_table(self) -> None:
        self.table.setRowCount(len(self.views))
        ok = True
        for r, (cid, views) in enumerate(self.views.items()):
            dets = [d for d in self.detections[cid].values() if d is not None]
            size = next(iter(views.values())).shape[1::-1] if views else (640, 480)
            cov = coverage_map(tuple(size), dets, COVERAGE_GRID)
            frac = float((cov > 0).mean())
            enough = len(dets) >= ENOUGH_VIEWS and frac >= 0.6
            ok &= enough
            self.table.setItem(r, 0, QtWidgets.QTableWidgetItem(cid))
            self.table.setItem(r, 1, QtWidgets.QTableWidgetItem(f"{len(dets)}"))
            lab = QtWidgets.QLabel()
            lab.setPixmap(coverage_pixmap(cov))
            lab.setToolTip(f"{100 * frac:.0f} % of the image cells have corners")
            self.table.setCellWidget(r, 2, lab)
            if self.result is not None and cid in self.result.intrinsics:
                ir = self.result.intrinsics[cid]
                item = QtWidgets.QTableWidgetItem(f"{ir.rms_px:.3f}")
                item.setToolTip("per view: " + ", ".join(f"{k} {v:.2f} px" for k, v in sorted(ir.per_view_rms.items())))
                self.table.setItem(r, 3, item)
                self.table.setItem(r, 4, QtWidgets.QTableWidgetItem(
                    ", ".join(f"{k} ({why})" for k, why in ir.views_rejected.items()) or "none"))
        self.enough_views = ok and bool(self.views)
        self.enough.setText("Enough views: calibrate." if self.enough_views else
                            f"Need >= {ENOUGH_VIEWS} views per camera covering >= 60 % of the image "
                            "(tilt the board, fill the corners, show it to neighbouring cameras together).")
        self.enough.setStyleSheet("color: #7fdc7f" if self.enough_views else "color: #ffb04a")

    def run_calibration(self):
        from misen_app.core.photogrammetry.calibrate import calibrate_intrinsics, calibrate_rig

        board = self.board()
        views = {k: dict(v) for k, v in self.views.items() if v}
        dets = {k: dict(self.detections[k]) for k in views}

        def fn(progress, cancel):
            intr = {}
            for cid, vs in views.items():
                size = next(iter(vs.values())).shape[1::-1]
                intr[cid] = calibrate_intrinsics(cid, dets[cid], tuple(size), board, vs)
            return calibrate_rig(intr, progress=progress)

        return self.panel.window.run_job("Calibrating cameras", fn, self._on_result)

    def _on_result(self, res) -> None:
        self.result = res
        self._update_table()
        self.enough.setText(f"Rig reprojection RMS {res.rig_rms_px:.3f} px over {len(res.cameras)} cameras")

    def save_dialog(self) -> None:
        if self.result is None:
            return
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save calibration", "calibration.json", "JSON (*.json)")
        if path:
            self.save(path)

    def save(self, path) -> bool:
        """Write the calibration to ``path``; a file that cannot be written is said (which and why), False."""
        from misen_app.gui.errors import file_op

        return file_op(self.panel.window.notify, path, lambda: self._write(path))[0]

    def _write(self, path) -> None:
        from misen_app.core.photogrammetry.calibration_file import write_calibration

        write_calibration(path, self.result.cameras, board=self.board().describe(), rig_rms_px=self.result.rig_rms_px)

    def use(self) -> None:
        if self.result is not None:
            self.calibrated.emit(self.result.cameras)
            self.accept()
