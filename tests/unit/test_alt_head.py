"""The independent head phantom (``misen_app.phantoms.alt_head``): its ground truth is geometrically right, its
DICOM series round-trips through misen_app's loader to the same LPS positions, and the finder on one small
alt head stays within the tolerance measured on such heads."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.phantoms.alt_head import AltHeadModel, canthus_truth, draw_params, generate_alt_head, write_alt_head




@pytest.fixture(scope="module")
def small_case():
    # 1 mm pixels, 240 x 240, drawn pose (yaw -13.9, pitch +14.7, roll +10.6) and 1.25 mm slices; the
    # generator's default is 0.4-0.6 mm x 512
    return generate_alt_head(1007, spacing_mm=1.0, rows=240, columns=240)


@pytest.mark.parametrize("seed", [3, 1007, 2024])
def test_truth_is_on_the_skin_and_where_the_definitions_put_it(seed):
    m = AltHeadModel(draw_params(seed))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        ear = m.ears[side]
        tip = ear["tip"]
        # the tragus apex is on the skin ...
        assert abs(float(m.skin(tip[None])[0])) < 0.05
        # ... and it is the most lateral point of the tragus: nothing of the skin within 6 mm is more lateral
        rng = np.random.default_rng(seed)
        pts = tip + rng.uniform(-6, 6, (20000, 3))
        pts = pts[np.linalg.norm(pts - tip, axis=1) < 6]
        more_lateral = pts[sign * (pts[:, 0] - tip[0]) > 0.15]
        assert np.all(m.skin(more_lateral) > 0)
        # it lies in front of the canal opening and lateral of the head's side
        assert tip[1] < ear["O"][1] and sign * (tip[0] - ear["O"][0]) > 1.5
        # the medial canthus: on the skin, between the eyeballs (medial of its globe), at eye height
        c = canthus_truth(m, side)
        e = m.eyes[side]
        assert abs(float(m.skin(c[None])[0])) < 0.05
        assert 0 < sign * c[0] < abs(e["c"][0]) - e["R"]
        assert abs(c[2] - e["c"][2]) < e["R"]
        assert -4.0 < c[1] - e["ya"] < 10.0  # near the corneal plane, not on the nose or deep in the socket
        # the lids have joined there: tissue just behind the point
        assert float(m.skin((c + [0.0, 1.0, 0.0])[None])[0]) < 0


@pytest.fixture(scope="module")
def written(small_case, tmp_path_factory):
    out = tmp_path_factory.mktemp("alt")
    return write_alt_head(small_case, out), out


def test_dicom_round_trips_through_the_loader(small_case, written):
    from misen_app.io.loader import load_volume

    files, out = written
    vol = load_volume(files["dicom"])
    assert vol.shape == small_case.array.shape
    np.testing.assert_allclose(vol.voxel_to_lps, small_case.voxel_to_lps, atol=1e-4)
    assert np.max(np.abs(vol.array.astype(np.float32) - np.round(small_case.array))) <= 1.0
    gt = json.loads((out / "ground_truth.json").read_text())
    inv = np.linalg.inv(vol.voxel_to_lps)
    for name, p in gt["landmarks"].items():
        assert gt["landmark_visibility"][name]
        ijk = (inv @ np.r_[p, 1.0])[:3]
        back = (vol.voxel_to_lps @ np.r_[ijk, 1.0])[:3]
        np.testing.assert_allclose(back, p, atol=1e-6)


def _hu_at(case, p):
    from scipy import ndimage as ndi

    ijk = (np.linalg.inv(case.voxel_to_lps) @ np.r_[p, 1.0])[:3]
    return float(ndi.map_coordinates(case.array, [[ijk[2]], [ijk[1]], [ijk[0]]], order=1)[0])


def test_tragus_truth_is_on_the_volume_skin(small_case):
    gt = small_case.ground_truth
    rot = np.asarray(gt["head_to_lps"])[:3, :3]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p = np.asarray(gt["landmarks"][f"{side}_tragus"])
        lat = rot @ np.array([sign, 0.0, 0.0])
        assert _hu_at(small_case, p + 2.0 * lat) < -700  # air just lateral
        assert _hu_at(small_case, p - 2.0 * lat) > -250  # tissue just medial
        assert -850 < _hu_at(small_case, p) < -100  # the partial-volume edge itself


# Measured with `misen bench landmarks --generator alt --first 1000 --cases 8 --spacing 1.0 --rows 240` (1 mm
# heads, seeds 1000-1007): unflagged tragi 0.40-1.19 mm; every canthus but one (1001 left, 5.1 mm) flagged.
TRAGUS_TOL_MM = 1.5


def test_finder_on_a_small_alt_head(small_case, written, capsys):
    from misen_app.cli import main

    files, _ = written
    assert main(["landmarks", files["dicom"], "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    gt = small_case.ground_truth["landmarks"]
    for name in ("left_tragus", "right_tragus"):
        lm = out["landmarks"][name]
        err = float(np.linalg.norm(np.asarray(lm["position"]) - gt[name]))
        assert err < TRAGUS_TOL_MM, (name, err)
        assert not lm["evidence"].get("flagged")
    for name in ("left_medial_canthus", "right_medial_canthus"):
        lm = out["landmarks"].get(name)
        if lm is None:
            assert name in out["missing"]
            continue
        err = float(np.linalg.norm(np.asarray(lm["position"]) - gt[name]))
        # never confidently wrong: > 3 mm must be flagged (on this head both canthi are 2.2 mm off, flagged:
        # no eyeball was accepted in the alt head's orbit, see README "Heads built by someone else")
        assert err < 3.0 or lm["evidence"].get("flagged"), (name, err)


def test_cli_parses_the_alt_commands():
    from misen_app.cli import build_parser

    a = build_parser().parse_args(["phantom", "alt-head", "out", "--seed", "3", "--json"])
    assert (a.seed, a.outdir, a.json) == (3, "out", True)
    b = build_parser().parse_args(["bench", "landmarks", "--generator", "alt", "--first", "100", "--cases", "20"])
    assert (b.generator, b.first, b.cases) == ("alt", 100, 20)
