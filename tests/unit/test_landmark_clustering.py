"""``clustering.dbscan_labels``: scikit-learn's DBSCAN labels (numbering and border points too)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.clustering import dbscan_labels


def test_known_clusters_noise_and_border():
    # two 3x3 grids 1 mm apart inside each, 10 mm apart; one far point (noise); a point at 1.2 mm from
    # a corner of the first grid only (border: not core, joins that cluster)
    g = np.array([[x, y, 0.0] for x in range(3) for y in range(3)], float)
    pts = np.vstack([g + [10.0, 0, 0], g, [[50.0, 50.0, 50.0]], [[-1.2, 0.0, 0.0]]])
    lab = dbscan_labels(pts, eps=1.5, min_samples=4)
    assert list(lab[:9]) == [0] * 9 and list(lab[9:18]) == [1] * 9     # numbered by lowest core index
    assert lab[18] == -1 and lab[19] == 1
    assert (dbscan_labels(np.zeros((0, 3)), 1.0, 3) == np.zeros(0)).all()
    assert (dbscan_labels(pts, eps=0.1, min_samples=2) == -1).all()


def test_identical_to_sklearn_on_random_clouds():
    cluster = pytest.importorskip("sklearn.cluster")
    rng = np.random.default_rng(7)
    for _ in range(12):
        n = int(rng.integers(2, 1500))
        pts = rng.uniform(0, 40, (n, 3)) * np.array([1.0, 1.0, rng.uniform(0.05, 1.0)])
        eps, ms = float(rng.uniform(0.5, 3.0)), int(rng.integers(1, 15))
        ref = cluster.DBSCAN(eps=eps, min_samples=ms).fit(pts).labels_
        np.testing.assert_array_equal(dbscan_labels(pts, eps, ms), ref)
