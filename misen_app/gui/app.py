"""The QApplication: created once, Fusion style with a dark palette (what radiology workstations use)."""

from __future__ import annotations

import sys

from PySide6 import QtGui, QtWidgets


def dark_palette() -> QtGui.QPalette:
    p = QtGui.QPalette()
    C = QtGui.QPalette.ColorRole
    window = QtGui.QColor(37, 39, 44)
    base = QtGui.QColor(25, 26, 30)
    text = QtGui.QColor(225, 228, 232)
    p.setColor(C.Window, window)
    p.setColor(C.WindowText, text)
    p.setColor(C.Base, base)
    p.setColor(C.AlternateBase, QtGui.QColor(44, 46, 52))
    p.setColor(C.ToolTipBase, QtGui.QColor(50, 52, 58))
    p.setColor(C.ToolTipText, text)
    p.setColor(C.Text, text)
    p.setColor(C.Button, QtGui.QColor(50, 53, 60))
    p.setColor(C.ButtonText, text)
    p.setColor(C.BrightText, QtGui.QColor(255, 90, 90))
    p.setColor(C.Highlight, QtGui.QColor(48, 120, 200))
    p.setColor(C.HighlightedText, QtGui.QColor(255, 255, 255))
    p.setColor(C.PlaceholderText, QtGui.QColor(140, 140, 140))
    disabled = QtGui.QPalette.ColorGroup.Disabled
    for role in (C.Text, C.ButtonText, C.WindowText):
        p.setColor(disabled, role, QtGui.QColor(120, 120, 120))
    return p


def ensure_app(argv: list[str] | None = None) -> QtWidgets.QApplication:
    """The running QApplication, or a new one with the app's name, style and palette."""
    app = QtWidgets.QApplication.instance()
    if app is None:
        app = QtWidgets.QApplication(argv if argv is not None else sys.argv[:1])
        app.setApplicationName("MISEN Planner")
        app.setOrganizationName("misen-planner")
        app.setStyle("Fusion")
        app.setPalette(dark_palette())
    return app  # type: ignore[return-value]
