"""The FLE estimated from the FRE of four landmarks (the app's usual registration) is weak evidence: the
registration says how weak (before: no warning, and the TRE overlay at the 'estimated FLE' looked as sure
as one from many fiducials)."""

from __future__ import annotations

import numpy as np

from misen_app.core.registration.rigid import fle_estimate_range, register_points

CT = np.array([[-72.0, 0, -10], [72, 0, -10], [-15, -90, -5], [15, -90, -5]])


def test_the_95_percent_range_covers_the_true_fle_and_is_said():
    rng = np.random.default_rng(7)
    lo, hi = fle_estimate_range(4)
    assert 0.5 < lo < 0.7 and 2.0 < hi < 2.4
    fle, covered, trials = 2.0, 0, 600
    for _ in range(trials):
        r = register_points(CT, CT + rng.normal(0.0, fle / np.sqrt(3.0), CT.shape))
        covered += lo * r.fle_estimate_mm <= fle <= hi * r.fle_estimate_mm
    assert 0.92 <= covered / trials <= 0.98
    w = [x for x in r.warnings if "FLE estimated from the FRE of only 4 fiducials" in x]
    assert w and "6 degrees of freedom" in w[0] and "common to every fiducial" in w[0]
    many = np.vstack([CT, CT * 0.5 + [0, 0, 60], CT * 0.7 + [0, 20, 40]])
    assert not any("FLE estimated" in x for x in register_points(many, many + 0.1).warnings)
