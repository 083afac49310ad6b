"""Intraoperative visual inspection of the burr-hole surgical actions (thesis Chapters 5-6), no Qt.

- :mod:`.incision`: before/after differencing, the complete-incision-line detector (six 13-px profiles,
  Eq. 6.3 specular clamp, cubic smoothing spline, max second derivative > 0.015, LSQ-line residual),
  directional-lighting edge fusion;
- :mod:`.retraction`: CIELAB k-means seeded by 3D-histogram hill climbing, retractor recognition by the
  nearest mean colour (Table 6), edge map, distance transform, largest inscribed circle, image scale from
  the retractor prong spacing;
- :mod:`.burrhole`: Hough circle with the edge-pixel/perimeter ratio, colour/texture features, naive
  Bayes/LDA/QDA, leave-one-out tables, the zero-false-positive operating threshold, versioned model files;
- :mod:`.dataset`: the labelled image-set format (folder + ``labels.csv``);
- :mod:`.evaluate`: per-action evaluation, per difficulty level, and the demo on a fresh generated set;
- :mod:`.verdict`: :class:`Verdict`, the result of one inspection with the camera/frame it came from.

The synthetic images used to test and tune all of this come from :mod:`misen_app.phantoms.surgical_images`,
which this package never imports (the generator stays independent of the classifiers).
"""

from misen_app.core.inspection.verdict import Verdict

__all__ = ["Verdict"]
