"""Trajectory views: the probe's-eye view (plane perpendicular to the trajectory, slider from entry to
target) and two in-line views (orthogonal planes containing the trajectory, entry at the top).

Each view is an oblique :class:`misen_app.gui.mpr_view.MprView` on the case, so the case's layers (the
planned trajectories, entry/target points) are drawn over it. The plane maths is
:func:`misen_app.core.planning.trajectory.trajectory_view_planes`.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtWidgets

from misen_app.core.planning.trajectory import Trajectory, trajectory_view_planes
from misen_app.gui.mpr_view import MprView

SLIDER_STEPS_PER_MM = 2


class TrajectoryViews(QtWidgets.QWidget):
    """Three oblique views of one trajectory and a depth slider. ``position_changed(s_mm)``."""

    position_changed = QtCore.Signal(float)

    def __init__(self, case, parent=None, extent_mm: float = 110.0) -> None:
        super().__init__(parent)
        self.case = case
        self.extent_mm = float(extent_mm)
        self.trajectory: Trajectory | None = None
        self.views = {k: MprView(case, "oblique", max_pixels=384) for k in ("probe", "inline1", "inline2")}
        titles = {"probe": "Probe's-eye view", "inline1": "In-line view 1", "inline2": "In-line view 2"}
        grid = QtWidgets.QGridLayout(self)
        grid.setContentsMargins(2, 2, 2, 2)
        for col, key in enumerate(("probe", "inline1", "inline2")):
            lab = QtWidgets.QLabel(titles[key])
            lab.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
            grid.addWidget(lab, 0, col)
            self.views[key].setMinimumSize(220, 220)
            grid.addWidget(self.views[key], 1, col)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("Entry"))
        self.slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.slider.setObjectName("probe_slider")
        row.addWidget(self.slider, 1)
        row.addWidget(QtWidgets.QLabel("Target"))
        self.depth_label = QtWidgets.QLabel("")
        self.depth_label.setMinimumWidth(260)
        row.addWidget(self.depth_label)
        grid.addLayout(row, 2, 0, 1, 3)
        self.slider.valueChanged.connect(self._on_slider)

    @property
    def position_mm(self) -> float:
        """Distance from the entry (mm); the slider's last step is the target itself."""
        s = self.slider.value() / SLIDER_STEPS_PER_MM
        if self.trajectory is not None and self.slider.value() >= self.slider.maximum():
            return self.trajectory.length_mm
        return s

    def set_trajectory(self, traj: Trajectory | None, keep_fraction: bool = True) -> None:
        old = self.trajectory
        frac = (self.position_mm / old.length_mm) if (keep_fraction and old is not None and old.length_mm > 0) else 0.0
        self.trajectory = traj
        with QtCore.QSignalBlocker(self.slider):
            if traj is None:
                self.slider.setRange(0, 0)
            else:
                self.slider.setRange(0, int(round(traj.length_mm * SLIDER_STEPS_PER_MM)))
                self.slider.setValue(int(round(frac * traj.length_mm * SLIDER_STEPS_PER_MM)))
        self._update_planes()

    def set_position_mm(self, s_mm: float) -> None:
        self.slider.setValue(int(round(float(s_mm) * SLIDER_STEPS_PER_MM)))

    def _on_slider(self, _value: int) -> None:
        self._update_planes()
        self.position_changed.emit(self.position_mm)

    def _update_planes(self) -> None:
        t = self.trajectory
        if t is None or self.case.volume is None:
            self.depth_label.setText("")
            return
        planes = trajectory_view_planes(t, self.position_mm)
        for key, view in self.views.items():
            p = planes[key]
            view.set_plane(p.origin_lps, p.u, p.v, extent_mm=self.extent_mm)
        s = self.position_mm
        self.depth_label.setText(f"{s:.1f} mm from entry, {t.length_mm - s:.1f} mm to target")

    def current_point_lps(self) -> np.ndarray | None:
        return None if self.trajectory is None else self.trajectory.point_at(self.position_mm)

    def detach(self) -> None:
        for v in self.views.values():
            v.detach()
