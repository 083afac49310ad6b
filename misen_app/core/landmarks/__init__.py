"""Automatic localisation of the medial canthi and tragi in head CT (thesis Chapter 4).

One step per module: ``orientation`` (segmentation, Eq. 4.15), ``misen_app.core.surface`` (skin),
``curvature`` (Eq. 4.17), ``candidates`` (thresholds in mm^-1), ``clustering`` (DBSCAN, regions),
``skeleton`` (Cao et al. 2010), ``canthus`` and ``tragus`` (rules), ``pipeline`` (all together).
"""

from misen_app.core.landmarks.pipeline import (LANDMARK_NAMES, Landmark, LandmarkError, LandmarkResult,
                                               localize_landmarks)

__all__ = ["LANDMARK_NAMES", "Landmark", "LandmarkError", "LandmarkResult", "localize_landmarks"]
