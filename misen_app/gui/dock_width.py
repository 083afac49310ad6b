"""The width of the panel dock: the app's choice until the user drags the dock's edge, then the user's.

The main window sizes the (tabbed) panel dock from the window width when it opens and gives it its width back
when the window grows again after a shrink (Qt gives all the growth to the views). Before, that happened at
every resize, so a width the user had dragged (wider for a table, narrower for the views) was lost at the next
resize. :class:`PanelDockWidth` watches the panel docks' resize events: one that comes while the window keeps
its size and the left mouse button is down is the user dragging the separator; from then on that width is the
one given back, not the app's.
"""

from __future__ import annotations

from typing import Callable, Sequence

from PySide6 import QtCore, QtWidgets


class PanelDockWidth(QtCore.QObject):
    """``docks``: the tabbed panel docks; ``auto_width()``: the app's width for them (px)."""

    def __init__(self, window: QtWidgets.QMainWindow, docks: Sequence[QtWidgets.QDockWidget],
                 auto_width: Callable[[], int]) -> None:
        super().__init__(window)
        self.window = window
        self.docks = list(docks)
        self.auto_width = auto_width
        self.user_width: int | None = None   # set once the user dragged the dock's edge
        self._window_size = window.size()
        self._applying = False
        for d in self.docks:
            d.installEventFilter(self)

    def visible_dock(self) -> QtWidgets.QDockWidget | None:
        """The panel dock in view (Qt keeps the other tabs 'visible' but moves them out of the window)."""
        area = self.window.rect()
        return next((d for d in self.docks if d.isVisible() and not d.isFloating()
                     and area.intersects(d.geometry())), None)

    def eventFilter(self, obj, event) -> bool:  # noqa: N802 (Qt)
        if (event.type() == QtCore.QEvent.Type.Resize and not self._applying and obj is self.visible_dock()
                and self.window.size() == self._window_size
                and QtWidgets.QApplication.mouseButtons() & QtCore.Qt.MouseButton.LeftButton
                and abs(event.size().width() - event.oldSize().width()) > 2 and event.oldSize().width() > 0):
            self.user_width = int(event.size().width())   # the separator dragged: the user's width from now on
        return False

    def apply(self, docks: Sequence[QtWidgets.QDockWidget], widths: Sequence[int]) -> None:
        """``resizeDocks`` by the app (not taken for the user's)."""
        self._applying = True
        try:
            self.window.resizeDocks(list(docks), [int(v) for v in widths], QtCore.Qt.Orientation.Horizontal)
        finally:
            self._applying = False

    def window_resized(self) -> None:
        """After the window's resize (its layout done): remember its size; give the dock back the user's width,
        or the app's, when it was squeezed narrower (never narrows it)."""
        self._window_size = self.window.size()

    def restore(self) -> None:
        dock = self.visible_dock()
        if dock is None:
            return
        want = self.user_width if self.user_width is not None else self.auto_width()
        if dock.width() < want - 4:
            self.apply([dock], [want])
