"""The tragus apex is never taken behind the ear canal entrance (``tragus.pick_tragus``)."""

from __future__ import annotations

import numpy as np

from misen_app.core.landmarks.clustering import Cluster
from misen_app.core.landmarks.tragus import EarCanal, pick_tragus


def test_apex_not_behind_canal_entrance():
    # left ear, head frame = LPS (x lateral, y posterior). One candidate cluster runs from a 4 mm
    # tragus bump at y = 1 back to a taller ridge at y = 13, 5 mm behind the canal entrance at y = 8;
    # the C_gauss peak sits between them (y = 5), within reach of both.
    y, z = np.meshgrid(np.arange(-2.0, 14.01, 0.25), np.arange(-6.0, 6.01, 0.25), indexing="ij")
    y, z = y.ravel(), z.ravel()
    x = 70.0 + 4.0 * np.exp(-((y - 1.0) ** 2 + z ** 2) / 8.0) + 7.0 * np.exp(-((y - 13.0) ** 2) / 4.5)
    pts = np.stack([x, y, z], axis=1)
    gauss = np.exp(-((y - 5.0) ** 2 + z ** 2) / 2.0)
    ids = np.arange(pts.shape[0])
    c = Cluster(ids, pts.mean(axis=0), pts.mean(axis=0), "left_ear", ids.size, 10.0)
    canal = EarCanal("left", True, np.array([60.0, 8.0, 0.0]), np.array([40.0, 8.0, 0.0]), 20.0, 100.0, 0,
                     "ear canal found")
    pick = pick_tragus(pts, gauss, [c], canal, lambda p: np.asarray(p, float), np.array([1.0, 0.0, 0.0]))
    assert pick.found
    np.testing.assert_allclose(pick.position_lps, [74.0, 1.0, 0.0], atol=0.3)
