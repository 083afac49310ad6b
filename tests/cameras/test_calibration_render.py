"""Calibration from rendered (realistic) ChArUco views of the simulated rig, at low resolution."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.photogrammetry.boards import BoardSpec


@pytest.fixture(scope="module")
def calibrated(rendered_rig, rig_calibration):
    rig, board, images = rendered_rig
    return rig, board, images, rig_calibration


def test_rig_calibration_recovers_intrinsics_and_is_subpixel(calibrated):
    rig, _board, _images, res = calibrated
    assert res.rig_rms_px < 0.5
    for c, true in zip(res.cameras, rig.cameras):
        assert abs(c.K[0, 0] / true.K[0, 0] - 1) < 0.01
        assert abs(c.K[1, 1] / true.K[1, 1] - 1) < 0.01
        assert np.all(np.abs(c.K[:2, 2] - true.K[:2, 2]) / true.K[:2, 2] < 0.01)
    s = res.summary()
    assert all(c["views_used"] >= 4 for c in s["cameras"])
    assert s["spanning_tree"]


def test_undistorted_board_corners_are_straight(calibrated):
    """Undistorted with the calibration, every row and column of detected corners is a straight line,
    while the raw (distorted) corners are measurably curved."""
    from misen_app.core.photogrammetry.calibrate import straightness_px
    from misen_app.core.photogrammetry.camera_model import CameraModel

    rig, board, images, res = calibrated
    cal, raw_ = [], []
    for c in res.cameras:
        raw = CameraModel(c.id, c.image_size, c.K, np.zeros(5))
        for det in res.intrinsics[c.id].detections.values():
            cal.append(straightness_px(c, det, board))
            raw_.append(straightness_px(raw, det, board))
    assert 0 < max(cal) < 0.3
    assert np.mean(cal) < 0.8 * np.mean(raw_)


def test_legacy_pattern_hint():
    board = BoardSpec("charuco", (6, 4), 30.0, 22.0, "DICT_5X5_100", legacy=True)
    img = BoardSpec("charuco", (6, 4), 30.0, 22.0, "DICT_5X5_100").board_image(3.0)
    assert board.detect(img) is None or len(board.detect(img)) < 6
    assert "current" in board.missing_corners_hint(img)


def test_chessboard_single_camera():
    from misen_app.core.photogrammetry.calibrate import calibrate_from_images
    from misen_app.phantoms.camera_rig import SimulatedRig

    rig = SimulatedRig.arc(2, size=(640, 360), seed=4)
    board = BoardSpec("chessboard", (9, 6), 25.0)
    cam = rig.cameras[0]
    rng = np.random.default_rng(1)
    corners = board.corner_positions()
    poses = [m for m in rig.solo_board_poses(cam, 45, board, rng)      # a chessboard must be seen whole
             if cam.in_image(cam.project(corners @ m[:3, :3].T + m[:3, 3]), 15).all()][:10]
    assert len(poses) >= 6
    views = {f"v{k}": rig.render_board(cam.id, board, m, rng) for k, m in enumerate(poses)}
    res = calibrate_from_images({cam.id: views}, board)
    (c,) = res.cameras
    assert board.chessboard_inner == (8, 5)
    assert res.rig_rms_px < 0.5
    assert abs(c.K[0, 0] / cam.K[0, 0] - 1) < 0.01
    assert np.all(np.abs(c.K[:2, 2] - cam.K[:2, 2]) / cam.K[:2, 2] < 0.015)
