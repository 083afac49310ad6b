"""Issue 9: medial canthi behind swollen lids and folds. A swollen closed eye (the lids cover the whole
globe) has its commissure on the lids, at the end of their groove: placed unflagged at the swollen cap;
a partly open swollen eye shows its globe and stays flagged when the end lies off it (a slit)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.globe import find_globe, fissure_end
from misen_app.core.landmarks.pipeline import _Frame

head = pytest.importorskip("misen_app.phantoms.head")


def _phantom(seed, eyes, scan_range=(-20.0, 55.0)):
    p = head.HeadPhantomParams(seed=seed, spacing_mm=1.0, rows=200, columns=200, noise_hu=8.0, eyes=eyes,
                               yaw_deg=8.0, pitch_deg=-5.0, roll_deg=4.0, scan_range=scan_range, varied=True,
                               asymmetry_mm=2.0, vessels=False)
    return head.generate_head_phantom(p)


def _frame(ph):
    return _Frame(ph.head_to_lps[:3, :3], ph.head_to_lps[:3, 3])


@pytest.fixture(scope="module")
def closed_swollen():
    return _phantom(43, "closed")        # tuning seed 43: left lids 2.9 mm swollen, right normal


def test_closed_swollen_eye_is_covered_and_placed_unflagged(closed_swollen):
    from misen_app.core.landmarks import localize_landmarks
    from misen_app.core.landmarks.pipeline import COVERED_MM, SLIT_DR_MM, SWOLLEN_CONFIDENCE

    ph = closed_swollen
    assert ph.model.geo["left"].sd.swelling_mm > 2.5 and ph.model.geo["right"].sd.swelling_mm == 0.0
    frame = _frame(ph)
    covers = {}
    for side in ("left", "right"):
        g = find_globe(ph.volume, frame, side)
        assert g.found, g.reason
        covers[side] = fissure_end(ph.volume, g, frame, side, -450.0).cover_mm
    assert covers["left"] > COVERED_MM, covers               # swollen closed lids over the whole globe
    res = localize_landmarks(ph.volume, keep_mesh=False)
    lm = res.landmarks["left_medial_canthus"]
    truth = np.asarray(ph.ground_truth["landmarks"]["left_medial_canthus"])
    err = float(np.linalg.norm(lm.position_lps - truth))
    ev = lm.evidence
    assert "swelling" in ev and ev["lids_cover_the_globe"] is True, ev.get("fissure")
    assert ev["fissure"]["dr_mm"] > SLIT_DR_MM                 # the end lies on the lids (was flagged as a slit)
    assert not lm.flagged, ev.get("flag_reason")
    assert lm.confidence <= SWOLLEN_CONFIDENCE
    assert err < 2.5, err


def test_partly_open_swollen_eye_shows_its_globe():
    """Tuning seed 56, partly open, left lids swollen: the fissure shows the eyeball (cover_mm well below
    zero), so an end off the globe there stays a flagged slit."""
    from misen_app.core.landmarks.pipeline import COVERED_MM

    ph = _phantom(56, "partial", scan_range=(-5.0, 45.0))      # the orbits only
    assert ph.model.geo["left"].sd.swelling_mm > 1.0
    frame = _frame(ph)
    g = find_globe(ph.volume, frame, "left")
    assert g.found, g.reason
    fe = fissure_end(ph.volume, g, frame, "left", -450.0)
    assert fe.found and fe.lid_mm > 1.0, (fe.reason, fe.lid_mm)
    assert fe.cover_mm < COVERED_MM - 0.5, fe.cover_mm
