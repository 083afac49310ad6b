"""Kocher and haematoma presets on a synthetic head with known geometry, and on the head phantom.

The synthetic head (built here, 1.5 mm voxels): an ellipsoidal scalp (40 HU), a 6 mm skull (1200 HU),
brain (35 HU), two lateral ventricles (5 HU) joined to a midline third ventricle through two small
foramina (the truth for the foramen of Monro), a vessel, a haematoma (65 HU). Kocher truth for the
face without a nose: the nasion falls back to the canthi's height on the midline, and the walks along
the ellipse cross-sections are integrated numerically here.
"""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.planning import presets
from misen_app.core.planning.safety import CriticalStructures, clearance_profile
from misen_app.core.planning.trajectory import Trajectory
from misen_app.core.volume import Volume

R_HEAD = np.array([72.0, 92.0, 88.0])  # lateral, AP, SI semi-axes of the skin (mm)
CENTRE = np.array([0.0, 0.0, 0.0])
C_S = -5.0  # canthi height relative to the centre (superior)
FORAMEN = {"left": np.array([4.0, -8.0, 6.0]), "right": np.array([-4.0, -8.0, 6.0])}
VESSEL_X = 20.0


def _ell(p, c, r):
    return np.sqrt((((p - c) / r) ** 2).sum(-1))


def build_head(spacing=1.5, yaw_deg=0.0):
    n = np.array([int(2 * 100 / spacing) + 1] * 3)
    origin = -100.0 * np.ones(3)
    ii, jj, kk = np.meshgrid(*(np.arange(m) for m in n), indexing="ij")
    p = np.stack([ii, jj, kk], -1) * spacing + origin  # LPS (x, y, z); anterior = -y
    t = np.radians(yaw_deg)
    rot = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    q = p @ rot  # head coordinates: q = R^T p
    hu = np.full(p.shape[:3], -1000.0, np.float32)
    e = _ell(q, CENTRE, R_HEAD)
    hu[e <= 1] = 40.0
    skull_out = _ell(q, CENTRE, R_HEAD - 5)
    skull_in = _ell(q, CENTRE, R_HEAD - 11)
    hu[skull_out <= 1] = 1200.0
    hu[skull_in <= 1] = 35.0
    hu[(q[..., 2] < -40) & (e <= 1) & (skull_out > 1)] = 40.0
    for s in (1, -1):
        hu[_ell(q, np.array([s * 11.0, 3.0, 14.0]), np.array([8.0, 28.0, 9.0])) <= 1] = 5.0
        # the interventricular foramen: a 2.5 mm radius channel from the third ventricle up to the
        # lateral ventricle; its midpoint is the truth
        a, b = np.array([0.0, -8.0, 2.0]), np.array([s * 8.0, -8.0, 10.0])
        ab = b - a
        t = np.clip(((q - a) @ ab) / (ab @ ab), 0, 1)
        hu[np.linalg.norm(q - (a + t[..., None] * ab), axis=-1) <= 2.5] = 5.0
    hu[_ell(q, np.array([0.0, -4.0, -2.0]), np.array([2.2, 10.0, 8.0])) <= 1] = 5.0
    vessel = (np.hypot(q[..., 0] - VESSEL_X, q[..., 2] - 30.0) <= 2.0) & (skull_in <= 1)
    hu[vessel] = 180.0
    haem = _ell(q, np.array([-40.0, 20.0, 25.0]), np.array([10.0, 14.0, 10.0])) <= 1
    hu[haem] = 65.0
    arr = np.ascontiguousarray(np.transpose(hu, (2, 1, 0)))
    vol = Volume.from_spacing(arr, (spacing,) * 3, origin)
    lm_head = {"right_tragus": [-R_HEAD[0], 0.0, C_S - 5.0], "left_tragus": [R_HEAD[0], 0.0, C_S - 5.0],
               "right_medial_canthus": [-15.0, -R_HEAD[1] * np.sqrt(1 - (15 / R_HEAD[0]) ** 2 - (C_S / R_HEAD[2]) ** 2), C_S],
               "left_medial_canthus": [15.0, -R_HEAD[1] * np.sqrt(1 - (15 / R_HEAD[0]) ** 2 - (C_S / R_HEAD[2]) ** 2), C_S]}
    lm = {k: rot @ np.array(v) for k, v in lm_head.items()}
    truth = {"foramen_left": rot @ FORAMEN["left"], "foramen_right": rot @ FORAMEN["right"], "rot": rot,
             "vessel": np.transpose(vessel, (2, 1, 0)), "haematoma_centroid": rot @ np.array([-40.0, 20.0, 25.0])}
    return vol, lm, truth


def nasion_truth(rot):
    """The nasion used for the synthetic head (no nose): the midline skin point at the canthi's height."""
    t0 = np.arcsin(C_S / R_HEAD[2])
    return rot @ np.array([0.0, -R_HEAD[1] * np.cos(t0), C_S])


def _ellipse_walk(a_ax, b_ax, t0, dist, sign=1):
    """Point on the ellipse (a cos t, b sin t) after arc length ``dist`` from angle t0."""
    t = np.linspace(t0, t0 + sign * np.pi, 20001)
    pts = np.stack([a_ax * np.cos(t), b_ax * np.sin(t)], 1)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts[np.searchsorted(s, dist)]


def kocher_truth(side, rot):
    """Nasion at the canthi height on the midline ellipse (AP 92, SI 88), 110 mm over the top, then 30 mm
    lateral along the ellipsoid's cross-section by the coronal plane through that point (head frame
    pitched by the landmarks' 3 deg is ignored here: < 1 mm at 30 mm)."""
    ay, az = R_HEAD[1], R_HEAD[2]
    t0 = np.arcsin(C_S / az)  # angle of (y=-ay cos t, z=az sin t)
    yz = _ellipse_walk(ay, az, t0, 110.0)  # (anterior coordinate, superior)
    mid = np.array([0.0, -yz[0], yz[1]])
    # Lateral walk: in the coronal plane through the midline point (rays from 60 mm below it).
    c = mid - np.array([0.0, 0.0, 60.0])
    u = np.array([0.0, 0.0, 1.0])
    lat = np.array([1.0 if side == "left" else -1.0, 0, 0])
    phi = np.radians(np.linspace(0, 70, 70001))
    dirs = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * lat
    # Ray-ellipsoid intersection from c.
    A = ((dirs / R_HEAD) ** 2).sum(1)
    B = 2 * ((dirs * c) / R_HEAD ** 2).sum(1)
    C = ((c / R_HEAD) ** 2).sum() - 1
    r = (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)
    pts = c + dirs * r[:, None]
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return rot @ pts[np.searchsorted(s, 30.0)], rot @ mid


@pytest.fixture(scope="module")
def head():
    return build_head(yaw_deg=12.0)


def test_head_frame_axes(head):
    vol, lm, truth = head
    f = presets.head_frame_from_landmarks(lm)
    np.testing.assert_allclose(f.left, truth["rot"] @ [1, 0, 0], atol=1e-9)
    # anterior: tragi midpoint -> canthi midpoint (here 5 mm higher over ~91 mm: tilted up ~3.1 deg),
    # tilted down by the canthomeatal angle (15 deg)
    tilt = np.degrees(np.arccos(f.anterior @ (truth["rot"] @ [0, -1, 0])))
    assert tilt == pytest.approx(presets.CANTHOMEATAL_PITCH_DEG - np.degrees(np.arctan2(5.0, 90.7)), abs=0.2)
    assert f.anterior[2] < 0  # points slightly downward
    np.testing.assert_allclose(f.superior, np.cross(f.left, -f.anterior), atol=1e-12)
    assert abs(f.anterior @ f.left) < 1e-12


def test_head_frame_rejects_missing_landmark(head):
    _, lm, _ = head
    bad = dict(lm)
    del bad["left_tragus"]
    with pytest.raises(presets.PresetError, match="left_tragus"):
        presets.head_frame_from_landmarks(bad)


@pytest.mark.parametrize("side", ["left", "right"])
def test_kocher_on_synthetic_head(head, side):
    vol, lm, truth = head
    prop = presets.propose_kocher(vol, lm, side=side, nasion_lps=nasion_truth(truth["rot"]))
    entry_true, mid_true = kocher_truth(side, truth["rot"])
    assert np.linalg.norm(prop.midline_point_lps - mid_true) < 2.5
    assert np.linalg.norm(prop.entry_lps - entry_true) < 3.0
    assert np.linalg.norm(prop.target_lps - truth[f"foramen_{side}"]) < 2.0
    assert prop.evidence["nasion_method"] == "nasion given by the user"
    assert prop.trajectory.kind == "kocher"
    lateral = prop.evidence["entry_lateral_mm"]
    assert (lateral > 20) == (side == "left") and abs(lateral) == pytest.approx(29.0, abs=3.0)


def test_nasion_is_the_deepest_point_of_the_profile():
    lm = {"right_tragus": [-70, 0, 0], "left_tragus": [70, 0, 0], "right_medial_canthus": [-15, -80, 0],
          "left_medial_canthus": [15, -80, 0]}
    frame = presets.head_frame_from_landmarks(lm, pitch_deg=0.0)
    sup = np.linspace(-40, 80, 600)
    # forehead and nose bulge forward; the concavity (4 mm deep) lies 12 mm above the canthi
    ant = 95.0 - 4.0 * np.exp(-((sup - 12.0) / 7.0) ** 2) + 0.002 * (sup - 12.0) ** 2
    pts = np.stack([np.zeros_like(sup), -ant, sup], 1)
    prof = presets.MidlineProfile(np.zeros(3), np.zeros(len(sup)), pts)
    nas = presets.estimate_nasion(prof, frame)
    assert nas.nasion_lps[2] == pytest.approx(12.0, abs=0.5) and not nas.warnings
    flat = np.stack([np.zeros_like(sup), -np.full_like(sup, 95.0) + 0.01 * sup, sup], 1)
    nas2 = presets.estimate_nasion(presets.MidlineProfile(np.zeros(3), np.zeros(len(sup)), flat), frame)
    assert nas2.warnings and "shallow" in nas2.warnings[0]


def test_kocher_rejects_lateral_out_of_range(head):
    vol, lm, _ = head
    with pytest.raises(presets.PresetError, match="20-40"):
        presets.propose_kocher(vol, lm, lateral_mm=50.0)


def test_vessel_crossing_is_flagged(head):
    vol, lm, truth = head
    crit = CriticalStructures(vol, truth["vessel"], name="vessel")
    r = truth["rot"]
    through = Trajectory("through", r @ [VESSEL_X, -20.0, 80.0], r @ [VESSEL_X, -20.0, 10.0])
    beside = Trajectory("beside", r @ [VESSEL_X + 10.0, -20.0, 80.0], r @ [VESSEL_X + 10.0, -20.0, 10.0])
    p1 = clearance_profile(through, crit)
    p2 = clearance_profile(beside, crit)
    assert p1.min_clearance_mm < 0 and p1.warnings and "passes through" in p1.warnings[0]
    # beside: axis 10 mm from the vessel axis, vessel radius 2, instrument radius 1.5 -> ~6.5 mm
    assert p2.min_clearance_mm == pytest.approx(6.5, abs=1.0) and not p2.warnings


def test_haematoma_preset(head):
    vol, lm, truth = head
    crit = CriticalStructures(vol, truth["vessel"], name="vessel")
    prop = presets.propose_haematoma(vol, truth["haematoma_centroid"], critical=crit, landmarks=lm)
    assert np.linalg.norm(prop.centroid_lps - truth["haematoma_centroid"]) < 1.5
    assert prop.volume_ml == pytest.approx(4 / 3 * np.pi * 10 * 14 * 10 / 1000, rel=0.25)
    assert prop.min_clearance_mm >= 3.0
    # nearest skin from the centroid (-40, 20, 25) in head coordinates is lateral right
    e_head = truth["rot"].T @ prop.entry_lps
    assert e_head[0] < -55
    assert 15 < prop.trajectory.length_mm < 45


def test_haematoma_seed_outside_blood_is_refused(head):
    vol, _, truth = head
    with pytest.raises(presets.PresetError, match="seed"):
        presets.segment_haematoma(vol, truth["rot"] @ [30.0, 40.0, -20.0])
