"""The "Network" dialog (reachable from the study browser and File > Network…): our node's settings and
the receiver (Storage SCP) on/off, remote nodes (add, remove, test with C-ECHO), C-FIND of studies on a
node and retrieve (C-MOVE to our receiver, or C-GET) as a job with progress and cancel. Received and
retrieved series appear in the study browser as soon as they are filed (a series still arriving is listed
greyed as "receiving").

Also installs, through :func:`install_network`, "File > Clear cached data", the audit hooks on the case
(:func:`misen_app.model.audit.watch_case`) and the patient banners of the views
(:mod:`misen_app.gui.patient_banner`). Every action here has its CLI twin (``misen dicom ...``,
``misen cache clear``); the work is done in :mod:`misen_app.io.dicom_net` off the GUI thread.
"""

from __future__ import annotations

import logging

from PySide6 import QtCore, QtWidgets

log = logging.getLogger(__name__)


class _Bridge(QtCore.QObject):
    """Carries "a series was filed" from the SCP's filing thread to the GUI thread."""

    filed = QtCore.Signal(str, list)


class NetworkDialog(QtWidgets.QDialog):
    def __init__(self, window, parent=None) -> None:
        super().__init__(parent or window)
        from misen_app.io.dicom_net.settings import load_settings

        self.window_ = window
        self.setWindowTitle("Network")
        self.setModal(False)
        self.settings = load_settings()
        self.results: list[dict] = []
        lay = QtWidgets.QVBoxLayout(self)

        box = QtWidgets.QGroupBox("This workstation (receives images)")
        form = QtWidgets.QFormLayout(box)
        self.aet_edit = QtWidgets.QLineEdit(self.settings.aet)
        self.port_spin = QtWidgets.QSpinBox()
        self.port_spin.setRange(1, 65535)
        self.port_spin.setValue(self.settings.port)
        self.bind_edit = QtWidgets.QLineEdit(self.settings.bind)
        self.allow_edit = QtWidgets.QLineEdit(", ".join(self.settings.allowed_callers))
        self.allow_edit.setPlaceholderText("AET@HOST, ... (empty: accept every caller)")
        self.receive_button = QtWidgets.QPushButton("Start receiving")
        self.receive_button.setCheckable(True)
        self.receive_button.toggled.connect(self._toggle_receiving)
        self.receive_status = QtWidgets.QLabel("not receiving")
        form.addRow("AE title", self.aet_edit)
        form.addRow("Port", self.port_spin)
        form.addRow("Listen on", self.bind_edit)
        form.addRow("Allowed callers", self.allow_edit)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.receive_button)
        row.addWidget(self.receive_status, 1)
        form.addRow(row)
        lay.addWidget(box)

        box = QtWidgets.QGroupBox("Remote nodes (PACS, scanners)")
        v = QtWidgets.QVBoxLayout(box)
        self.nodes = QtWidgets.QTableWidget(0, 4)
        self.nodes.setHorizontalHeaderLabels(["Name", "AE title", "Host", "Port"])
        self.nodes.horizontalHeader().setStretchLastSection(True)
        self.nodes.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        for n in self.settings.remote_nodes:
            self._add_node_row(n.name, n.aet, n.host, n.port)
        v.addWidget(self.nodes)
        row = QtWidgets.QHBoxLayout()
        self.add_button = QtWidgets.QPushButton("Add")
        self.add_button.clicked.connect(lambda: self._add_node_row("PACS", "ORTHANC", "127.0.0.1", 4242))
        self.remove_button = QtWidgets.QPushButton("Remove")
        self.remove_button.clicked.connect(lambda: self.nodes.removeRow(max(0, self.nodes.currentRow())))
        self.echo_button = QtWidgets.QPushButton("Test (C-ECHO)")
        self.echo_button.clicked.connect(self.test_node)
        self.save_button = QtWidgets.QPushButton("Save settings")
        self.save_button.clicked.connect(self.save)
        for b in (self.add_button, self.remove_button, self.echo_button, self.save_button):
            row.addWidget(b)
        v.addLayout(row)
        self.node_status = QtWidgets.QLabel("")
        self.node_status.setWordWrap(True)
        v.addWidget(self.node_status)
        lay.addWidget(box)

        box = QtWidgets.QGroupBox("Query and retrieve (selected node)")
        v = QtWidgets.QVBoxLayout(box)
        row = QtWidgets.QHBoxLayout()
        self.patient_edit = QtWidgets.QLineEdit()
        self.patient_edit.setPlaceholderText("Patient ID (empty: all)")
        self.find_button = QtWidgets.QPushButton("Find studies")
        self.find_button.clicked.connect(self.find_studies)
        row.addWidget(self.patient_edit, 1)
        row.addWidget(self.find_button)
        v.addLayout(row)
        self.study_list = QtWidgets.QListWidget()
        v.addWidget(self.study_list)
        row = QtWidgets.QHBoxLayout()
        self.move_button = QtWidgets.QPushButton("Retrieve (C-MOVE)")
        self.move_button.clicked.connect(lambda: self.retrieve("move"))
        self.get_button = QtWidgets.QPushButton("Retrieve (C-GET)")
        self.get_button.clicked.connect(lambda: self.retrieve("get"))
        row.addWidget(self.move_button)
        row.addWidget(self.get_button)
        v.addLayout(row)
        lay.addWidget(box)
        self.resize(560, 640)

    # --- settings ---------------------------------------------------------------------------------
    def _add_node_row(self, name, aet, host, port) -> None:
        r = self.nodes.rowCount()
        self.nodes.insertRow(r)
        for c, val in enumerate((name, aet, host, str(port))):
            self.nodes.setItem(r, c, QtWidgets.QTableWidgetItem(str(val)))
        self.nodes.selectRow(r)

    def collect(self):
        """The settings as edited (raises NetworkSettingsError naming the bad field)."""
        from misen_app.io.dicom_net.settings import NetworkSettings, RemoteNode, check_aet, parse_callers

        nodes = []
        for r in range(self.nodes.rowCount()):
            vals = [(self.nodes.item(r, c).text() if self.nodes.item(r, c) else "") for c in range(4)]
            nodes.append(RemoteNode(vals[0], vals[1], vals[2], vals[3]))
        callers = [str(c) for c in parse_callers(self.allow_edit.text())]
        return NetworkSettings(aet=check_aet(self.aet_edit.text()), port=int(self.port_spin.value()),
                               bind=self.bind_edit.text().strip() or "0.0.0.0", allowed_callers=callers,
                               storage_dir=self.settings.storage_dir, quiet_seconds=self.settings.quiet_seconds,
                               remote_nodes=nodes)

    def save(self) -> bool:
        from misen_app.io.dicom_net.settings import save_settings

        try:
            self.settings = self.collect()
            save_settings(self.settings)
        except (ValueError, OSError) as exc:
            self.node_status.setText(f"Not saved: {exc}")
            return False
        self.node_status.setText("Settings saved.")
        return True

    def selected_node(self):
        try:
            st = self.collect()
        except ValueError as exc:
            self.node_status.setText(str(exc))
            return None
        r = self.nodes.currentRow()
        if not st.remote_nodes:
            self.node_status.setText("Add a remote node first.")
            return None
        return st.remote_nodes[r if 0 <= r < len(st.remote_nodes) else 0]

    # --- receiving --------------------------------------------------------------------------------
    def _toggle_receiving(self, on: bool) -> None:
        ctl = receiver_of(self.window_)
        if on:
            try:
                st = self.collect()
                ctl.start(st)
            except (ValueError, OSError) as exc:
                self.receive_status.setText(f"cannot receive: {exc}")
                with QtCore.QSignalBlocker(self.receive_button):
                    self.receive_button.setChecked(False)
                return
            self.receive_status.setText(f"listening on {ctl.scp.port} as {ctl.scp.aet}")
            self.receive_button.setText("Stop receiving")
        else:
            ctl.stop()
            self.receive_status.setText("not receiving")
            self.receive_button.setText("Start receiving")

    # --- echo, find, retrieve ---------------------------------------------------------------------
    def test_node(self):
        node = self.selected_node()
        if node is None:
            return None
        from misen_app.io.dicom_net.scu import echo

        aet = self.aet_edit.text().strip() or "MISEN"
        self.node_status.setText(f"Testing {node.name}…")

        def done(r):
            self.node_status.setText(f"{node.name}: C-ECHO {'OK' if r['ok'] else 'status ' + r['status']} "
                                     f"({r['seconds'] * 1000:.0f} ms)")

        def error(exc):
            self.node_status.setText(f"{node.name}: {exc}")

        return self.window_.run_job(f"C-ECHO {node.name}", lambda p, c: echo(node.host, node.port, node.aet, aet,
                                                                            timeout=5), done, error)

    def find_studies(self):
        node = self.selected_node()
        if node is None:
            return None
        from misen_app.io.dicom_net.scu import find

        aet = self.aet_edit.text().strip() or "MISEN"
        pid = self.patient_edit.text().strip() or None

        def done(rows):
            self.results = rows
            self.study_list.clear()
            for r in rows:
                item = QtWidgets.QListWidgetItem(
                    f"{r.get('PatientName', '')}  {r.get('PatientID', '')}  {r.get('StudyDate', '')}  "
                    f"{r.get('StudyDescription', '')}  ({r.get('ModalitiesInStudy', '')}, "
                    f"{r.get('NumberOfStudyRelatedInstances') or '?'} images)")
                item.setData(QtCore.Qt.ItemDataRole.UserRole, r.get("StudyInstanceUID", ""))
                self.study_list.addItem(item)
            if rows:
                self.study_list.setCurrentRow(0)
            self.node_status.setText(f"{node.name}: {len(rows)} stud{'y' if len(rows) == 1 else 'ies'} found")

        def error(exc):
            self.node_status.setText(f"{node.name}: {exc}")

        return self.window_.run_job(f"C-FIND on {node.name}",
                                    lambda p, c: find(node.host, node.port, node.aet, "study", pid, calling_aet=aet,
                                                      timeout=10, cancel=c), done, error)

    def retrieve(self, method: str):
        node = self.selected_node()
        item = self.study_list.currentItem()
        if node is None or item is None:
            self.node_status.setText("Find and select a study first.")
            return None
        study = str(item.data(QtCore.Qt.ItemDataRole.UserRole))
        try:
            st = self.collect()
        except ValueError as exc:
            self.node_status.setText(str(exc))
            return None
        ctl = receiver_of(self.window_)

        def fn(progress, cancel):
            from misen_app.io.dicom_net.scp import StorageSCP
            from misen_app.io.dicom_net.scu import retrieve

            scp, temporary = None, False
            if method == "move":
                if ctl.scp is not None:
                    scp = ctl.scp
                else:
                    scp = StorageSCP(aet=st.aet, port=st.port, bind=st.bind, storage_dir=st.storage_path(),
                                     quiet_seconds=1e9).start()
                    temporary = True
            try:
                return retrieve(node.host, node.port, node.aet, study, method=method, calling_aet=st.aet, scp=scp,
                                storage_dir=st.storage_path(), timeout=30, progress=progress, cancel=cancel)
            finally:
                if temporary:
                    scp.stop()

        def done(res):
            self.node_status.setText(f"{node.name}: {res.completed} image(s) retrieved"
                                     + (" (cancelled)" if res.cancelled else ""))
            self.window_.study_browser.refresh()

        def error(exc):
            self.node_status.setText(f"{node.name}: {exc}")

        return self.window_.run_job(f"Retrieving from {node.name} (C-{method.upper()})", fn, done, error)


class ReceiverControl:
    """The app's Storage SCP (one per main window); refreshes the study browser when a series is filed."""

    def __init__(self, window) -> None:
        self.window = window
        self.scp = None
        self.bridge = _Bridge()
        self.bridge.filed.connect(self._on_filed, QtCore.Qt.ConnectionType.QueuedConnection)
        self._timer = QtCore.QTimer()
        self._timer.setInterval(1000)
        self._timer.timeout.connect(self._poll)

    def start(self, settings) -> None:
        from misen_app.io.dicom_net.scp import StorageSCP

        self.stop()
        self.scp = StorageSCP(aet=settings.aet, port=settings.port, bind=settings.bind, allowed=settings.callers(),
                              storage_dir=settings.storage_path(), quiet_seconds=settings.quiet_seconds,
                              on_filed=lambda s, ids: self.bridge.filed.emit(s, list(ids))).start()
        self._timer.start()

    def stop(self) -> None:
        if self.scp is not None:
            self.scp.stop()
            self.scp = None
        try:
            self._timer.stop()
        except RuntimeError:  # the window (and Qt) is already gone
            pass

    def _poll(self) -> None:  # "receiving" rows appear while a series arrives
        if self.scp is not None and self.scp.pending():
            self.window.study_browser.refresh()

    def _on_filed(self, series_uid: str, ids: list) -> None:
        self.window.study_browser.refresh()
        self.window.statusBar().showMessage(f"Received a series ({len(ids)} stack(s)).", 8000)


def receiver_of(window) -> ReceiverControl:
    ctl = getattr(window, "_network_receiver", None)
    if ctl is None:
        ctl = window._network_receiver = ReceiverControl(window)
        window.destroyed.connect(lambda *_: ctl.stop())
    return ctl


def open_network_dialog(window) -> NetworkDialog:
    dlg = getattr(window, "_network_dialog", None)
    if dlg is None:
        dlg = window._network_dialog = NetworkDialog(window)
    dlg.show()
    dlg.raise_()
    return dlg


def clear_cached_data(window) -> dict:
    from misen_app.paths import clear_cache

    freed = clear_cache()
    window.notify(f"Cleared cached data: {freed['files']} file(s), {freed['bytes'] / 1e6:.1f} MB "
                  "(plans, settings, received images and the audit log are kept).", "info")
    return freed


def install_network(window) -> None:
    """Add the Network button to the study browser, File > Network… and File > Clear cached data, and
    start logging landmark edits and registrations of the case to the audit log."""
    from misen_app.model import audit

    browser = window.study_browser
    browser.network_button = QtWidgets.QPushButton("Network…")
    browser.network_button.setToolTip("Receive from the scanner, query and retrieve from PACS")
    browser.network_button.clicked.connect(lambda: open_network_dialog(window))
    browser.layout().insertWidget(1, browser.network_button)
    menu = window._menu("&File")
    quit_action = next((a for a in menu.actions() if a.text().replace("&", "") == "Quit"), None)
    for text, cb in (("Network…", lambda: open_network_dialog(window)),
                     ("Clear cached data", lambda: clear_cached_data(window))):
        act = window.add_menu_action("&File", text, cb)
        if quit_action is not None:  # above the separator before Quit
            menu.removeAction(act)
            menu.insertAction(quit_action, act)
    if quit_action is not None:
        menu.insertSeparator(quit_action)
    window._case_auditor = audit.watch_case(window.case)
    from misen_app.gui.patient_banner import install_banners

    install_banners(window)  # the patient is named in the views (screenshots), never in the title or logs
