"""Accuracy against the head phantom's ground truth (small, 1 mm, posed); the bench covers 20 cases."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks import LANDMARK_NAMES, localize_landmarks

head = pytest.importorskip("misen_app.phantoms.head")


@pytest.fixture(scope="module")
def phantom():
    params = head.HeadPhantomParams(seed=5, spacing_mm=1.0, rows=256, columns=256, yaw_deg=18.0, pitch_deg=-9.0,
                                    roll_deg=6.0, noise_hu=8.0, eyes="closed", scan_range=(-45.0, 75.0))
    return head.generate_head_phantom(params)


def test_phantom_landmarks(phantom):
    res = localize_landmarks(phantom.volume, keep_mesh=False)
    truth = phantom.ground_truth["landmarks"]
    assert set(res.landmarks) == set(LANDMARK_NAMES)
    for name in LANDMARK_NAMES:
        err = float(np.linalg.norm(res.landmarks[name].position_lps - np.asarray(truth[name])))
        # bench (20 phantoms): tragi mean 0.12 / max 0.31 mm; canthi mean ~1.1 / max ~3.9 mm
        assert err < (0.6 if "tragus" in name else 3.0), (name, err)
    d = np.linalg.norm(res.landmarks["left_tragus"].position_lps - res.landmarks["right_tragus"].position_lps)
    np.testing.assert_allclose(d, phantom.ground_truth["measurements"]["bitragal_width_mm"], atol=1.0)


def test_ear_outside_scan_range_is_missing():
    params = head.HeadPhantomParams(seed=5, spacing_mm=1.5, rows=180, columns=180, noise_hu=8.0,
                                    scan_range=(12.0, 80.0))  # starts above the ear canals
    res = localize_landmarks(head.generate_head_phantom(params).volume, keep_mesh=False)
    for name in ("right_tragus", "left_tragus"):
        assert name in res.missing or res.landmarks[name].flagged
