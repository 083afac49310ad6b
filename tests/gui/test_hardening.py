"""Hardening of the main window (issue 13/14 leftovers and a hurried user's walkthrough)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from misen_app.core.volume import Volume

from .helpers import close_panels, open_with_panels
from .helpers import landmark_result as _result

pytestmark = pytest.mark.gui


def _fresh_volume(value: float = 0.0) -> Volume:
    a = np.full((40, 64, 64), value, np.float32)
    a[10:30, 20:44, 20:44] = 1000.0
    return Volume.from_spacing(a, (1.0, 1.0, 2.0), (-32.0, -32.0, -40.0),
                               metadata={"series_instance_uid": f"1.2.826.0.9.{int(value) + 5}",
                                         "description": "fresh"})


def test_volume_hash_off_the_gui_thread_and_plan_creation_does_not_rehash(window, qtbot, monkeypatch):
    """Before: Plan.for_volume hashed the whole volume on the GUI thread each time a plan was created."""
    from misen_app.core.planning.plan_file import Plan

    threads = []
    real = Volume.content_sha256
    monkeypatch.setattr(Volume, "content_sha256",
                        lambda self: threads.append(threading.current_thread().name) or real(self))
    vol = _fresh_volume(3.0)
    window.load_volume(vol, {})  # a volume handed in directly (the loading jobs hash in their worker)
    qtbot.waitUntil(vol.identity_sha256_cached, timeout=30000)
    assert threads and threading.main_thread().name not in threads, threads
    n = len(threads)
    plan = Plan.for_volume(window.case.volume)  # what the planning panel does on the GUI thread
    assert plan.volume["sha256"] == window.case.volume_identity.sha256 == real(vol)
    assert len(threads) == n  # nothing re-hashed


# ------------------------------------------------------------------ a hurried user, out of order


@pytest.fixture
def hurried(shared_window, head, qapp):
    """The shared window showing the synthetic head, with the landmarks, registration and planning panels."""
    vol, lm, _truth = head
    w = shared_window
    w.resize(1400, 950)
    panels = open_with_panels(w, qapp, vol, lm)
    yield w, panels
    close_panels(w, qapp, panels)


def _other(head, description="other CT"):
    vol = head[0]
    return Volume(vol.array[:, :, ::-1].copy(), vol.voxel_to_lps.copy(), metadata={"description": description})


def test_ctrl_z_in_a_slice_view_undoes_the_landmark_drag(hurried, head, qtbot):
    """Before: Undo was a shortcut of the landmarks panel only; after dragging a landmark in a view (the
    keyboard focus is there) Ctrl+Z did nothing."""
    from PySide6 import QtCore, QtWidgets

    w, (lmp, _reg, _plan) = hurried
    lmp.set_result(_result(head[1]))
    name = "right_tragus"
    before = w.case.landmarks.get(name).position_lps.copy()
    view = w.mpr_views["axial"]
    w.case.set_cursor(before)
    view.simulate_drag("Landmarks", name, before + [0.0, 6.0, 0.0])
    assert w.case.landmarks.get(name).status == "corrected"
    w.activateWindow()
    qtbot.waitUntil(lambda: QtWidgets.QApplication.activeWindow() is w, timeout=10000)
    view.setFocus()
    qtbot.waitUntil(view.hasFocus, timeout=5000)
    qtbot.keyClick(view, QtCore.Qt.Key.Key_Z, QtCore.Qt.KeyboardModifier.ControlModifier)
    e = w.case.landmarks.get(name)
    assert e.status == "auto" and np.allclose(e.position_lps, before)
    assert "Undone: move R tragus" in w.statusBar().currentMessage()
    qtbot.keyClick(view, QtCore.Qt.Key.Key_Z,
                   QtCore.Qt.KeyboardModifier.ControlModifier | QtCore.Qt.KeyboardModifier.ShiftModifier)
    assert w.case.landmarks.get(name).status == "corrected"  # redo
    # one Undo entry in the Edit menu (panels that went away leave none behind)
    edit = [a.text() for a in w._menus["Edit"].actions()]
    assert edit.count("Undo landmark edit") == 1


def test_back_on_a_ct_its_landmarks_registration_and_plan_return(hurried, head, qapp, qtbot, tmp_path,
                                                                monkeypatch):
    """Before: opening another series and coming back lost the validated landmarks, the registration and
    the plan of the CT (an edit of the last 1.5 s not even autosaved); they must come back, and never on
    the other CT."""
    from misen_app.core.planning import plan_file

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    w, (lmp, reg, plan) = hurried
    vol = w.case.volume
    lmp.set_result(_result(head[1]))
    lmp.validate_all()
    assert reg.simulate_measurement()
    plan.add_trajectory("T1", entry=[20.0, -30.0, 75.0], target=[0.0, 0.0, 10.0])
    assert plan._autosave_timer.isActive()  # the edit is not autosaved yet
    other = _other(head)
    w.load_volume(other, {})
    qapp.processEvents()
    # the edit was autosaved before its plan left the case
    assert [r.plan.names() for r in plan_file.find_recovery(volume=vol)] == [["T1"]]
    assert w.case.landmarks is None and w.case.plan is None and not reg.session.pairs  # nothing on the other CT
    w.load_volume(vol, {})
    qtbot.waitUntil(lambda: w.case.plan is not None and w.case.landmarks is not None, timeout=5000)
    assert {e.status for e in w.case.landmarks.entries()} == {"validated"}
    assert w.case.plan.names() == ["T1"] and not plan.recovery_box.isVisible()
    assert len(reg.session.pairs) == 4 and w.case.registration is reg.session
    texts = [m for _l, m in w.notifications]
    assert any("Landmarks of this CT restored" in m and "4 validated" in m for m in texts)
    assert any("Plan of this CT restored" in m for m in texts)
    # a plan file of this CT opened on the other CT: refused, and the message names the file
    saved = plan.save_plan_to(tmp_path / "plan_A.json")
    w.load_volume(other, {})
    qapp.processEvents()
    from PySide6 import QtWidgets

    monkeypatch.setattr(QtWidgets.QFileDialog, "getOpenFileName", lambda *a, **k: (str(saved), ""))
    plan.open_plan_dialog()
    errors = [m for lvl, m in w.notifications if lvl == "error"]
    assert errors and "plan_A.json" in errors[-1] and "not opened" in errors[-1] and w.case.plan is None


def test_find_landmarks_waits_for_a_ct(qtbot, qapp):
    """Before: "Find landmarks" (button and Tools menu) was enabled with no CT open."""
    from misen_app.gui.main_window import MainWindow
    from misen_app.gui.panels import landmarks_panel

    w = MainWindow(load_panels=False)
    w._quiet = True
    qtbot.addWidget(w)
    lmp = landmarks_panel.create_panel(w)
    assert not lmp.btn_find.isEnabled() and not lmp.find_action.isEnabled()
    w.load_volume(_fresh_volume(), {})
    assert lmp.btn_find.isEnabled() and lmp.find_action.isEnabled()
    lmp.detach()
    w.close()


def test_a_second_click_while_it_runs_is_the_same_run(hurried, qtbot, tmp_path, monkeypatch):
    """Before: clicking "Phantom skull registration" (or opening the same folder) twice ran the work twice
    in parallel and opened two result dialogs."""
    import time

    import SimpleITK as sitk

    from misen_app.core.registration import skull_demo
    from misen_app.phantoms import demo
    from misen_app.pipelines.progress import Cancelled

    w, (_lmp, reg, _plan) = hurried

    def slow_demo(**kw):
        while not kw["cancel"].cancelled:
            time.sleep(0.01)
        raise Cancelled()

    monkeypatch.setattr(skull_demo, "run_skull_demo", slow_demo)
    monkeypatch.setattr(demo, "load_skull_case", lambda progress=None, cancel=None: (None, None))
    first, second = reg.run_skull_demo(), reg.run_skull_demo()
    assert first is second and [j.title for j in w.jobs if j.running].count("Phantom skull registration") == 1
    assert "already running" in w.statusBar().currentMessage()
    first.cancel()
    qtbot.waitUntil(lambda: not first.running, timeout=30000)

    vol = _fresh_volume(7.0)
    img = sitk.GetImageFromArray(vol.array)
    img.SetSpacing(tuple(float(s) for s in vol.spacing))
    img.SetOrigin(tuple(float(v) for v in vol.origin_lps))
    path = tmp_path / "ct.mha"
    sitk.WriteImage(img, str(path))
    loads = []
    real = w.load_volume
    monkeypatch.setattr(w, "load_volume", lambda v, extras=None: loads.append(v) or real(v, extras))
    a, b = w.load_path(path), w.load_path(path)
    assert a is b
    qtbot.waitUntil(lambda: not a.running, timeout=60000)
    assert a.status == "done" and len(loads) == 1


def test_cameras_register_refuses_unvalidated_landmarks_on_an_open_ct(hurried, head):
    """Before: Cameras > Register on the demo head before any landmark was validated silently registered on
    the phantom's ground truth (the registration panel then showed it as if measured)."""
    from misen_app.gui.panels.camera_panel import CameraPanel

    w, (lmp, reg, _plan) = hurried
    vol, lm, _truth = head
    w.load_volume(vol, {"ground_truth": {"phantom": "head", "landmarks": {k: list(v) for k, v in lm.items()}}})
    lmp.set_result(_result(lm))  # found, none validated
    cams = CameraPanel(w)
    try:
        assert cams.register() is None
        last = [m for lvl, m in w.notifications if lvl == "error"][-1]
        assert "3 validated CT landmarks" in last and "0 validated" in last
        assert not reg.session.pairs
    finally:
        cams.detach()
        cams.deleteLater()


def test_the_demo_asked_for_again_after_a_folder_opens_anew(shared_window, qtbot, monkeypatch):
    """Before: demo head, then a folder (which stops the demo quietly), then the demo again: the click got
    the stopped demo job back ('already running') and no demo was ever shown."""
    from misen_app.pipelines.progress import Cancelled
    from misen_app.phantoms import demo

    w = shared_window

    def slow_demo(progress=None, cancel=None):
        while not cancel.cancelled:
            time.sleep(0.01)
        raise Cancelled()

    monkeypatch.setattr(demo, "load_demo_case", slow_demo)
    first = w.open_demo()
    folder = w._run_open_job("Opening a folder", lambda progress, cancel: None, lambda r: None)
    assert first.token.cancelled
    again = w.open_demo()
    assert again is not first and again.running and not again.token.cancelled
    again.cancel()
    qtbot.waitUntil(lambda: not (first.running or again.running or folder.running), timeout=30000)


def test_the_same_folder_asked_for_again_after_another_open_loads_anew(shared_window, qtbot, monkeypatch, tmp_path):
    """The same rule for a folder (lead's review: `load_path`'s 'same folder clicked twice' check still took
    a cancelled load): folder A, then the demo (which stops A quietly), then A again got the stopped load
    back ('already running') and A was never shown."""
    from misen_app.gui import main_window
    from misen_app.pipelines.progress import Cancelled

    w = shared_window

    def slow_load(path, uid):
        def fn(progress, cancel):
            while not cancel.cancelled:
                time.sleep(0.01)
            raise Cancelled()
        return fn

    monkeypatch.setattr(main_window, "_load_job", slow_load)
    first = w.load_path(tmp_path)
    other = w._run_open_job("Opening the demo", lambda progress, cancel: None, lambda r: None)
    assert first.token.cancelled
    again = w.load_path(tmp_path)
    assert again is not first and again.running and not again.token.cancelled
    again.cancel()
    qtbot.waitUntil(lambda: not (first.running or again.running or other.running), timeout=30000)
