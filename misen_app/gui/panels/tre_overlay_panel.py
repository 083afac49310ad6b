"""FLE/TRE overlay panel: predicted TRE isocontours (user-chosen levels) over the three MPR views and as
semi-transparent iso-surfaces in 3D, for an FLE set on a slider (per-landmark values allowed) or the FLE
estimated from the current FRE; the TRE map on the landmarks' principal-axis planes (thesis Figure 18);
predicted TRE at the cursor and at plan targets. Hovering any MPR point shows its predicted TRE (the
views' read-out of FieldLayer values).

Speed: the first-order TRE model (Danilchenko & Fitzpatrick 2011) is built once per fiducial geometry
for unit FLE; the slider only changes the scale (TRE is proportional to FLE), so a redraw is one
quadratic-form evaluation on the views' grids plus contouring.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from PySide6 import QtCore, QtWidgets

from misen_app.core.registration.errors import TreField, tre_model
from misen_app.core.registration.rigid import RegistrationError
from misen_app.model.case import FieldLayer, display_name

log = logging.getLogger(__name__)

LAYER_NAME = "Predicted TRE"          # MPR isocontours and hover read-out (updated on every slider move)
LAYER_3D = "Predicted TRE (3D)"       # 3D iso-surfaces (updated once the slider rests: they cost ~0.3 s)
SURFACE_DEBOUNCE_MS = 250
DEFAULT_LEVELS = (1.0, 2.0, 3.0, 5.0, 10.0)
SLIDER_STEPS_PER_MM = 10


def parse_levels(text: str) -> tuple[float, ...]:
    vals = []
    for part in text.replace(";", ",").replace(" ", ",").split(","):
        if part.strip():
            v = float(part)
            if not (np.isfinite(v) and v > 0):
                raise ValueError("levels must be positive numbers of mm")
            vals.append(v)
    if not vals:
        raise ValueError("give at least one level, e.g. 1, 2, 3, 5, 10")
    return tuple(sorted(set(vals)))


def plan_targets(plan: Any) -> dict[str, np.ndarray]:
    """Named target points (LPS) of a ``misen_app.core.planning`` plan, read defensively (trajectories
    with ``target_lps``/``target`` and ``name``; or a ``targets`` mapping)."""
    if plan is None:
        return {}
    out: dict[str, np.ndarray] = {}
    targets = getattr(plan, "targets", None)
    if isinstance(targets, dict):
        for k, v in targets.items():
            try:
                out[str(k)] = np.asarray(getattr(v, "position_lps", v), float).reshape(3)
            except (TypeError, ValueError):
                continue
    trajs = getattr(plan, "trajectories", None)
    if isinstance(trajs, dict):
        trajs = list(trajs.values())
    for i, t in enumerate(trajs or []):
        p = None
        for attr in ("target_lps", "target"):
            p = t.get(attr) if isinstance(t, dict) else getattr(t, attr, None)
            if p is not None:
                break
        if p is None:
            continue
        name = (t.get("name") if isinstance(t, dict) else getattr(t, "name", None)) or f"trajectory {i + 1}"
        try:
            out[str(name)] = np.asarray(p, float).reshape(3)
        except (TypeError, ValueError):
            continue
    return out


class TreOverlayPanel(QtWidgets.QWidget):
    panel_title = "TRE overlay"

    def __init__(self, window) -> None:
        super().__init__()
        self.window = window
        self.case = window.case
        self.field: TreField | None = None
        self.fiducial_ids: list[str] = []
        self.fiducials = np.zeros((0, 3))
        self._geometry_key = None
        self.last_update_ms = float("nan")
        self.figure_dialog = None
        self._surface_timer = QtCore.QTimer(self)
        self._surface_timer.setSingleShot(True)
        self._surface_timer.setInterval(SURFACE_DEBOUNCE_MS)
        self._surface_timer.timeout.connect(self._update_surfaces)
        self._build()
        self._connections = [(self.case.registration_changed, self.rebuild),
                             (self.case.landmarks_changed, self.rebuild),
                             (self.case.volume_changed, self.rebuild),
                             (self.case.cursor_changed, self._update_readouts),
                             (self.case.plan_changed, self._update_readouts)]
        for event, cb in self._connections:
            event.connect(cb)
        self.rebuild()

    def detach(self) -> None:
        """Stop listening to the case (before the panel goes away)."""
        for event, cb in self._connections:
            event.disconnect(cb)
        self._surface_timer.stop()

    def _remove_layers(self) -> None:
        self.case.remove_layer(LAYER_NAME)
        self.case.remove_layer(LAYER_3D)

    def _update_surfaces(self) -> None:
        self._surface_timer.stop()
        if LAYER_3D in self.case.layers:
            self.case.update_layer(LAYER_3D)

    # ------------------------------------------------------------------ UI
    def _build(self) -> None:
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        self.show_box = QtWidgets.QCheckBox("Show predicted TRE isocontours")
        self.show_box.setChecked(False)  # off until asked for
        self._fle_chosen = False         # the user picked an FLE mode: do not switch to the estimate
        self._auto_per = False           # per-landmark mode chosen here for a measured FLE (not by the user)
        self._per_edited: set[str] = set()  # per-landmark FLE rows the user typed (others follow the slider)
        self._last_levels = DEFAULT_LEVELS
        lay.addWidget(self.show_box)
        grp = QtWidgets.QGroupBox("FLE (RMS localisation error)")
        g = QtWidgets.QGridLayout(grp)
        self.rb_user = QtWidgets.QRadioButton("Set:")
        self.rb_estimate = QtWidgets.QRadioButton("Estimated from FRE")
        self.rb_per = QtWidgets.QRadioButton("Per landmark:")
        self.rb_user.setChecked(True)
        self.slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.slider.setRange(1, 20 * SLIDER_STEPS_PER_MM)
        self.slider.setValue(5 * SLIDER_STEPS_PER_MM)
        self.slider_label = QtWidgets.QLabel("5.0 mm")
        self.estimate_label = QtWidgets.QLabel("–")
        g.addWidget(self.rb_user, 0, 0)
        g.addWidget(self.slider, 0, 1)
        g.addWidget(self.slider_label, 0, 2)
        g.addWidget(self.rb_estimate, 1, 0)
        g.addWidget(self.estimate_label, 1, 1, 1, 2)
        g.addWidget(self.rb_per, 2, 0, 1, 3)
        self.per_table = QtWidgets.QTableWidget(0, 2)
        self.per_table.setHorizontalHeaderLabels(["Landmark", "FLE (mm)"])
        self.per_table.verticalHeader().setVisible(False)
        self.per_table.horizontalHeader().setStretchLastSection(True)
        self.per_table.setMaximumHeight(130)
        g.addWidget(self.per_table, 3, 0, 1, 3)
        lay.addWidget(grp)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("Levels (mm):"))
        self.levels_edit = QtWidgets.QLineEdit(", ".join(f"{v:g}" for v in DEFAULT_LEVELS))
        row.addWidget(self.levels_edit)
        lay.addLayout(row)
        self.levels_error = QtWidgets.QLabel("")
        self.levels_error.setWordWrap(True)
        self.levels_error.setStyleSheet("color: #ff6b5e")
        self.levels_error.hide()
        lay.addWidget(self.levels_error)
        row3 = QtWidgets.QHBoxLayout()
        self.iso3d_box = QtWidgets.QCheckBox("3D iso-surfaces:")
        self.iso3d_box.setChecked(True)
        self.iso3d_level = QtWidgets.QComboBox()
        self.iso3d_level.setToolTip("Which TRE levels to draw as semi-transparent surfaces in 3D")
        self._fill_3d_levels(DEFAULT_LEVELS)
        row3.addWidget(self.iso3d_box)
        row3.addWidget(self.iso3d_level, 1)
        lay.addLayout(row3)
        self.source_label = QtWidgets.QLabel("")
        self.source_label.setWordWrap(True)
        lay.addWidget(self.source_label)
        self.cursor_label = QtWidgets.QLabel("")
        self.cursor_label.setWordWrap(True)
        lay.addWidget(self.cursor_label)
        self.targets_label = QtWidgets.QLabel("")
        self.targets_label.setWordWrap(True)
        lay.addWidget(self.targets_label)
        self.btn_fig18 = QtWidgets.QPushButton("TRE on principal-axis planes (Fig. 18)…")
        self.btn_fig18.setToolTip("The predicted TRE map on the planes spanned by the landmarks' principal axes")
        lay.addWidget(self.btn_fig18)
        self.btn_views = QtWidgets.QPushButton("Show the principal-axis planes in the views")
        self.btn_views.setCheckable(True)
        self.btn_views.setToolTip("Set the three slice views to the landmarks' principal-axis planes through "
                                  "their centroid (uncheck for axial/coronal/sagittal)")
        lay.addWidget(self.btn_views)
        lay.addStretch(1)

        self.slider.valueChanged.connect(self._on_slider)
        self.slider.sliderReleased.connect(self._update_surfaces)
        for rb in (self.rb_user, self.rb_estimate, self.rb_per):
            rb.toggled.connect(lambda checked: checked and self._mark_fle_chosen())
            rb.toggled.connect(lambda checked: checked and self.rebuild())
        self.slider.sliderPressed.connect(self._mark_fle_chosen)
        self.show_box.toggled.connect(lambda _c: self.rebuild())
        self.iso3d_box.toggled.connect(lambda _c: self.rebuild(force=True))
        self.iso3d_level.currentIndexChanged.connect(lambda _i: self.rebuild(force=True))
        self.levels_edit.editingFinished.connect(lambda: self.rebuild(force=True))
        self.per_table.itemChanged.connect(self._on_per_item_changed)
        self.btn_fig18.clicked.connect(self.show_principal_planes)
        self.btn_views.toggled.connect(self.set_principal_plane_views)

    def _mark_fle_chosen(self, *_a) -> None:
        self._fle_chosen = True

    def _on_per_item_changed(self, item) -> None:
        key = self._per_id(item.row())
        if key is not None and item.column() == 1:
            self._per_edited.add(key)
        if self.rb_per.isChecked():
            self.rebuild(force=True)

    def _follow_slider_in_table(self) -> None:
        """Per-landmark FLE rows the user did not type follow the slider's value."""
        v = self.slider.value() / SLIDER_STEPS_PER_MM
        self.per_table.blockSignals(True)
        for r in range(self.per_table.rowCount()):
            k = self._per_id(r)
            if k is not None and k not in self._per_edited:
                self.per_table.setItem(r, 1, QtWidgets.QTableWidgetItem(f"{v:.1f}"))
        self.per_table.blockSignals(False)

    def _read_levels(self) -> tuple[float, ...]:
        """The typed levels; invalid text is refused visibly (red note, text restored)."""
        try:
            levels = parse_levels(self.levels_edit.text())
        except ValueError as exc:
            bad = self.levels_edit.text()
            self.levels_error.setText(f"Levels {bad!r} refused: {exc}; kept "
                                      + ", ".join(f"{v:g}" for v in self._last_levels) + " mm")
            self.levels_error.show()
            self.levels_edit.setText(", ".join(f"{v:g}" for v in self._last_levels))
            return self._last_levels
        self.levels_error.hide()
        self._last_levels = levels
        return levels

    def _fill_3d_levels(self, levels) -> None:
        first_fill = self.iso3d_level.count() == 0
        current = self.iso3d_level.currentData() if not first_fill else None
        if first_fill and len(levels):
            # One surface by default (the level nearest 3 mm): all of them nested over the face hide it.
            current = float(min(levels, key=lambda v: abs(float(v) - 3.0)))
        self.iso3d_level.blockSignals(True)
        self.iso3d_level.clear()
        self.iso3d_level.addItem("all levels", None)
        for v in levels:
            self.iso3d_level.addItem(f"{v:g} mm only", float(v))
        idx = self.iso3d_level.findData(current) if current is not None else 0
        self.iso3d_level.setCurrentIndex(max(idx, 0))
        self.iso3d_level.blockSignals(False)

    def levels_3d(self, levels) -> tuple[float, ...]:
        v = self.iso3d_level.currentData()
        return tuple(levels) if v is None or v not in levels else (float(v),)

    # ------------------------------------------------------------------ fiducials and FLE
    def _current_fiducials(self) -> tuple[np.ndarray, np.ndarray, list[str], str]:
        sess = self.case.registration
        if sess is not None and hasattr(sess, "overlay_fiducials"):
            pts, w, ids = sess.overlay_fiducials()
            if len(ids) >= 3:
                return pts, w, ids, "registration fiducials"
        if self.case.landmarks is not None:
            from misen_app.gui.panels.registration_panel import validated_landmarks

            lm = validated_landmarks(self.case.landmarks)
            if len(lm) >= 3:
                ids = list(lm)
                return np.array([lm[k] for k in ids]), np.ones(len(ids)), ids, "validated landmarks"
        return np.zeros((0, 3)), np.zeros(0), [], ""

    def fle_mm(self) -> float | None:
        """The global FLE in use (slider or estimate); None in per-landmark mode or without an estimate."""
        if self.rb_estimate.isChecked():
            sess = self.case.registration
            return getattr(sess, "fle_estimate_mm", None) if sess is not None else None
        if self.rb_per.isChecked():
            return None
        return self.slider.value() / SLIDER_STEPS_PER_MM

    def set_fle(self, fle_mm: float) -> None:
        """Set the slider (the user-set FLE) and redraw."""
        self._fle_chosen = True
        self.rb_user.setChecked(True)
        self.slider.setValue(int(round(float(fle_mm) * SLIDER_STEPS_PER_MM)))

    def _per_id(self, row: int) -> str | None:
        k = self.per_table.item(row, 0)
        if k is None:
            return None
        pid = k.data(QtCore.Qt.ItemDataRole.UserRole)
        return str(pid) if pid else k.text()

    def measured_fle(self, ids: list[str]) -> dict[str, float]:
        """The per-landmark FLE the registration session carries for ``ids`` (the RMS of each point's
        triangulation covariance, set by the Cameras panel): the expected error of this measurement."""
        sess = self.case.registration
        pairs = getattr(sess, "pairs", None) if sess is not None else None
        if not isinstance(pairs, dict):
            return {}
        out = {}
        for k in ids:
            v = getattr(pairs.get(k), "fle_mm", None)
            if v is not None and np.isfinite(v):
                out[k] = float(v)
        return out

    def _per_landmark_values(self, ids: list[str]) -> np.ndarray:
        vals = {}
        for r in range(self.per_table.rowCount()):
            k = self._per_id(r)
            v = self.per_table.item(r, 1)
            if k is not None and v is not None:
                try:
                    vals[k] = max(0.0, float(v.text()))
                except ValueError:
                    continue
        default = self.slider.value() / SLIDER_STEPS_PER_MM
        return np.array([vals.get(k, default) for k in ids])

    def _sync_per_table(self, ids: list[str]) -> None:
        current = [self._per_id(r) for r in range(self.per_table.rowCount()) if self.per_table.item(r, 0)]
        measured = self.measured_fle(ids)
        if current == ids:
            # rows nobody typed show the measurement's FLE when there is one (a new triangulation updates them)
            self.per_table.blockSignals(True)
            for r, k in enumerate(current):
                if k in measured and k not in self._per_edited:
                    self.per_table.setItem(r, 1, QtWidgets.QTableWidgetItem(f"{measured[k]:.2f}"))
            self.per_table.blockSignals(False)
            return
        old = {k: v for k, v in zip(current, self._per_landmark_values(current))} if current else {}
        self.per_table.blockSignals(True)
        self.per_table.setRowCount(len(ids))
        default = self.slider.value() / SLIDER_STEPS_PER_MM
        for r, k in enumerate(ids):
            it = QtWidgets.QTableWidgetItem(display_name(k))
            it.setData(QtCore.Qt.ItemDataRole.UserRole, k)
            it.setToolTip(k)
            it.setFlags(QtCore.Qt.ItemFlag.ItemIsEnabled)
            self.per_table.setItem(r, 0, it)
            v = measured[k] if k in measured and k not in self._per_edited else old.get(k, default)
            self.per_table.setItem(r, 1, QtWidgets.QTableWidgetItem(f"{v:.2f}"))
        self.per_table.blockSignals(False)

    # ------------------------------------------------------------------ field layer
    def rebuild(self, *_args, force: bool = False) -> None:
        """Rebuild the TRE model if the fiducial geometry (or per-landmark FLE) changed, then redraw."""
        pts, w, ids, source = self._current_fiducials()
        self._sync_per_table(ids)
        sess = self.case.registration
        est = getattr(sess, "fle_estimate_mm", None) if sess is not None else None
        self.estimate_label.setText("–" if est is None else f"{est:.2f} mm (from FRE)")
        self.rb_estimate.setEnabled(est is not None)
        measured = self.measured_fle(ids)
        if len(ids) >= 3 and len(measured) == len(ids) and not self._fle_chosen and not self.rb_per.isChecked():
            # a measurement that knows each point's error (the cameras' covariance): its FLE, not a guess
            # from 4 residuals (the Registration panel's TRE uses the same values)
            for rb in (self.rb_user, self.rb_estimate, self.rb_per):
                rb.blockSignals(True)
            self.rb_per.setChecked(True)
            for rb in (self.rb_user, self.rb_estimate, self.rb_per):
                rb.blockSignals(False)
            self._auto_per = True
        elif self._auto_per and self.rb_per.isChecked() and len(measured) < len(ids) and not self._fle_chosen:
            # that measurement is gone (another registration): back to the estimate / the slider
            self._auto_per = False
            for rb in (self.rb_user, self.rb_estimate, self.rb_per):
                rb.blockSignals(True)
            (self.rb_estimate if est is not None else self.rb_user).setChecked(True)
            for rb in (self.rb_user, self.rb_estimate, self.rb_per):
                rb.blockSignals(False)
            self._follow_slider_in_table()
        elif est is not None and not self._fle_chosen and self.rb_user.isChecked():
            for rb in (self.rb_user, self.rb_estimate):  # the estimate, when there is one, unless the user chose
                rb.blockSignals(True)
            self.rb_estimate.setChecked(True)
            for rb in (self.rb_user, self.rb_estimate):
                rb.blockSignals(False)
        elif est is None and self.rb_estimate.isChecked():
            for rb in (self.rb_user, self.rb_estimate):
                rb.blockSignals(True)
            self.rb_user.setChecked(True)
            for rb in (self.rb_user, self.rb_estimate):
                rb.blockSignals(False)
        if not self.show_box.isChecked() or len(ids) < 3 or self.case.volume is None:
            self.field = None
            self._remove_layers()
            self.source_label.setText("Predicted TRE needs 3 or more landmarks (registration fiducials or "
                                      "validated landmarks)." if len(ids) < 3 else "")
            self._update_readouts()
            return
        per = self.rb_per.isChecked()
        fle_vec = self._per_landmark_values(ids) if per else None
        key = (tuple(ids), pts.tobytes(), w.tobytes(), None if fle_vec is None else fle_vec.tobytes())
        try:
            if force or key != self._geometry_key or self.field is None:
                model = tre_model(pts, fle_vec if per else 1.0, weights=w)
                self.field = TreField(model, 1.0)
                self._geometry_key = key
        except RegistrationError as exc:
            self.field = None
            self._remove_layers()
            self.source_label.setText(f"No TRE prediction: {exc}")
            return
        self.fiducials, self.fiducial_ids = pts, ids
        self.source_label.setText(f"From {len(ids)} {source}: {', '.join(display_name(i) for i in ids)}")
        levels = self._read_levels()
        self._fill_3d_levels(levels)
        vol = self.case.volume
        ident = getattr(sess, "volume_identity", None) or self.case.volume_identity
        fle = self.fle_mm()
        fle_text = ("per-landmark FLE" + (" (measured)" if len(measured) == len(ids) and not self._per_edited
                                          else "")) if self.rb_per.isChecked() else (
            f"FLE {fle:.1f} mm ({'estimated' if self.rb_estimate.isChecked() else 'set'})" if fle is not None else "")
        layer = FieldLayer(name=LAYER_NAME, func=self.field, levels=levels, cmap="RdYlGn_r", iso_surfaces_3d=False,
                           show_in_3d=False, bounds_lps=vol.bounds_lps(), units="mm", opacity=0.9,
                           volume_identity=ident, legend=self._legend(levels, fle_text))
        self._set_scale()
        self.case.set_layer(layer)
        if self.iso3d_box.isChecked():
            self.case.set_layer(FieldLayer(name=LAYER_3D, func=self.field, levels=self.levels_3d(levels),
                                           cmap="RdYlGn_r",
                                           iso_surfaces_3d=True, show_in_mpr=False, bounds_lps=vol.bounds_lps(),
                                           units="mm", opacity=0.3, volume_identity=ident))
        else:
            self.case.remove_layer(LAYER_3D)
        self._update_readouts()

    @staticmethod
    def _legend(levels, fle_text: str) -> tuple:
        """``[(rgb, text), ...]`` for the views: one entry per contour level (colours of the layer's cmap)."""
        from misen_app.gui.mpr_view import _cmap_colors  # the colours the views draw the contours in

        lv = sorted(levels)
        out = [((1.0, 1.0, 1.0), "Predicted TRE" + (f", {fle_text}" if fle_text else ""))]
        for v, c in zip(lv, _cmap_colors("RdYlGn_r", len(lv))):
            out.append((tuple(float(x) for x in c), f"{v:g} mm"))
        return tuple(out)

    def _set_scale(self) -> bool:
        if self.field is None:
            return False
        if self.rb_per.isChecked():
            self.field.fle_scale = 1.0
            return True
        fle = self.fle_mm()
        if fle is None:
            return False
        self.field.fle_scale = float(fle)
        return True

    def _on_slider(self, value: int) -> None:
        self.slider_label.setText(f"{value / SLIDER_STEPS_PER_MM:.1f} mm")
        self._follow_slider_in_table()
        if self.rb_per.isChecked():
            return
        if not self.rb_user.isChecked():
            self.rb_user.setChecked(True)   # rebuild through the toggle
            return
        t0 = time.perf_counter()
        if self._set_scale() and LAYER_NAME in self.case.layers:
            self.case.update_layer(LAYER_NAME)
            if LAYER_3D in self.case.layers:
                self._surface_timer.start()
        self.last_update_ms = (time.perf_counter() - t0) * 1000
        self._update_readouts()

    # ------------------------------------------------------------------ read-outs
    def tre_at(self, point_lps) -> float | None:
        if self.field is None or (not self.rb_per.isChecked() and self.fle_mm() is None):
            return None
        return float(self.field.model.tre_rms_mm(np.asarray(point_lps, float).reshape(3), self.field.fle_scale))

    def _update_readouts(self, *args) -> None:
        v = self.tre_at(self.case.cursor_lps) if self.field is not None else None
        self.cursor_label.setText("" if v is None else f"Predicted TRE at the cursor: <b>{v:.1f} mm</b>")
        targets = plan_targets(self.case.plan)
        if targets and self.field is not None:
            lines = [f"{k}: predicted TRE {self.tre_at(p):.1f} mm" for k, p in targets.items()]
            self.targets_label.setText("Plan targets — " + "; ".join(lines))
        else:
            self.targets_label.setText("")

    # ------------------------------------------------------------------ Figure 18
    def principal_planes_figure(self):
        from misen_app.core.registration.overlay import tre_plane_figure

        if self.field is None:
            raise RegistrationError("no TRE prediction (3 or more landmarks needed)")
        fle_txt = ("per-landmark FLE" if self.rb_per.isChecked() else f"FLE {self.field.fle_scale:.1f} mm")
        return tre_plane_figure(self.field.model, self.field.fle_scale, self.fiducials, self.case.volume,
                                levels=parse_levels(self.levels_edit.text()), window=(self.case.window,
                                                                                       self.case.level),
                                title=f"Predicted TRE ({fle_txt}) on the principal-axis planes of "
                                      f"{', '.join(self.fiducial_ids)}")

    def set_principal_plane_views(self, on: bool) -> bool:
        """Put the three MPR views on the principal-axis planes (``on``) or back to standard planes."""
        from misen_app.core.registration.overlay import principal_planes

        views = getattr(self.window, "mpr_views", {}) or {}
        if on:
            if len(self.fiducials) < 3:
                self.window.notify("Principal-axis planes need 3 or more landmarks.", "warning")
                self.btn_views.blockSignals(True)
                self.btn_views.setChecked(False)
                self.btn_views.blockSignals(False)
                return False
            for pl in principal_planes(self.fiducials):
                view = views.get(pl.name)
                if view is not None:
                    view.set_plane(pl.origin_lps, pl.u_lps, pl.v_lps, extent_mm=260.0)
        else:
            for name, view in views.items():
                if name in ("axial", "coronal", "sagittal") and getattr(view, "orientation", name) == "oblique":
                    view.set_orientation(name)
        return True

    def show_principal_planes(self):
        try:
            fig = self.principal_planes_figure()
        except (RegistrationError, ValueError) as exc:
            self.window.notify(str(exc), "warning")
            return None
        from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg

        dlg = QtWidgets.QDialog(self)
        dlg.setWindowTitle("Predicted TRE on the principal-axis planes")
        dlg.resize(1200, 520)
        lay = QtWidgets.QVBoxLayout(dlg)
        canvas = FigureCanvasQTAgg(fig)
        lay.addWidget(canvas, 1)
        row = QtWidgets.QHBoxLayout()
        save = QtWidgets.QPushButton("Save PNG…")

        def do_save():
            path, _ = QtWidgets.QFileDialog.getSaveFileName(dlg, "Save figure", "tre_principal_planes.png",
                                                            "PNG (*.png)")
            if path:
                from misen_app.gui.errors import file_op

                # a folder that cannot be written, an unknown format
                file_op(self.window.notify, path, lambda: fig.savefig(path, dpi=150), errors=(OSError, ValueError))

        save.clicked.connect(do_save)
        row.addStretch(1)
        row.addWidget(save)
        lay.addLayout(row)
        dlg.figure = fig
        dlg.show()
        self.figure_dialog = dlg
        return dlg


def create_panel(window) -> QtWidgets.QWidget:
    return TreOverlayPanel(window)
