"""Issue 9: canthi behind swollen lids. A swollen closed eye's fissure end lies on the lids, at or below the
globe centre's level (the closed groove's end: the commissure, placed unflagged at a low confidence); a
partly open swollen eye's slit ends above it (the commissure's depth unknown: flagged). The premise of
``pipeline.CLOSED_SLIT_EL_DEG``, on two tuning heads in poses the bench did not use."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks.globe import find_globe, fissure_end, globe_coordinates
from misen_app.core.landmarks.pipeline import CLOSED_SLIT_EL_DEG, SLIT_DR_MM, _Frame

head = pytest.importorskip("misen_app.phantoms.head")


def _end(seed, eyes, side):
    p = head.HeadPhantomParams(seed=seed, spacing_mm=1.0, rows=200, columns=200, noise_hu=8.0, eyes=eyes,
                               yaw_deg=8.0, pitch_deg=-5.0, roll_deg=4.0, scan_range=(-5.0, 45.0), varied=True,
                               asymmetry_mm=2.0, vessels=False)
    ph = head.generate_head_phantom(p)
    assert ph.model.geo[side].sd.swelling_mm > 1.0
    frame = _Frame(ph.head_to_lps[:3, :3], ph.head_to_lps[:3, 3])
    g = find_globe(ph.volume, frame, side)
    assert g.found, g.reason
    fe = fissure_end(ph.volume, g, frame, side, -450.0)
    assert fe.found and fe.lid_mm > 1.0, (fe.reason, fe.lid_mm)
    dr, el, _ = globe_coordinates(fe.position_lps[None], g, frame, side)[0]
    err = float(np.linalg.norm(fe.position_lps - np.asarray(ph.ground_truth["landmarks"][f"{side}_medial_canthus"])))
    return dr, el, err


def test_swollen_closed_eye_ends_low_on_the_lids_at_the_commissure():
    dr, el, err = _end(43, "closed", "left")        # tuning seed 43: left lids 2.9 mm swollen
    assert dr > SLIT_DR_MM and el <= CLOSED_SLIT_EL_DEG, (dr, el)
    assert err < 2.0, err


def test_swollen_partly_open_eye_is_never_taken_for_a_closed_slit():
    """Tuning seed 56 (left lids swollen, partly open): the end reaches the fissure's floor on the globe
    (then it is placed as usual, within 2.5 mm), or, if it stays on the lids as a slit, above the globe
    centre's level, so the pipeline flags it rather than taking it for a closed eye's groove end."""
    dr, el, err = _end(56, "partial", "left")
    if dr > SLIT_DR_MM:
        assert el > CLOSED_SLIT_EL_DEG, (dr, el, err)
    else:
        assert err < 2.5, (dr, el, err)
