"""Landmarks panel: find (worker job), glyphs, drag in 3D (slides on the skin) and in a slice (moves in
the plane) -> "corrected", undo/redo, validate -> registration sees only validated landmarks."""

from __future__ import annotations

import os

import numpy as np
import pytest

from misen_app.core.landmarks.synthetic import make_synthetic_head


@pytest.fixture(scope="module")
def head():
    return make_synthetic_head(1.0, yaw_deg=10.0, noise_hu=10.0, seed=2)


@pytest.fixture(scope="module")
def win(qapp, head, shared_window):
    """The module's shared window of ``tests/gui/conftest.py``, showing the synthetic head."""
    w = shared_window
    w.resize(1300, 900)
    qapp.processEvents()
    w.load_volume(head.volume, {})
    qapp.processEvents()
    return w


@pytest.fixture(scope="module")
def panel(win):
    from misen_app.gui.panels.landmarks_panel import create_panel

    p = create_panel(win)
    p.resize(420, 500)
    p.show()
    job = p.find_landmarks()
    assert job is not None
    assert win.wait_for_jobs(120.0)
    yield p
    p.detach()
    p.deleteLater()


def test_find_shows_landmarks(panel, win, head, qapp):
    from misen_app.gui.panels.landmarks_panel import LAYER_POINTS

    case = win.case
    assert case.landmarks is not None
    layer = case.layers[LAYER_POINTS]
    assert layer.draggable and layer.drag_surface is not None and layer.on_drag is not None
    for name, truth in head.landmarks.items():
        # accuracy is tested in tests/unit (phantom); here the glyphs must be at the found landmarks,
        # near the analytic head's truth (its groove has no lid pit, see canthus.refine_corner)
        assert np.linalg.norm(layer.points_lps[name] - truth) < (1.5 if "tragus" in name else 5.0)
        np.testing.assert_allclose(layer.points_lps[name], panel.result.landmarks[name].position_lps, atol=1e-9)
        assert case.landmarks.get(name).status == "auto"
    assert panel.table.rowCount() == 4
    assert panel.table.item(0, 5).text().startswith("auto")
    panel.combo_map.setCurrentText("Mean curvature")
    panel.chk_candidates.setChecked(True)
    qapp.processEvents()
    assert "Skin curvature" in case.layers and "Landmark candidates" in case.layers
    if os.environ.get("MISEN_SCREENSHOT_DIR"):
        win.view3d.flush()
        win.save_screenshot(os.path.join(os.environ["MISEN_SCREENSHOT_DIR"], "landmarks_panel.png"))
    panel.combo_map.setCurrentText("No curvature map")
    panel.chk_candidates.setChecked(False)


def test_drag_in_3d_slides_on_skin(panel, win, qapp):
    from misen_app.gui.panels.landmarks_panel import LAYER_POINTS

    case = win.case
    name = "left_tragus"
    old = case.landmarks.get(name).position_lps.copy()
    target = old + np.array([0.0, 4.0, 3.0])   # along the skin, a little off it
    events = []
    case.landmarks_changed.connect(lambda *a: events.append(1))
    committed = win.view3d.simulate_drag(LAYER_POINTS, name, target)
    qapp.processEvents()
    e = case.landmarks.get(name)
    assert e.status == "corrected"
    np.testing.assert_allclose(e.position_lps, committed, atol=1e-6)
    skin = case.layers[LAYER_POINTS].drag_surface
    dist = np.min(np.linalg.norm(np.asarray(skin.points) - e.position_lps, axis=1))
    assert dist < 1.5                                   # on the skin surface
    # it went to the skin point closest to where it was dropped
    d_target = np.min(np.linalg.norm(np.asarray(skin.points) - target, axis=1))
    assert np.linalg.norm(e.position_lps - target) <= d_target + 1e-6
    assert np.linalg.norm(e.position_lps - old) > 2.0
    assert events
    np.testing.assert_allclose(case.layers[LAYER_POINTS].points_lps[name], e.position_lps, atol=1e-9)
    # undo restores the automatic position and status; redo re-applies
    panel.undo()
    assert case.landmarks.get(name).status == "auto"
    np.testing.assert_allclose(case.landmarks.get(name).position_lps, old, atol=1e-9)
    panel.redo()
    assert case.landmarks.get(name).status == "corrected"


def test_drag_in_slice_moves_in_plane(panel, win, qapp):
    from misen_app.gui.panels.landmarks_panel import LAYER_POINTS

    case = win.case
    name = "right_medial_canthus"
    view = win.mpr_views["axial"]
    old = case.landmarks.get(name).position_lps.copy()
    case.set_cursor(old)
    qapp.processEvents()
    target = old + np.array([2.0, -1.5, 7.0])           # the z part is out of the axial plane
    new = view.simulate_drag(LAYER_POINTS, name, target)
    qapp.processEvents()
    e = case.landmarks.get(name)
    assert e.status == "corrected"
    np.testing.assert_allclose(e.position_lps, new, atol=1e-6)
    n = view.plane.normal_lps
    assert abs(float(np.dot(e.position_lps - old, n))) < 1e-6   # stayed in its slice
    np.testing.assert_allclose(e.position_lps - old, [2.0, -1.5, 0.0], atol=1e-6)


def test_validate_and_table(panel, win, qapp):
    from misen_app.gui.panels.registration_panel import validated_landmarks

    case = win.case
    assert validated_landmarks(case.landmarks) == {} or "right_tragus" not in validated_landmarks(case.landmarks)
    panel.select("right_tragus")
    panel.validate_selected()
    qapp.processEvents()
    assert set(case.landmarks.validated()) == {"right_tragus"}
    # the analytic head has no eyeballs, so its canthi are flagged (issue 9): validating all asks first
    flagged = case.landmarks.flagged()
    assert "left_medial_canthus" in flagged        # (the right one was dragged by an earlier test)
    panel.confirm_flagged = lambda names: True
    panel.validate_all()
    qapp.processEvents()
    assert set(case.landmarks.validated()) == {"right_tragus", "left_tragus", "right_medial_canthus",
                                               "left_medial_canthus"}
    statuses = {panel.table.item(r, 0).text(): panel.table.item(r, 5).text() for r in range(panel.table.rowCount())}
    assert all(s == "validated" for s in statuses.values())
    assert panel.table.item(0, 6).text() != ""
    assert set(validated_landmarks(case.landmarks)) == set(case.landmarks.validated())


def test_withheld_landmark_shows_missing_with_its_reason_and_is_not_registered(panel, win, qapp):
    """A failed search (``pipeline._withhold_failed``) reaches the panel as missing with the reason: the row
    says missing with the reason in its tooltip, the panel's text names it, and registration cannot use it."""
    from dataclasses import replace

    from misen_app.gui.panels.registration_panel import validated_landmarks

    res = panel.result
    why = "the search failed: right canthus-tragus distance 20 mm, far outside any adult head (45-130)"
    lms = {n: lm for n, lm in res.landmarks.items() if n != "right_tragus"}
    cut = replace(res, landmarks=lms, missing={"right_tragus": why},
                  withheld={"right_tragus": {"position": [0.0, 0.0, 0.0], "confidence": 0.3, "reason": why}})
    panel.set_result(cut)
    qapp.processEvents()
    row = [r for r in range(panel.table.rowCount()) if panel.table.item(r, 0).data(0x0100) == "right_tragus"][0]
    assert panel.table.item(row, 5).text() == "missing" and panel.table.item(row, 1).text() == "-"
    assert why in panel.table.item(row, 0).toolTip()
    assert why in panel.info.text()
    assert win.case.landmarks.get("right_tragus").position_lps is None
    panel.confirm_flagged = lambda names: True
    panel.validate_all()
    qapp.processEvents()
    assert "right_tragus" not in validated_landmarks(win.case.landmarks)
    assert "right_tragus" not in win.case.landmarks.positions()
