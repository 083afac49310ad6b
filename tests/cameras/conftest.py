"""Shared low-resolution simulated-rig fixtures (rendered once per session)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def rendered_rig():
    """(rig, board, images): 3 simulated 640x360 cameras, 16 shared + 7 solo ChArUco views each."""
    from misen_app.core.photogrammetry.boards import BoardSpec
    from misen_app.phantoms.camera_rig import SimulatedRig

    rig = SimulatedRig.arc(3, size=(640, 360), seed=11)
    board = BoardSpec("charuco", (7, 5), 30.0, 22.0, "DICT_5X5_100")
    images = rig.calibration_images(board, n_views=16, ss=2, solo_views=7)
    return rig, board, images


@pytest.fixture(scope="session")
def rig_calibration(rendered_rig):
    from misen_app.core.photogrammetry.calibrate import calibrate_from_images

    rig, board, images = rendered_rig
    return calibrate_from_images(images, board)
