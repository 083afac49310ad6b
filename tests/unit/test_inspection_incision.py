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


def _line_mask(shape, centre_y, t_ok):
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = (xx - 40) / 240
    return np.exp(-((yy - centre_y(xx)) ** 2) / (2 * 1.1 ** 2)) * t_ok(t) * (t >= 0) * (t <= 1)


def test_directional_frames_are_two_more_exposures_of_a_faint_line():
    """A faint line (14 grey levels) under sensor noise (sigma 10): the after-image alone leaves it uncertain;
    with the top- and bottom-lit frames (the same scene, independent noise; the walls, 2-7 px from the
    middle, 30 grey levels brighter on the side facing the lit half of the ring and darker on the other,
    so their mean is the after-image) it is traced along the cut."""
    b = _skin()
    clean = _cut(b, 7, 14).astype(np.float32)
    rng = np.random.default_rng(5)
    yy = np.mgrid[0:clean.shape[0], 0:clean.shape[1]][0].astype(np.float32) - 100
    walls = (30 * np.sign(yy) * ((np.abs(yy) >= 2) & (np.abs(yy) <= 7)))[..., None] * (clean != b)

    def noisy(shade=0):
        return np.clip(clean + shade * walls + rng.normal(0, 10, clean.shape[:2])[..., None], 0, 255).astype(np.uint8)

    a, top, bottom = noisy(), noisy(1), noisy(-1)
    one = I.detect_incision_line(a, START, END, method="combined", before=b.astype(np.uint8))
    three = I.detect_incision_line(a, START, END, method="combined", before=b.astype(np.uint8), lit_top=top,
                                   lit_bottom=bottom)
    assert one.trace.frames == 1 and three.trace.frames == 3
    assert not one.complete and one.status == "uncertain", one.reason
    assert three.complete, three.reason
    assert three.trace.coverage > one.trace.coverage + 0.1


def test_line_depth_is_relative_to_the_brightness_around_it():
    """The same cut at full, half and 30 % exposure: the same relative depth (about 70 grey levels out of the
    wound floor's ~230 on the darkest channel mix, i.e. ~0.29) and the same verdict."""
    b = _skin()
    a = _cut(b, 7, 70)
    depths = []
    for f in (1.0, 0.5, 0.3):
        r = I.detect_incision_line((a * f).astype(np.uint8), START, END, method="combined",
                                   before=(b * f).astype(np.uint8))
        assert r.complete, (f, r.reason)
        depths.append(r.trace.depth_median)
    assert max(depths) - min(depths) < 0.02 and 0.2 < depths[0] < 0.4


def test_scattered_marks_are_not_a_line_but_a_curved_off_centre_line_is():
    """Dark marks 16 px long alternately 3 px above and below the middle of an uncut-to-the-bone wound: the
    free path zigzags from mark to mark, the second pass along its smoothed course finds almost nothing.
    A continuous line 2 px off centre, curving +-3 px along the cut, is followed all the way."""
    b = _skin()
    img = _cut(b, 8, 0).astype(np.float32)
    m = sum(_line_mask(b.shape, lambda x, o=(3 if k % 2 == 0 else -3): 100 + o + 0 * x,
                       lambda t, x0=x0: ((t * 240 + 40 >= x0) & (t * 240 + 40 < x0 + 16)).astype(np.float32))
            for k, x0 in enumerate(range(40, 280, 20)))
    marks = np.clip(img - 70 * m[..., None], 0, 255).astype(np.uint8)
    r = I.detect_incision_line(marks, START, END, method="combined", before=b.astype(np.uint8))
    assert not r.complete and r.status == "incomplete"
    assert r.trace.coverage_first_pass > 0.65 and r.trace.coverage < 0.2
    curve = _line_mask(b.shape, lambda x: 102 + 3 * np.sin(2 * np.pi * 1.5 * (x - 40) / 240),
                       lambda t: np.ones_like(t))
    r = I.detect_incision_line(np.clip(img - 70 * curve[..., None], 0, 255).astype(np.uint8), START, END,
                               method="combined", before=b.astype(np.uint8))
    assert r.complete and r.trace.coverage > 0.95, r.reason


def test_the_smooth_floor_of_a_narrow_wound_is_not_a_line():
    """A 10-px wound whose floor darkens smoothly towards its middle (19 % at the centre, a parabola, like an
    uncut wound's shaded floor) and no line: 2 px from the middle it is already ~4 % darker, which the
    relative valley depth alone would take for a faint line along the whole cut; discounting the valley's
    growth from 2 to 4 px (LINE_BROAD_WEIGHT) rejects it. A thin line (40 grey levels) on the same floor is
    found. (A still narrower, deeper floor -- half-width 4 px at 19 % -- still passes: see the report.)"""
    b = _skin()
    h, w = b.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.abs(yy - 100) / 5.0
    shade = np.where(d < 1, 1 - 0.19 * (1 - d ** 2), 1.0)
    floor = np.clip(_cut(b, 5, 0).astype(np.float32) * shade[..., None], 0, 255)
    r = I.detect_incision_line(floor.astype(np.uint8), START, END, method="combined", before=b.astype(np.uint8))
    assert not r.complete and r.trace.coverage < 0.3, r.reason
    line = _line_mask(b.shape, lambda x: 100 + 0 * x, lambda t: np.ones_like(t))
    r = I.detect_incision_line(np.clip(floor - 40 * line[..., None], 0, 255).astype(np.uint8), START, END,
                               method="combined", before=b.astype(np.uint8))
    assert r.complete and r.trace.coverage > 0.95, r.reason


def test_a_segment_without_the_line_is_uncertain():
    """The line missing over 14 % of the cut (chord 0.48-0.62): coverage 0.87 and the gap are below their
    limits, but the fifth of the eight segments has no line: uncertain, never complete."""
    b = _skin()
    img = _cut(b, 7, 0).astype(np.float32)
    line = _line_mask(b.shape, lambda x: 100 + 0 * x, lambda t: ((t < 0.48) | (t > 0.62)).astype(np.float32))
    r = I.detect_incision_line(np.clip(img - 70 * line[..., None], 0, 255).astype(np.uint8), START, END,
                               method="combined", before=b.astype(np.uint8))
    assert r.status == "uncertain" and not r.complete
    assert r.trace.coverage > I.LINE_COVERAGE_COMPLETE_1FRAME and r.trace.longest_gap < I.LINE_MAX_GAP
    assert "no line in segment 5 of 8" in r.reason
    assert r.trace.segment_depths[4] < I.LINE_SEGMENT_MIN_DEPTH < min(r.trace.segment_depths[:3])


# (seed, index) of generated pairs from the TUNING seeds 100-106 (iter_samples("incision", 100, seed)),
# chosen for what they show: the hardest incomplete cuts seen while tuning and hard complete cuts that the
# first trace left uncertain.
TUNING_CASES = [
    ((106, 81), False),   # marginal, hard: the highest incomplete coverage of trace v2 before LINE_BROAD_WEIGHT (0.76);
                          # v3 (blood hidden): 0.73 in a 9-px wound, held by LINE_COVERAGE_NARROW
    ((101, 63), False),   # marginal, medium: clots along the wound (coverage 0.69)
    ((104, 63), False),   # marginal, medium (coverage 0.71)
    ((103, 82), True),    # complete, hard: trace v1 saw the line along 80 % (uncertain), v2 along 100 %
    ((101, 74), True),    # complete, hard, line off centre (v1 0.82)
]


@pytest.mark.parametrize("key,complete", TUNING_CASES)
def test_tuning_cases(key, complete):
    from misen_app.phantoms.surgical_images import _level_of, generate_incision

    seed, i = key
    s = generate_incision(np.random.default_rng([seed, 0, i]), i % 2 == 0, _level_of(i, 100))
    assert s.complete == complete
    r = I.detect_incision_line(s.after, s.start, s.end, method="combined", before=s.before,
                               lit_top=s.lit_top, lit_bottom=s.lit_bottom)
    assert r.complete == complete, r.reason
    if not complete:
        need = I.LINE_COVERAGE_NARROW if r.trace.wound_width_px <= I.WOUND_NARROW_PX else I.LINE_COVERAGE_COMPLETE
        assert r.trace.coverage < need or min(r.trace.segment_depths) < I.LINE_SEGMENT_MIN_DEPTH


@pytest.mark.parametrize("subtype,level", [("complete", 0), ("complete", 1), ("marginal", 0), ("marginal", 2),
                                           ("superficial", 1), ("superficial", 2)])
def test_generated_samples_no_false_positive(subtype, level):
    """Generated pairs from tuning seed 190 (rng streams [190, level, subtype]): incomplete cuts are never
    called complete; the easy/medium complete cuts are found."""
    from misen_app.phantoms.surgical_images import generate_incision

    rng = np.random.default_rng([190, level, ("complete", "marginal", "superficial").index(subtype)])
    s = generate_incision(rng, subtype == "complete", level, subtype=subtype)
    r = I.detect_incision_line(s.after, s.start, s.end, method="combined", before=s.before,
                               lit_top=s.lit_top, lit_bottom=s.lit_bottom)
    if subtype == "complete":
        assert r.complete, r.reason
    else:
        assert not r.complete, r.reason


def test_eval_reports_the_coverage_margin(tmp_path):
    """``misen eval incision``: the highest line coverage of an incomplete cut and the lowest of a complete cut
    called complete, overall and per level (4 pairs of tuning seed 190)."""
    from misen_app.core.inspection.dataset import load_set
    from misen_app.core.inspection.evaluate import eval_incision
    from misen_app.phantoms.surgical_images import write_dataset

    write_dataset("incision", tmp_path, 4, seed=190)
    r = eval_incision(load_set(tmp_path, "incision"))
    m = r["line_coverage"]
    cov = {(s["truth"], s["predicted"]): s["line_coverage"] for s in r["samples"]}
    assert m["incomplete_max"] == max(s["line_coverage"] for s in r["samples"] if not s["truth"])
    assert r["false_positives"] == 0
    assert m["incomplete_max_by_subtype"].get("marginal", 0.0) < I.LINE_COVERAGE_COMPLETE
    assert set(m["incomplete_max_by_subtype"]) == {s["subtype"] for s in r["samples"] if not s["truth"]}
    if (True, True) in cov:
        assert m["complete_accepted_min"] >= I.LINE_COVERAGE_COMPLETE
    assert set(r["per_difficulty"]["0"]["line_coverage"]) == {"incomplete_max", "complete_accepted_min",
                                                              "incomplete_max_by_subtype"}


def test_an_end_outside_the_image_is_named_in_plain_numbers():
    img = np.zeros((100, 120, 3), np.uint8)
    with pytest.raises(ValueError, match=r"incision end \(327\.5, 50\) px is outside the 120x100 image"):
        I.detect_incision_line(img, (10, 10), (np.float64(327.5), 50))
