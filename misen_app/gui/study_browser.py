"""The study browser dock: imported studies from the study index (with thumbnails), open actions, and the
series found by the last scan (double-click or "Load series" loads one)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

log = logging.getLogger(__name__)

ROLE_PATH = QtCore.Qt.ItemDataRole.UserRole
ROLE_SERIES = QtCore.Qt.ItemDataRole.UserRole + 1
ROLE_AVAILABLE = QtCore.Qt.ItemDataRole.UserRole + 2


def _thumbnail_icon(thumb: Any) -> QtGui.QIcon | None:
    """A QIcon from a thumbnail given as PNG bytes, a file path, or a 2D uint8 array."""
    try:
        if thumb is None:
            return None
        if isinstance(thumb, (bytes, bytearray, memoryview)):
            pix = QtGui.QPixmap()
            if pix.loadFromData(bytes(thumb)):
                return QtGui.QIcon(pix)
            return None
        if isinstance(thumb, str):
            return QtGui.QIcon(thumb)
        a = np.ascontiguousarray(np.asarray(thumb))
        if a.ndim == 2:
            if a.dtype != np.uint8:
                lo, hi = np.nanpercentile(a, (1, 99)) if a.size else (0, 1)
                a = np.clip((a - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
            h, w = a.shape
            img = QtGui.QImage(a.data, w, h, w, QtGui.QImage.Format.Format_Grayscale8).copy()
            return QtGui.QIcon(QtGui.QPixmap.fromImage(img))
    except Exception:  # noqa: BLE001 - a bad thumbnail is not worth an error
        log.debug("thumbnail failed", exc_info=True)
    return None


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


class StudyBrowser(QtWidgets.QWidget):
    """Signals: ``open_requested(path, series_uid or "")``."""

    open_requested = QtCore.Signal(str, str)

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        buttons = QtWidgets.QHBoxLayout()
        self.open_folder_button = QtWidgets.QPushButton("Folder…")
        self.open_file_button = QtWidgets.QPushButton("File…")
        self.open_dicomdir_button = QtWidgets.QPushButton("DICOMDIR…")
        buttons.setSpacing(4)
        for b in (self.open_folder_button, self.open_file_button, self.open_dicomdir_button):
            # as narrow as the text allows, so the dock can be narrow on a small screen
            need = b.fontMetrics().horizontalAdvance(b.text()) + 22
            b.setMinimumWidth(need)
            b.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Fixed)
            buttons.addWidget(b, need)   # widths in proportion to the labels
        layout.addLayout(buttons)
        layout.addWidget(QtWidgets.QLabel("Imported series (double-click to open)"))
        self.studies = QtWidgets.QListWidget()
        self.studies.setIconSize(QtCore.QSize(56, 56))
        self.studies.setUniformItemSizes(False)
        self.studies.setWordWrap(True)
        self.studies.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.studies.itemActivated.connect(self._study_activated)
        self.studies.setContextMenuPolicy(QtCore.Qt.ContextMenuPolicy.CustomContextMenu)
        self.studies.customContextMenuRequested.connect(self._study_context_menu)
        layout.addWidget(self.studies, 3)
        self.missing_row = QtWidgets.QHBoxLayout()
        self.missing_label = QtWidgets.QLabel("")
        self.missing_label.setWordWrap(True)
        self.missing_label.setStyleSheet("color: #c8a050;")
        self.remove_missing_button = QtWidgets.QPushButton("Remove")
        self.remove_missing_button.setToolTip("Remove the series whose files are gone from the study list "
                                              "(no file is deleted)")
        self.remove_missing_button.clicked.connect(self.remove_missing)
        self.missing_row.addWidget(self.missing_label, 1)
        self.missing_row.addWidget(self.remove_missing_button)
        layout.addLayout(self.missing_row)
        self.series_label = QtWidgets.QLabel("Series in the last scan")
        layout.addWidget(self.series_label)
        self.series = QtWidgets.QListWidget()
        self.series.setWordWrap(True)
        self.series.itemActivated.connect(self._series_activated)
        layout.addWidget(self.series, 2)
        self.load_series_button = QtWidgets.QPushButton("Load series")
        self.load_series_button.clicked.connect(lambda: self._series_activated(self.series.currentItem()))
        layout.addWidget(self.load_series_button)
        self._scan_path = ""
        self.missing_ids: list[str] = []
        self._set_series_visible(False)
        self._set_missing([])

    def _set_series_visible(self, visible: bool) -> None:
        """The series picker only takes room once a scan found something to pick from."""
        for w in (self.series_label, self.series, self.load_series_button):
            w.setVisible(visible)

    def _set_missing(self, ids: list[str]) -> None:
        self.missing_ids = list(ids)
        n = len(ids)
        self.missing_label.setText(f"{n} series not found on disk (moved or deleted): greyed out." if n else "")
        self.missing_label.setVisible(bool(n))
        self.remove_missing_button.setVisible(bool(n))

    def remove_missing(self) -> int:
        """Remove the series whose files are gone from the study index (files are never touched)."""
        try:
            from misen_app.io.study_index import StudyIndex

            index = StudyIndex()
            n = sum(index.remove(uid) for uid in self.missing_ids)
        except Exception:  # noqa: BLE001
            log.exception("removing missing series from the study index failed")
            return 0
        self.refresh()
        return n

    def _study_context_menu(self, pos) -> None:
        item = self.studies.itemAt(pos)
        if item is None or not item.data(ROLE_SERIES):
            return
        menu = QtWidgets.QMenu(self)
        open_action = menu.addAction("Open")
        open_action.setEnabled(bool(item.data(ROLE_AVAILABLE)))
        remove_action = menu.addAction("Remove from the list (keeps the files)")
        chosen = menu.exec(self.studies.viewport().mapToGlobal(pos))
        if chosen is open_action:
            self._study_activated(item)
        elif chosen is remove_action:
            try:
                from misen_app.io.study_index import StudyIndex

                StudyIndex().remove(str(item.data(ROLE_SERIES)))
            except Exception:  # noqa: BLE001
                log.exception("removing a series from the study index failed")
            self.refresh()

    # ------------------------------------------------------------------ study index
    def refresh(self) -> None:
        """Reload the list from the study index (``misen_app.io.study_index.StudyIndex``), if available."""
        self.studies.clear()
        try:
            from misen_app.io.study_index import StudyIndex
        except ImportError:
            item = QtWidgets.QListWidgetItem("(study index not available)")
            item.setFlags(QtCore.Qt.ItemFlag.NoItemFlags)
            self.studies.addItem(item)
            return
        try:
            index = StudyIndex()
            rows = self._index_rows(index)
        except Exception as exc:  # noqa: BLE001
            log.exception("reading the study index failed")
            item = QtWidgets.QListWidgetItem(f"(study index unreadable: {exc})")
            item.setFlags(QtCore.Qt.ItemFlag.NoItemFlags)
            self.studies.addItem(item)
            return
        missing = []
        available_items, missing_items = [], []
        for row in rows:
            item = self._study_item(row)
            if item.data(ROLE_AVAILABLE):
                available_items.append(item)
            else:
                missing_items.append(item)
                missing.append(str(_get(row, "stack_id") or _get(row, "series_instance_uid") or ""))
        try:
            receiving = index.list_receiving() if hasattr(index, "list_receiving") else []
        except Exception:  # noqa: BLE001 - the receiving list is informative only
            receiving = []
        for r in receiving:  # arriving over the network: shown, not openable until filed complete
            sender = f"{' from ' + r['calling_aet'] if r.get('calling_aet') else ''}"
            if (r.get("status") or "receiving") == "interrupted":  # its listener died; nothing openable
                item = QtWidgets.QListWidgetItem(f"⚠ interrupted: {r.get('n_instances', 0)} image(s){sender}\n"
                                                 + str(r.get("reason") or "ask the sender to send it again"))
                item.setToolTip(str(r.get("reason") or ""))
            else:
                item = QtWidgets.QListWidgetItem(f"receiving… {r.get('n_instances', 0)} image(s) so far{sender}\n"
                                                 "opens when the series is complete")
            item.setFlags(QtCore.Qt.ItemFlag.NoItemFlags)
            item.setData(ROLE_SERIES, str(r.get("series_instance_uid", "")))
            item.setData(ROLE_AVAILABLE, False)
            self.studies.addItem(item)
        for item in available_items + missing_items:   # what can be opened first
            self.studies.addItem(item)
        self._set_missing([m for m in missing if m])
        if not rows and not receiving:
            item = QtWidgets.QListWidgetItem("(no studies imported yet: open a folder, file or DICOMDIR)")
            item.setFlags(QtCore.Qt.ItemFlag.NoItemFlags)
            self.studies.addItem(item)

    def _study_item(self, row) -> QtWidgets.QListWidgetItem:
        """A list entry for an index row; greyed out and not openable when its files are gone."""
        desc = _get(row, "description") or _get(row, "study_description") or ""
        patient = _get(row, "patient_name") or ""
        date = _get(row, "study_date") or ""
        if len(date) == 8 and date.isdigit():
            date = f"{date[:4]}-{date[4:6]}-{date[6:]}"
        modality = _get(row, "modality") or ""
        n = _get(row, "n_slices")
        spacing = _get(row, "output_spacing") or _get(row, "pixel_spacing")
        sp = ""
        if spacing:
            try:
                sp = " x ".join(f"{float(v):.2g}" for v in spacing) + " mm"
            except (TypeError, ValueError):
                sp = ""
        tilt = float(_get(row, "gantry_tilt_deg") or 0.0)
        first = "  ".join(x for x in (patient or "(no name)", date) if x)
        head = " ".join(x for x in (modality, desc) if x)
        details = [series_kind_text(n), sp, f"tilt {tilt:.1f}°" if abs(tilt) > 0.05 else "",
                   f"#{_get(row, 'series_number')}" if _get(row, "series_number") not in (None, "") else ""]
        second = ", ".join(x for x in details if x)
        text = first + "\n" + (f"{head} — {second}" if head and second else head or second)
        source = str(_get(row, "source_path") or "")
        available = bool(source) and Path(source).exists()
        if not available:
            text += "\nfiles not found"
        copy_note, copy_tip = _copies_text(row)
        text += copy_note
        item = QtWidgets.QListWidgetItem(text.strip())
        icon = _thumbnail_icon(_get(row, "thumbnail_png"))
        if icon is not None:
            item.setIcon(icon)
        item.setData(ROLE_PATH, source)
        item.setData(ROLE_SERIES, str(_get(row, "stack_id") or _get(row, "series_instance_uid") or ""))
        item.setData(ROLE_AVAILABLE, available)
        if available:
            item.setToolTip(source + copy_tip)
        else:
            item.setToolTip(f"{source}\nThe files are no longer there (moved or deleted). Right-click to "
                            "remove the entry from the list." + copy_tip)
            item.setForeground(QtGui.QBrush(QtGui.QColor(130, 130, 130)))
            font = item.font()
            font.setItalic(True)
            item.setFont(font)
        return item

    @staticmethod
    def _index_rows(index) -> list[Any]:
        return list(index.list_series())

    def _study_activated(self, item) -> None:
        if item is None or not item.data(ROLE_AVAILABLE):
            return
        path = item.data(ROLE_PATH)
        if path:
            self.open_requested.emit(str(path), str(item.data(ROLE_SERIES) or ""))

    # ------------------------------------------------------------------ scan results
    def show_scan(self, scan: Any, loaded_uid: str | None = None) -> None:
        """List the series of a ``ScanResult``; the loaded one is selected."""
        self.series.clear()
        self._set_series_visible(True)
        self._scan_path = str(_get(scan, "path", ""))
        for info in _get(scan, "series", []) or []:
            uid = str(_get(info, "stack_id") or _get(info, "series_instance_uid") or "")
            desc = _get(info, "description") or _get(info, "study_description") or "(no description)"
            num = _get(info, "series_number")
            tail = uid[-6:] if uid else ""
            text = (f"{_get(info, 'modality', '')} {desc} — {series_kind_text(_get(info, 'n_slices'))}"
                    + (f", #{num}" if num not in (None, "") else "") + (f" (…{tail})" if tail else ""))
            tilt = _get(info, "gantry_tilt_deg", 0.0) or 0.0
            if abs(float(tilt)) > 0.05:
                text += f", tilt {float(tilt):.1f}°"
            item = QtWidgets.QListWidgetItem(text)
            item.setData(ROLE_PATH, self._scan_path)
            item.setData(ROLE_SERIES, uid)
            item.setToolTip(uid)
            if is_localizer(_get(info, "n_slices")):
                item.setForeground(QtGui.QBrush(QtGui.QColor(150, 150, 150)))
                item.setToolTip(f"{uid}\nA localizer/scout or 1-2 slice series: not a volume, not opened.")
            self.series.addItem(item)
            if loaded_uid and uid == loaded_uid:
                self.series.setCurrentItem(item)
        skipped = _get(scan, "skipped_files", []) or []
        if skipped:
            # the file and why, here: the log has them only as hashes (no user paths in logs)
            first = skipped[0]
            more = f"; {len(skipped) - 1} more (hover)" if len(skipped) > 1 else ""
            item = QtWidgets.QListWidgetItem(f"{len(skipped)} file(s) skipped: {Path(str(_get(first, 'path'))).name} "
                                             f"({_get(first, 'reason')}){more}")
            item.setFlags(QtCore.Qt.ItemFlag.NoItemFlags)
            item.setToolTip("\n".join(f"{_get(s, 'path')}: {_get(s, 'reason')}" for s in skipped[:30]))
            self.series.addItem(item)

    def _series_activated(self, item) -> None:
        if item is None or not item.data(ROLE_PATH):
            return
        self.open_requested.emit(str(item.data(ROLE_PATH)), str(item.data(ROLE_SERIES) or ""))


#: Series with at most this many slices are localizers/scouts (or single images): listed, not opened as volumes.
MAX_LOCALIZER_SLICES = 2


def _problem_items(d) -> list[dict]:
    """The structured problems (``problem_items``: problem, file, detail) of an index row or copy; rows made
    without them (a plain dict in a test, an older index) fall back to the sentences, each one problem."""
    items = _get(d, "problem_items")
    if items is None:
        from misen_app.io.study_index import problem_items

        items = problem_items(list(_get(d, "problems") or []))
    return list(items or [])


def _problem_line(item) -> str:
    """One problem in full for a tooltip: what is wrong, then the file with its folder (the entry's line
    has only the short phrase)."""
    text = str(item.get("problem", ""))
    if item.get("detail"):
        text += f" ({item['detail']})"
    if item.get("file"):
        text += f": {item['file']}" + (f" and {item['more']} more" if item.get("more") else "")
    return text


def _copies_text(row) -> tuple[str, str]:
    """(lines for the entry, lines for its tooltip): what is wrong with the copy the entry opens, and the
    other copies of the series the study index knows (``copies``: where, and what is wrong with each). The
    entry shows each problem's short phrase (``problem``), the tooltip the details and the files."""
    own = _problem_items(row)
    copies = list(_get(row, "copies") or [])
    note = ("\n⚠ " + ", ".join(str(q["problem"]) for q in own)) if own else ""
    tip = "".join(f"\n⚠ {_problem_line(q)}" for q in own)
    if copies:
        first = copies[0]
        name = Path(str(_get(first, "source_path") or "")).name or str(_get(first, "source_path") or "")
        probs = _problem_items(first)
        more = f" (+{len(copies) - 1} more, hover)" if len(copies) > 1 else ""
        short = ", ".join(str(q["problem"]) for q in probs)   # details in the tooltip
        note += (f"\n⚠ other copy in {name}: {short}{more}" if probs
                 else f"\nalso in {name} (complete copy){more}")
        tip += "\nOpens the copy above" + (" (the most complete one)." if own or probs else ".") + "".join(
            f"\nOther copy: {_get(c, 'source_path')} -- {_get(c, 'n_slices')} slices"
            + (": " + "; ".join(_problem_line(q) for q in _problem_items(c)) if _problem_items(c)
               else ", nothing wrong found")
            for c in copies)
    return note, tip


def is_localizer(n_slices) -> bool:
    try:
        return n_slices is not None and int(n_slices) <= MAX_LOCALIZER_SLICES
    except (TypeError, ValueError):
        return False


def series_kind_text(n_slices) -> str:
    """'N slices', or 'localizer (1 slice)' for a scout / 1-2 image series."""
    if n_slices in (None, ""):
        return ""
    n = int(n_slices)
    if is_localizer(n):
        return f"localizer ({n} slice{'s' if n != 1 else ''}, not a volume)"
    return f"{n} slices"


def connect_open_buttons(browser: StudyBrowser, folder: Callable, file: Callable, dicomdir: Callable) -> None:
    browser.open_folder_button.clicked.connect(folder)
    browser.open_file_button.clicked.connect(file)
    browser.open_dicomdir_button.clicked.connect(dicomdir)


def close_better_copy_box(window) -> None:
    """Close the "better copy" box of an earlier open: once another CT is asked for, its offer is stale
    (its button would replace whatever CT is open now); quiet windows never showed it, so they piled up."""
    box = getattr(window, "better_copy_box", None)
    window.better_copy_box = None
    if box is not None:
        try:
            box.close()
        except RuntimeError:   # already deleted by Qt (WA_DeleteOnClose)
            pass


def tell_index_report(window, report: dict, stack_id: str | None) -> QtWidgets.QMessageBox | None:
    """After a folder was opened directly: what the study index found about the series just opened
    (:meth:`~misen_app.io.study_index.StudyIndex.file_scan`'s report). A more complete copy of it is indexed
    elsewhere: a note naming that folder and what is wrong with this one, and a box that offers to open
    the better copy (kept as ``window.better_copy_box``; not shown when the window is quiet, as in tests).
    The series' own folder lost slices since it was indexed: a warning saying what is now wrong (the entry
    in the study list says it too), and the same box when a more complete copy is recorded elsewhere.
    Returns the box, or None. An earlier box is closed first (its offer was about the CT opened then)."""
    close_better_copy_box(window)
    sid = str(stack_id or "")
    offer = None   # (the better copy's folder, the text of the box)
    for g in [g for g in report.get("got_worse", []) if not sid or g.get("stack_id") == sid]:
        window.notify(f"This series has changed since {Path(str(g['source_path'])).name} was indexed: "
                      + "; ".join(g["problems"]), "warning")
        if g.get("better_copy") and offer is None:
            offer = (str(g["better_copy"]), f"A more complete copy of this series is indexed, in "
                     f"{g['better_copy']}. The folder opened, {g['source_path']}, now has: "
                     + "; ".join(g["problems"]) + ".", g.get("stack_id"))
    kept = [k for k in report.get("kept_aside", []) if (not sid or k.get("stack_id") == sid) and not k.get("equal")]
    if kept and offer is None:
        k = kept[0]
        text = (f"A more complete copy of this series is indexed, in {k['opens']}. The folder opened, "
                f"{k['source_path']}, has: " + "; ".join(k["problems"]) + ".")
        window.notify(text + " Open the complete copy from the study list.", "info")   # the box is the pop-up
        offer = (str(k["opens"]), text, k.get("stack_id"))
    if offer is None:
        return None
    better, text, offer_sid = offer
    box = QtWidgets.QMessageBox(QtWidgets.QMessageBox.Icon.Warning, "A better copy is indexed", text,
                                QtWidgets.QMessageBox.StandardButton.NoButton, window)
    box.open_better = box.addButton("Open the complete copy", QtWidgets.QMessageBox.ButtonRole.AcceptRole)
    box.keep = box.addButton("Keep this one", QtWidgets.QMessageBox.ButtonRole.RejectRole)
    box.setDefaultButton(box.open_better)
    box.setModal(False)
    box.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose, True)
    box.open_better.clicked.connect(lambda: window.load_path(better, offer_sid or None))
    window.better_copy_box = box
    if not getattr(window, "_quiet", False):
        box.show()
    return box
