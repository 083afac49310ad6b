"""The clearance's distance index (safety.NearestCritical) gives the values of the whole Euclidean
distance transform, exactly at voxel centres and to float32 rounding in between, without computing the
transform of the whole CT (26-29 s CPU once per mask on the demo head: ``misen bench kocher --critical``
and ``misen bench planning-clearance`` measure both ways)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy import ndimage

from misen_app.core.planning import safety
from misen_app.core.planning.trajectory import Trajectory
from misen_app.core.volume import Volume


@pytest.mark.parametrize("shape, spacing", [((30, 34, 38), (1.3, 0.9, 0.8)), ((1, 20, 22), (2.0, 1.0, 1.0)),
                                            ((24, 24, 24), (2.0, 0.5, 0.5))])
def test_the_index_is_the_distance_transform_at_voxels_and_between(shape, spacing):
    rng = np.random.default_rng(sum(shape))
    mask = rng.random(shape) < 0.003
    mask[0, 2:6, 3:5] = True                       # a blob on the CT's border
    mask[shape[0] // 2:, 10:14, 10:15] = True      # a solid block (interior voxels not in the tree)
    near = safety.NearestCritical(mask, spacing)
    full = ndimage.distance_transform_edt(~mask, sampling=spacing).astype(np.float32)
    kji = np.argwhere(np.ones(shape, bool))
    assert np.array_equal(near.at_voxels(kji), full.ravel())
    coords = rng.uniform(0, np.array(shape) - 1, (400, 3))
    ref = ndimage.map_coordinates(full, coords.T, order=1, mode="nearest")
    assert np.abs(near.interpolate(coords) - ref).max() < 1e-5
    again = pickle.loads(pickle.dumps(near))        # a worker process hands it over
    assert np.array_equal(again.at_voxels(kji[:50]), near.at_voxels(kji[:50]))


def test_clearance_from_the_index_is_the_clearance_from_the_map_inside_and_outside_the_grid():
    n = (20, 26, 30)
    vol = Volume.from_spacing(np.zeros(n, np.int16), (0.7, 0.8, 1.5))
    mask = np.zeros(n, bool)
    mask[8:12, 10:14, 5:25] = True
    crit = safety.CriticalStructures(vol, mask, name="vessel")
    old = safety.FullMapCriticalStructures(vol, mask, name="vessel")
    rng = np.random.default_rng(4)
    for _ in range(20):   # paths that leave the grid too (the gap to the grid is added to the bound)
        t = Trajectory("t", rng.uniform(-10, 40, 3), rng.uniform(-10, 40, 3))
        a, b = safety.clearance_profile(t, crit), safety.clearance_profile(t, old)
        assert abs(a.min_clearance_mm - b.min_clearance_mm) < 1e-5 and a.warnings == b.warnings
    empty = safety.CriticalStructures(vol, np.zeros(n, bool))
    assert np.isinf(safety.clearance_profile(Trajectory("t", [1, 1, 1], [5, 5, 5]), empty).min_clearance_mm)
    with pytest.raises(safety.SafetyError, match="does not match the mask"):
        crit.use_nearest(safety.NearestCritical(np.zeros((2, 2, 2), bool), (1, 1, 1)))


def test_the_critical_structures_jobs_hand_over_the_index_not_a_map():
    from misen_app.pipelines import planning_jobs

    n = (16, 18, 20)
    a = np.zeros(n, np.int16)
    labels = np.zeros(n, np.uint8)
    labels[5:9, 6:10, 4:16] = 11
    vol = Volume.from_spacing(a, (1.0, 1.0, 1.0))
    mask, name, _desc, near = planning_jobs.critical_from_labels_job(vol, labels, {0: "air", 11: "vessel"})
    assert isinstance(near, safety.NearestCritical) and near.shape == mask.shape == n and mask.sum() == 4 * 4 * 12
