"""3D view: renders the volume and layers; a point dragged in 3D slides on its surface."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.model.case import CaseModel, FieldLayer, LinesLayer, MeshLayer, PointsLayer

from .conftest import SPHERE_CENTER_LPS

pytestmark = pytest.mark.gui


@pytest.fixture
def view3d(qtbot, sphere_volume):
    from misen_app.gui.view3d import View3D

    case = CaseModel()
    view = View3D(case)  # no run_job: the isosurface is computed inline
    qtbot.addWidget(view)
    view.resize(400, 300)
    view.show()
    qtbot.waitExposed(view)
    case.set_volume(sphere_volume)
    yield case, view
    view.detach()
    view.close_plotter()


def _non_background(img) -> int:
    bg = np.array([int(255 * c) for c in (0.08, 0.09, 0.12)])
    return int((np.abs(img[..., :3].astype(int) - bg).max(axis=-1) > 25).sum())


def test_renders_non_empty_in_every_mode(view3d):
    case, view = view3d
    assert view.plotter is not None
    counts = {}
    for mode in ("isosurface", "skin", "bone", "off"):
        view.set_render_mode(mode)
        counts[mode] = _non_background(view.render_image())
    assert counts["isosurface"] > 5000
    assert counts["skin"] > 2000
    assert counts["bone"] > 200      # the 1000 HU sphere
    assert counts["off"] < counts["bone"]  # only the orientation marker is left
    with pytest.raises(ValueError):
        view.set_render_mode("mip")


def test_drag_slides_on_the_drag_surface(view3d):
    import pyvista as pv

    case, view = view3d
    surface = pv.Sphere(radius=20.0, center=SPHERE_CENTER_LPS, theta_resolution=80, phi_resolution=80)
    start = SPHERE_CENTER_LPS + np.array([0.0, -20.0, 0.0])
    calls = []
    layer = PointsLayer("landmarks", points_lps={"nasion": start}, draggable=True, drag_surface=surface)

    def on_drag(label, new_lps):
        calls.append((label, new_lps))
        layer.points_lps[label] = new_lps
        case.update_layer("landmarks")

    layer.on_drag = on_drag
    case.set_layer(layer)
    view.flush()
    assert set(view._layer_widgets["landmarks"]) == {"nasion"}
    target = SPHERE_CENTER_LPS + np.array([30.0, -30.0, 10.0])  # off the surface
    new = view.simulate_drag("landmarks", "nasion", target)
    assert calls and calls[-1][0] == "nasion"
    np.testing.assert_allclose(calls[-1][1], new)
    # snapped onto the sphere, toward the target direction
    assert np.linalg.norm(new - SPHERE_CENTER_LPS) == pytest.approx(20.0, abs=0.1)
    d = (target - SPHERE_CENTER_LPS) / np.linalg.norm(target - SPHERE_CENTER_LPS)
    np.testing.assert_allclose(new, SPHERE_CENTER_LPS + 20.0 * d, atol=0.3)
    view.flush()
    widget = view._layer_widgets["landmarks"]["nasion"]
    np.testing.assert_allclose(widget.GetCenter(), new, atol=1e-6)
    # the sphere widget's callback path snaps while moving, too
    view._on_widget_moving("landmarks", "nasion", SPHERE_CENTER_LPS + np.array([0.0, 0.0, 50.0]))
    np.testing.assert_allclose(widget.GetCenter(), SPHERE_CENTER_LPS + [0, 0, 20.0], atol=0.3)
    # without a surface the point goes where it is dragged
    layer.drag_surface = None
    free = view.simulate_drag("landmarks", "nasion", target)
    np.testing.assert_allclose(free, target)


def test_layers_render_and_are_removed(view3d):
    import pyvista as pv

    case, view = view3d
    view.set_render_mode("off")
    base = _non_background(view.render_image())
    case.set_layer(PointsLayer("pts", points_lps={"a": SPHERE_CENTER_LPS}, radius_mm=4.0, color=(1, 0, 0)))
    case.set_layer(LinesLayer("traj", segments=[("t", SPHERE_CENTER_LPS - 20, SPHERE_CENTER_LPS + 20)],
                              radius_mm=1.0))
    mesh = pv.Sphere(radius=10.0, center=SPHERE_CENTER_LPS)
    mesh.point_data["curv"] = mesh.points[:, 2]
    case.set_layer(MeshLayer("skin", mesh=mesh, scalars="curv", opacity=0.8))
    case.set_layer(FieldLayer("TRE", func=lambda p: np.linalg.norm(p - SPHERE_CENTER_LPS, axis=1),
                              levels=(10.0, 20.0)))
    with_layers = _non_background(view.render_image())
    assert with_layers > base + 1000
    assert {"pts", "traj", "skin", "TRE"} <= set(view._layer_actors)
    assert len(view._layer_actors["TRE"]) == 1
    for name in ("pts", "traj", "skin", "TRE"):
        case.remove_layer(name)
    view.flush()
    assert not any(view._layer_actors.get(n) for n in ("pts", "traj", "skin", "TRE"))
    assert _non_background(view.render_image()) == pytest.approx(base, rel=0.05, abs=50)


def test_downsample_keeps_geometry(sphere_volume):
    from misen_app.gui.view3d import downsample_volume

    small = downsample_volume(sphere_volume, max_dim=30)
    assert max(small.dims_ijk) <= 30
    # block means sit at the mean position of their voxels: the sphere centre still reads high
    assert small.sample(SPHERE_CENTER_LPS[None])[0] > 400
    np.testing.assert_allclose(small.center_lps(), sphere_volume.center_lps(), atol=1.5)


def test_the_display_copy_lives_on_the_volume_and_dies_with_it():
    """Before: a module dict keyed by id(array), with a lock and weak references: the display copy lived as
    long as the voxel array did, even after its volume was gone. Now it is cached on the volume (the pattern
    of ``identity_of``): the same copy while the volume's array and matrix are the ones it was made from, a
    new one when either is replaced, gone with the volume; it does not travel in a pickle."""
    import gc
    import pickle
    import weakref

    from misen_app.core.volume import Volume
    from misen_app.gui.view3d import display_volume

    arr = np.zeros((40, 40, 300), np.float32)   # 300 wide: averaged (MAX_RENDER_DIM is smaller)
    vol = Volume.from_spacing(arr, (0.5, 0.5, 0.5))
    small = display_volume(vol)
    assert small is not vol and display_volume(vol) is small
    vol.voxel_to_lps = vol.voxel_to_lps.copy()           # the same values in a new matrix: still valid
    assert display_volume(vol) is small
    vol.voxel_to_lps[0, 3] += 5.0                        # moved: a new copy in the new place
    moved = display_volume(vol)
    assert moved is not small and moved.voxel_to_lps[0, 3] == pytest.approx(small.voxel_to_lps[0, 3] + 5.0)
    assert "_misen_display_copy" not in pickle.loads(pickle.dumps(vol)).__dict__
    gone = weakref.ref(moved)
    del vol, small, moved
    gc.collect()
    assert gone() is None   # the array (``arr``) is still alive here: the copy went with its volume


def test_mpr_planes_in_3d_follow_the_cursor(qtbot, view3d):
    case, view = view3d
    view.set_render_mode("off")
    view.set_show_planes(True)
    assert len(view._plane_actors) == 3

    def plane_z():
        # the mapper's input is a pipeline output that only a render brings up to date: update it here, so
        # the test does not depend on the view having been painted (not yet exposed, a busy CI machine)
        mapper = view._plane_actors[0].GetMapper()
        mapper.Update()
        return mapper.GetInput().bounds[4]

    z_before = plane_z()
    case.set_cursor(case.cursor_lps + np.array([0.0, 0.0, 6.0]))
    qtbot.waitUntil(lambda: view._plane_actors and abs(plane_z() - z_before - 6.0) < 1.6, timeout=15000)
    view.set_show_planes(False)
    assert view._plane_actors == []


def test_picking_a_surface_point_moves_the_cursor(qtbot, view3d):
    case, view = view3d
    got = []
    view.point_picked.connect(got.append)
    target = SPHERE_CENTER_LPS + np.array([3.0, -2.0, 1.0])
    view._on_picked(target)
    np.testing.assert_allclose(case.cursor_lps, target)
    assert len(got) == 1
    np.testing.assert_allclose(got[0], target)
