"""The Kocher preset's foramen search stops its Dijkstra searches early (``geodesic="bounded"``, the default)
and must give the answer of the exhaustive search it replaced (``geodesic="exhaustive"``), to the bit.

1. The bounded geodesic against skimage's exhaustive one on random masks: the same distance (exactly)
   wherever the exhaustive one is within the cap, ``inf`` only beyond it, the goals' nearest distances
   exact; handing skimage only the border voxels of the start set changes no distance.
2. ``estimate_foramen_of_monro`` on synthetic ventricles with a known foramen (two lateral ventricles,
   a midline third ventricle, a channel between them whose midpoint is the truth): bounded == exhaustive
   (same point, same method) and both at the truth, for oblique heads, anisotropic voxels, a channel cut
   by a tissue gap (the path crosses tissue at 10x cost), one-sided and no-third-ventricle fallbacks.
The demo head (425 x 512 x 512) is compared by ``misen bench kocher`` (both searches, same run).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from misen_app.core.planning import presets
from misen_app.core.volume import Volume

# --- 1. the bounded Dijkstra itself -------------------------------------------------------------


def _blobs(rng, shape, n, r):
    kk, jj, ii = np.indices(shape)
    m = np.zeros(shape, bool)
    for _ in range(n):
        c = rng.uniform(0, shape)
        m |= ((kk - c[0]) ** 2 + (jj - c[1]) ** 2 + (ii - c[2]) ** 2) <= rng.uniform(1.5, r) ** 2
    return m


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_bounded_distances_equal_exhaustive_within_the_cap(seed):
    rng = np.random.default_rng(seed)
    shape = (22, 26, 24)
    sp = tuple(rng.choice([0.5, 0.7, 1.0], 3))
    mask = _blobs(rng, shape, 12, 5.0)
    starts = _blobs(rng, shape, 2, 3.0) & mask
    if not starts.any():
        starts[tuple(np.argwhere(mask)[0])] = True
    goal_a, goal_b = _blobs(rng, shape, 1, 3.0) & ~starts, _blobs(rng, shape, 1, 3.0) & ~starts
    full = presets._geodesic_mm(mask, np.argwhere(starts), sp)
    bg = presets._BoundedGeodesic(mask, sp)
    slack = 1.3
    d, found = bg.distances(starts, goals={"a": goal_a, "b": goal_b}, slack=slack)
    for name, g in (("a", goal_a), ("b", goal_b)):
        if g.any():
            assert found[name] == float(full[g].min())
    cap = max(found.values()) + slack if found else math.inf
    within = full <= cap
    assert np.array_equal(d[within], full[within])  # bit for bit
    assert np.all(d[np.isfinite(d)] == full[np.isfinite(d)])  # nothing finite is wrong
    assert np.isinf(d[full > cap + 20.0]).all()  # and it did stop
    assert (np.isfinite(d).sum() < d.size) or cap >= full.max()
    # a cap given directly, and the object reused for a second search
    d2, _ = bg.distances(goal_a if goal_a.any() else starts, cap=4.0)
    full2 = presets._geodesic_mm(mask, np.argwhere(goal_a if goal_a.any() else starts), sp)
    assert np.array_equal(d2[full2 <= 4.0], full2[full2 <= 4.0])
    assert np.isinf(d2[full2 > 4.0 + 10.0 * max(sp) * 2]).all()
    # the first result was copied out of skimage's buffer before the second search
    assert np.array_equal(d[within], full[within])


def test_border_starts_give_the_distances_of_all_starts():
    rng = np.random.default_rng(7)
    shape = (20, 20, 20)
    mask = _blobs(rng, shape, 10, 6.0)
    starts = np.zeros(shape, bool)
    starts[4:13, 5:14, 3:12] = True  # a solid block: most of it is inner
    starts &= mask
    full = presets._geodesic_mm(mask, np.argwhere(starts), (0.6, 0.6, 1.1))
    d, _ = presets._BoundedGeodesic(mask, (0.6, 0.6, 1.1)).distances(starts)
    assert np.array_equal(d, full)


# --- 2. the foramen search on synthetic ventricles with a known answer ----------------------------

def _ventricles(spacing=(0.6, 0.6, 0.6), yaw_deg=0.0, gap_mm=0.0, sides=("left", "right"), third=True,
                channels=True):
    """(volume, head frame, ventricle mask, truth {side: foramen}), built in head coordinates q = R^T p:
    a third ventricle (|x| <= 2 mm, the midline set is |x| < 1.5), per side a spherical lateral ventricle
    (radius 6 at x = +-12: its core, >= 3 mm inside the wall, is the ball of radius 3) and a straight
    channel (radius 1.6) along x at y = -8, z = 8 between them. The shortest CSF path runs along the
    channel's axis from x = 1.5 to x = 9, so its middle -- the foramen -- is at x = +-5.25."""
    origin = np.array([-25.0, -22.0, -8.0])
    n = np.ceil(np.array([50.0, 34.0, 26.0]) / np.asarray(spacing)).astype(int)
    ii, jj, kk = np.meshgrid(*(np.arange(m) for m in n), indexing="ij")
    p = np.stack([ii, jj, kk], -1) * np.asarray(spacing) + origin
    t = math.radians(yaw_deg)
    rot = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    q = p @ rot
    m = np.zeros(p.shape[:3], bool)
    truth = {}
    for side in sides:
        s = 1.0 if side == "left" else -1.0
        m |= np.linalg.norm(q - [s * 12.0, -8.0, 8.0], axis=-1) <= 6.0
        chan = (np.hypot(q[..., 1] + 8.0, q[..., 2] - 8.0) <= 1.6) & (s * q[..., 0] >= 0) & (s * q[..., 0] <= 12)
        if gap_mm > 0:  # partial volume cuts the channel half way: tissue across it
            chan &= np.abs(s * q[..., 0] - 5.25) > gap_mm / 2
        if channels:
            m |= chan
        truth[side] = rot @ np.array([s * 5.25, -8.0, 8.0])
    if third:
        m |= (np.abs(q[..., 0]) <= 2.0) & (np.abs(q[..., 1] + 4.0) <= 9.0) & (np.abs(q[..., 2] - 3.0) <= 6.0)
    vol = Volume.from_spacing(np.zeros(tuple(n[::-1]), np.int16), spacing, origin)
    mask = np.ascontiguousarray(np.transpose(m, (2, 1, 0)))
    left, anterior = rot @ [1.0, 0, 0], rot @ [0, -1.0, 0]
    frame = presets.HeadFrame(left, anterior, np.cross(left, -anterior), rot @ [0, 0, -30.0],
                              rot @ [0, -60.0, -25.0], np.zeros(3))
    return vol, frame, mask, truth


# case: (geometry, tolerance to the truth in mm: a voxel or so; two across a tissue gap cut on an oblique grid)
CASES = {"straight": ({}, 1.0), "yaw 17 deg": (dict(yaw_deg=17.0), 1.0),
         "anisotropic 0.5x0.5x1.0": (dict(spacing=(0.5, 0.5, 1.0)), 1.0),
         "channel cut by 1.2 mm of tissue": (dict(gap_mm=1.2, yaw_deg=-9.0), 1.5)}


@pytest.mark.parametrize("case", list(CASES))
def test_foramen_bounded_equals_exhaustive_and_truth(case):
    geometry, tol = CASES[case]
    vol, frame, mask, truth = _ventricles(**geometry)
    fast = presets.estimate_foramen_of_monro(vol, frame, mask)
    slow = presets.estimate_foramen_of_monro(vol, frame, mask, geodesic="exhaustive")
    for side in ("left", "right"):
        assert np.array_equal(fast.foramen_lps[side], slow.foramen_lps[side]), side
        assert fast.method[side] == slow.method[side]
        assert "shortest CSF path" in fast.method[side]
        err = np.linalg.norm(fast.foramen_lps[side] - truth[side])
        assert err < tol, f"{case} {side}: {err:.2f} mm from the channel's midpoint"
    assert fast.warnings == slow.warnings and fast.ventricle_volume_ml == slow.ventricle_volume_ml


def _both(vol, frame, mask):
    out = []
    for mode in presets.GEODESIC_MODES:
        try:
            out.append(presets.estimate_foramen_of_monro(vol, frame, mask, geodesic=mode))
        except presets.PresetError as exc:
            out.append(str(exc))
    return out


def test_foramen_fallbacks_are_the_same_too():
    # one lateral ventricle only: the left by the shortest path, the right by the fallback, alike
    fast, slow = _both(*_ventricles(sides=("left",))[:3])
    assert "shortest CSF path" in fast.method["left"] and "no third ventricle seen" in fast.method["right"]
    assert fast.warnings == slow.warnings and len(fast.warnings) == 1
    for side in ("left", "right"):
        assert np.array_equal(fast.foramen_lps[side], slow.foramen_lps[side])
    # slit ventricles, no third ventricle and no channel: the anterior-third fallback on both sides
    fast, slow = _both(*_ventricles(third=False, channels=False)[:3])
    assert fast.warnings == slow.warnings and len(fast.warnings) == 2
    for side in ("left", "right"):
        assert np.array_equal(fast.foramen_lps[side], slow.foramen_lps[side])
        assert "no third ventricle seen" in fast.method[side]
    vol, frame, mask, _ = _ventricles()
    with pytest.raises(ValueError, match="geodesic"):
        presets.estimate_foramen_of_monro(vol, frame, mask, geodesic="fast")


def test_foramen_search_reports_progress_and_honours_cancel():
    from misen_app.pipelines.progress import CancelToken, Cancelled

    vol, frame, mask, _ = _ventricles()
    seen = []
    presets.estimate_foramen_of_monro(vol, frame, mask, progress=lambda f, m="": seen.append((f, m)))
    assert [f for f, _ in seen] == sorted(f for f, _ in seen) and seen[-1][0] >= 0.8
    assert any("left foramen" in m for _, m in seen) and any("right foramen" in m for _, m in seen)
    token = CancelToken()

    def cancel_at_the_left_path(f, m=""):
        if "left foramen" in m:
            token.cancel()

    with pytest.raises(Cancelled):  # checked between the searches, not only before and after the step
        presets.estimate_foramen_of_monro(vol, frame, mask, progress=cancel_at_the_left_path, cancel=token)
