"""The clearance of a trajectory while its entry or target is dragged: the critical structures' mask is
not hashed again at every query (the hash of a 512 x 512 x 425 mask took ~25 ms of each drag refresh; the
distance index, safety.NearestCritical, needs no hash at all); the figures are those of a fresh lookup."""

from __future__ import annotations

import numpy as np

from misen_app.core.planning import safety
from misen_app.core.planning.trajectory import Trajectory
from misen_app.core.volume import Volume


def test_clearance_queries_never_hash_the_mask_and_match_a_fresh_lookup(monkeypatch):
    n = 48
    mask = np.zeros((n, n, n), bool)
    mask[20:24, 10:40, 30:33] = True  # a vessel-like bar
    vol = Volume.from_spacing(np.zeros((n, n, n), np.int16), (0.8, 0.9, 1.1))
    calls = []
    key = safety._edt_key
    monkeypatch.setattr(safety, "_edt_key", lambda *a: calls.append(1) or key(*a))
    safety._EDT_CACHE.clear()
    crit = safety.CriticalStructures(vol, mask)
    rng = np.random.default_rng(3)
    trajs = [Trajectory(f"t{i}", rng.uniform(0, 40, 3), rng.uniform(0, 40, 3)) for i in range(12)]
    mins = [safety.clearance_profile(t, crit).min_clearance_mm for t in trajs]
    assert calls == []
    for t, m in zip(trajs, mins):  # the same figure as a new CriticalStructures (a new lookup) gives
        assert m == safety.clearance_profile(t, safety.CriticalStructures(vol, mask.copy())).min_clearance_mm
    # a known answer: a point 5 mm above the bar's top face along z (k), instrument radius 1.5 mm
    top_z = 23 * 1.1  # k = 23 is the top row of the bar (mask is indexed k, j, i)
    t = Trajectory("above", [30 * 0.8, 22 * 0.9, top_z + 5.0], [30 * 0.8, 22 * 0.9, top_z + 9.0])
    assert abs(safety.clearance_profile(t, crit).min_clearance_mm - (5.0 - 0.5 * 0.8 - 1.5)) < 1e-5
    # replacing the mask is seen; an empty mask gives infinite clearance
    crit.mask = np.zeros_like(mask)
    assert np.isinf(safety.clearance_profile(trajs[0], crit).min_clearance_mm)
