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
