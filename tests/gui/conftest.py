"""GUI test fixtures (pytest-qt under Xvfb). Every test in ``tests/gui`` is skipped cleanly when there is no
display (run them with ``xvfb-run -a python -m pytest tests/gui``): pyvistaqt's QtInteractor needs an X
server, ``QT_QPA_PLATFORM=offscreen`` is not enough."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from misen_app.core.volume import Volume

HAVE_DISPLAY = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("win32",
                                                                                                      "darwin")
#: The synthetic test volume's known geometry (LPS mm).
SPHERE_CENTER_LPS = np.array([12.0, -8.0, 6.0])
SPHERE_RADIUS_MM = 7.0
SPHERE_HU = 1000.0
BACKGROUND_HU = 0.0


_UNIT = Path(__file__).resolve().parents[1] / "unit"


def load_unit_module(name: str, file: str):
    """A module of ``tests/unit`` by file name (its builders and constants), imported under ``name``."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, _UNIT / file)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def unit_module():
    """:func:`load_unit_module` for tests that need another unit-test module (e.g. the IGTL receiver)."""
    return load_unit_module


@pytest.fixture(scope="session")
def synth():
    """``tests/unit/test_planning_presets.py``: the synthetic head with ventricles, a vessel (``VESSEL_X``)
    and a haematoma, with known landmarks (loaded once per session)."""
    return load_unit_module("_synth_head_gui", "test_planning_presets.py")


@pytest.fixture(scope="module")
def head(synth):
    """The synthetic head at 2 mm voxels: ``(volume, landmarks, truth)``; one per test module (tests may
    edit its metadata)."""
    return synth.build_head(spacing=2.0, yaw_deg=0.0)


@pytest.fixture(scope="module")
def big_head(synth):
    """The synthetic head at 1.5 mm voxels (the heavier GUI-latency cases)."""
    return synth.build_head(spacing=1.5, yaw_deg=0.0)


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).resolve().parent
    for item in items:
        if here in Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.gui)
            if not HAVE_DISPLAY:
                item.add_marker(pytest.mark.skip(reason="no display: run GUI tests under xvfb-run"))


def make_sphere_volume() -> Volume:
    """80 x 90 x 40 voxels of 1 x 1 x 1.5 mm, water (0 HU) with a 1000 HU sphere (radius 7 mm) centred
    at ``SPHERE_CENTER_LPS``; air (-1000 HU) in the outer 5 voxels of every side."""
    shape = (40, 90, 80)  # k, j, i
    vol = Volume.from_spacing(np.zeros(shape, np.float32), spacing_ijk=(1.0, 1.0, 1.5), origin_lps=(-40.0, -45.0, -30.0),
                              metadata={"description": "test sphere", "modality": "CT"})
    k, j, i = np.indices(shape)
    lps = vol.voxel_to_lps_points(np.stack([i.ravel(), j.ravel(), k.ravel()], 1)).reshape(shape + (3,))
    arr = np.full(shape, BACKGROUND_HU, np.float32)
    arr[np.linalg.norm(lps - SPHERE_CENTER_LPS, axis=-1) <= SPHERE_RADIUS_MM] = SPHERE_HU
    edge = np.zeros(shape, bool)
    edge[:, :5, :] = edge[:, -5:, :] = edge[:, :, :5] = edge[:, :, -5:] = True
    arr[edge] = -1000.0
    vol.array = arr
    return vol


@pytest.fixture(scope="session")
def sphere_volume() -> Volume:
    return make_sphere_volume()


@pytest.fixture
def window(qtbot, sphere_volume):
    """A main window (no panels) of 1200 x 900 px showing the sphere volume, cursor at the volume centre."""
    from misen_app.gui.main_window import MainWindow

    w = MainWindow(load_panels=False)
    w._quiet = True  # no message boxes during tests; notifications are still recorded
    qtbot.addWidget(w)
    w.resize(1200, 900)
    w.show()
    qtbot.waitExposed(w)
    w.load_volume(sphere_volume, {})
    qtbot.wait(20)
    yield w
    w.close()


@pytest.fixture(scope="module")
def shared_window(qapp, sphere_volume):
    """One main window (no panels) per test module: building one costs seconds on a loaded machine."""
    from misen_app.gui.main_window import MainWindow

    from PySide6 import QtTest

    w = MainWindow(load_panels=False)
    w._quiet = True
    w.resize(1200, 900)
    w.show()
    # exposed (mapped and painted once), not just one event-loop pass: on a busy machine the window may not
    # be on screen yet, and the 3D view renders nothing / keyboard focus goes nowhere until it is
    QtTest.QTest.qWaitForWindowExposed(w, 10000)
    qapp.processEvents()
    yield w
    w.close()


REGISTRATION_LAYERS = ("Predicted TRE", "Predicted TRE (3D)", "Registration points")


@pytest.fixture
def registration_window(shared_window, sphere_volume, qapp):
    """The module's shared window, reset for registration/TRE panel tests: the sphere volume reloaded,
    no registration layers, no notifications; panels in ``w._test_panels`` are detached afterwards."""
    w = shared_window
    w.notifications.clear()
    for name in REGISTRATION_LAYERS:
        w.case.remove_layer(name)
    w.load_volume(sphere_volume, {})
    qapp.processEvents()
    yield w
    for p in getattr(w, "_test_panels", []):
        p.detach()
        p.deleteLater()
    w._test_panels = []
    for name in REGISTRATION_LAYERS:
        w.case.remove_layer(name)


@pytest.fixture
def walk(shared_window, head, qapp):
    """``(window, (landmarks, registration, planning panels))``: the shared window on the synthetic head
    with the three panels open, the head's landmarks found (from its truth) and validated."""
    from .helpers import close_panels, landmark_result, open_with_panels

    vol, lm, _truth = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    panels[0].set_result(landmark_result(lm))
    panels[0].validate_all()
    yield w, panels
    close_panels(w, qapp, panels)
