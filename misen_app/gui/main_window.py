"""The main window: study browser, three linked MPR views and a 3D view (2x2), window/level presets,
a status-bar read-out, background jobs with progress and Cancel, and the panels of the other areas.

Panel API (what ``create_panel(window)`` may use):

- ``window.case``                       the :class:`~misen_app.model.case.CaseModel`
- ``window.run_job(title, fn, on_done, on_error=None, bind_volume=False) -> Job``   ``fn(progress, cancel)``
  on a worker thread; ``on_done(result)`` / ``on_error(exc)`` on the GUI thread (default errors go to
  ``notify``); a cancelled job (``Cancelled``) is reported as "cancelled". With ``bind_volume=True`` the
  job belongs to the volume open when it started: when another volume is opened it is cancelled (a child
  process is terminated) and its result discarded (``job.status == "stale"``, said in a notification),
  never applied to the open one.
- ``window.add_menu_action(menu_title, text, callback) -> QAction``
- ``window.notify(message, level="info"|"warning"|"error")``
- ``window.mpr_views`` ({"axial", "coronal", "sagittal"} -> MprView), ``window.view3d`` (View3D, ``.plotter``)
- ``window.load_path(path, series_uid=None)``, ``window.load_volume(volume, extras=None)``
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from misen_app.gui.errors import install_excepthooks, route_vtk_output_to_logging
from misen_app.logs import register_sensitive
from misen_app.gui.jobs import Job, start_job
from misen_app.gui.mpr_view import MprView
from misen_app.gui.study_browser import StudyBrowser, close_better_copy_box, connect_open_buttons
from misen_app.gui.view3d import RENDER_MODES, View3D
from misen_app.model.case import WINDOW_PRESETS, CaseModel
from misen_app.pipelines.progress import sub_progress

log = logging.getLogger(__name__)

_VOLUME_FILE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")
_MAX_OPEN_MESSAGE_BOXES = 3
_PRESET_SHORTCUTS = {"brain": "1", "subdural": "2", "stroke": "3", "bone": "4", "soft tissue": "5"}


def _prepare_off_gui_thread(vol) -> None:
    """In a loading job's worker: what opening the volume would otherwise compute on the GUI thread (the voxel
    hash, the 3D view's block-averaged copy: ~1 s each for a 512 x 512 x 425 CT; the plan-schema validator the
    autosave check reads with, ~0.4 s on first use)."""
    from misen_app.core.planning.plan_schema import prepare_validator
    from misen_app.gui.view3d import display_volume
    from misen_app.model.identity import identity_of

    identity_of(vol)
    display_volume(vol)
    prepare_validator()


def _load_job(path: str, series_uid: str | None):
    """The loading job: scan (for DICOM) then read the chosen series. Returns (volume, scan or None)."""

    def fn(progress, cancel):
        from misen_app.io import loader

        p = Path(path)
        if p.is_file() and p.name.lower().endswith(_VOLUME_FILE_SUFFIXES):  # NIfTI/NRRD/MHA: no series
            vol = loader.load_volume(p, progress=progress, cancel=cancel)
            _prepare_off_gui_thread(vol)
            return vol, None
        scan = loader.scan_path(p, progress=sub_progress(progress, 0.0, 0.15), cancel=cancel)
        info = scan.find(series_uid or None)
        from misen_app.gui.study_browser import is_localizer

        if is_localizer(getattr(info, "n_slices", None)):
            if series_uid:
                raise ValueError(f"series '{info.description or info.series_instance_uid}' has {info.n_slices} "
                                 "slice(s): a localizer/scout or single image, not a volume; pick a CT series")
            volumes = [s for s in scan.series if not is_localizer(getattr(s, "n_slices", None))]
            if not volumes:
                raise ValueError(f"{p.name} holds only localizer/single-image series (1-2 slices): no volume to open")
            info = max(volumes, key=lambda s: s.n_slices)
        vol = loader.load_series(info, progress=sub_progress(progress, 0.15, 1.0), cancel=cancel)
        report = None
        try:  # the study index is a convenience: never fail a load for it
            from misen_app.io.study_index import StudyIndex

            report = StudyIndex().file_scan(scan)   # which copy the entry opens, what is wrong with this one
        except Exception:  # noqa: BLE001
            log.exception("adding the scan to the study index failed")
        if scan.skipped_files:
            vol.metadata["skipped_files"] = [{"path": s.path, "reason": s.reason} for s in scan.skipped_files]
        vol.metadata.setdefault("stack_id", info.stack_id)
        _prepare_off_gui_thread(vol)  # hash the voxels here, off the GUI thread (cached on the volume)
        return vol, scan, report

    return fn


def default_window_for(volume) -> str | None:
    """The window preset for the content: "bone" for a dry skull (little soft tissue next to the bone, as
    in the phantom skull CT), else None (keep the brain window). Sampled on a coarse grid."""
    a = np.asarray(volume.array)
    step = max(1, int(round((a.size / 2e5) ** (1 / 3))))
    v = a[::step, ::step, ::step].astype(np.float32)
    soft = np.count_nonzero((v > -200) & (v < 200))
    bone = np.count_nonzero(v >= 300)
    if bone > 0.002 * v.size and soft < 0.5 * bone:
        return "bone"
    return None


class MainWindow(QtWidgets.QMainWindow):
    """The MISEN Planner main window. ``case`` defaults to a new empty CaseModel. ``load_panels=False``
    skips the other areas' panels (fast tests of the views alone)."""

    job_finished = QtCore.Signal(object)  # Job

    def __init__(self, case: CaseModel | None = None, load_panels: bool = True,
                 parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.case = case if case is not None else CaseModel()
        self.notifications: list[tuple[str, str]] = []   # (level, message), newest last
        self.jobs: list[Job] = []
        self.panels: dict[str, QtWidgets.QWidget] = {}
        self.panel_errors: dict[str, str] = {}
        self._menus: dict[str, QtWidgets.QMenu] = {}
        self._message_boxes: list[QtWidgets.QMessageBox] = []
        self._pool = QtCore.QThreadPool(self)
        self._pool.setMaxThreadCount(2)
        self.setWindowTitle("MISEN Planner")
        self.resize(1600, 1000)
        self.setDockOptions(QtWidgets.QMainWindow.DockOption.AnimatedDocks
                            | QtWidgets.QMainWindow.DockOption.AllowTabbedDocks)

        route_vtk_output_to_logging()
        install_excepthooks(self.notify)

        self._build_views()
        self._build_status_bar()
        self._build_menus_and_toolbar()
        self._build_study_browser()
        from misen_app.gui.network import install_network

        install_network(self)  # Network dialog, "Clear cached data", audit hooks on the case
        if load_panels:
            self._load_panels()
        edit = self._menus.get("Edit")
        if edit is not None:  # shown once a panel puts something in it
            edit.menuAction().setVisible(bool(edit.actions()))
        self.case.volume_changed.connect(self._on_volume_changed)
        self.case.cursor_changed.connect(self._on_cursor_changed)
        self.case.status.connect(lambda msg: self.statusBar().showMessage(str(msg), 8000))
        self.study_browser.refresh()

    # ================================================================== panel API
    def run_job(self, title: str, fn: Callable, on_done: Callable | None = None,
                on_error: Callable | None = None, bind_volume: bool = False) -> Job:
        """Run ``fn(progress, cancel)`` on a worker thread with the progress bar and Cancel button.
        ``on_done(result)`` runs on the GUI thread; errors go to ``on_error(exc)`` if given, else to
        ``notify`` (level "error"); ``Cancelled`` shows "<title>: cancelled". ``bind_volume``: see the
        module docstring (a result of a volume that is no longer open is discarded)."""
        job = start_job(self._pool, title, fn, self._on_job_progress, self._on_job_finished, on_done, on_error,
                        self)
        job.volume = self.case.volume if bind_volume else None
        self.jobs.append(job)
        self._show_progress(job)
        return job

    def running_job(self, title: str) -> Job | None:
        """The running job called ``title`` (a second click on an action that is still running gets this
        job back instead of starting the same work twice; the status bar says so), or None."""
        for job in self.jobs:
            # a cancelled job still winding down is not "running" for a new click: a demo stopped by a folder
            # opened after it, then asked for again, was handed back and never shown
            if job.live and job.title == title:
                self.statusBar().showMessage(f"{title}: already running", 5000)
                return job
        return None

    def add_menu_action(self, menu_title: str, text: str, callback: Callable) -> QtGui.QAction:
        """Add ``text`` to the menu ``menu_title`` (created if needed); ``callback()`` on trigger."""
        menu = self._menu(menu_title)
        action = QtGui.QAction(text, self)
        action.triggered.connect(lambda checked=False: callback())
        menu.addAction(action)
        return action

    def notify(self, message: str, level: str = "info") -> None:
        """Show a message: always in the status bar; warnings and errors also in a non-modal box."""
        level = level if level in ("info", "warning", "error") else "info"
        self.notifications.append((level, str(message)))
        getattr(log, {"info": "info", "warning": "warning", "error": "error"}[level])("%s", message)
        prefix = {"info": "", "warning": "Warning: ", "error": "Error: "}[level]
        self.statusBar().showMessage(prefix + str(message), 15000 if level != "info" else 8000)
        if (level in ("warning", "error") and not getattr(self, "_quiet", False)
                and len(self._message_boxes) < _MAX_OPEN_MESSAGE_BOXES):
            box = QtWidgets.QMessageBox(self)
            box.setIcon(QtWidgets.QMessageBox.Icon.Critical if level == "error"
                        else QtWidgets.QMessageBox.Icon.Warning)
            box.setWindowTitle("MISEN Planner")
            box.setText(str(message))
            box.setModal(False)
            box.setWindowModality(QtCore.Qt.WindowModality.NonModal)
            box.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose, True)
            box.finished.connect(lambda *_: self._message_boxes.remove(box) if box in self._message_boxes else None)
            self._message_boxes.append(box)
            box.show()

    def load_path(self, path: str | Path, series_uid: str | None = None) -> Job:
        """Load a DICOM folder/file/DICOMDIR or NIfTI/NRRD/MHA in a job; the series picker lists what
        the scan found. Errors name the path."""
        path = str(path)
        name = Path(path).name or path
        register_sensitive(path)  # named on screen, redacted in the log and crash reports
        close_better_copy_box(self)   # an offer about the CT open before is stale now
        for job in self.jobs:  # the same folder clicked twice: one load
            if job.live and getattr(job, "source", None) == (path, series_uid):
                self.statusBar().showMessage(f"Loading {name}: already running", 5000)
                return job

        def done(result):
            vol, scan, *rest = result
            if not self._is_latest_open(job):
                return
            if scan is not None:
                self.study_browser.show_scan(scan, vol.metadata.get("stack_id"))
                if len(scan.series) > 1 and not series_uid:
                    self.notify(f"{len(scan.series)} series found in {name}; loaded the largest. "
                                "Pick another in the study browser.", "info")
            self.load_volume(vol, {"source_path": path})
            self.study_browser.refresh()
            if rest and rest[0]:   # a better copy of this series is indexed, or this folder lost slices
                from misen_app.gui.study_browser import tell_index_report

                tell_index_report(self, rest[0], vol.metadata.get("stack_id"))

        def error(exc):
            self.notify(f"Could not load {path}: {exc}", "error")

        job = self._run_open_job(f"Loading {name}", _load_job(path, series_uid), done, error)
        job.source = (path, series_uid)
        return job

    def _run_open_job(self, title: str, fn: Callable, on_done: Callable, on_error: Callable | None = None) -> Job:
        """A job that opens a volume. The user's last choice wins: a newer open stops the older one (quietly),
        and an older one finishing anyway is not shown (before, opening the demo head and then a folder
        showed whichever finished last -- the demo -- without a word)."""
        for old in self.jobs:
            if old.running and getattr(old, "opens_volume", False):
                old.quiet = True
                old.cancel()
        job = self.run_job(title, fn, on_done, on_error)
        job.opens_volume = True
        self._latest_open = job
        return job

    def _is_latest_open(self, job: Job) -> bool:
        if getattr(self, "_latest_open", None) is job:
            return True
        log.info("%s finished after a newer open was asked for: not shown", job.title)
        return False

    def load_volume(self, volume, extras: dict | None = None) -> None:
        """Show ``volume`` (a :class:`~misen_app.core.volume.Volume`) with ``extras`` in the case; its
        warnings go to the persistent strip above the views (not the status bar); the window preset
        follows the content (bone for a dry skull)."""
        md = getattr(volume, "metadata", None) or {}
        register_sensitive(md.get("patient_name"), md.get("patient_id"), (extras or {}).get("source_path"))
        if hasattr(volume, "identity_sha256_cached") and not volume.identity_sha256_cached():
            # the loading jobs hash in their worker; a volume handed in directly is hashed on a thread now,
            # so that the first plan, audit line or result check does not block the GUI thread
            import threading

            threading.Thread(target=volume.identity_sha256, name="misen-volume-hash", daemon=True).start()
        self.statusBar().clearMessage()   # "4 landmarks found" etc. spoke of the previous CT
        self.case.set_volume(volume, extras)
        preset = default_window_for(volume)
        if preset is not None:
            self.case.apply_preset(preset)
        self._show_series_banner(volume)
        if volume.warnings:
            log.info("%d warning(s) for the opened series (shown above the views)", len(volume.warnings))

    def _show_series_banner(self, volume) -> None:
        md = volume.metadata or {}
        patient = md.get("patient_name") or ""
        pid = md.get("patient_id") or ""
        desc = md.get("series_description") or md.get("description") or "(no description)"
        uid = md.get("series_instance_uid") or ""
        dims = "x".join(str(d) for d in volume.dims_ijk)
        sp = " x ".join(f"{v:.2f}" for v in volume.spacing)
        parts = [f"Patient: {patient or '(no name)'}" + (f" ({pid})" if pid else ""),
                 f"Series: {desc}" + (f" #{md.get('series_number')}" if md.get("series_number") not in (None, "") else ""),
                 f"{dims} voxels, {sp} mm"]
        if uid:
            parts.append(f"UID …{uid[-12:]}")
        self.banner.setText("   ·   ".join(parts))
        self.banner.setToolTip(uid)
        ws = list(volume.warnings)
        self.series_warnings.setText("⚠ " + "<br>⚠ ".join(ws) if ws else "")
        self.series_warnings.setTextFormat(QtCore.Qt.TextFormat.RichText)
        self.series_warnings.setVisible(bool(ws))

    # ================================================================== helpers for tests and the CLI
    def wait_for_jobs(self, timeout_s: float = 60.0) -> bool:
        """Process events until no job runs (True) or the timeout passes (False)."""
        app = QtWidgets.QApplication.instance()
        end = time.monotonic() + timeout_s
        while any(j.running for j in self.jobs):
            if time.monotonic() > end:
                return False
            app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 50)
            time.sleep(0.005)
        app.processEvents()
        return True

    def cancel_jobs(self) -> None:
        for job in self.jobs:
            if job.running:
                job.cancel()

    def grab_window(self) -> QtGui.QImage:
        """An image of the whole window with the 3D view's rendering composited in (a plain
        ``grab()`` can miss OpenGL content)."""
        self.view3d.flush()
        image = self.grab().toImage().convertToFormat(QtGui.QImage.Format.Format_RGB32)
        rgb = self.view3d.render_image()
        if rgb is not None and self.view3d.isVisible():
            rgb = np.ascontiguousarray(rgb[..., :3].astype(np.uint8))
            h, w = rgb.shape[:2]
            shot = QtGui.QImage(rgb.data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888).copy()
            widget = self.view3d.plotter.interactor
            top_left = widget.mapTo(self, QtCore.QPoint(0, 0))
            painter = QtGui.QPainter(image)
            painter.drawImage(QtCore.QRect(top_left, widget.size()), shot)
            painter.end()
        return image

    def save_screenshot(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.grab_window().save(str(path)):
            import errno

            raise OSError(errno.EIO, "the image could not be written", str(path))
        return path

    # ================================================================== demo cases
    def open_demo(self) -> Job:
        """The built-in demo case (the digital head phantom) in a job."""

        def load(progress, cancel):
            from misen_app.phantoms.demo import load_demo_case

            return load_demo_case(progress, cancel)

        return self._open_phantom_case("Opening the demo head", load)

    def open_skull(self) -> Job | None:
        """The phantom skull case (a dry skull: the bone window, see default_window_for) in a job."""
        try:
            from misen_app.phantoms.demo import load_skull_case
        except ImportError:
            self.notify("The phantom skull case is not available in this build.", "warning")
            return None
        return self._open_phantom_case("Opening the phantom skull", load_skull_case)

    def _open_phantom_case(self, title: str, load) -> Job:
        """A built-in case opened in a job (the running one if it is already opening); shown only if it is
        still the last CT asked for when it is ready."""

        def fn(progress, cancel):
            vol, extras = load(progress, cancel)
            _prepare_off_gui_thread(vol)
            return vol, extras

        running = self.running_job(title)
        if running is not None:
            return running
        job = self._run_open_job(title, fn, lambda r: self.load_volume(*r) if self._is_latest_open(job) else None)
        return job

    # ================================================================== building
    def _build_views(self) -> None:
        self.mpr_views: dict[str, MprView] = {o: MprView(self.case, o) for o in ("axial", "coronal", "sagittal")}
        self.view3d = View3D(self.case, run_job=self.run_job)
        for view in self.mpr_views.values():
            view.hovered.connect(self._on_hover)
        central = QtWidgets.QWidget()
        outer = QtWidgets.QVBoxLayout(central)
        outer.setContentsMargins(0, 0, 0, 0)
        outer.setSpacing(0)
        self.banner = QtWidgets.QLabel("No image loaded")
        self.banner.setObjectName("series_banner")
        self.banner.setStyleSheet("QLabel#series_banner { background: #1d2330; color: #e8ecf4; padding: 3px 6px; "
                                  "font-weight: bold; }")
        self.banner.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        self.banner.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Fixed)
        self.series_warnings = QtWidgets.QLabel("")
        self.series_warnings.setObjectName("series_warnings")
        self.series_warnings.setWordWrap(True)
        self.series_warnings.setStyleSheet("QLabel#series_warnings { background: #3d3012; color: #ffe3a3; "
                                           "padding: 3px 6px; }")
        self.series_warnings.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored,
                                           QtWidgets.QSizePolicy.Policy.Preferred)
        self.series_warnings.setMaximumHeight(64)
        self.series_warnings.hide()
        outer.addWidget(self.banner)
        outer.addWidget(self.series_warnings)
        grid_host = QtWidgets.QWidget()
        outer.addWidget(grid_host, 1)
        grid = QtWidgets.QGridLayout(grid_host)
        grid.setContentsMargins(2, 2, 2, 2)
        grid.setSpacing(3)
        grid.addWidget(self.mpr_views["axial"], 0, 0)
        grid.addWidget(self.view3d, 0, 1)
        grid.addWidget(self.mpr_views["coronal"], 1, 0)
        grid.addWidget(self.mpr_views["sagittal"], 1, 1)
        for i in (0, 1):
            grid.setRowStretch(i, 1)
            grid.setColumnStretch(i, 1)
        self.view_grid = grid
        self.setCentralWidget(central)

    def _build_status_bar(self) -> None:
        from misen_app.gui.status_bar import MessageStatusBar

        bar = MessageStatusBar(self)   # messages elided beside the read-out, in full in a tooltip and the log
        self.setStatusBar(bar)
        self.readout = QtWidgets.QLabel("")
        self.readout.setMinimumWidth(460)
        font = QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont)
        self.readout.setFont(font)
        self.progress_label = QtWidgets.QLabel("")
        self.progress_label.setFixedWidth(330)  # text changes do not re-layout the window
        self._progress_timer = QtCore.QTimer(self)
        self._progress_timer.setSingleShot(True)
        self._progress_timer.setInterval(250)
        self._progress_timer.timeout.connect(self._apply_progress)
        self.progress_bar = QtWidgets.QProgressBar()
        self.progress_bar.setRange(0, 1000)
        self.progress_bar.setFixedWidth(220)
        self.progress_bar.setTextVisible(True)
        self.cancel_button = QtWidgets.QPushButton("Cancel")
        self.cancel_button.clicked.connect(self.cancel_jobs)
        bar.addPermanentWidget(self.readout)
        bar.addPermanentWidget(self.progress_label)
        bar.addPermanentWidget(self.progress_bar)
        bar.addPermanentWidget(self.cancel_button)
        self._set_progress_visible(False)

    def _menu(self, title: str) -> QtWidgets.QMenu:
        key = title.replace("&", "")
        if key not in self._menus:
            help_menu = self._menus.get("Help")
            if help_menu is not None:  # Help stays the last menu, whatever the panels add later
                menu = QtWidgets.QMenu(title, self)
                self.menuBar().insertMenu(help_menu.menuAction(), menu)
                self._menus[key] = menu
            else:
                self._menus[key] = self.menuBar().addMenu(title)
        return self._menus[key]

    def _build_menus_and_toolbar(self) -> None:
        file_menu = self._menu("&File")
        self.add_menu_action("&File", "Open folder…", self._open_folder_dialog).setShortcut("Ctrl+Shift+O")
        self.add_menu_action("&File", "Open file…", self._open_file_dialog).setShortcut("Ctrl+O")
        self.add_menu_action("&File", "Open DICOMDIR…", self._open_dicomdir_dialog)
        file_menu.addSeparator()
        self.add_menu_action("&File", "Open demo head", self.open_demo)
        self.add_menu_action("&File", "Open phantom skull", self.open_skull)
        file_menu.addSeparator()
        self.add_menu_action("&File", "Save screenshot…", self._screenshot_dialog)
        file_menu.addSeparator()
        self.add_menu_action("&File", "Quit", self.request_quit).setShortcut("Ctrl+Q")
        self._menu("&Edit")  # after File: the panels add their undo/redo here

        tb = self.addToolBar("Window/level")
        tb.setObjectName("window_level_toolbar")
        tb.setMovable(False)
        tb.addWidget(QtWidgets.QLabel(" Window: "))
        self.preset_actions: dict[str, QtGui.QAction] = {}
        group = QtGui.QActionGroup(self)
        view_menu = self._menu("&View")
        for name, (w, l) in WINDOW_PRESETS.items():
            act = QtGui.QAction(name.capitalize(), self)
            act.setCheckable(True)
            act.setToolTip(f"{name}: W {w:g} / L {l:g} HU (key {_PRESET_SHORTCUTS.get(name, '')})")
            if name in _PRESET_SHORTCUTS:
                act.setShortcut(_PRESET_SHORTCUTS[name])
            act.triggered.connect(lambda checked=False, n=name: self.case.apply_preset(n))
            group.addAction(act)
            tb.addAction(act)
            view_menu.addAction(act)
            self.preset_actions[name] = act
        self.case.window_level_changed.connect(self._sync_preset_buttons)
        view_menu.addSeparator()
        view_menu.addAction("Messages…", self.statusBar().show_log)   # the status bar's messages in full
        tb.addSeparator()
        tb.addWidget(QtWidgets.QLabel(" 3D: "))
        self.render_mode_combo = QtWidgets.QComboBox()
        for mode in RENDER_MODES:
            self.render_mode_combo.addItem({"skin": "Skin (volume)", "bone": "Bone (volume)",
                                            "isosurface": "Isosurface", "off": "Off"}[mode], mode)
        self.render_mode_combo.setCurrentIndex(RENDER_MODES.index(self.view3d.render_mode))
        self.render_mode_combo.currentIndexChanged.connect(
            lambda i: self.view3d.set_render_mode(self.render_mode_combo.itemData(i)))
        tb.addWidget(self.render_mode_combo)
        self.view3d.render_mode_changed.connect(self._sync_render_mode_combo)
        self.iso_spin = QtWidgets.QSpinBox()
        self.iso_spin.setRange(-1000, 3000)
        self.iso_spin.setSingleStep(50)
        self.iso_spin.setValue(int(self.view3d.iso_level_hu))
        self.iso_spin.setSuffix(" HU")
        self.iso_spin.setToolTip("Isosurface level")
        self.iso_spin.editingFinished.connect(lambda: self.view3d.set_iso_level(self.iso_spin.value()))
        tb.addWidget(self.iso_spin)
        self.planes_action = QtGui.QAction("Slices in 3D", self)
        self.planes_action.setCheckable(True)
        self.planes_action.toggled.connect(self.view3d.set_show_planes)
        tb.addAction(self.planes_action)
        tb.addSeparator()
        reset = QtGui.QAction("Reset views", self)
        reset.triggered.connect(self.reset_views)
        tb.addAction(reset)
        view_menu.addSeparator()
        view_menu.addAction(reset)
        view_menu.addAction(self.planes_action)
        self._menu("&Help")
        self.add_menu_action("&Help", "Mouse and keys", self._show_help)
        self.add_menu_action("&Help", "About plugins…", self._show_plugins)

    def _show_plugins(self):
        from misen_app.gui.plugins_dialog import show_plugins_dialog

        return show_plugins_dialog(self)

    def _build_study_browser(self) -> None:
        self.study_browser = StudyBrowser()
        connect_open_buttons(self.study_browser, self._open_folder_dialog, self._open_file_dialog,
                             self._open_dicomdir_dialog)
        self.study_browser.open_requested.connect(lambda p, s: self.load_path(p, s or None))
        dock = QtWidgets.QDockWidget("Studies", self)
        dock.setObjectName("studies_dock")
        dock.setWidget(self.study_browser)
        dock.setFeatures(QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetMovable
                         | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetClosable)
        self.addDockWidget(QtCore.Qt.DockWidgetArea.LeftDockWidgetArea, dock)
        self.study_dock = dock
        self._menu("&View").addAction(dock.toggleViewAction())

    def _load_panels(self) -> None:
        from misen_app.gui.panels import PANEL_MODULES

        first: QtWidgets.QDockWidget | None = None
        panel_docks: list[QtWidgets.QDockWidget] = []
        failures = []
        from misen_app import plugins

        # Built-in panels are modules with create_panel; plugin panels are "module:callable" references.
        sources = [(m, f"{m}:create_panel") for m in PANEL_MODULES]
        sources += [(ref.partition(":")[0], ref) for _name, ref in plugins.items("panels")]
        for module_name, reference in sources:
            short = module_name.rsplit(".", 1)[-1]
            try:
                widget = plugins.resolve(reference)(self)
            except ModuleNotFoundError as exc:
                if exc.name == module_name:
                    log.info("panel %s is not installed", module_name)
                    self.panel_errors[short] = "not installed"
                else:
                    log.exception("panel %s failed to load", module_name)
                    self.panel_errors[short] = str(exc)
                    failures.append(f"{short}: {exc}")
                continue
            except Exception as exc:  # noqa: BLE001 - one broken panel must not stop the app
                log.exception("panel %s failed to load", module_name)
                self.panel_errors[short] = f"{type(exc).__name__}: {exc}"
                failures.append(f"{short}: {type(exc).__name__}: {exc}")
                continue
            title = getattr(widget, "panel_title", None) or short.replace("_", " ").capitalize()
            dock = QtWidgets.QDockWidget(title, self)
            dock.setObjectName(f"panel_{short}")
            scroll = QtWidgets.QScrollArea()  # lets the dock be narrower than the panel's minimum
            scroll.setWidgetResizable(True)
            scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
            scroll.setWidget(widget)
            dock.setWidget(scroll)
            self.addDockWidget(QtCore.Qt.DockWidgetArea.RightDockWidgetArea, dock)
            panel_docks.append(dock)
            if first is None:
                first = dock
            else:
                self.tabifyDockWidget(first, dock)
            self.panels[short] = widget
            self._menu("&View").addAction(dock.toggleViewAction())
        if first is not None:
            first.raise_()
            self._panel_dock = first
            from misen_app.gui.dock_width import PanelDockWidth

            study = lambda: self.study_dock.width() if self.study_dock.isVisible() else 0  # noqa: E731
            self._dock_width = PanelDockWidth(self, panel_docks, lambda: self._panel_dock_width(study()))
        missing = [k for k, v in self.panel_errors.items() if v == "not installed"]
        if failures:
            self.statusBar().showMessage("Panel failed to load: " + "; ".join(failures), 20000)
        elif missing:
            self.statusBar().showMessage("Panels not installed: " + ", ".join(missing), 8000)

    # ================================================================== slots
    def _on_job_progress(self, job: Job) -> None:
        self._show_progress(job)

    def _on_job_finished(self, job: Job, on_done: Callable | None, on_error: Callable | None) -> None:
        try:
            bound = getattr(job, "volume", None)
            if bound is not None and job.status in ("done", "failed", "cancelled") and self.case.volume is not bound:
                job.status = "stale"
                job.result = None
                desc = bound.metadata.get("series_description") or bound.metadata.get("description") or "the previous CT"
                if not job.display_only:
                    self.notify(f"{job.title} on {desc} was stopped when another volume was opened and its result "
                                "discarded (run it again on this volume).", "warning")
            elif job.status == "done" and on_done is not None:
                try:
                    on_done(job.result)
                except Exception as exc:  # noqa: BLE001
                    log.exception("on_done of job %r failed", job.title)
                    self.notify(f"{job.title} failed while showing its result: {exc}", "error")
            elif job.status == "failed":
                if on_error is not None:
                    try:
                        on_error(job.error)
                    except Exception:  # noqa: BLE001
                        log.exception("on_error of job %r failed", job.title)
                else:
                    self.notify(f"{job.title} failed: {job.error}", "error")
            elif job.status == "cancelled" and not job.quiet:
                self.notify(f"{job.title}: cancelled", "info")
        finally:
            running = [j for j in self.jobs if j.running]
            self.jobs = running + [job]  # keep the last finished one for inspection
            if running:
                self._show_progress(running[-1])
            else:
                self._set_progress_visible(False)
            self.job_finished.emit(job)

    def _show_progress(self, job: Job) -> None:
        """Show ``job``'s progress, at most ~4 times a second: ``QProgressBar.setValue`` repaints at once
        (synchronously), and with the OpenGL 3D view in the window a repaint can cost tens of ms on a
        software renderer; 20 progress reports a second would then keep the GUI thread busy."""
        if not job.running:
            return
        self._progress_job = job
        if not self.progress_bar.isVisible():
            self._apply_progress()
        elif not self._progress_timer.isActive():
            self._progress_timer.start()

    def _apply_progress(self) -> None:
        job = getattr(self, "_progress_job", None)
        if job is None or not job.running:
            return
        self._set_progress_visible(True)
        value = int(1000 * job.fraction)
        if value != self.progress_bar.value():
            self.progress_bar.setValue(value)
            self.progress_bar.setFormat(f"{100 * job.fraction:.0f}%")
        n = sum(1 for j in self.jobs if j.running)
        more = f" (+{n - 1})" if n > 1 else ""
        text = f"{job.title}{more}: {job.message}"[:80]
        if text != self.progress_label.text():
            self.progress_label.setText(text)

    def _set_progress_visible(self, visible: bool) -> None:
        self.progress_bar.setVisible(visible)
        self.cancel_button.setVisible(visible)
        self.progress_label.setVisible(visible)
        if not visible:
            self.progress_label.setText("")
            self.progress_bar.setValue(0)

    def _on_hover(self, info: dict) -> None:
        self.readout.setText(info.get("text", ""))

    def _on_cursor_changed(self, cursor) -> None:
        if self.case.volume is not None:
            view = self.mpr_views["axial"]
            self.readout.setText("Cursor " + view.readout(cursor)["text"])

    def _on_volume_changed(self, volume) -> None:
        for job in self.jobs:  # work bound to the previous CT: its result would be discarded, stop it now
            bound = getattr(job, "volume", None)
            if job.running and bound is not None and bound is not volume:
                job.quiet = True
                job.cancel()  # a child process (run_isolated) is terminated, a thread stops at its next check
        desc = volume.metadata.get("description") or volume.metadata.get("series_description") or ""
        dims = "x".join(str(d) for d in volume.dims_ijk)
        sp = " x ".join(f"{s:.2f}" for s in volume.spacing)
        self.setWindowTitle(f"MISEN Planner — {desc} ({dims}, {sp} mm)" if desc else
                            f"MISEN Planner — {dims}, {sp} mm")
        self._sync_preset_buttons(self.case.window, self.case.level)

    def _sync_preset_buttons(self, window, level) -> None:
        for name, act in self.preset_actions.items():
            w, l = WINDOW_PRESETS[name]
            act.setChecked(abs(w - window) < 1e-6 and abs(l - level) < 1e-6)

    def _sync_render_mode_combo(self, mode: str) -> None:
        with QtCore.QSignalBlocker(self.render_mode_combo):
            self.render_mode_combo.setCurrentIndex(RENDER_MODES.index(mode))

    def reset_views(self) -> None:
        for v in self.mpr_views.values():
            v.reset_view()
        self.view3d.reset_camera()

    # ---------------------------------------------------------------- dialogs
    def _open_folder_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(self, "Open DICOM folder")
        if path:
            self.load_path(path)

    def _open_file_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Open image file", "", "Images (*.dcm *.nii *.nii.gz *.nrrd *.nhdr *.mha *.mhd);;All files (*)")
        if path:
            self.load_path(path)

    def _open_dicomdir_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open DICOMDIR", "", "DICOMDIR (DICOMDIR*);;All (*)")
        if path:
            self.load_path(path)

    def _screenshot_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save screenshot", "misen.png", "PNG (*.png)")
        if path:
            from misen_app.gui.errors import file_op

            if file_op(self.notify, path, lambda: self.save_screenshot(path))[0]:
                self.notify(f"Screenshot saved to {path}")

    def _show_help(self) -> None:
        QtWidgets.QMessageBox.information(
            self, "Mouse and keys",
            "Slice views: left click/drag moves the cursor (all views follow), or drags a marker;\n"
            "wheel or Up/Down scrolls slices (PageUp/PageDown by 10); right drag or Ctrl+left drag changes "
            "window/level;\nmiddle drag or Shift+left drag pans; Ctrl+wheel zooms; R resets zoom.\n"
            "Window presets: 1 brain, 2 subdural, 3 stroke, 4 bone, 5 soft tissue.\n"
            "3D view: left drag rotates, wheel zooms, middle drag pans; markers can be dragged.")

    def showEvent(self, event) -> None:  # noqa: N802
        super().showEvent(event)
        if not getattr(self, "_docks_sized", False):
            self._docks_sized = True
            QtCore.QTimer.singleShot(0, self._size_docks)

    def _size_docks(self) -> None:
        """Give the views most of the width: study browser ~230 px (at least what its buttons need, ~237 px),
        panels ~22 % of the window but at least their tab bar (all six titles in full) while the views keep
        45 % of the width -- where the panels' floor of 350 px leaves that much: from 1090 px wide. At
        1024 x 700 the views get 1024 - 237 - 350 - the dock separators = 425 px, 41 %. The tab titles are
        never elided ("Registration", not "Registra..."); in a window too narrow for all of them the tab bar
        scrolls (before, the tab bar forced a 1100 px wide window, wider than a 1024 px screen)."""
        bars = self.findChildren(QtWidgets.QTabBar)
        for bar in bars:
            bar.setElideMode(QtCore.Qt.TextElideMode.ElideNone)
            bar.setUsesScrollButtons(True)
        study = max(230 if self.width() >= 1500 else 215, self.study_dock.minimumSizeHint().width())
        docks, sizes = [self.study_dock], [study]
        if getattr(self, "_panel_dock", None) is not None:
            docks.append(self._panel_dock)
            sizes.append(self._panel_dock_width(study))
        keeper = getattr(self, "_dock_width", None)
        if keeper is not None:
            keeper.apply(docks, sizes)   # the app's sizing, not a width the user chose
        else:
            self.resizeDocks(docks, sizes, QtCore.Qt.Orientation.Horizontal)

    def _panel_dock_width(self, study: int) -> int:
        bars = [b for b in self.findChildren(QtWidgets.QTabBar) if b.isVisible()]
        tabs = max([b.sizeHint().width() + 12 for b in bars] or [0])
        seps = 2 * self.style().pixelMetric(QtWidgets.QStyle.PixelMetric.PM_DockWidgetSeparatorExtent, None, self)
        room = max(350, self.width() - study - seps - int(math.ceil(0.45 * self.width())))
        return min(room, max(350, int(0.22 * self.width()), tabs))

    def resizeEvent(self, event) -> None:  # noqa: N802
        super().resizeEvent(event)
        keeper = getattr(self, "_dock_width", None)
        if keeper is not None:
            keeper.window_resized()
        if getattr(self, "_docks_sized", False):
            timer = getattr(self, "_widen_timer", None)
            if timer is None:
                timer = self._widen_timer = QtCore.QTimer(self)
                timer.setSingleShot(True)
                timer.timeout.connect(self._widen_panel_dock)
            timer.start(0)

    def _widen_panel_dock(self) -> None:
        """A window made larger again gives the panels their width back: Qt gives all the growth to the
        views, so after a shrink (un-maximise, a smaller screen) the dock stayed narrow for good, the
        landmark table cut at 'Status' behind a horizontal scroll bar even at 2500 px. Only widens, and to the
        width the user dragged the dock to once they have (:mod:`misen_app.gui.dock_width`; before, every
        resize put the app's width back)."""
        keeper = getattr(self, "_dock_width", None)
        if keeper is not None:
            keeper.restore()

    def quit_concerns(self) -> list[str]:
        """What quitting now would stop or leave unsaved: running jobs (with their progress) and plans
        changed since they were saved (the autosave keeps those, but the user should know)."""
        out = [f"{j.title} is running ({100.0 * j.fraction:.0f} %) and will be cancelled"
               for j in self.jobs if j.running and not j.display_only]
        planning = self.panels.get("planning_panel")
        plans = planning.unsaved_plans() if planning is not None and hasattr(planning, "unsaved_plans") else []
        if plans:
            n = sum(len(p.trajectories) for p in plans)
            what = "a plan" if len(plans) == 1 else f"{len(plans)} plans"
            out.append(f"{what} with {n} {'trajectory' if n == 1 else 'trajectories'} not saved since the last "
                       "change (an autosave is kept and offered next time)")
        return out

    def _ask_quit(self, concerns: list[str]) -> str:
        """Ask the user; "save" (save the open plan, then quit), "quit" or "cancel"."""
        box = QtWidgets.QMessageBox(self)
        box.setIcon(QtWidgets.QMessageBox.Icon.Question)
        box.setWindowTitle("Quit MISEN Planner?")
        box.setText("Quit now?")
        box.setInformativeText("\n".join(f"- {c}" for c in concerns))
        save = None
        planning = self.panels.get("planning_panel")
        if planning is not None and getattr(planning, "plan", None) is not None \
                and planning.plan in planning.unsaved_plans():
            save = box.addButton("Save plan and quit", QtWidgets.QMessageBox.ButtonRole.AcceptRole)
        quit_b = box.addButton("Quit", QtWidgets.QMessageBox.ButtonRole.DestructiveRole)
        cancel = box.addButton(QtWidgets.QMessageBox.StandardButton.Cancel)
        box.setDefaultButton(cancel)
        box.exec()
        clicked = box.clickedButton()
        return "save" if clicked is save and save is not None else ("quit" if clicked is quit_b else "cancel")

    def confirm_quit(self) -> bool:
        """True when the window may close: nothing running or unsaved, or the user said so."""
        concerns = self.quit_concerns()
        if not concerns:
            return True
        answer = self._ask_quit(concerns)
        if answer == "save":
            planning = self.panels.get("planning_panel")
            try:
                return planning.save_plan() is not None  # a cancelled file dialog keeps the window open
            except (OSError, ValueError) as exc:
                self.notify(f"plan not saved: {exc}", "error")
                return False
        return answer == "quit"

    def request_quit(self) -> bool:
        """File > Quit: asks first when a job is running or a plan is unsaved; True if the window closed."""
        if not self.confirm_quit():
            return False
        self._quit_confirmed = True
        return self.close()

    def closeEvent(self, event) -> None:  # noqa: N802
        # The window manager's close button asks like File > Quit; a close() from code (tests, scripts,
        # --screenshot) does not.
        if event.spontaneous() and not getattr(self, "_quit_confirmed", False) and not self.confirm_quit():
            event.ignore()
            return
        self.cancel_jobs()
        self._pool.waitForDone(3000)
        for panel in self.panels.values():   # writes a panel holds back a moment (the landmark store)
            flush = getattr(panel, "flush_pending", None)
            if callable(flush):
                flush()
        for v in self.mpr_views.values():
            v.detach()
        self.view3d.detach()
        self.view3d.close_plotter()
        for box in list(self._message_boxes):
            box.close()
        super().closeEvent(event)
