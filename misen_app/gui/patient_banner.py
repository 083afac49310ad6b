"""A patient/series banner in each slice view, so a screenshot says which patient and series it shows.

The banner (name, patient ID, study date, modality and series description) is drawn inside the views, not
in the window title: the title and the logs never carry patient names or IDs (issue 14). It is a child
label of each :class:`~misen_app.gui.mpr_view.MprView`, below the view's title, updated when the case's
volume changes; volumes without patient data (NIfTI, phantoms) show the series description only.
"""

from __future__ import annotations

from PySide6 import QtCore, QtWidgets


def banner_text(metadata: dict) -> str:
    md = metadata or {}
    name = str(md.get("patient_name") or "").replace("^", " ").strip()
    pid = str(md.get("patient_id") or "").strip()
    date = str(md.get("study_date") or "")
    if len(date) == 8 and date.isdigit():
        date = f"{date[:4]}-{date[4:6]}-{date[6:]}"
    series = " ".join(x for x in (str(md.get("modality") or ""), str(md.get("description") or "")) if x)
    who = "  ".join(x for x in (name, f"ID {pid}" if pid else "") if x)
    return "  ·  ".join(x for x in (who, date, series) if x)


class PatientBanner(QtWidgets.QLabel):
    def __init__(self, view: QtWidgets.QWidget) -> None:
        super().__init__(view)
        self.setObjectName("patient_banner")
        self.setAttribute(QtCore.Qt.WidgetAttribute.WA_TransparentForMouseEvents, True)
        self.setStyleSheet("QLabel { color: #f0f0f0; background: rgba(0, 0, 0, 150); padding: 1px 4px; "
                           "font-size: 11px; }")
        self.move(8, 26)
        self.hide()

    def set_metadata(self, metadata: dict) -> None:
        text = banner_text(metadata)
        self.setText(text)
        self.adjustSize()
        self.setVisible(bool(text))


def install_banners(window) -> dict:
    """One banner per standard slice view of ``window``; follows ``window.case.volume_changed``."""
    banners = {k: PatientBanner(v) for k, v in getattr(window, "mpr_views", {}).items()}

    def update(volume) -> None:
        md = getattr(volume, "metadata", {}) or {}
        for b in banners.values():
            b.set_metadata(md)

    window.case.volume_changed.connect(update)
    if window.case.volume is not None:
        update(window.case.volume)
    window.patient_banners = banners
    return banners
