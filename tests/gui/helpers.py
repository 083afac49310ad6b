"""Helpers shared by the GUI tests (import as ``from .helpers import ...``)."""

from __future__ import annotations

import numpy as np

from misen_app.core.landmarks.pipeline import Landmark, LandmarkResult


def landmark_result(lm: dict, flagged=()) -> LandmarkResult:
    """A finder result with the landmarks ``lm`` (name -> LPS point); those in ``flagged`` are flagged
    with confidence 0.1, the others unflagged at 0.9."""
    return LandmarkResult({k: Landmark(k, np.asarray(v, float), 0.1 if k in flagged else 0.9, "auto",
                                       {"flagged": k in flagged, "reason": "test"}) for k, v in lm.items()},
                          {}, {"total": 0.1})


def open_with_panels(w, qapp, vol, lm):
    """The window showing ``vol`` (its landmarks ``lm`` as ground truth) with the landmarks, registration and
    planning panels; returns the panels (give them to :func:`close_panels` afterwards)."""
    from misen_app.gui.panels import landmarks_panel, planning_panel, registration_panel

    w.notifications.clear()
    w.load_volume(vol, {"ground_truth": {"landmarks": {k: list(v) for k, v in lm.items()}}})
    panels = (landmarks_panel.create_panel(w), registration_panel.create_panel(w), planning_panel.create_panel(w))
    qapp.processEvents()
    return panels


def close_panels(w, qapp, panels) -> None:
    """Detach ``panels`` and remove every layer they left (the shared window is reused by the next test)."""
    for p in panels:
        p.detach()
        p.deleteLater()
    for name in list(w.case.layers):
        w.case.remove_layer(name)
    qapp.processEvents()
