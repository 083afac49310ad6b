"""A failed landmark search is reported missing with the reason, not offered as a flagged guess far away;
the joint-geometry sanity gate flags what breaks it; a head cut by the field of view has its frame checked
by the eyeballs (``pipeline._cut_head_frame``, ``_frame_failed``, ``_blame_failed``, ``_shape_prior``).

Known answers: an adult head's four landmarks built in a known frame (the analytic head's construction:
intercanthal 32 mm, bitragal 140 mm), and the analytic head (``core.landmarks.synthetic``) with its head
frame known, whose eyeballs are simulated by a stand-in that finds both only in a frame within 10 deg of
the true one (the analytic head has eye grooves, no globes)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks import pipeline as P
from misen_app.core.landmarks.globe import Globe
from misen_app.core.landmarks.pipeline import Landmark, _Frame

RT, RC, LC, LT = P.LANDMARK_NAMES


def _adult(flagged=(), moved: dict | None = None):
    """The four landmarks of an adult head in the identity frame (x lateral to the left, y posterior, z up):
    canthi 16 mm either side of the midline, 62 mm in front of and 16 mm above the tragi, tragi 70 mm out."""
    pos = {RT: [-70.0, 0.0, 0.0], RC: [-16.0, -62.0, 16.0], LC: [16.0, -62.0, 16.0], LT: [70.0, 0.0, 0.0]}
    for n, p in (moved or {}).items():
        pos[n] = p
    out = {}
    for n, p in pos.items():
        ev = {"step": "tragus" if "tragus" in n else "canthus", "rule": "fissure_end" if "canthus" in n else "flap_cluster"}
        if n in flagged:
            ev.update(flagged=True, flag_reason="weak evidence")
        out[n] = Landmark(n, np.asarray(p, float), 0.3 if n in flagged else 0.9, "auto", ev)
    return out


FRAME = _Frame(np.eye(3), np.zeros(3))


def test_the_adult_head_passes_every_check():
    m = P.joint_measures({n: lm.position_lps for n, lm in _adult().items()})
    assert m["intercanthal_mm"] == pytest.approx(32.0)
    assert m["bitragal_mm"] == pytest.approx(140.0)
    assert m["canthus_tragus_asym_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["canthi_midplane_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["canthi_line_deg"] == pytest.approx(0.0, abs=1e-6)
    lms = _adult()
    P._blame_failed(lms)
    assert set(lms) == set(P.LANDMARK_NAMES)   # nothing withheld
    out, checks = P._shape_prior(lms, FRAME)
    assert not any(lm.flagged for lm in out.values())


def test_a_flagged_tragus_across_the_head_is_marked_failed_not_withheld():
    # the right "tragus" of a failed canal search: on the face, 80 mm from the true one
    lms = _adult(flagged=(RT,), moved={RT: [-10.0, -70.0, 0.0]})
    P._blame_failed(lms)
    assert set(lms) == set(P.LANDMARK_NAMES) and lms[RT].flagged and lms[RT].confidence <= P.GROSS_CONFIDENCE
    assert lms[RT].evidence["flag_reason"].startswith("the search most likely failed")
    assert "canthus-tragus distance" in lms[RT].evidence["gross_violation"]
    np.testing.assert_allclose(lms[RT].position_lps, [-10.0, -70.0, 0.0])   # kept where it was, to be dragged
    assert not any(lms[n].flagged for n in (RC, LC, LT))      # the good ones are not blamed
    assert not hasattr(P, "WITHHOLD_GROSS")


def test_an_unflagged_landmark_breaking_the_gate_is_flagged_never_silently_accepted():
    # the left canthus 25 mm too far lateral (unflagged): the gross gate does not withhold an unflagged
    # landmark, the shape prior flags it (with the reason) and the others it cannot blame
    lms = _adult(moved={LC: [41.0, -62.0, 16.0]})
    P._blame_failed(lms)
    assert set(lms) == set(P.LANDMARK_NAMES)
    out, checks = P._shape_prior(lms, FRAME)
    assert out[LC].flagged and "shape prior" in out[LC].evidence["flag_reason"]
    assert out[LC].confidence <= 0.35
    assert checks["canthi_midplane_mm"] == pytest.approx(12.5)


def test_the_symmetry_gates_catch_what_each_distance_alone_passes():
    # the right canthus moved 14 mm down the face: intercanthal 35 mm, canthus-tragus 82 mm (both adult),
    # but the canthi's line tilts 24 deg against the tragi's
    lms = _adult(moved={RC: [-16.0, -62.0, 2.0]})
    out, checks = P._shape_prior(lms, FRAME)
    assert 25.0 <= checks["intercanthal_mm"] <= 40.0 and 70.0 <= checks["right_canthus_tragus_mm"] <= 100.0
    assert checks["canthi_line_deg"] > P.CANTHI_LINE_DEG
    assert all(lm.flagged for lm in out.values())    # nothing was flagged before: which one is wrong is unknown
    assert "intercanthal line" in out[RC].evidence["flag_reason"]
    # the same with the right canthus already flagged on its own evidence: blamed on it alone
    out, _ = P._shape_prior(_adult(flagged=(RC,), moved={RC: [-16.0, -62.0, 2.0]}), FRAME)
    assert out[RC].flagged and not out[LC].flagged and not out[RT].flagged


def test_the_greedy_gate_withholds_the_one_flagged_landmark_that_explains_the_violations():
    # two flagged landmarks; only the left canthus (on the wrong side of the face) breaks the geometry
    lms = _adult(flagged=(LC, RT), moved={LC: [-70.0, -40.0, 16.0]})
    P._blame_failed(lms)
    assert "gross_violation" in lms[LC].evidence and "gross_violation" not in lms[RT].evidence
    assert lms[RT].confidence == 0.3


def test_a_cut_head_with_no_eyeball_in_any_frame_withholds_its_unconfirmed_landmarks():
    lms = _adult(flagged=(RT,))
    lms[RC] = Landmark(RC, lms[RC].position_lps, 0.3, "auto", {"rule": "longest_unbranched", "flagged": True,
                                                              "flag_reason": "curvature pick not confirmed"})
    lms[LC] = Landmark(LC, lms[LC].position_lps, 0.2, "auto", {"rule": "from_other_canthus", "flagged": True,
                                                              "flag_reason": "placed from the other canthus"})
    missing, withheld = {}, {}
    why = P._frame_failed(lms, missing, withheld, {"tried": [{}, {}], "eyeballs": 0, "turn_deg": 0.0})
    assert "ear-canal search failed" in why and "field of view" in why
    assert set(missing) == {RT, RC, LC} and all(why in r for r in missing.values())
    assert lms[LT].flagged and why in lms[LT].evidence["flag_reason"]      # strong evidence: kept, flagged
    # one eyeball found (or a head not cut: no frame check): nothing is withheld
    lms2, missing2 = _adult(flagged=(RT,)), {}
    assert P._frame_failed(lms2, missing2, {}, {"tried": [{}], "eyeballs": 1, "turn_deg": 0.0}) == ""
    assert P._frame_failed(lms2, missing2, {}, None) == "" and not missing2 and len(lms2) == 4


@pytest.fixture(scope="module")
def analytic_head():
    from misen_app.core.landmarks.synthetic import make_synthetic_head

    return make_synthetic_head(2.0, yaw_deg=20.0, pitch_deg=4.0, roll_deg=6.0)


def test_cut_head_frame_search_recovers_the_true_frame(analytic_head, monkeypatch):
    """The moments 35 deg off (as on a head cut by the field of view): the first frame misses the eyeballs;
    the canal search repeated with the moments turned gives the frame in which both are found."""
    from misen_app.core.landmarks.orientation import estimate_orientation, otsu_threshold_hu, segment_head
    from misen_app.core.landmarks.tragus import find_ear_canals

    vol, truth = analytic_head.volume, analytic_head.head_to_lps
    thr = otsu_threshold_hu(vol)
    head = segment_head(vol, threshold_hu=thr)
    biased = P._turned(estimate_orientation(vol, head), 35.0)
    calls = []

    def eyeballs(volume, frame, thr_, cancel=None):
        calls.append(frame.r[:, 0].copy())
        ok = float(frame.r[:, 0] @ truth[:, 0]) >= np.cos(np.radians(10.0))
        g = {s: (Globe(True, frame.centre + sx * 30.0 * truth[:, 0] - 60.0 * truth[:, 1], 12.0, 1.6, 0.2) if ok
                 else Globe(False, reason="no eyeball")) for s, sx in (("right", -1.0), ("left", 1.0))}
        return g, {}, (0.0, 0.0)

    monkeypatch.setattr(P, "_eyeballs", eyeballs)
    wrong = _Frame(biased.head_to_lps, biased.centre_lps)
    canals = find_ear_canals(vol, head.mask, biased, grid_mm=P.SEGMENT_GRID_MM)
    frame, source, canals2, eyes, check = P._cut_head_frame(vol, vol, head.mask, biased, canals, wrong,
                                                            "axial moments (Eq. 4.15)", thr)
    assert check["eyeballs"] == 2 and check["turn_deg"] != 0.0 and source == "ear canals"
    assert float(frame.r[:, 0] @ truth[:, 0]) >= np.cos(np.radians(4.0))
    assert canals2["right"].found and canals2["left"].found and len(calls) == len(check["tried"])
    # no frame shows the eyeballs (none in the scan): the first frame is kept and the failure reported
    monkeypatch.setattr(P, "_eyeballs", lambda *a, **k: ({s: Globe(False, reason="none") for s in ("right", "left")},
                                                        {}, (0.0, 0.0)))
    frame, source, _, _, check = P._cut_head_frame(vol, vol, head.mask, biased, canals, wrong, "axial moments", thr)
    assert check["eyeballs"] == 0 and check["turn_deg"] == 0.0 and frame is wrong and len(check["tried"]) > 1


def test_one_table_two_levels_of_the_joint_geometry_checks():
    """Every joint-geometry check is one row of ``_JOINT_CHECKS`` with an adult and a gross limit: an
    intercanthal width of 50 mm breaks the adult range (20-42) only, 70 mm breaks both (gross 10-60)."""
    m = P.joint_measures({n: lm.position_lps for n, lm in _adult(moved={LC: [34.0, -62.0, 16.0]}).items()})
    assert m["intercanthal_mm"] == pytest.approx(50.0)
    adult = P.joint_violations(m, P.ADULT)
    assert ((RC, LC), "intercanthal width 50 mm outside 20-42") in adult
    assert not any("intercanthal width" in why for _, why in P.joint_violations(m, P.GROSS))
    m = P.joint_measures({n: lm.position_lps for n, lm in _adult(moved={LC: [54.0, -62.0, 16.0]}).items()})
    gross = P.joint_violations(m, P.GROSS)
    assert ((RC, LC), "intercanthal width 70 mm, far outside any adult head (10-60)") in gross
    assert gross == P._gross_violations({n: lm.position_lps for n, lm in _adult(moved={LC: [54.0, -62.0, 16.0]}).items()})
    # the frame rows (canthus in front of / medial of / above the tragus, own side) are adult-only
    frame_rows = [r for r in P._JOINT_CHECKS if r[2][1] is None]
    assert {r[0] for r in frame_rows} == {f"{s}_canthus_{k}_mm" for s in ("right", "left")
                                          for k in ("side", "front", "medial", "above")}
    hp = {n: lm.position_lps for n, lm in _adult(moved={LC: [-5.0, -62.0, 16.0]}).items()}   # across the midline
    fm = P._frame_measures(hp)
    assert fm["left_canthus_side_mm"] == pytest.approx(-5.0) and fm["right_canthus_front_mm"] == pytest.approx(62.0)
    assert ((LC,), "on the wrong side of the mid-sagittal plane") in P.joint_violations(fm, P.ADULT)
    assert P.joint_violations(fm, P.GROSS) == []


def test_cut_head_frame_search_reports_progress_and_stops_on_cancel(analytic_head, monkeypatch):
    """One progress report per frame hypothesis, in order; Cancel during the first frame's eyeball search
    stops the search before another starts; the first search's canal cavities are reused."""
    from misen_app.core.landmarks import tragus as T
    from misen_app.core.landmarks.orientation import estimate_orientation, otsu_threshold_hu, segment_head
    from misen_app.pipelines.progress import CancelToken, Cancelled

    vol = analytic_head.volume
    thr = otsu_threshold_hu(vol)
    head = segment_head(vol, threshold_hu=thr)
    biased = P._turned(estimate_orientation(vol, head), 35.0)
    cavities = T.canal_cavities(vol, head.mask, grid_mm=P.SEGMENT_GRID_MM)
    canals = T.find_ear_canals(vol, head.mask, biased, grid_mm=P.SEGMENT_GRID_MM, cavities=cavities)
    wrong = _Frame(biased.head_to_lps, biased.centre_lps)

    def no_second_cavity_search(*a, **k):
        raise AssertionError("the cavities of the first canal search are reused")

    monkeypatch.setattr(T, "canal_cavities", no_second_cavity_search)
    tok, calls, seen = CancelToken(), [], []

    def eyeballs(volume, frame, thr_, cancel=None):       # no eyeball in any frame: every hypothesis is tried
        calls.append(frame)
        tok.cancel()                                       # Cancel pressed during the first frame's search
        return {s: Globe(False, reason="none") for s in ("right", "left")}, {}, (0.0, 0.0)

    monkeypatch.setattr(P, "_eyeballs", eyeballs)
    with pytest.raises(Cancelled):
        P._cut_head_frame(vol, vol, head.mask, biased, canals, wrong, "axial moments", thr, tok,
                          progress=lambda f, msg: seen.append((f, msg)), cavities=cavities)
    assert len(calls) == 1 and len(seen) == 1 and seen[0][1] == "cut head: frame check 1/7"
    # not cancelled: every hypothesis is tried and the progress reaches the last one
    seen.clear()
    calls.clear()
    tok = CancelToken()
    monkeypatch.setattr(P, "_eyeballs", lambda volume, frame, thr_, cancel=None: (
        calls.append(frame), ({s: Globe(False, reason="none") for s in ("right", "left")}, {}, (0.0, 0.0)))[1])
    _, _, _, _, check = P._cut_head_frame(vol, vol, head.mask, biased, canals, wrong, "axial moments", thr, tok,
                                          progress=lambda f, msg: seen.append((f, msg)), cavities=cavities)
    assert len(calls) == len(check["tried"]) >= 2 and check["eyeballs"] == 0
    fr = [f for f, _ in seen]
    assert len(seen) == 1 + len(P.CUT_FRAME_TURNS_DEG) and fr == sorted(fr) and fr[0] == 0.0
    assert fr[-1] == pytest.approx(len(P.CUT_FRAME_TURNS_DEG) / (1 + len(P.CUT_FRAME_TURNS_DEG)))
    assert all(msg.startswith("cut head: frame check") for _, msg in seen) and "turned +45 deg" in seen[-1][1]


def test_the_two_sides_of_an_eyeball_search_run_side_by_side(monkeypatch):
    """``_per_side``: each side's value as a serial run gives it, the right side on its own thread (while
    the left runs on the caller's), and that thread's CPU counted."""
    import threading

    names = {}

    def work(side, n):
        names[side] = threading.current_thread().name
        x = np.random.default_rng(n).normal(size=(80, 80))
        return side, float(np.linalg.svd(x, compute_uv=False)[0])

    args = {"right": ("right", 1), "left": ("left", 2)}
    out, cpu = P._per_side(work, args)
    assert list(out) == ["right", "left"] and out["right"][0] == "right"
    assert names["right"] != names["left"] == threading.current_thread().name and cpu > 0.0
    monkeypatch.setattr(P, "EYEBALL_SIDES_CONCURRENT", False)
    serial, cpu_serial = P._per_side(work, args)
    assert serial == out and cpu_serial == 0.0           # all on the caller's thread: counted there
    assert P._per_side(work, {}) == ({}, 0.0)              # no eyeball found: no fissure search


def test_the_finder_reports_the_frame_checks_and_stops_there_on_cancel(analytic_head, monkeypatch):
    """``localize_landmarks`` on a head taken as cut by the field of view: the first frame's eyeballs are
    searched beside the skin surface and curvature, the frame checks report after them (0.5-0.6), and
    Cancel pressed at the first one stops the run before the canthi."""
    from misen_app.pipelines.progress import CancelToken, Cancelled

    monkeypatch.setattr(P, "FOV_CUT_MIN_VOXELS", 0)       # every head is "cut"
    tok, seen = CancelToken(), []

    def progress(f, msg):
        seen.append((f, msg))
        if msg.startswith("cut head: frame check"):
            tok.cancel()

    with pytest.raises(Cancelled):
        P.localize_landmarks(analytic_head.volume, progress=progress, cancel=tok, keep_mesh=False)
    msgs = [m for _, m in seen]
    checks = [(f, m) for f, m in seen if m.startswith("cut head")]
    assert checks and all(0.5 <= f < 0.6 for f, _ in checks)
    assert msgs.index("computing surface curvature") < msgs.index(checks[0][1]) and "medial canthi" not in msgs


def test_the_skin_is_redone_when_the_frame_check_moves_the_canals(analytic_head, monkeypatch):
    """The skin slab is centred on the canals' level: when the cut head's frame check settles on canals at
    another level that changes the slab's slices, the surface and curvature are computed again (and only
    then)."""
    from dataclasses import replace as dc_replace

    monkeypatch.setattr(P, "FOV_CUT_MIN_VOXELS", 0)
    real_check, real_skin, levels = P._cut_head_frame, P._skin_volume, []

    def moved_canals(*a, **k):
        frame, source, canals, eyes, check = real_check(*a, **k)
        up = {s: dc_replace(c, opening_lps=c.opening_lps + np.array([0.0, 0.0, 30.0])) if c.found else c
              for s, c in canals.items()}
        return frame, source, up, eyes, check

    monkeypatch.setattr(P, "_skin_volume", lambda volume, mask, stride, z, *a, **k: (
        levels.append(z), real_skin(volume, mask, stride, z, *a, **k))[1])
    monkeypatch.setattr(P, "_cut_head_frame", moved_canals)
    res = P.localize_landmarks(analytic_head.volume, keep_mesh=False)
    assert len(levels) == 2 and levels[1] == pytest.approx(levels[0] + 30.0)
    assert P._slab_range(analytic_head.volume, levels[1]) != P._slab_range(analytic_head.volume, levels[0])
    assert "cut_head_resurface" in res.timings_s and res.frame_check is not None
    levels.clear()
    monkeypatch.setattr(P, "_cut_head_frame", real_check)     # the check keeps the canals: one surface
    res = P.localize_landmarks(analytic_head.volume, keep_mesh=False)
    assert len(levels) == 1 and "cut_head_resurface" not in res.timings_s


def test_the_reasons_are_kept_as_a_list_next_to_the_joined_string():
    """Before: only ``flag_reason`` (reasons joined by "; "), which the panel cut up again -- and the gross
    gate's reason ("the search most likely failed: A; B") has "; " inside. Now ``flag_reasons`` is the list
    (the gate's reason first, whole), ``flag_reason`` the same joined (the JSON contract)."""
    lms = _adult(flagged=(RT,), moved={RT: [-10.0, -70.0, 0.0]})
    P._blame_failed(lms)
    ev = lms[RT].evidence
    assert ev["flag_reasons"][0] == ev["gross_violation"] and ev["flag_reasons"][1:] == ["weak evidence"]
    assert "; " in ev["gross_violation"], ev["gross_violation"]   # two broken relations: one reason
    assert ev["flag_reason"] == "; ".join(ev["flag_reasons"])
    out, _ = P._shape_prior(lms, FRAME)
    assert out[RT].evidence["flag_reasons"][:2] == ev["flag_reasons"]
    assert all(r.startswith("shape prior: ") for r in out[RT].evidence["flag_reasons"][2:])
    assert out[RT].evidence["flag_reason"] == "; ".join(out[RT].evidence["flag_reasons"])
