"""Landmarks panel: find (worker job), glyphs, drag in 3D (slides on the skin) and in a slice (moves in
the plane) -> "corrected", undo/redo, validate -> registration sees only validated landmarks."""

from __future__ import annotations

import html
import os

import numpy as np
import pytest
from PySide6 import QtCore

from misen_app.core.landmarks.synthetic import make_synthetic_head
from misen_app.gui.panels.landmarks_panel import C_STATUS, C_X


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


def test_status_and_confidence_stay_visible_in_a_narrow_dock(panel, qapp):
    """At 1024 px the panel dock shows ~345 px of the panel (its buttons make it wider; the dock scrolls) and
    the table's last columns are cut off: 'Status' (FAILED, low!) was cut to 'Stat'. It now comes right after
    the name, with the confidence."""
    try:
        panel.resize(panel.minimumSizeHint().width(), 500)
        qapp.processEvents()
        table = panel.table
        for c in (C_STATUS, C_STATUS + 1):   # the status and the confidence
            right = table.mapTo(panel, QtCore.QPoint(table.columnViewportPosition(c) + table.columnWidth(c), 0))
            assert right.x() + table.viewport().x() <= 345, (c, right.x())
    finally:
        panel.resize(420, 500)
        qapp.processEvents()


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
    assert panel.table.item(0, C_STATUS).text().startswith("auto")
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
    statuses = {panel.table.item(r, 0).text(): panel.table.item(r, C_STATUS).text() for r in range(panel.table.rowCount())}
    assert all(s == "validated" for s in statuses.values())
    assert panel.table.item(0, 6).text() != ""
    assert set(validated_landmarks(case.landmarks)) == set(case.landmarks.validated())


def _weak_result(res):
    """``res`` with the right tragus a failed search (the gross gate's evidence, as on the GE CT) and the left
    canthus flagged with two reasons; the other two unflagged."""
    from dataclasses import replace

    from misen_app.core.landmarks.pipeline import Landmark, flag_evidence

    failed = ("the search most likely failed: right canthus-tragus distance 138 mm, far outside any adult head "
              "(45-130)")
    lms = dict(res.landmarks)
    rt, lc = lms["right_tragus"], lms["left_medial_canthus"]
    plain = {k: v for k, v in rt.evidence.items() if k not in ("flagged", "flag_reason", "flag_reasons")}
    lms["right_tragus"] = Landmark(rt.name, rt.position_lps, 0.1, "auto", flag_evidence(
        {**plain, "gross_violation": failed, "reason": "convex-peak cluster near the ear canal"},
        failed, "apex 24 mm from the canal opening",
        "the two canthus-tragus distances differ by 30 mm (a face: a few mm; over 25 none)"))
    plain = {k: v for k, v in lc.evidence.items() if k not in ("flagged", "flag_reason", "flag_reasons")}
    lms["left_medial_canthus"] = Landmark(lc.name, lc.position_lps, 0.3, "auto", flag_evidence(
        {**plain, "reason": "longest unbranched skeleton"}, "curvature pick not confirmed by the eyeball",
        "shape prior: canthus-tragus distance 144 mm outside 70-100"))
    for n in ("left_tragus", "right_medial_canthus"):
        lm = lms[n]
        lms[n] = Landmark(n, lm.position_lps, 0.9, "auto", {k: v for k, v in lm.evidence.items()
                                                            if k not in ("flagged", "flag_reason", "flag_reasons")})
    return replace(res, landmarks=lms, missing={}, withheld={})


def test_failed_and_flagged_landmarks_are_written_out_and_cannot_pass_for_good(panel, win, qapp, monkeypatch):
    """Every reason of every flagged landmark is on the panel (not only in a tooltip); a failed search is
    red and says FAILED in the table, in the views' label and in the validation question, which names the
    finder's reasons (``flag_reason``), not the rule that placed the point."""
    from PySide6 import QtWidgets

    from misen_app.gui.panels.landmarks_panel import LAYER_POINTS, ROW_BACKGROUND, LandmarksPanel

    panel.set_result(_weak_result(panel.result))
    qapp.processEvents()
    rows = {panel.table.item(r, 0).data(0x0100): r for r in range(panel.table.rowCount())}
    status = {n: panel.table.item(r, C_STATUS).text() for n, r in rows.items()}
    assert status == {"right_tragus": "auto (FAILED)", "left_medial_canthus": "auto (low!)",
                      "left_tragus": "auto", "right_medial_canthus": "auto"}
    bg = {n: panel.table.item(r, 1).background().color().getRgb()[:3] for n, r in rows.items()}
    assert bg["right_tragus"] == ROW_BACKGROUND["failed"] and bg["left_medial_canthus"] == ROW_BACKGROUND["low"]
    assert bg["left_tragus"] not in ROW_BACKGROUND.values()
    assert panel.table.item(rows["right_tragus"], 0).font().bold()
    text = panel.flags.text()
    assert panel.flags.isVisibleTo(panel) and "SEARCH MOST LIKELY FAILED" in text
    for clause in ("right canthus-tragus distance 138 mm, far outside any adult head (45-130)",
                   "apex 24 mm from the canal opening", "curvature pick not confirmed by the eyeball",
                   "shape prior: canthus-tragus distance 144 mm outside 70-100",
                   "<li>the two canthus-tragus distances differ by 30 mm (a face: a few mm; over 25 none)</li>"):
        assert clause in text                                               # one reason per line, whole
    assert text.index("R tragus") < text.index("L med. canthus")            # the failed search first
    assert "L tragus" not in text and "1 search failed, 1 low confidence" in panel.info.text()
    assert "Every flagged landmark" not in text                             # no reason shared by both
    names = win.case.layers[LAYER_POINTS].display_names
    assert names["right_tragus"] == "R tragus: FAILED?" and names["left_medial_canthus"] == "L med. canthus (low)"
    assert names["left_tragus"] == "L tragus"
    # the question before validating names the finder's reasons
    asked = []
    monkeypatch.setattr(win, "_quiet", False, raising=False)
    monkeypatch.setattr(QtWidgets.QMessageBox, "exec", lambda box: asked.append((box.text(), box.detailedText())) or 0)
    assert LandmarksPanel.confirm_flagged(panel, ["right_tragus", "left_medial_canthus"]) is False   # not clicked
    question, details = asked[0]
    assert question.startswith("The search most likely FAILED for: R tragus")
    assert "R tragus: confidence 0.10; the search most likely failed" in question and "(+2 more)" in question
    assert "convex-peak cluster" not in question and "longest unbranched" not in question
    assert "apex 24 mm from the canal opening" in details and "144 mm outside 70-100" in details
    # "Validate all" leaves the failed search out (and says so); validated on its own, unmoved, it stays marked
    panel.confirm_flagged = lambda names: asked.append(("confirm", list(names))) or True
    done = panel.validate_all()
    qapp.processEvents()
    assert "right_tragus" not in done and set(done) == {"left_medial_canthus", "left_tragus", "right_medial_canthus"}
    assert asked[-1] == ("confirm", ["left_medial_canthus"])
    assert win.case.landmarks.get("right_tragus").status == "auto"
    assert "NOT validated, the search most likely failed: R tragus" in win.notifications[-1][1]
    panel.select("right_tragus")
    panel.validate_selected()
    qapp.processEvents()
    assert asked[-1] == ("confirm", ["right_tragus"]) and win.case.landmarks.get("right_tragus").status == "validated"
    assert panel.table.item(rows["right_tragus"], C_STATUS).text() == "validated (finder: FAILED)"
    assert win.case.layers[LAYER_POINTS].display_names["right_tragus"] == "R tragus (finder: failed)"
    for _ in range(2):
        panel.undo()
    assert win.case.landmarks.get("right_tragus").status == "auto"
    assert win.case.landmarks.get("left_tragus").status == "auto"
    # dragged by 1 mm (or 40): still the finder's failure -- marked, left out of Validate all, and said so
    # (before, a 1 mm nudge made it "corrected", the clinician's, validated with the others)
    from misen_app.gui.panels.landmarks_panel import FAILED_RULE

    auto = win.case.landmarks.get("right_tragus").position_lps.copy()
    for shift in (1.0, 40.0):
        panel.on_drag("right_tragus", auto + np.array([0.0, shift, 0.0]))
        qapp.processEvents()
        assert panel.table.item(rows["right_tragus"], C_STATUS).text() == "corrected (finder: FAILED)"
        assert "SEARCH MOST LIKELY FAILED, dragged" in panel.flags.text()
        assert html.escape(FAILED_RULE) in panel.flags.text()
        assert win.case.layers[LAYER_POINTS].display_names["right_tragus"] == "R tragus: FAILED? (dragged)"
        assert "1 search failed" in panel.info.text()
    done = panel.validate_all()
    assert "right_tragus" not in done and win.case.landmarks.get("right_tragus").status == "corrected"
    assert "NOT validated, the search most likely failed: R tragus" in win.notifications[-1][1]
    # validated on its own (it asks first, with the finder's reasons): the clinician's now
    panel.select("right_tragus")
    panel.validate_selected()
    qapp.processEvents()
    assert asked[-1] == ("confirm", ["right_tragus"]) and win.case.landmarks.get("right_tragus").status == "validated"
    assert panel.table.item(rows["right_tragus"], C_STATUS).text() == "validated"
    assert "R tragus" not in panel.flags.text() and FAILED_RULE not in panel.flags.text()
    # or placed at a point clicked in a slice: corrected, the clinician's
    panel.undo()
    spot = win.case.landmarks.get("right_tragus").position_lps + np.array([2.0, 0.0, 0.0])
    win.case.set_cursor(spot, picked=True)   # what a click in the slice at that spot does
    assert panel.place_selected_at_cursor()
    qapp.processEvents()
    assert panel.table.item(rows["right_tragus"], C_STATUS).text() == "corrected"
    assert "R tragus" not in panel.flags.text() and FAILED_RULE not in panel.flags.text()
    del panel.confirm_flagged


def test_place_at_cursor_places_a_missing_landmark_and_undo_takes_it_back(panel, win, qapp):
    from dataclasses import replace

    from misen_app.core.landmarks.pipeline import flag_evidence

    res = _weak_result(panel.result)
    why = "the ear-canal search failed (head cut by the field of view)"
    panel.set_result(replace(res, landmarks={n: lm for n, lm in res.landmarks.items() if n != "left_tragus"},
                             missing={"left_tragus": why}))
    qapp.processEvents()
    assert "missing: place it by hand" in panel.flags.text() and why in panel.flags.text()
    # a reason both flagged landmarks share (thick slices) is said once, before them
    thick = "slices up to 7.0 mm apart (reliable up to 1.5 mm)"
    lms = {n: lm for n, lm in res.landmarks.items() if n != "left_tragus"}
    for n in ("right_tragus", "left_medial_canthus"):
        lms[n] = replace(lms[n], evidence=flag_evidence(lms[n].evidence, thick))
    panel.set_result(replace(res, landmarks=lms, missing={"left_tragus": why}))
    qapp.processEvents()
    text = panel.flags.text()
    assert text.count(thick) == 1 and text.index(thick) < text.index("R tragus") and "Every flagged landmark" in text
    spot = np.array([70.0, 2.0, -1.0])
    win.case.set_cursor(spot, picked=True)   # as a click in a slice view does
    panel.select("left_tragus")
    panel.place_selected_at_cursor()
    qapp.processEvents()
    e = win.case.landmarks.get("left_tragus")
    assert e.status == "corrected"
    np.testing.assert_allclose(e.position_lps, spot)
    assert "left_tragus" in win.case.layers["Landmarks"].points_lps and "L tragus" not in panel.flags.text()
    assert panel.undo() and win.case.landmarks.get("left_tragus").position_lps is None
    assert win.statusBar().currentMessage().startswith("Undone: move L tragus")
    assert panel.redo() and win.statusBar().currentMessage().startswith("Redone: move L tragus")
    assert win.case.landmarks.get("left_tragus").status == "corrected"


def test_withheld_landmark_shows_missing_with_its_reason_and_is_not_registered(panel, win, qapp):
    """A failed search (``pipeline._blame_failed``) reaches the panel as missing with the reason: the row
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
    assert panel.table.item(row, C_STATUS).text() == "missing" and panel.table.item(row, C_X).text() == "-"
    assert why in panel.table.item(row, 0).toolTip()
    assert why in panel.info.text()
    assert win.case.landmarks.get("right_tragus").position_lps is None
    panel.confirm_flagged = lambda names: True
    panel.validate_all()
    qapp.processEvents()
    assert "right_tragus" not in validated_landmarks(win.case.landmarks)
    assert "right_tragus" not in win.case.landmarks.positions()


def test_place_at_cursor_needs_a_point_clicked_in_a_slice(panel, win, head, qapp, qtbot):
    """Before: "Place at cursor" with no click yet put the landmark where the crosshair starts (the middle of
    the CT) or where a double-clicked table row sent it. Now it refuses, saying why, until the user clicks
    the spot in a slice view; and one click places one landmark (a second one there is refused)."""
    from dataclasses import replace

    from .helpers import landmark_result

    res = landmark_result({k: v for k, v in head.landmarks.items() if k != "left_tragus"})
    panel.set_result(replace(res, missing={"left_tragus": "not found"}))
    win.case.set_cursor(win.case.volume.center_lps())   # where the app puts it (a new CT): nobody clicked
    qapp.processEvents()
    assert not win.case.cursor_picked
    panel.select("left_tragus")
    before = len(win.notifications)
    assert not panel.place_selected_at_cursor()
    assert win.case.landmarks.get("left_tragus").position_lps is None
    (msg,) = [m for _lvl, m in win.notifications[before:]]
    assert "click the spot of L tragus in a slice view first" in msg
    # a double-clicked row moves the crosshair too: the app's doing, not a point the user chose
    panel._go_to_row(0, 0)
    assert not win.case.cursor_picked and not panel.place_selected_at_cursor()
    # a real click in the axial view
    view = win.mpr_views["axial"]
    view.show()
    qtbot.waitExposed(view)
    at = QtCore.QPoint(view.width() // 2 + 15, view.height() // 2 - 10)
    qtbot.mouseClick(view, QtCore.Qt.MouseButton.LeftButton, pos=at)
    qapp.processEvents()
    assert win.case.cursor_picked
    clicked = win.case.cursor_lps.copy()
    np.testing.assert_allclose(clicked, view.widget_to_lps(at.x(), at.y()), atol=1e-6)
    panel.select("left_tragus")
    assert panel.place_selected_at_cursor()
    np.testing.assert_allclose(win.case.landmarks.get("left_tragus").position_lps, clicked)
    assert win.case.landmarks.get("left_tragus").moved_by == "cursor"
    # the same click for another landmark: refused (two landmarks on one point is a slip, not a placement)
    panel.select("right_tragus")
    before = len(win.notifications)
    assert not panel.place_selected_at_cursor()
    assert "the last click placed one already" in win.notifications[-1][1]
    assert not np.allclose(win.case.landmarks.get("right_tragus").position_lps, clicked)
    # ... also after scrolling a slice (the crosshair moves, still 'picked'): before, a second landmark went
    # one slice from the first with no click (lead's review)
    win.case.set_cursor(clicked + np.array([0.0, 0.0, 2.0]), picked=None)
    assert not panel.place_selected_at_cursor()
