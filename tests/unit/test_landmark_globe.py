"""Issue 9 section 4: the eyeball in the CT and the nasal end of the palpebral fissure on it."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.globe import find_globe, fissure_end, globe_coordinates
from misen_app.core.landmarks.pipeline import _Frame
from misen_app.core.volume import Volume

head = pytest.importorskip("misen_app.phantoms.head")


@pytest.fixture(scope="module")
def phantom():
    p = head.HeadPhantomParams(seed=21, spacing_mm=1.0, rows=200, columns=200, noise_hu=10.0, eyes="open",
                               yaw_deg=12.0, pitch_deg=-8.0, roll_deg=5.0, scan_range=(-20.0, 55.0), varied=True,
                               asymmetry_mm=2.0, vessels=False)
    return head.generate_head_phantom(p)


def test_globe_centre_and_fissure_end(phantom):
    h2l = phantom.head_to_lps
    frame = _Frame(h2l[:3, :3], h2l[:3, 3])
    for side, sx in (("left", 1.0), ("right", -1.0)):
        geo = phantom.model.geo[side]
        truth_c = h2l[:3, :3] @ (np.array(geo.eye_c) * [sx, 1.0, 1.0]) + h2l[:3, 3]
        g = find_globe(phantom.volume, frame, side)
        assert g.found, g.reason
        assert np.linalg.norm(g.centre_lps - truth_c) < 0.7
        fe = fissure_end(phantom.volume, g, frame, side, -450.0)
        assert fe.found, fe.reason
        truth = np.asarray(phantom.ground_truth["landmarks"][f"{side}_medial_canthus"])
        assert np.linalg.norm(fe.position_lps - truth) < 2.5, (side, np.linalg.norm(fe.position_lps - truth))
        dr, el, az = globe_coordinates(truth[None], g, frame, side)[0]
        assert 45 < az < 80 and abs(el) < 15          # the commissure's place on the globe


def test_no_eyeball_in_a_ball_of_soft_tissue():
    n, sp = 90, 2.0
    g = (np.arange(n) - (n - 1) / 2) * sp
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    arr = np.where((x / 75) ** 2 + (y / 95) ** 2 + (z / 80) ** 2 < 1.0, 40.0, -1000.0).astype(np.float32)
    vol = Volume.from_spacing(arr, (sp, sp, sp), origin_lps=(g[0], g[0], g[0]))
    res = find_globe(vol, _Frame(np.eye(3), np.zeros(3)), "left")
    assert not res.found and "no eyeball" in res.reason
