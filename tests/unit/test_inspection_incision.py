"""The combined incision decision (``method="combined"``): the dark line traced along the whole cut, vetoed
by any strong sign of an uncut part (differencing, wound width, directional light), ``uncertain`` never
complete. Known geometry first, then a few generated samples of every subtype."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.inspection import incision as I

START, END = (40, 100), (280, 100)


def _skin(h=200, w=320, seed=0):
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float32)
    img[:] = (150, 160, 200)                      # BGR pinkish skin
    img += rng.normal(0, 2.0, (h, w, 1))
    return img


def _cut(before: np.ndarray, half_width: float, line_depth: float, line_from: float = 0.0, line_to: float = 1.0,
         cut_from: float = 0.0, cut_to: float = 1.0):
    """A parted cut along y=100 (x 40..280) of ``half_width`` px (pale wound floor) with a thin dark line
    of ``line_depth`` grey levels along the chord fraction [line_from, line_to]; the cut itself only over
    [cut_from, cut_to] (the rest of the skin unchanged)."""
    h, w = before.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = (xx - 40) / 240
    img = before.copy()
    cut = (np.abs(yy - 100) <= half_width) & (t >= cut_from) & (t <= cut_to)
    img[cut] = (120, 150, 215)
    line = np.exp(-((yy - 100) ** 2) / (2 * 1.1 ** 2)) * ((t >= line_from) & (t <= line_to) & cut)
    img -= line_depth * line[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def test_complete_cut_with_the_line_along_it():
    b = _skin()
    a = _cut(b, 7, 70)
    r = I.detect_incision_line(a, START, END, method="combined", before=b.astype(np.uint8))
    assert r.complete and r.status == "complete", r.reason
    assert r.trace.coverage > 0.95 and r.trace.longest_gap < 0.05
    assert r.trace.wound_width_px == pytest.approx(15, abs=2)
    assert all(abs(y - 100) <= 1.5 for _, y in r.trace.points_px)
    d = r.to_dict()
    assert d["status"] == "complete" and d["line_trace"]["coverage"] > 0.95
    assert {"complete", "segments_with_line", "residual"} <= set(d)


def test_a_gap_in_the_line_or_in_the_cut_is_incomplete():
    b = _skin()
    gap = _cut(b, 7, 70, line_from=0.0, line_to=0.55)        # the line stops after 55 % of the cut
    r = I.detect_incision_line(gap, START, END, method="combined", before=b.astype(np.uint8))
    assert not r.complete and r.status == "incomplete" and "in one stretch" in r.reason
    uncut = _cut(b, 7, 70, cut_from=0.0, cut_to=0.6)          # the skin is not cut over the last 40 %
    r = I.detect_incision_line(uncut, START, END, method="combined", before=b.astype(np.uint8))
    assert not r.complete and "not cut there" in r.reason
    assert r.trace.uncut_gap > 0.2


def test_no_line_is_incomplete_and_a_narrow_wound_is_superficial():
    b = _skin()
    r = I.detect_incision_line(_cut(b, 7, 0), START, END, method="combined", before=b.astype(np.uint8))
    assert not r.complete and r.trace.coverage < 0.3
    # a 5-px-wide red scratch: dark along its whole length, but no wound to speak of
    thin = _cut(b, 2, 60)
    r = I.detect_incision_line(thin, START, END, method="combined", before=b.astype(np.uint8))
    assert not r.complete and r.superficial and "superficial" in r.reason


def test_without_a_before_image_it_is_never_complete():
    b = _skin()
    r = I.detect_incision_line(_cut(b, 7, 70), START, END, method="combined")
    assert r.status == "uncertain" and not r.complete and r.confidence == 0.0


def test_straighten_samples_along_and_across_the_chord():
    img = np.zeros((50, 80), np.float32)
    img[20, :] = 1.0                                   # a horizontal line at y=20
    band = I._straighten(img, np.array([10.0, 20.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), 50, 5)
    assert band.shape == (11, 51)
    assert np.all(band[5] == 1.0) and np.all(band[4] == 0.0)
    assert I._longest_run(np.array([1, 1, 0, 1, 1, 1, 0], bool)) == 3 and I._longest_run(np.zeros(4, bool)) == 0


@pytest.mark.parametrize("subtype,level", [("complete", 0), ("complete", 1), ("marginal", 0), ("marginal", 2),
                                           ("superficial", 1), ("superficial", 2)])
def test_generated_samples_no_false_positive(subtype, level):
    """Generated pairs (seed range 900+, not a tuning or report seed): incomplete cuts are never called
    complete; the easy/medium complete cuts are found."""
    from misen_app.phantoms.surgical_images import generate_incision

    rng = np.random.default_rng([900, level, ("complete", "marginal", "superficial").index(subtype)])
    s = generate_incision(rng, subtype == "complete", level, subtype=subtype)
    r = I.detect_incision_line(s.after, s.start, s.end, method="combined", before=s.before,
                               lit_top=s.lit_top, lit_bottom=s.lit_bottom)
    if subtype == "complete":
        assert r.complete, r.reason
    else:
        assert not r.complete, r.reason
