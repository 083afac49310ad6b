"""The tragus apex along z (issue 9, session 4): known geometry, every answer computed from it.

Bench seeds 36, 1063, 1073, 1076 and 1091 put a tragus 3.4-5 mm off along z, unflagged: one side's weak
pick sent both sides to the 0.02 mm^-2 curvature retry, whose cluster had shrunk to the tragus's lower
flank, and the apex was taken on that cluster's upper edge. Here: a cluster on the flank must still give
the bump's top (``tragus.climb_apex``); a z-smeared tragus with a flat top must be placed at the centre
of its plateau and flagged (``tragus.apex_profile``); a retry for one side must not move the other
(``pipeline._choose_tragi``). The phantom's motion blur itself (sd <= 1.3 mm along z) barely changes the
tragus's shape: the bench's z errors came from the retry, not from the blur.
"""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.clustering import Cluster
from misen_app.core.landmarks.synthetic import rotation_matrix
from misen_app.core.landmarks.tragus import EarCanal, TragusPick, pick_tragus

POSES = [dict(), dict(yaw_deg=20.0, pitch_deg=6.0, roll_deg=12.0), dict(yaw_deg=-25.0, pitch_deg=-10.0, roll_deg=-14.0)]
TOP_H = np.array([74.0, -6.0, 0.0])      # the tragus top in the head frame (x lateral, y posterior, z superior)


def _patch(rot, height, step=0.5):
    """Left-ear skin patch x = 70 + height(y, z) (head frame), mapped to LPS by ``rot``."""
    y, z = np.meshgrid(np.arange(-24.0, 16.01, step), np.arange(-20.0, 14.01, step), indexing="ij")
    y, z = y.ravel(), z.ravel()
    ph = np.stack([70.0 + height(y, z), y, z], axis=1)
    return ph @ rot.T, ph


def _canal(rot):
    return EarCanal("left", True, rot @ np.array([66.0, 0.0, 0.0]), rot @ np.array([45.0, 0.0, 0.0]), 20.0, 800.0,
                    0, "ear canal found", axis_lps=rot[:, 0].copy(), axis_source="canal")


def _pick(rot, pts, ph, members):
    ids = np.flatnonzero(members)
    gauss = np.zeros(len(pts))
    gauss[ids] = 0.03 - 0.001 * np.abs(ph[ids, 2] - ph[ids, 2].min())     # C_gauss peak at the flank's bottom
    c = Cluster(ids, pts[ids].mean(axis=0), ph[ids].mean(axis=0), "left_ear", ids.size, 10.0)
    return pick_tragus(pts, gauss, [c], _canal(rot), lambda p: np.asarray(p, float) @ rot, rot[:, 0],
                       mean=np.ones(len(pts)))


@pytest.mark.parametrize("pose", POSES)
def test_cluster_on_the_lower_flank_still_gives_the_top(pose):
    """An ellipsoid-like tragus (4 mm high, sd 2.5 mm front-back, 3.5 mm up-down) whose convex-peak cluster
    covers only its lower flank (z < -2.5 mm, as at the 0.02 mm^-2 retry): the apex is the top, within
    0.5 mm (the cluster's own most lateral point lies 2.5 mm below it; the old pick sat there)."""
    rot = rotation_matrix(**pose)
    pts, ph = _patch(rot, lambda y, z: 4.0 * np.exp(-(y + 6.0) ** 2 / 12.5 - z ** 2 / 24.5))
    members = (ph[:, 0] > 71.0) & (ph[:, 2] < -2.5)
    assert np.min(np.abs(ph[members, 2])) >= 2.5         # the top is not in the cluster
    pick = _pick(rot, pts, ph, members)
    assert pick.found and not pick.weak, pick
    err = np.linalg.norm(pick.position_lps @ rot - TOP_H)
    assert err < 0.5, (pick.position_lps @ rot, err)
    assert pick.climb_mm > 1.5 and pick.drop_sup_mm > 0.3     # moved up off the cluster; a defined apex


@pytest.mark.parametrize("pose", POSES[:2])
def test_z_smeared_tragus_is_placed_at_its_plateau_centre_and_flagged(pose):
    """A tragus smeared along z: its top is flat (within 0.01 mm) from z = -6 to +6 mm, the cluster again on
    the lower flank. Its most lateral point is the whole plateau: the apex goes to the plateau's centre
    (within 2.5 mm of z = 0, not to its lower end at -6) and is flagged with the reason."""
    rot = rotation_matrix(**pose)

    def height(y, z):
        over = np.maximum(np.abs(z) - 6.0, 0.0)
        return 4.0 * np.exp(-(y + 6.0) ** 2 / 12.5 - over ** 2 / 8.0)

    pts, ph = _patch(rot, height)
    pick = _pick(rot, pts, ph, (ph[:, 0] > 71.0) & (ph[:, 2] < -6.5))
    assert pick.found
    assert np.linalg.norm(pick.position_lps @ rot - TOP_H) < 2.5, pick.position_lps @ rot
    assert "apex ill-defined" in pick.weak and "above/below" in pick.weak, pick.weak
    assert pick.drop_sup_mm < 0.1


def _tp(pos, weak=""):
    return TragusPick(True, np.asarray(pos, float), 0, 50, 0.03, 8.0, "convex-peak cluster on the flap", weak)


def test_a_retry_for_one_side_keeps_the_other_sides_pick():
    """Attempt 0: right strong at its apex, left weak; attempt 2 (higher threshold): left strong, right
    moved 4 mm down its flank. The right tragus stays attempt 0's, the left comes from attempt 2."""
    from misen_app.core.landmarks.pipeline import _choose_tragi, _Frame

    frame = _Frame(np.eye(3), np.zeros(3))
    canals = {s: _canal(np.eye(3)) for s in ("right", "left")}
    r0, l0 = _tp([-70.0, 0.0, 0.0]), _tp([70.0, 0.0, 3.5], weak="the canal's axis and the inter-canal line disagree")
    r2, l2 = _tp([-70.0, 0.0, -4.0]), _tp([70.0, 0.0, 0.0])
    history = [(0, 0.012, {"right": r0, "left": l0}), (1, 0.006, {"right": r0, "left": l0}),
               (2, 0.02, {"right": r2, "left": l2})]
    picks, tries, ok, checks = _choose_tragi(history, canals, frame)
    assert ok and picks["right"] is r0 and picks["left"] is l2
    assert tries == {"right": (0, 0.012), "left": (2, 0.02)}
    assert checks["intertragal_mm"] == pytest.approx(140.0)
    # a pair that fails the bitragal check falls back to the best single attempt
    far = _tp([100.0, 0.0, 0.0])
    picks, tries, ok, _ = _choose_tragi([(0, 0.012, {"right": r0, "left": far})], canals, frame)
    assert not ok and picks["left"] is far
