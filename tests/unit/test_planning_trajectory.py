"""Trajectory geometry, angles, depths along a CT, clearance and the motor-strip check (known answers)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.planning import safety
from misen_app.core.planning.trajectory import (ReferencePlanes, Trajectory, TrajectoryError, angle_to_plane_deg,
                                                depths_along, trajectory_angles)
from misen_app.core.volume import Volume


def test_length_direction_and_points():
    t = Trajectory("a", [0, 0, 0], [3, 4, 12])
    assert t.length_mm == pytest.approx(13.0, abs=1e-12)
    np.testing.assert_allclose(t.direction, [3 / 13, 4 / 13, 12 / 13], atol=1e-12)
    s, pts = t.sample_path(1.0)
    assert s[-1] == pytest.approx(13.0) and np.allclose(pts[-1], [3, 4, 12], atol=1e-12)


@pytest.mark.parametrize("entry,target,err", [([0, 0, 0], [0, 0, 0], "coincide"),
                                              ([0, 0, np.nan], [0, 0, 1], "finite")])
def test_invalid_trajectories(entry, target, err):
    with pytest.raises(TrajectoryError, match=err):
        Trajectory("a", entry, target)


def test_invalid_diameter_and_name():
    with pytest.raises(TrajectoryError, match="diameter"):
        Trajectory("a", [0, 0, 0], [0, 0, 1], diameter_mm=0)
    with pytest.raises(TrajectoryError, match="name"):
        Trajectory(" ", [0, 0, 0], [0, 0, 1])


def test_angles_to_planes():
    planes = ReferencePlanes(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), "volume")
    vertical = Trajectory("v", [0, 0, 100], [0, 0, 0])
    assert trajectory_angles(vertical, planes) == pytest.approx({"axial": 90.0, "midsagittal": 0.0}, abs=1e-9)
    # 30 deg off vertical toward the left, in the coronal plane
    d = np.array([np.sin(np.radians(30)), 0, -np.cos(np.radians(30))])
    t = Trajectory("t", [0, 0, 0], 50 * d)
    a = trajectory_angles(t, planes)
    assert a["axial"] == pytest.approx(60.0, abs=1e-9) and a["midsagittal"] == pytest.approx(30.0, abs=1e-9)
    assert angle_to_plane_deg([1, 1, 0], [0, 0, 1]) == pytest.approx(0.0, abs=1e-12)


def _slab_volume():
    """x-ramp of tissues along +z: air below z=10, scalp 10..15 (40 HU), bone 15..22 (1000 HU), brain above."""
    z = np.arange(0, 80) * 1.0
    prof = np.where(z < 10, -1000.0, np.where(z < 15, 40.0, np.where(z < 22, 1000.0, 35.0)))
    arr = np.broadcast_to(prof[:, None, None], (80, 140, 20)).astype(np.float32).copy()
    return Volume.from_spacing(arr, (1.0, 1.0, 1.0), (-10.0, -100.0, 0.0))


def test_depths_on_a_slab():
    vol = _slab_volume()
    t = Trajectory("d", [0, 0, 10.0], [0, 0, 60.0])
    d = depths_along(vol, t)
    # -400 HU crossing between z=9 (-1000) and z=10 (40): 9 + 600/1040 = 9.577
    assert d.depth_from_skin_mm == pytest.approx(60 - 9.577, abs=0.05)
    # +300 between z=14 (40) and 15 (1000): 14 + 260/960
    assert d.depth_from_outer_table_mm == pytest.approx(60 - 14.271, abs=0.05)
    # inner table: below 300 between z=21 (1000) and 22 (35): 21 + 700/965
    assert d.skull_thickness_mm == pytest.approx(21.725 - 14.271, abs=0.05)
    assert d.warnings == ()


def test_depths_oblique_and_entry_inside_warns():
    vol = _slab_volume()
    d_dir = np.array([0.0, np.sin(np.radians(30)), np.cos(np.radians(30))])
    target = np.array([0, 0, 60.0])
    entry = target - 45.0 / d_dir[2] * d_dir  # z = 15 (inside the scalp by 5.4 mm / cos)
    d = depths_along(vol, Trajectory("o", entry, target))
    assert d.depth_from_skin_mm == pytest.approx((60 - 9.577) / np.cos(np.radians(30)), abs=0.1)
    assert d.entry_to_skin_mm == pytest.approx((15 - 9.577) / np.cos(np.radians(30)), abs=0.1)
    assert any("inside the skin" in w for w in d.warnings)


def test_clearance_cylinder_known_distance_and_cache():
    vol = Volume.from_spacing(np.zeros((60, 60, 60), np.float32), (1.0, 1.0, 1.0))
    kk, jj, ii = np.mgrid[0:60, 0:60, 0:60]
    mask = np.hypot(ii - 30, jj - 30) <= 3.0  # a vertical vessel, radius 3, at x=y=30
    crit = safety.CriticalStructures(vol, mask, name="vessel")
    for offset in (8.0, 12.0, 20.0):
        t = Trajectory("p", [30 + offset, 5, 30], [30 + offset, 55, 30], diameter_mm=2.0)
        prof = safety.clearance_profile(t, crit)
        assert prof.min_clearance_mm == pytest.approx(offset - 3.0 - 1.0, abs=0.6)
    before = safety.distance_map_mm(mask, (1.0, 1.0, 1.0))
    assert safety.distance_map_mm(mask.copy(), (1.0, 1.0, 1.0)) is before  # cached by content
    near = safety.clearance_profile(Trajectory("n", [35.5, 5, 30], [35.5, 55, 30], diameter_mm=2.0), crit)
    assert 0 < near.min_clearance_mm < 3.0 and "margin" in near.warnings[0]


def test_clearance_mask_shape_mismatch():
    vol = Volume.from_spacing(np.zeros((10, 10, 10), np.float32))
    with pytest.raises(safety.SafetyError, match="shape"):
        safety.CriticalStructures(vol, np.zeros((10, 10, 9), bool))


def test_label_masks_by_name():
    vol = Volume.from_spacing(np.zeros((4, 4, 4), np.float32))
    labels = np.zeros((4, 4, 4), np.uint8)
    labels[0] = 1
    labels[1] = 7
    crit = safety.critical_from_labels(vol, labels, {1: "brain", 7: "vessels"})
    assert crit.voxel_count == 16 and crit.name == "vessels"
    with pytest.raises(safety.SafetyError, match="unknown label"):
        safety.critical_from_labels(vol, labels, {1: "brain"}, ["sinus"])


@pytest.mark.parametrize("entry_y,warn", [(-15.0, False), (-5.0, True), (5.0, True)])
def test_motor_strip(entry_y, warn):
    # suture points on the plane y = 0 (LPS: anterior = -y); entry at y<0 lies anterior
    suture = [[-30, 0, 80], [0, 0, 90], [30, 0, 80]]
    r = safety.motor_strip_check([20, entry_y, 85], suture)
    assert r.anterior_mm == pytest.approx(-entry_y, abs=1e-9)
    assert bool(r.warnings) is warn
