"""The phantom-skull camera route: markers found in rendered images, matched across cameras without
labels, triangulated, paired with the CT markers and registered (known rig calibration, to stay quick)."""

from __future__ import annotations

import numpy as np


def test_camera_route_finds_pairs_and_registers_the_skull_markers():
    from misen_app.core.photogrammetry.skull_route import run_camera_route

    out = run_camera_route(5, seed=1, size=(960, 540), calibrate=False, mesh_mm=2.0)
    assert set(out["fiducials"]) <= set(out["markers_paired"])
    assert len(out["markers_paired"]) >= 7
    # internal markers (on posts inside the cranial cavity) are never "seen"
    assert not set(out["internal_markers"]) & set(out["markers_paired"])
    assert out["localisation_error_mean_mm"] < 0.6
    assert out["tre_vs_truth_mean"] < 1.0 and out["fre_mean"] < 0.5
    assert all(np.isfinite(v) for v in out["tre"].values())
