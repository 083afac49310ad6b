"""Issue 13, findings 6-8 in the GUI: panels fit a 1600 x 1000 window, units in headers, labels placed
without collisions (2D and 3D, short names, all four), status colours identical in 2D and 3D, one legend
per overlay, confirmation before validating flagged landmarks, the series banner and persistent warnings,
localizers not opened, the bone window for a dry skull, actions disabled until they can work, the
previous CT's planning note cleared."""

from __future__ import annotations


import numpy as np
import pytest
from PySide6 import QtWidgets

from misen_app.core.volume import Volume

from .helpers import landmark_result as _result


@pytest.fixture(scope="module")
def full_window(qapp, head):
    """The main window with all panels, at 1600 x 1000, showing the synthetic head."""
    from misen_app.gui.main_window import MainWindow

    w = MainWindow()
    w._quiet = True
    w.resize(1600, 1000)
    w.show()
    qapp.processEvents()
    vol, lm, truth = head
    vol.metadata.update({"patient_name": "Test^Patient", "patient_id": "P123", "description": "synthetic head",
                         "series_instance_uid": "1.2.826.0.1.3680043.9.7.13.1"})
    vol.warnings[:] = ["input: gantry tilt 18.50 deg (resampled)"]
    w.load_volume(vol, {"ground_truth": {"landmarks": {k: list(v) for k, v in lm.items()}}})
    w.wait_for_jobs(120)
    for _ in range(10):
        qapp.processEvents()
    yield w
    w.close()




# ------------------------------------------------------------------ finding 6: clipped and colliding display
def test_panels_fit_1600x1000_without_horizontal_scrolling_and_headers_carry_units(full_window, qapp):
    w = full_window
    mine = ("landmarks_panel", "registration_panel", "tre_overlay_panel", "planning_panel")
    docks = {d.objectName(): d for d in w.findChildren(QtWidgets.QDockWidget)}
    for name in mine:
        dock = docks[f"panel_{name}"]
        dock.raise_()
        dock.show()
        for _ in range(5):
            qapp.processEvents()
        scroll = dock.widget()
        assert scroll.horizontalScrollBar().maximum() == 0, name
        for table in w.panels[name].findChildren(QtWidgets.QTableWidget):
            assert table.horizontalScrollBar().maximum() == 0, (name, table.objectName())
    # at 1600 px all six panel tabs show in full (no scroll arrows needed)
    bars = [b for b in w.findChildren(QtWidgets.QTabBar) if b.isVisible()]
    assert bars and all(b.width() >= b.sizeHint().width() for b in bars)
    reg = w.panels["registration_panel"]
    headers = [reg.table.horizontalHeaderItem(c).text() for c in range(reg.table.columnCount())]
    assert all("(mm)" in h for h in headers if h.split("\n")[0] in ("FRE", "LOO", "TRE", "Pred."))
    lm = w.panels["landmarks_panel"]
    headers = [lm.table.horizontalHeaderItem(c).text() for c in range(lm.table.columnCount())]
    assert "x\n(mm)" in headers and "When\n(UTC)" in headers


def test_labels_short_names_no_collisions_all_four_in_2d_and_3d(full_window, head, qapp):
    w = full_window
    lmp = w.panels["landmarks_panel"]
    lmp.set_result(_result(head[1]))
    w.case.set_cursor(np.mean([head[1]["left_medial_canthus"], head[1]["right_medial_canthus"]], axis=0))
    w.view3d.flush()
    w.view3d._relayout_labels()
    texts3d = [t for t, _p in w.view3d.label_layout]
    assert sorted(texts3d) == sorted(["R tragus", "L tragus", "R med. canthus", "L med. canthus"])
    boxes = [p.rect() for _t, p in w.view3d.label_layout]
    from misen_app.model.label_layout import _overlap

    assert all(_overlap(a, b) == 0 for i, a in enumerate(boxes) for b in boxes[i + 1:])
    view = w.mpr_views["coronal"]
    view.grab()
    texts2d = [t for t, _p in view.label_layout]
    assert texts2d and all("_" not in t for t in texts2d)
    labels = [p.rect() for _t, p in view.label_layout]
    assert all(_overlap(a, b) == 0 for i, a in enumerate(labels) for b in labels[i + 1:])
    assert all(_overlap(a, b) == 0 for a in labels for b in view.reserved_rects())


def test_label_layout_moves_crowded_labels_with_leaders():
    from misen_app.model.label_layout import _overlap, place_labels

    anchors = [(100, 100), (104, 100), (100, 104), (104, 104)]  # four markers in a 4 px square
    placed = place_labels(anchors, [(60, 14)] * 4, [4] * 4, (400, 300), [(150, 80, 100, 40)])
    rects = [p.rect() for p in placed]
    assert all(_overlap(a, b) == 0 for i, a in enumerate(rects) for b in rects[i + 1:])
    assert all(_overlap(r, (150, 80, 100, 40)) == 0 for r in rects)
    assert any(p.leader for p in placed)


# ------------------------------------------------------------------ finding 7: status shown where it matters
def test_status_colours_match_in_2d_and_3d_and_flagged_validation_asks(full_window, head, qapp):
    from misen_app.gui.panels.landmarks_panel import FLAGGED_COLOR, LAYER_POINTS, STATUS_COLORS

    w = full_window
    lmp = w.panels["landmarks_panel"]
    lmp.set_result(_result(head[1], flagged=("left_tragus",)))
    asked = []
    lmp.confirm_flagged = lambda names: asked.append(list(names)) or False
    assert lmp.validate_all() == [] and asked == [["left_tragus"]]
    assert w.case.landmarks.get("left_tragus").status == "auto"
    lmp.confirm_flagged = lambda names: True
    assert set(lmp.validate_all()) == set(head[1])
    w.case.landmarks.move("right_tragus", np.asarray(head[1]["right_tragus"]) + 1.0)
    w.view3d.flush()
    layer = w.case.layers[LAYER_POINTS]
    for name in head[1]:
        want = STATUS_COLORS["corrected" if name == "right_tragus" else "validated"]
        assert tuple(layer.colors[name]) == want
        assert np.allclose(w.view3d.widget_color(LAYER_POINTS, name), want)
    assert FLAGGED_COLOR not in [tuple(c) for c in layer.colors.values()]


def test_tre_overlay_legend_once_per_view(full_window, head, qapp):
    w = full_window
    lmp, reg, ov = (w.panels[k] for k in ("landmarks_panel", "registration_panel", "tre_overlay_panel"))
    lmp.set_result(_result(head[1]))
    w.case.landmarks.validate_all()
    assert reg.simulate_measurement()
    assert "Predicted TRE" not in w.case.layers  # off until asked for
    ov.show_box.setChecked(True)
    assert ov.rb_estimate.isChecked()
    view = w.mpr_views["axial"]
    view.grab()
    assert len(view._legend_rects) == 1  # the TRE overlay's legend, once
    legend = w.case.layers["Predicted TRE"].legend
    assert "estimated" in legend[0][1] and legend[-1][1] == "10 mm"
    ov.show_box.setChecked(False)


# ------------------------------------------------------------------ finding 8: stale or dead state
def test_banner_warnings_note_cleared_and_actions_disabled(full_window, head, qapp):
    w = full_window
    assert "Test^Patient" in w.banner.text() and "synthetic head" in w.banner.text()
    assert w.series_warnings.isVisibleTo(w) and "gantry tilt" in w.series_warnings.text()
    plan = w.panels["planning_panel"]
    plan.preset_note.setText("Kocher right: landmarks from ...")
    other = Volume(head[0].array[:, :, ::-1].copy(), head[0].voxel_to_lps.copy(), metadata={"description": "other"})
    w.load_volume(other, {})
    assert plan.preset_note.text() == ""
    assert not w.series_warnings.isVisibleTo(w) and "other" in w.banner.text()
    assert not plan.menu_actions["Save plan"].isEnabled() and not plan.menu_actions["Trajectory views"].isEnabled()
    reg = w.panels["registration_panel"]
    assert not reg.btn_sim.isEnabled() and not reg.btn_remove.isEnabled() and not reg.btn_clear.isEnabled()
    ov = w.panels["tre_overlay_panel"]
    ov.levels_edit.setText("abc, -1")
    ov._read_levels()
    assert ov.levels_error.isVisibleTo(ov) and "refused" in ov.levels_error.text()
    assert ov.levels_edit.text() == "1, 2, 3, 5, 10"


def test_dry_skull_opens_in_the_bone_window():
    from misen_app.gui.main_window import default_window_for

    a = np.full((40, 60, 60), -1000.0, np.float32)
    a[10:30, 10:50, 10:14] = 1200.0  # bone in air, no soft tissue
    assert default_window_for(Volume.from_spacing(a)) == "bone"
    a[10:30, 15:45, 14:45] = 40.0     # a brain inside
    assert default_window_for(Volume.from_spacing(a)) is None


def test_localizer_series_is_listed_as_such_and_not_opened(full_window, tmp_path, qapp):
    from misen_app.gui.study_browser import series_kind_text
    from misen_app.io.dicom_writer import write_ct_series

    assert series_kind_text(1) == "localizer (1 slice, not a volume)" and series_kind_text(120) == "120 slices"
    scout = Volume.from_spacing(np.zeros((1, 64, 64), np.float32), metadata={"description": "Exam Summary"})
    write_ct_series(scout, tmp_path / "scout")
    w = full_window
    before = w.case.volume
    w.notifications.clear()
    w.load_path(tmp_path / "scout")
    assert w.wait_for_jobs(60)
    assert w.case.volume is before
    assert any("localizer" in m for _lvl, m in w.notifications)
