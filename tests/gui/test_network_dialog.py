"""The Network dialog from the study browser: receive a CT sent by dcmtk's storescu (it appears in the
browser and opens), test a node with C-ECHO, find and retrieve (C-GET and C-MOVE) a study from Orthanc;
File > Clear cached data; no patient name or ID in the window title."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

_PEERS = Path(__file__).resolve().parents[1] / "net" / "peers.py"
_spec = importlib.util.spec_from_file_location("_misen_net_peers_gui", _PEERS)
peers = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = peers
_spec.loader.exec_module(peers)


@pytest.fixture(scope="module")
def series(tmp_path_factory):
    return peers.write_series(tmp_path_factory.mktemp("gui_series"))


@pytest.fixture
def win(shared_window, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    shared_window.study_browser.refresh()
    yield shared_window
    from misen_app.gui.network import receiver_of

    receiver_of(shared_window).stop()
    dlg = getattr(shared_window, "_network_dialog", None)
    if dlg is not None:
        dlg.close()
        dlg.deleteLater()
        shared_window._network_dialog = None


def _items(win):
    lst = win.study_browser.studies
    return [lst.item(i) for i in range(lst.count())]


def test_network_dialog_from_browser_and_menu(win, qtbot):
    assert win.study_browser.network_button.isVisible()
    qtbot.mouseClick(win.study_browser.network_button, __import__("PySide6").QtCore.Qt.MouseButton.LeftButton)
    dlg = win._network_dialog
    assert dlg.isVisible() and dlg.windowTitle() == "Network"
    texts = [a.text() for a in win._menu("&File").actions()]
    assert texts.index("Network…") < texts.index("Quit") and "Clear cached data" in texts


def test_receive_from_storescu_appears_in_browser_and_opens(win, qtbot, series, tmp_path):
    storescu = peers.need("storescu")
    from misen_app.gui.network import open_network_dialog

    dlg = open_network_dialog(win)
    dlg.port_spin.setValue(peers.free_port())
    dlg.bind_edit.setText("127.0.0.1")
    dlg.allow_edit.setText("SCANNER@127.0.0.1")
    dlg.settings.quiet_seconds = 0.5
    dlg.receive_button.setChecked(True)
    assert dlg.receive_status.text().startswith("listening on"), dlg.receive_status.text()
    port = dlg.port_spin.value()
    proc = subprocess.Popen([storescu, "-aet", "SCANNER", "-aec", "MISEN", "127.0.0.1", str(port),
                             *map(str, series["files"])], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.wait(timeout=30) == 0
    finally:
        proc.stdout.close()
        proc.stderr.close()
    qtbot.waitUntil(lambda: any("NET HEAD" in (it.text() or "") for it in _items(win)), timeout=15000)
    item = next(it for it in _items(win) if "NET HEAD" in it.text())
    win.study_browser._study_activated(item)
    assert win.wait_for_jobs(60)
    assert win.case.volume is not None and win.case.volume.shape == (5, 64, 64)
    title = win.windowTitle()
    assert peers.PATIENT_ID not in title and "NETWORK" not in title and "PATIENT" not in title
    banner = win.patient_banners["axial"]  # the views name the patient (a screenshot says who it is)
    assert banner.isVisible() and "NETWORK PATIENT" in banner.text() and peers.PATIENT_ID in banner.text()
    shot = tmp_path / "shot.png"
    win.save_screenshot(shot)
    assert shot.stat().st_size > 1000
    dlg.receive_button.setChecked(False)
    assert dlg.receive_status.text() == "not receiving"


def test_echo_find_and_retrieve_from_orthanc(win, qtbot, series, tmp_path_factory):
    from misen_app.gui.network import open_network_dialog

    with peers.running_orthanc(tmp_path_factory.mktemp("gui_orthanc"), series["files"]) as pacs:
        dlg = open_network_dialog(win)
        dlg.nodes.setRowCount(0)
        dlg._add_node_row("PACS", pacs["aet"], "127.0.0.1", pacs["port"])
        dlg.port_spin.setValue(pacs["move_port"])  # where Orthanc sends C-MOVE results for MISEN
        dlg.bind_edit.setText("127.0.0.1")
        dlg.aet_edit.setText(peers.OUR_AET)
        dlg.test_node()
        assert win.wait_for_jobs(30)
        assert "C-ECHO OK" in dlg.node_status.text(), dlg.node_status.text()
        dlg.patient_edit.setText(peers.PATIENT_ID)
        dlg.find_studies()
        assert win.wait_for_jobs(30)
        assert dlg.study_list.count() == 1 and peers.PATIENT_ID in dlg.study_list.item(0).text()
        job = dlg.retrieve("get")
        assert win.wait_for_jobs(60) and job.status == "done", (job.status, job.error)
        assert "5 image(s) retrieved" in dlg.node_status.text()
        assert any("NET HEAD" in it.text() for it in _items(win))
        from misen_app.io.study_index import StudyIndex

        StudyIndex().remove(series["series_uid"])
        win.study_browser.refresh()
        job = dlg.retrieve("move")
        assert win.wait_for_jobs(60) and job.status == "done", (job.status, job.error)
        assert job.result.completed == 5 and any("NET HEAD" in it.text() for it in _items(win))


def test_clear_cached_data(win, tmp_path):
    from misen_app import paths
    from misen_app.gui.network import clear_cached_data

    (paths.cache_dir() / "demo_x.npz").write_bytes(b"x" * 1000)
    (paths.data_dir() / "keep.json").write_text("{}")
    freed = clear_cached_data(win)
    assert freed["files"] == 1 and freed["bytes"] == 1000
    assert not list(paths.cache_dir().iterdir()) and (paths.data_dir() / "keep.json").exists()
