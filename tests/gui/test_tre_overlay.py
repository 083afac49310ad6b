"""TRE overlay panel: FieldLayer values against the 1998 formula, the FLE slider, estimate and per-landmark
modes, hover read-out in the MPR views, plan targets and the principal-axis planes figure."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from misen_app.core.registration import tre_fitzpatrick_1998, tre_model

FID = {"a": [-30.0, -30.0, 0.0], "b": [30.0, -30.0, 5.0], "c": [25.0, 30.0, -5.0], "d": [-30.0, 25.0, 10.0]}
FID_ARR = np.array(list(FID.values()))
PROBE = np.array([12.0, -8.0, 6.0])


@pytest.fixture
def window(registration_window):
    """The shared window of ``tests/gui/conftest.py``, reset for this test."""
    return registration_window


@pytest.fixture
def panels(window):
    from misen_app.gui.panels import registration_panel, tre_overlay_panel

    reg = registration_panel.create_panel(window)
    ov = tre_overlay_panel.create_panel(window)
    window._test_panels = [reg, ov]
    reg.session.set_moving_points(FID)
    reg.session.simulate_patient_measurement(2.0, seed=1)
    assert "Predicted TRE" not in window.case.layers  # off until asked for (issue 13)
    ov.show_box.setChecked(True)
    return reg, ov


def test_overlay_layer_matches_theory_and_slider(window, panels):
    reg, ov = panels
    layer = window.case.layers["Predicted TRE"]
    assert layer.levels == (1.0, 2.0, 3.0, 5.0, 10.0)
    # with a registration, the overlay starts at its estimated FLE (not a default 5 mm)
    est = reg.session.fle_estimate_mm
    assert ov.rb_estimate.isChecked() and est is not None
    assert layer.func(PROBE[None])[0] == pytest.approx(tre_fitzpatrick_1998(FID_ARR, est, PROBE), abs=1e-9)
    assert [t for _c, t in layer.legend][1:] == ["1 mm", "2 mm", "3 mm", "5 mm", "10 mm"]
    assert "estimated" in layer.legend[0][1]
    ov.set_fle(2.0)
    assert layer.func(PROBE[None])[0] == pytest.approx(tre_fitzpatrick_1998(FID_ARR, 2.0, PROBE), abs=1e-9)
    assert ov.last_update_ms == ov.last_update_ms  # measured (not NaN)
    # Hover read-out of the MPR views gives the same value.
    view = window.mpr_views["axial"]
    vals = view.field_values_at(PROBE)
    assert vals["Predicted TRE"][0] == pytest.approx(tre_fitzpatrick_1998(FID_ARR, 2.0, PROBE), abs=1e-9)
    assert "Predicted TRE at the cursor" in ov.cursor_label.text()


def test_contours_drawn_in_views(window, panels, qtbot):
    reg, ov = panels
    ov.set_fle(4.0)
    view = window.mpr_views["axial"]
    layer = window.case.layers["Predicted TRE"]
    view.repaint()
    contours = view._field_contours(layer)
    levels = [c[0] for c in contours]
    # FLE 4 mm, N = 4: the minimum TRE is 2 mm, so no 1 mm contour; 3 mm is drawn.
    assert 1.0 not in levels and 3.0 in levels


def test_estimate_and_per_landmark_modes(window, panels):
    reg, ov = panels
    ov.rb_estimate.setChecked(True)
    est = reg.session.fle_estimate_mm
    layer = window.case.layers["Predicted TRE"]
    assert layer.func(PROBE[None])[0] == pytest.approx(tre_fitzpatrick_1998(FID_ARR, est, PROBE), rel=1e-9)
    ov.rb_per.setChecked(True)
    assert ov.per_table.rowCount() == 4
    ov.per_table.item(1, 1).setText("6.0")
    vals = ov._per_landmark_values(ov.fiducial_ids)
    layer = window.case.layers["Predicted TRE"]
    expected = tre_model(FID_ARR, vals).tre_rms_mm(PROBE)
    assert vals[1] == 6.0
    assert layer.func(PROBE[None])[0] == pytest.approx(float(expected), rel=1e-9)


def test_levels_and_hide(window, panels):
    reg, ov = panels
    # By default one 3D surface (the level nearest 3 mm), not every level nested over the face.
    assert window.case.layers["Predicted TRE (3D)"].levels == (3.0,)
    ov.levels_edit.setText("2, 4")
    ov.levels_edit.editingFinished.emit()
    assert window.case.layers["Predicted TRE"].levels == (2.0, 4.0)
    ov.show_box.setChecked(False)
    assert "Predicted TRE" not in window.case.layers and "Predicted TRE (3D)" not in window.case.layers
    ov.show_box.setChecked(True)
    assert "Predicted TRE" in window.case.layers
    # 3D iso-surfaces are a separate layer (debounced while the slider moves), hidden from the MPR read-out.
    surf = window.case.layers["Predicted TRE (3D)"]
    assert surf.iso_surfaces_3d and not surf.show_in_mpr
    assert not window.case.layers["Predicted TRE"].show_in_3d
    assert list(window.mpr_views["axial"].field_values_at(PROBE)) == ["Predicted TRE"]
    ov.iso3d_level.setCurrentIndex(ov.iso3d_level.findData(4.0))
    assert window.case.layers["Predicted TRE (3D)"].levels == (4.0,)
    assert window.case.layers["Predicted TRE"].levels == (2.0, 4.0)
    ov.iso3d_box.setChecked(False)
    assert "Predicted TRE (3D)" not in window.case.layers


def test_plan_targets_and_figure(window, panels):
    reg, ov = panels
    ov.set_fle(3.0)
    window.case.plan = SimpleNamespace(trajectories=[SimpleNamespace(name="left Kocher", target_lps=PROBE)])
    window.case.plan_changed.emit()
    expected = tre_fitzpatrick_1998(FID_ARR, 3.0, PROBE)
    assert f"left Kocher: predicted TRE {expected:.1f} mm" in ov.targets_label.text()
    fig = ov.principal_planes_figure()
    assert len(fig.axes) == 3
    dlg = ov.show_principal_planes()
    assert dlg is not None
    dlg.close()


def test_too_few_fiducials_removes_layer(window, panels):
    reg, ov = panels
    reg.session.set_included("a", False)
    reg.session.set_included("b", False)
    assert "Predicted TRE" not in window.case.layers
    assert "3 or more" in ov.source_label.text()


def test_principal_plane_views(window, panels):
    from misen_app.core.registration.overlay import principal_planes

    reg, ov = panels
    ov.btn_views.setChecked(True)
    ax = window.mpr_views["axial"]
    assert ax.orientation == "oblique"
    expected = principal_planes(FID_ARR)[0]
    np.testing.assert_allclose(ax.plane.origin_lps, expected.origin_lps, atol=1e-9)
    assert abs(ax.plane.normal_lps @ np.cross(expected.u_lps, expected.v_lps)) == pytest.approx(1.0, abs=1e-9)
    # The TRE contours are drawn on the oblique plane too.
    ax.repaint()
    assert ax._field_contours(window.case.layers["Predicted TRE"])
    ov.btn_views.setChecked(False)
    assert [window.mpr_views[n].orientation for n in ("axial", "coronal", "sagittal")] == [
        "axial", "coronal", "sagittal"]
