"""Hurried users, session 7: results that finish after another CT opened, and out-of-order clicks."""

from __future__ import annotations

import time

import numpy as np


def _other_volume(vol, description="other CT"):
    from misen_app.core.volume import Volume

    return Volume(vol.array[:, :, ::-1].copy(), vol.voxel_to_lps.copy(), metadata={"description": description})


def test_markers_detected_on_a_ct_closed_meanwhile_never_become_points_of_the_open_one(
        registration_window, sphere_volume, qapp, monkeypatch):
    """Before: 'Detect markers' was not bound to its CT; opening another CT while it ran put the first CT's
    marker positions into the new CT's registration as its CT points."""
    from misen_app.core.registration import markers
    from misen_app.gui.panels import registration_panel

    w = registration_window
    p = registration_panel.create_panel(w)
    w._test_panels = [p]
    real = markers.detect_markers

    def slow(volume, *a, **kw):
        time.sleep(0.6)
        return markers.DetectedMarkers(points_lps=np.array([[12.0, -8.0, 6.0], [0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]),
                                       volume_mm3=np.ones(3), sphericity=np.ones(3), peak_hu=np.full(3, 3000.0))

    monkeypatch.setattr(markers, "detect_markers", slow)
    job = p.detect_markers()
    w.load_volume(_other_volume(sphere_volume), {})
    assert w.wait_for_jobs(30)
    assert job.status == "stale"
    assert not p.session.pairs and not w.case.registration.pairs
    assert any("discarded" in m for _lvl, m in w.notifications)
    # on the CT it was started on, it still fills the points
    monkeypatch.setattr(markers, "detect_markers", lambda volume, *a, **kw: slow(volume))
    w.load_volume(sphere_volume, {})
    qapp.processEvents()
    p.detect_markers()
    assert w.wait_for_jobs(30)
    assert len(p.session.pairs) == 3
    monkeypatch.setattr(markers, "detect_markers", real)
