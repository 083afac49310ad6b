"""Retraction inspection, fast pipeline (method="watershed"): known answers on generated images (true
free diameter and image scale from the generator), conservative verdicts on half-retracted and
scale-ambiguous scenes, the prong-pitch fit, and the live path that carries k-means centres."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from misen_app.core.inspection import retraction as R
from misen_app.phantoms.surgical_images import generate_retraction, iter_samples


def _inspect(s, **kw):
    return R.inspect_retraction(s.image, planned_diameter_mm=s.planned_diameter_mm,
                                prong_spacing_mm=s.prong_spacing_mm, incision_angle_deg=s.incision_angle_deg, **kw)


def test_generated_images_circle_within_10pct_and_no_false_positive():
    # seed 321 is not one of the tuning seeds (100-107); 9 images, difficulty levels 0, 1, 2 in thirds
    samples = list(iter_samples("retraction", 9, 321))
    ok = 0
    for s in samples:
        r = _inspect(s)
        if r.diameter_mm is not None and abs(r.diameter_mm / s.true_diameter_mm - 1) <= 0.10:
            ok += 1
            # the scale comes from the prongs: within 10 % of the generator's mm/px
            assert r.mm_per_px == pytest.approx(s.mm_per_px, rel=0.1)
        assert not (r.complete and not s.complete), f"false positive: {r.reason}"
        if r.complete:
            assert not r.uncertain and r.diameter_mm >= s.planned_diameter_mm
    assert ok >= 8, f"only {ok}/9 circles within 10 %"


def test_half_retracted_is_not_complete():
    for level in (0, 1, 2):
        rng = np.random.default_rng([77, level])
        s = generate_retraction(rng, complete=False, level=level)
        assert s.true_diameter_mm < s.planned_diameter_mm
        r = _inspect(s)
        assert not r.complete, r.reason
        if r.diameter_mm is not None and not r.uncertain:
            assert r.diameter_mm < s.planned_diameter_mm + 0.5


def _scene(prong_xs, r_free=40.0, bar_half=7, tine_half=4, sigma=0.8, seed=0, opening_bgr=(170, 200, 225)):
    """Pink skin, an elliptic bone-coloured opening (``opening_bgr``), two retractor blades (a bar with tines at
    ``prong_xs`` hooking each lip) of shaded steel with a specular streak; BGR uint8."""
    h, w = 300, 400
    img = np.zeros((h, w, 3), np.float32)
    img[:] = (150, 160, 205)
    cv2.ellipse(img, (200, 150), (125, int(r_free + 6)), 0, 0, 360, opening_bgr, -1)
    steel = np.zeros((h, w), np.uint8)
    streak = np.zeros((h, w), np.uint8)
    for sgn in (-1, 1):
        lip = 150 + sgn * (r_free + 6)
        tip = 150 + sgn * r_free
        bar = int(lip + sgn * (8 + bar_half))
        x0, x1 = min(prong_xs) - tine_half - 4, max(prong_xs) + tine_half + 4
        cv2.rectangle(steel, (x0, bar - bar_half), (x1, bar + bar_half), 1, -1)
        cv2.line(streak, (x0, bar - 2), (x1, bar - 2), 1, 2)
        for x in prong_xs:
            ya, yb = sorted((int(tip), bar))
            cv2.rectangle(steel, (x - tine_half, ya), (x + tine_half, yb), 1, -1)
            cv2.line(streak, (x - 1, ya), (x - 1, yb), 1, 2)
        arm_end = 0 if sgn < 0 else h - 1
        cv2.line(steel, (200, bar), (230, arm_end), 1, 2 * bar_half - 2)
        cv2.line(streak, (199, bar), (229, arm_end), 1, 2)
    img[steel > 0] = (178, 182, 186)
    img[streak > 0] = (235, 236, 238)
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    img += np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_synthetic_scene_known_diameter_and_scale():
    img = _scene([170, 200, 230])          # pitch 30 px = 5 mm -> 1/6 mm per px, free diameter ~80 px
    r = R.inspect_retraction(img, prong_spacing_mm=5.0, planned_diameter_mm=10.0)
    assert r.prong_spacing_px == pytest.approx(30.0, abs=1.0)
    assert r.radius_px == pytest.approx(40.0, rel=0.1)
    assert r.diameter_mm == pytest.approx(80 * 5 / 30, rel=0.1)
    assert r.complete and not r.uncertain
    assert not R.inspect_retraction(img, prong_spacing_mm=5.0, planned_diameter_mm=16.0).complete


def test_scale_ambiguous_scene_is_uncertain_not_complete():
    # the middle tine of each blade is missing: two tines 60 px apart on each blade, thin bars. The
    # pitch could be 60 px or 30 px (a missed middle tine): the free diameter is either 6.7 or 13.3 mm
    img = _scene([170, 230])
    r = R.inspect_retraction(img, prong_spacing_mm=5.0, planned_diameter_mm=6.0)
    assert r.uncertain and not r.complete, r.reason
    assert "uncertain" in r.reason
    assert r.diameter_range_mm is not None and r.diameter_range_mm[1] > 1.8 * r.diameter_range_mm[0]
    # one tine per blade: no scale at all
    one = R.inspect_retraction(_scene([200]), prong_spacing_mm=5.0, planned_diameter_mm=6.0)
    assert one.uncertain and not one.complete and one.diameter_mm is None
    # a known scale (calibrated camera) settles it
    known = R.inspect_retraction(img, prong_spacing_mm=5.0, planned_diameter_mm=6.0, mm_per_px=1 / 6)
    assert known.complete and not known.uncertain


def test_fit_pitch_missed_and_spurious_tines():
    t = lambda xs: [(float(x), 8.0, 0.0) for x in xs]  # noqa: E731
    # a tine missed on one blade: the spacing 60 is twice the pitch 30
    p, alts, probs, weak = R.fit_pitch([t([100, 130, 160]), t([100, 160])], 8.0, 18.0, 3.0, 5.0)
    assert p == pytest.approx(30.0, abs=0.5) and not alts and not weak
    # a spurious candidate between tines is ignored (and makes the pitch 'weak')
    p, alts, probs, weak = R.fit_pitch([t([100, 112, 130, 160, 190])], 8.0, 18.0, 3.0, 5.0)
    assert p == pytest.approx(30.0, abs=0.5) and weak and any("ignored" in x for x in probs)
    # two tines per blade 60 px apart with a 14 px bar (pitch/bar 4.3, nominal 5/3 = 1.67): middle tine missed
    p, alts, probs, weak = R.fit_pitch([t([100, 160]), t([100, 160])], 8.0, 14.0, 3.0, 5.0)
    assert p == pytest.approx(30.0, abs=0.5) and alts == [60.0] and weak
    # with an 18 px bar (ratio 3.3) either reading is possible: both are kept, the pitch is weak
    p, alts, probs, weak = R.fit_pitch([t([100, 160]), t([100, 160])], 8.0, 18.0, 3.0, 5.0)
    assert p == pytest.approx(60.0) and alts == [30.0] and weak
    # the same spacing with three tines on a blade is confirmed: nothing can be missing between them
    p, alts, probs, weak = R.fit_pitch([t([100, 160, 220])], 8.0, 18.0, 3.0, 5.0)
    assert p == pytest.approx(60.0) and not alts
    # too few tines
    assert R.fit_pitch([t([100])], 8.0, 18.0, 3.0, 5.0)[0] is None
    # a tine merged with a glint, its centre shifted by half a pitch (seed 118 image 87, an incomplete opening
    # called complete at twice the scale): a third of the pitch explained every tine, with two empty lattice
    # points between each pair; the true pitch leaves the shifted tine out and is weak
    p, alts, probs, weak = R.fit_pitch([t([92, 116]), t([84, 100, 116])], 3.0, 10.0, 3.0, 5.0)
    assert p == pytest.approx(16.0, abs=0.5) and weak and any("ignored" in x for x in probs)


def test_live_path_reuses_centres_and_matches_a_fresh_inspection():
    from misen_app.core.inspection.live import InspectionContext, inspect_image

    s = list(iter_samples("retraction", 3, 321))[0]
    ctx = InspectionContext(incision_angle_deg=s.incision_angle_deg, planned_diameter_mm=s.planned_diameter_mm)
    src = {"camera_id": "test", "frame_index": 0, "timestamp_s": 0.0}
    v1 = inspect_image("retraction", s.image, ctx, src)
    assert ctx.retraction_centres is not None
    rng = np.random.default_rng(1)
    frame = np.clip(s.image + rng.normal(0, 2.0, s.image.shape), 0, 255).astype(np.uint8)
    v2 = inspect_image("retraction", frame, ctx, {**src, "frame_index": 1})
    assert v2.complete == v1.complete
    assert v2.details["diameter_mm"] == pytest.approx(v1.details["diameter_mm"], rel=0.05)
    assert v2.source["frame_index"] == 1
    # a scene without any retractor (plain skin): no circle, not complete, the stale centres dropped
    skin = np.full_like(s.image, (150, 160, 205))
    v3 = inspect_image("retraction", skin, ctx, {**src, "frame_index": 2})
    assert not v3.complete and ctx.retraction_centres is None


def _tuning_sample(seed: int, i: int, n: int = 100):
    """Image ``i`` of the set ``misen phantom surgical retraction OUT --n n --seed seed`` (tuning seeds 100-139)."""
    from misen_app.phantoms.surgical_images import ACTIONS, _level_of

    rng = np.random.default_rng([seed, ACTIONS.index("retraction"), i])
    return generate_retraction(rng, complete=bool(i % 2 == 0), level=_level_of(i, n))


@pytest.mark.parametrize("seed, i", [(105, 78), (109, 70)])
def test_hard_complete_with_pale_tissue_measured_within_10pct(seed, i):
    # level 2, complete: pale, steel-coloured bone against dark skin; its noise pixels fell into the specular
    # core cluster and the steel grew over the opening (before: -80 % and -26 %)
    s = _tuning_sample(seed, i)
    assert s.difficulty == 2 and s.complete
    r = _inspect(s)
    assert r.diameter_mm == pytest.approx(s.true_diameter_mm, rel=0.10), r.reason
    assert r.mm_per_px == pytest.approx(s.mm_per_px, rel=0.05)


@pytest.mark.parametrize("seed, i", [(109, 99), (118, 87)])
def test_hard_incomplete_measured_and_still_incomplete(seed, i):
    # before: -12 %; and a false positive (complete, 21.9 mm at twice the image scale: the prong pitch fit)
    s = _tuning_sample(seed, i)
    assert s.difficulty == 2 and not s.complete
    r = _inspect(s)
    assert not r.complete, r.reason
    assert r.diameter_mm == pytest.approx(s.true_diameter_mm, rel=0.10), r.reason


def test_blade_cores_drop_thick_tissue_and_speckle_keep_a_thin_blade():
    core = np.zeros((150, 200), np.uint8)
    core[20:26, 20:180] = 1                       # a bar's highlight streak, 6 px thick
    cv2.circle(core, (100, 90), 28, 1, -1)        # a pale tissue blob, thicker than any blade
    core[30, 100] = 1                             # a speckle
    kept, thick = R._blade_cores(core, 0.5)
    assert kept[20:26, 20:180].all()              # the streak stays
    blob = np.zeros_like(core)
    cv2.circle(blob, (100, 90), 28, 1, -1)
    assert not kept[blob > 0].any() and thick[blob > 0].mean() > 0.99
    assert not kept[30, 100]
    kept2, _ = R._blade_cores(core, 0.5, despeckle=False)
    assert kept2[30, 100]


def _sheet_mask(joined: bool = True):
    """A retractor in the incision frame (150 x 200, centre row 75) whose opening's tissue was taken for steel:
    bars at rows 40-47 and 103-110, tines at x = 70, 100, 130 (5 px wide) from each bar to the lips, and a
    'steel' sheet over the opening between the lips (rows 56-94); with ``joined=False`` the sheet stops two
    rows short of the tines."""
    m = np.zeros((150, 200), bool)
    m[40:48, 60:141] = True
    m[103:111, 60:141] = True
    for x in (70, 100, 130):
        m[48:56, x - 2:x + 3] = True
        m[95:103, x - 2:x + 3] = True
    if joined:
        m[56:95, 50:151] = True
    else:
        m[58:93, 50:151] = True
    return m


def test_tines_read_through_a_sheet_of_steel_coloured_tissue():
    # hard scenes: pale bone as light and as cool as the steel grows the steel over the whole opening; the
    # bar-row search then took the sheet for a bar and found no tine (no scale). Read as a sheet, the tines
    # are the steel columns in the skin band between each bar and the lip
    m = _sheet_mask()
    plain, _, _, _ = R.tines_of(m, (100.0, 75.0), sheet=False)
    assert sum(len(t) for t in plain) == 0
    sides, width, bar, dbg = R.tines_of(m, (100.0, 75.0), sheet=True)
    assert [len(t) for t in sides] == [3, 3]
    for side in sides:
        assert [t[0] for t in side] == pytest.approx([70, 100, 130], abs=0.6)
    assert dbg["side-1"]["lip_row"] == 56 and dbg["side+1"]["lip_row"] == 94
    assert dbg["side-1"]["bar_row"] == 47 and dbg["side+1"]["bar_row"] == 103
    assert bar == pytest.approx(8, abs=1)
    # the sheet and the tines are one reading: _tines_either prefers it (more tines)
    assert sum(len(t) for t in R._tines_either(m, (100.0, 75.0))[0]) == 6
    # a sheet apart from the tines (a glint on the tissue) is not read as one
    sides2, _, _, dbg2 = R.tines_of(_sheet_mask(joined=False), (100.0, 75.0), sheet=True)
    assert not any("lip_row" in v for v in dbg2.values())


def test_steel_cut_to_the_tines_ending_where_their_streak_ends():
    m = _sheet_mask()
    sides, width, bar, dbg = R.tines_of(m, (100.0, 75.0), sheet=True)
    L = np.full(m.shape, 55.0, np.float32)
    for x in (70, 100, 130):                     # the tines' streaks reach 5 rows past each lip
        L[40:62, x - 1:x + 1] = 80.0
        L[89:111, x - 1:x + 1] = 80.0
    eye = cv2.getRotationMatrix2D((100.0, 75.0), 0.0, 1.0)
    steel, steel_rot, new_sides = R._steel_from_lattice(m, m.copy(), sides, dbg, L, eye, (100.0, 75.0))
    assert [t[2] for t in new_sides[0]] == [61.0] * 3 and [t[2] for t in new_sides[1]] == [89.0] * 3
    assert not steel[62:89].any()                   # the opening between the tips is free
    assert steel[56:62, 69:72].all() and not steel[56:62, 80:90].any()   # tines kept to their tips, sheet cut
    assert steel[40:48].sum() == m[40:48].sum()     # the bars untouched


def test_hard_pale_bone_sheet_measured_with_its_scale():
    # seed 107 image 69 (level 2, incomplete): grey-white bone taken for steel over the whole opening; before,
    # no tine and no scale ('uncertain'); read through the sheet: scale and circle within 10 %, not complete
    s = _tuning_sample(107, 69)
    r = _inspect(s)
    assert any("cut to its tines" in w for w in r.warnings), r.warnings
    assert r.mm_per_px == pytest.approx(s.mm_per_px, rel=0.05)
    assert r.diameter_mm == pytest.approx(s.true_diameter_mm, rel=0.10)
    assert not r.complete


def test_core_cluster_of_dull_blades_on_pale_skin():
    skin = np.array([65.0, 8.0, 14.0])
    ax = R.WARM_AXIS
    def col(dl, warm):   # a colour dl lighter than the skin and ``warm`` along the warm hue axis
        ab = skin[1:] + warm * ax
        return [skin[0] + dl, ab[0], ab[1]]
    tissue = [col(-20, 15), col(-35, 25), col(8, 6), col(0, 0.5)]
    # a normal highlight: lighter and cooler than the skin
    assert R.steel_core_cluster(np.array(tissue + [col(12, -6)]), skin) == 4
    # the highlight only slightly cooler than the skin but far lighter (seed 125 image 88: dL +25, warmth -2.4)
    assert R.steel_core_cluster(np.array(tissue + [col(25, -2.4)]), skin) == 4
    # a dull blade as light as the skin, or a little darker, and clearly cooler (seed 122 image 79: -4, -5.8)
    assert R.steel_core_cluster(np.array(tissue + [col(-4, -5.8)]), skin) == 4
    # warm or dark clusters alone are no retractor
    assert R.steel_core_cluster(np.array(tissue + [col(25, 3)]), skin) is None
    assert R.steel_core_cluster(np.array(tissue + [col(-12, -8)]), skin) is None


@pytest.mark.parametrize("seed, i", [(119, 72), (116, 97)])
def test_hard_dull_blades_found_and_measured(seed, i):
    # level 2: pale skin, dull blades, no cluster both lighter and cooler than the skin: 'no retractor
    # highlights found' before; now the blade is found, scale and circle within 10 %, no false positive
    s = _tuning_sample(seed, i)
    r = _inspect(s)
    assert r.diameter_mm == pytest.approx(s.true_diameter_mm, rel=0.10), r.reason
    assert r.mm_per_px == pytest.approx(s.mm_per_px, rel=0.05)
    assert not (r.complete and not s.complete)


def test_free_space_clipped_to_the_band_between_the_bars():
    # incision frame (rotation 0), centre row 75, bars' inner edges at rows 47 and 103, tines on both blades
    sides = [[(70.0, 5.0, 56.0), (100.0, 5.0, 56.0)], [(70.0, 5.0, 94.0), (100.0, 5.0, 94.0)]]
    dbg = {"side-1": {"bar_row": 47, "bar_x": [60, 140]}, "side+1": {"bar_row": 103, "bar_x": [60, 140]}}
    eye = cv2.getRotationMatrix2D((100.0, 75.0), 0.0, 1.0)
    free = np.zeros((150, 200), bool)
    free[58:93, 40:160] = True                 # the opening
    free[10:140, 0:40] = True                  # a leak into the skin at a lens end, past both bars
    out = R._clip_to_blades(free, sides, dbg, eye, (100.0, 75.0))
    assert out[58:93, 40:160].all()            # the opening untouched
    assert not out[:48].any() and not out[103:].any()
    assert out[48:103, 0:40].all()             # the leak kept only between the bars
    # a blade without a tine lattice: its 'bar' may be tissue taken for steel, nothing is clipped
    one = [sides[0][:1], sides[1]]
    assert (R._clip_to_blades(free, one, dbg, eye, (100.0, 75.0)) == free).all()


def test_hard_lens_end_leak_past_the_bars_measured_within_10pct():
    # seed 106 image 75 (level 2, incomplete): the opening leaked into dark skin at a lens end, above the top
    # bar; the circle sat in the leak (+31 %, 'measured'); clipped to the band between the bars: within 10 %
    s = _tuning_sample(106, 75)
    r = _inspect(s)
    assert r.diameter_mm == pytest.approx(s.true_diameter_mm, rel=0.10), r.reason
    assert not r.complete


def test_fit_pitch_that_fits_fewer_than_three_prongs_on_the_bar_is_ambiguous():
    t = lambda xs, w=8.0: [(float(x), w, 0.0) for x in xs]  # noqa: E731
    # two tines 75 px apart (a third candidate off the pitch) on a 97 px bar 10 px thick, the 'tines' 17 px
    # wide (tissue merged into them): three prongs cannot fit the bar at 75 px; the bar's thickness says 16.7
    p, alts, probs, weak = R.fit_pitch([t([62, 110, 137], 17.0)], 17.0, 10.0, 3.0, 5.0, bar_len_px=97.0)
    assert p == pytest.approx(75.0, abs=0.5) and weak
    assert alts and alts[0] == pytest.approx(10.0 * 5.0 / 3.0) and any("fit the cross-bar" in x for x in probs)
    # a pitch that fits three prongs on the bar is not questioned
    p, alts, probs, weak = R.fit_pitch([t([100, 130, 160])], 8.0, 18.0, 3.0, 5.0, bar_len_px=80.0)
    assert p == pytest.approx(30.0, abs=0.5) and not alts and not weak


def test_ambiguous_scale_reports_no_diameter_but_the_range_and_why():
    # seed 103 image 70 (level 2, complete, 15.5 mm): pale bone taken for steel, 'tines' of merged tissue and a
    # pitch 4.2x too large; before: 'uncertain' with diameter_mm 1.6 (a number 90 % wrong). Now no diameter,
    # the range under the plausible scales, the doubt said, never complete
    s = _tuning_sample(103, 70)
    r = _inspect(s)
    d = r.to_dict()
    assert not r.complete and r.uncertain
    assert d["diameter_mm"] is None and d["diameter_trust"] == "ambiguous" and d["mm_per_px"] is None
    lo, hi = d["diameter_range_mm"]
    assert hi > R.AMBIGUOUS_SPREAD * lo and lo - 1e-3 <= d["diameter_as_measured_mm"] <= hi + 1e-3
    assert "ambiguous" in d["diameter_doubt"] and "unknown" in d["reason"]
    # the contract keys are all there
    assert set(d) >= {"complete", "inscribed_circle", "diameter_mm"} and d["inscribed_circle"]["radius_px"] > 0
    # a trusted reading says so
    t = _inspect(_tuning_sample(106, 75)).to_dict()
    assert t["diameter_trust"] == "measured" and t["diameter_doubt"] is None and t["diameter_mm"] is not None


def test_only_the_prong_lattice_is_steel_between_the_bars():
    # incision frame, bars' inner edges at rows 47 / 103, tines every 30 px at x = 70, 100, 130 on the top blade and
    # 70, 130 on the bottom one (the middle tine missed: a lattice point), and a blob of steel-coloured tissue
    m = np.zeros((150, 200), bool)
    m[40:48, 60:141] = True
    m[103:111, 60:141] = True
    for x in (70, 100, 130):
        m[48:60, x - 2:x + 3] = True
    for x in (70, 100, 130):
        m[90:103, x - 2:x + 3] = True
    m[70:85, 80:95] = True                       # pale bone taken for steel between the tines
    top = [(70.0, 5.0, 59.0), (100.0, 5.0, 59.0), (130.0, 5.0, 59.0)]
    bottom = [(70.0, 5.0, 90.0), (130.0, 5.0, 90.0)]
    dbg = {"side-1": {"bar_row": 47, "bar_x": [60, 140]}, "side+1": {"bar_row": 103, "bar_x": [60, 140]}}
    eye = cv2.getRotationMatrix2D((100.0, 75.0), 0.0, 1.0)
    steel, rot, n = R._tines_only_between_bars(m, m.copy(), [top, bottom], dbg, 5.0, 9.0, eye, 3.0, 5.0)
    assert n == 15 * 15 and not steel[70:85, 80:95].any()     # the blob (no lattice point within its reach)
    for x in (70, 100, 130):                     # every tine kept, the missed one's lattice point too
        assert steel[48:60, x - 2:x + 3].all() and steel[90:103, x - 2:x + 3].all()
    assert steel[40:48].sum() == m[40:48].sum()  # the bars untouched
    # a doubtful pitch (a bar far too thin for it): nothing is cut
    assert R._tines_only_between_bars(m, m.copy(), [top, bottom], dbg, 5.0, 3.0, eye, 3.0, 5.0)[2] == 0


def test_hard_steel_blob_between_the_tines_is_opening():
    # seed 117 image 68 (level 2, complete): steel-coloured tissue between the tines bit the circle (-14 %)
    s = _tuning_sample(117, 68)
    r = _inspect(s)
    assert r.diameter_mm == pytest.approx(s.true_diameter_mm, rel=0.10), r.reason
    assert any("not on a prong" in w for w in r.warnings)


def test_lens_end_leak_is_flagged_not_measured_confidently():
    # seed 105 image 69 (level 2, incomplete, 6.3 mm): the opening leaked into the skin at a lens end and the
    # circle sat there, +47 %, reported as measured. Now flagged: uncertain, the doubt says why, the range
    # reaches down to the tip-bounded diameter (which brackets the truth), never complete
    s = _tuning_sample(105, 69)
    r = _inspect(s)
    d = r.to_dict()
    assert r.uncertain and not r.complete and d["diameter_trust"] == "weak"
    assert "leaked" in d["diameter_doubt"] and any("lens end" in w for w in r.warnings)
    assert d["diameter_range_mm"][0] <= s.true_diameter_mm <= d["diameter_range_mm"][1]
    assert d["geometry"]["beyond_tines_px"] > R.LENS_END_BEYOND * d["geometry"]["pitch_px"]
