"""MPR views: layers (points with drag, lines, mesh intersections, field isocontours), oblique planes."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtCore, QtGui, QtWidgets

from misen_app.model.case import CaseModel, FieldLayer, LinesLayer, MeshLayer, PointsLayer

from .conftest import SPHERE_CENTER_LPS, SPHERE_HU, SPHERE_RADIUS_MM

pytestmark = pytest.mark.gui

B = QtCore.Qt.MouseButton
M = QtCore.Qt.KeyboardModifier
T = QtCore.QEvent.Type


@pytest.fixture
def case_view(qtbot, sphere_volume):
    case = CaseModel()
    case.set_volume(sphere_volume)
    case.set_cursor(SPHERE_CENTER_LPS)
    from misen_app.gui.mpr_view import MprView

    view = MprView(case, "axial")
    qtbot.addWidget(view)
    view.resize(500, 500)
    view.show()
    qtbot.waitExposed(view)
    yield case, view
    view.detach()


def _send(view, kind, pos, button, buttons, mods=M.NoModifier):
    ev = QtGui.QMouseEvent(kind, QtCore.QPointF(pos), view.mapToGlobal(QtCore.QPointF(pos)), button, buttons, mods)
    QtWidgets.QApplication.sendEvent(view, ev)


def _colour_pixels(img: QtGui.QImage, rgb, tol=40) -> int:
    """Number of pixels within ``tol`` of colour ``rgb`` (0-255)."""
    a = img.convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h = a.width(), a.height()
    arr = np.frombuffer(a.constBits(), np.uint8, count=a.bytesPerLine() * h).reshape(h, a.bytesPerLine())
    arr = arr[:, :3 * w].reshape(h, w, 3).astype(int)
    return int((np.abs(arr - np.array(rgb)).max(axis=-1) <= tol).sum())


def test_slice_shows_the_sphere_where_it_is(case_view):
    case, view = case_view
    img = view.slice_image()
    assert np.nanmax(img) == pytest.approx(SPHERE_HU, abs=1e-3)
    # the pixel under the sphere centre reads 1000 HU, one radius + 2 mm away reads water
    assert view.hu_at(SPHERE_CENTER_LPS) == pytest.approx(SPHERE_HU, abs=1e-3)
    assert view.hu_at(SPHERE_CENTER_LPS + [SPHERE_RADIUS_MM + 2, 0, 0]) == pytest.approx(0.0, abs=1e-3)
    q = view.lps_to_widget(SPHERE_CENTER_LPS)
    np.testing.assert_allclose(view.widget_to_lps(q.x(), q.y()), SPHERE_CENTER_LPS, atol=1e-6)
    assert view.slice_position_text() == "z = 6.0 mm (S)"


def test_points_layer_drag_in_slice_moves_point_in_plane(qtbot, case_view):
    case, view = case_view
    start = SPHERE_CENTER_LPS + np.array([0.0, 0.0, 0.4])  # slightly off the plane: keeps its offset
    calls = []
    layer = PointsLayer("landmarks", points_lps={"nasion": start.copy()}, draggable=True, radius_mm=2.0)

    def on_drag(label, new_lps):
        calls.append((label, new_lps.copy()))
        layer.points_lps[label] = new_lps
        case.update_layer("landmarks")

    layer.on_drag = on_drag
    case.set_layer(layer)
    p0 = view.lps_to_widget(start)
    target = start + np.array([15.0, -10.0, 0.0])
    p1 = view.lps_to_widget(target)
    _send(view, T.MouseButtonPress, p0, B.LeftButton, B.LeftButton)
    _send(view, T.MouseMove, (p0 + p1) / 2, B.NoButton, B.LeftButton)
    _send(view, T.MouseMove, p1, B.NoButton, B.LeftButton)
    assert calls == []  # committed on release
    _send(view, T.MouseButtonRelease, p1, B.LeftButton, B.NoButton)
    assert len(calls) == 1 and calls[0][0] == "nasion"
    new = calls[0][1]
    px_mm = 1.0 / view._scale()
    np.testing.assert_allclose(new[:2], target[:2], atol=2 * px_mm)
    assert new[2] == pytest.approx(start[2], abs=1e-9)  # in-plane: the distance to the plane is kept
    assert case.cursor_lps == pytest.approx(SPHERE_CENTER_LPS)  # dragging a point does not move the cursor
    # a click away from the point moves the cursor instead
    away = view.lps_to_widget(SPHERE_CENTER_LPS + np.array([-20.0, 20.0, 0.0]))
    qtbot.mouseClick(view, B.LeftButton, pos=QtCore.QPoint(round(away.x()), round(away.y())))
    assert case.cursor_lps[0] == pytest.approx(SPHERE_CENTER_LPS[0] - 20.0, abs=2 * px_mm)
    # the programmatic drag uses the same path
    view.simulate_drag("landmarks", "nasion", start + np.array([1.0, 2.0, 30.0]))
    np.testing.assert_allclose(layer.points_lps["nasion"], start + [1.0, 2.0, 0.0], atol=1e-9)


def test_non_draggable_points_are_drawn_but_not_dragged(qtbot, case_view):
    case, view = case_view
    layer = PointsLayer("targets", points_lps={"t": SPHERE_CENTER_LPS.copy()}, color=(0.0, 1.0, 0.0))
    case.set_layer(layer)
    before = _colour_pixels(view.grab().toImage(), (0, 255, 0))
    assert before > 20
    p0 = view.lps_to_widget(SPHERE_CENTER_LPS)
    _send(view, T.MouseButtonPress, p0, B.LeftButton, B.LeftButton)
    _send(view, T.MouseMove, p0 + QtCore.QPointF(30, 0), B.NoButton, B.LeftButton)
    _send(view, T.MouseButtonRelease, p0 + QtCore.QPointF(30, 0), B.LeftButton, B.NoButton)
    np.testing.assert_allclose(layer.points_lps["t"], SPHERE_CENTER_LPS)
    # off-plane points far away are not drawn
    layer.points_lps["t"] = SPHERE_CENTER_LPS + np.array([0.0, 0.0, 40.0])
    case.update_layer("targets")
    assert _colour_pixels(view.grab().toImage(), (0, 255, 0)) < before / 4


def test_same_point_in_two_layers_is_labelled_once(qtbot, case_view):
    case, view = case_view
    case.set_layer(PointsLayer("targets", points_lps={"t": SPHERE_CENTER_LPS.copy()}, color=(0.0, 1.0, 0.0)))
    case.set_layer(PointsLayer("references", points_lps={"t": SPHERE_CENTER_LPS.copy(),
                                                         "u": SPHERE_CENTER_LPS + np.array([15.0, 0, 0])},
                               color=(1.0, 0.0, 1.0)))
    view.grab()
    assert sorted(text for text, _x, _y in view._point_labels_drawn) == ["t", "u"]
    # labels of points a millimetre apart are stacked, not printed over each other
    case.set_layer(PointsLayer("pair", points_lps={"foramen_left": SPHERE_CENTER_LPS + np.array([0.5, 0, 0]),
                                                   "foramen_right": SPHERE_CENTER_LPS - np.array([0.5, 0, 0])}))
    view.grab()
    boxes = view._point_label_boxes
    assert len(boxes) == 4  # t, u and the pair
    assert not any(a.intersects(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    case.remove_layer("pair")
    case.remove_layer("references")
    case.remove_layer("targets")


def test_field_layer_draws_labelled_contours_and_hover_value(qtbot, case_view):
    case, view = case_view

    def dist(p):
        return np.linalg.norm(np.asarray(p) - SPHERE_CENTER_LPS, axis=1)

    layer = FieldLayer("TRE", func=dist, levels=(5.0, 15.0), cmap="viridis")
    case.set_layer(layer)
    contours = view._field_contours(layer)
    assert [c[0] for c in contours] == [5.0, 15.0]
    # contour at level 5 is a circle of radius 5 mm around the centre (grid of 128: within a grid step)
    path = contours[0][2]
    rect = path.boundingRect()
    grid_mm = (view._grid[0][1] - 1) * view.pixel_mm / 127
    assert rect.width() == pytest.approx(10.0, abs=2 * grid_mm)
    centre = view.plane_coords(SPHERE_CENTER_LPS)[0]
    assert rect.center().x() == pytest.approx(centre[0], abs=grid_mm)
    info = view.readout(SPHERE_CENTER_LPS + [3.0, 4.0, 0.0])
    assert info["fields"]["TRE"][0] == pytest.approx(5.0, abs=1e-9)
    assert "TRE 5.0 mm" in info["text"]
    # the contours are visible in the rendering (viridis colours), and go away when hidden
    img = view.grab().toImage()
    top = tuple(int(255 * c) for c in contours[1][1])
    assert _colour_pixels(img, top, tol=30) > 30
    layer.visible = False
    case.update_layer("TRE")
    assert _colour_pixels(view.grab().toImage(), top, tol=30) < 10
    # a changed function (a new FLE) is re-contoured
    layer.visible = True
    layer.func = lambda p: 2 * dist(p)
    case.update_layer("TRE")
    rect2 = view._field_contours(layer)[0][2].boundingRect()
    assert rect2.width() == pytest.approx(5.0, abs=2 * grid_mm)


def test_mesh_layer_intersection_and_lines(qtbot, case_view):
    import pyvista as pv

    case, view = case_view
    sphere = pv.Sphere(radius=10.0, center=SPHERE_CENTER_LPS, theta_resolution=60, phi_resolution=60)
    case.set_layer(MeshLayer("skin", mesh=sphere, color=(1.0, 0.0, 1.0)))
    path = view._mesh_paths(case.layers["skin"])
    rect = path.boundingRect()
    assert rect.width() == pytest.approx(20.0, abs=0.5)   # the plane passes through the centre
    assert _colour_pixels(view.grab().toImage(), (255, 0, 255)) > 50
    seg = (SPHERE_CENTER_LPS + [-20, 0, -10], SPHERE_CENTER_LPS + [20, 0, 10])
    case.set_layer(LinesLayer("trajectory", segments=[("left", *seg)], color=(0.0, 1.0, 1.0)))
    assert _colour_pixels(view.grab().toImage(), (0, 255, 255)) > 30


def test_oblique_plane(qtbot, case_view):
    case, view = case_view
    u = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    v = np.array([0.0, 0.0, -1.0])
    view.set_plane(SPHERE_CENTER_LPS, u, v, extent_mm=60.0)
    assert view.orientation == "oblique" and not view.follow_cursor
    img = view.slice_image()
    h, w = img.shape
    assert img[h // 2, w // 2] == pytest.approx(SPHERE_HU, abs=1.0)
    labels = view.edge_labels()
    assert labels["right"] in ("LP", "PL") and labels["top"] == "S"
    # the cursor moving elsewhere does not move an oblique plane
    origin = view.plane.origin_lps.copy()
    case.set_cursor(SPHERE_CENTER_LPS + [5, 5, 5])
    np.testing.assert_allclose(view.plane.origin_lps, origin)
    # scrolling moves the plane along its normal by one voxel step
    view.scroll(1)
    moved = view.plane.origin_lps - origin
    assert np.linalg.norm(moved) == pytest.approx(view.slice_step_mm(), abs=1e-9)
    assert abs(np.dot(moved, np.cross(u, v))) == pytest.approx(np.linalg.norm(moved), abs=1e-9)
    view.set_orientation("sagittal")
    assert view.follow_cursor and view.edge_labels()["left"] == "A"


def test_zoom_and_pan_keep_geometry(qtbot, case_view):
    case, view = case_view
    q0 = view.lps_to_widget(SPHERE_CENTER_LPS)
    view.set_zoom(2.0)
    view.pan = QtCore.QPointF(10, -5)
    q1 = view.lps_to_widget(SPHERE_CENTER_LPS)
    np.testing.assert_allclose(view.widget_to_lps(q1.x(), q1.y()), SPHERE_CENTER_LPS, atol=1e-6)
    assert (q1.x(), q1.y()) != (q0.x(), q0.y())
    view.reset_view()
    q2 = view.lps_to_widget(SPHERE_CENTER_LPS)
    assert (q2.x(), q2.y()) == pytest.approx((q0.x(), q0.y()))


def _rgb_array(img: QtGui.QImage) -> np.ndarray:
    a = img.convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h = a.width(), a.height()
    arr = np.frombuffer(a.constBits(), np.uint8, count=a.bytesPerLine() * h).reshape(h, a.bytesPerLine())
    return arr[:, :3 * w].reshape(h, w, 3).astype(int)


def test_field_change_repaints_over_cached_base(qtbot, case_view):
    """An FLE-slider-like FieldLayer update re-contours the field only: no reslice, no new base pixmap
    (slice + mesh intersections), and the picture equals the uncached full redraw; a mesh change or a
    window/level change does re-render the base."""
    import pyvista as pv

    from misen_app.gui.mpr_view import MprView

    case, view = case_view
    sphere = pv.Sphere(radius=10.0, center=SPHERE_CENTER_LPS, theta_resolution=40, phi_resolution=40)
    case.set_layer(MeshLayer("skin", mesh=sphere, color=(1.0, 0.0, 1.0)))
    scale = {"k": 1.0}
    layer = FieldLayer("TRE", func=lambda p: scale["k"] * np.linalg.norm(np.asarray(p) - SPHERE_CENTER_LPS, axis=1),
                       levels=(15.0,), cmap="viridis")
    case.set_layer(layer)
    view.repaint()
    first = _rgb_array(view.grab().toImage())
    before = dict(view.stats)
    scale["k"] = 0.5                      # the 15 mm contour moves from r = 15 to r = 30 mm
    case.update_layer("TRE")
    after_img = _rgb_array(view.grab().toImage())
    assert view.stats["reslices"] == before["reslices"]
    assert view.stats["base_renders"] == before["base_renders"]
    assert view.stats["field_evaluations"] > before["field_evaluations"]
    # the contour moved outwards: pixels at 30 mm from the centre changed, the mesh ring (10 mm) stayed
    def ring(r):  # a diagonal point (off the crosshair lines) at r mm from the centre, as (row, column) px
        q = view.lps_to_widget(SPHERE_CENTER_LPS + r * np.array([-1.0, 1.0, 0.0]) / np.sqrt(2.0))
        return int(round(q.y())), int(round(q.x()))

    y, x = ring(30.0)
    assert np.abs(after_img[y - 2:y + 3, x - 2:x + 3] - first[y - 2:y + 3, x - 2:x + 3]).max() > 60
    y, x = ring(10.0)
    assert np.abs(after_img[y - 1:y + 2, x - 1:x + 2] - first[y - 1:y + 2, x - 1:x + 2]).max() < 8
    # same picture as the previous full-redraw path (text antialiasing may differ by a few levels)
    MprView.paint_cache = False
    try:
        full = _rgb_array(view.grab().toImage())
    finally:
        MprView.paint_cache = True
    assert np.mean(np.abs(full - after_img) > 40) < 0.002
    # a mesh change or a window/level change re-renders the base
    n = view.stats["base_renders"]
    case.update_layer("skin")
    view.grab()
    assert view.stats["base_renders"] == n + 1
    case.set_window_level(400.0, 40.0)
    view.grab()
    assert view.stats["base_renders"] == n + 2
    assert view.stats["reslices"] == before["reslices"]   # window/level reuses the resliced slice


def test_fonts_are_built_once_per_size_not_at_every_paint(case_view, monkeypatch):
    """Before: ``_text_size`` and the marker labels built a QFont and a QFontMetricsF at every paint (three
    read-outs and the labels: a dozen per paint per view). Now they come from a cache per size and DPI: a
    second paint of the same view builds none, and the sizes measured are the same."""
    from misen_app.gui import mpr_view

    case, view = case_view
    case.set_layer(PointsLayer(name="pts", points_lps={"a": SPHERE_CENTER_LPS}, display_names={"a": "R tragus"}))
    view.grab()   # the first paint fills the cache
    built = []

    class CountingMetrics(QtGui.QFontMetricsF):
        def __init__(self, *a):
            built.append("metrics")
            super().__init__(*a)

    class CountingFont(QtGui.QFont):
        def __init__(self, *a):
            built.append("font")
            super().__init__(*a)

    monkeypatch.setattr(QtGui, "QFontMetricsF", CountingMetrics)
    monkeypatch.setattr(QtGui, "QFont", CountingFont)
    view.grab()
    view.grab()
    assert built == []
    assert [t for t, _p in view.label_layout] == ["R tragus"] and len(view.corner_text_boxes) == 3
    mpr_view._FONT_CACHE.clear()   # measured afresh: the same sizes as from the cache
    boxes = list(view.corner_text_boxes)
    view.grab()
    assert built and view.corner_text_boxes == boxes
