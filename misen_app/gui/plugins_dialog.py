"""Help > Plugins: the installed entry-point plugins (``misen_app.plugins``) with package, version, origin
and what each contributes (commands, panels, landmark detectors, camera sources, inspection classifiers,
readers). A plugin that failed to load is listed in red with the reason; it never stops the app. The same
list is ``misen plugins [--json]``."""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets

COLUMNS = ("Plugin / contribution", "Kind", "Version", "Package", "Origin / reference", "Status")


class PluginsDialog(QtWidgets.QDialog):
    """A tree: one top-level row per plugin, one child per contribution."""

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.setWindowTitle("Plugins")
        self.setObjectName("plugins_dialog")
        self.resize(1100, 420)
        layout = QtWidgets.QVBoxLayout(self)
        self.summary = QtWidgets.QLabel()
        self.summary.setWordWrap(True)
        layout.addWidget(self.summary)
        self.tree = QtWidgets.QTreeWidget()
        self.tree.setColumnCount(len(COLUMNS))
        self.tree.setHeaderLabels(list(COLUMNS))
        self.tree.setRootIsDecorated(True)
        self.tree.setAlternatingRowColors(True)
        layout.addWidget(self.tree, 1)
        buttons = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.StandardButton.Close)
        buttons.rejected.connect(self.reject)
        buttons.accepted.connect(self.accept)
        layout.addWidget(buttons)
        self.refresh()

    def refresh(self) -> None:
        from misen_app import plugins

        self.tree.clear()
        try:
            rows = plugins.contributions()
            detectors = plugins.detector_names()
        except Exception as exc:  # noqa: BLE001 - the dialog must open whatever the plugins do
            rows, detectors = [], ["builtin"]
            self.summary.setText(f"Plugins could not be listed: {type(exc).__name__}: {exc}")
        red = QtGui.QBrush(QtGui.QColor(255, 110, 110))
        for r in rows:
            top = QtWidgets.QTreeWidgetItem([r["plugin"], "plugin", r["version"] or "?", r["package"] or "?",
                                             r["origin"] or "?", "OK" if r["status"] == "ok" else "BROKEN"])
            if r["status"] != "ok":
                top.setToolTip(5, r["error"])
                for c in range(len(COLUMNS)):
                    top.setForeground(c, red)
                err = QtWidgets.QTreeWidgetItem([r["error"], "error", "", "", "", ""])
                err.setForeground(0, red)
                top.addChild(err)
            for item in r["items"]:
                top.addChild(QtWidgets.QTreeWidgetItem([item["name"], item["kind"].replace("_", " "), "", "",
                                                        item["ref"], ""]))
            self.tree.addTopLevelItem(top)
            top.setExpanded(True)
            for j in range(top.childCount()):
                if top.child(j).text(1) == "error":
                    top.child(j).setFirstColumnSpanned(True)   # the reason across the whole row
        for c in range(len(COLUMNS)):
            self.tree.resizeColumnToContents(c)
        self.tree.setColumnWidth(0, min(self.tree.columnWidth(0), 260))  # long error lines span the row
        if rows:
            broken = sum(r["status"] != "ok" for r in rows)
            self.summary.setText(f"{len(rows)} plugin(s) installed" + (f", {broken} broken (in red)" if broken else "")
                                 + f". Landmark detectors: {', '.join(detectors)}.")
        elif not self.summary.text():
            self.summary.setText(f"No plugins installed (entry-point group {plugins.ENTRY_POINT_GROUP!r}). "
                                 f"Landmark detectors: {', '.join(detectors)}.")

    def rows(self) -> list[list[str]]:
        """Every line of the tree as text (tests, accessibility)."""
        out = []
        for i in range(self.tree.topLevelItemCount()):
            top = self.tree.topLevelItem(i)
            out.append([top.text(c) for c in range(len(COLUMNS))])
            for j in range(top.childCount()):
                ch = top.child(j)
                out.append([ch.text(c) for c in range(len(COLUMNS))])
        return out


def show_plugins_dialog(parent: QtWidgets.QWidget | None = None) -> PluginsDialog:
    """Open the dialog (non-modal) and return it."""
    dlg = PluginsDialog(parent)
    dlg.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose, True)
    dlg.show()
    return dlg
