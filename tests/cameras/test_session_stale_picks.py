"""A pick corrected after Triangulate is what gets registered (before: ``Register`` reused the triangulation
of the old picks, so a corrected mis-pick was silently ignored and the registration carried the bad point)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.photogrammetry.camera_model import CameraModel
from misen_app.core.photogrammetry.session import CameraSession

K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
CT = {"a": [0.0, 0.0, 0.0], "b": [60.0, 0.0, 0.0], "c": [0.0, 60.0, 0.0], "d": [20.0, 20.0, 50.0]}


def _cam(i, deg):
    a = np.radians(deg)
    r = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    return CameraModel(f"cam{i}", (1280, 720), K, np.zeros(5), r, np.array([0.0, 0.0, 500.0]))


def _uv(cam, x):
    p = cam.R @ np.asarray(x, float) + cam.t
    return (float(K[0, 0] * p[0] / p[2] + K[0, 2]), float(K[1, 1] * p[1] / p[2] + K[1, 2]))


def test_register_refuses_a_triangulation_of_picks_changed_since():
    cams = [_cam(0, -15), _cam(1, 15)]
    s = CameraSession()
    s.set_calibration(cams, "test")
    truth = {k: np.asarray(v) + [5.0, -3.0, 10.0] for k, v in CT.items()}  # rig frame = CT shifted
    for k, x in truth.items():
        for c in cams:
            s.set_pick(k, c.id, _uv(c, x))
    s.set_pick("d", "cam1", (_uv(cams[1], truth["d"])[0] + 40.0, _uv(cams[1], truth["d"])[1]))  # a mis-pick
    s.triangulate()
    assert s.triangulation_current
    s.set_pick("d", "cam1", _uv(cams[1], truth["d"]))  # corrected
    assert not s.triangulation_current
    with pytest.raises(ValueError, match="changed since the triangulation"):
        s.register(CT, {"sha256": "x"})
    s.triangulate()
    reg = s.register(CT, {"sha256": "x"})
    assert reg.fre_rms_mm < 0.05
    s.sigma_px = 2.0  # the covariances were made at the old sigma
    assert not s.triangulation_current
