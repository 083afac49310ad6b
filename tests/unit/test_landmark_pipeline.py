"""The landmark steps and the whole pipeline on the analytic head (exact truth), incl. pose and noise."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks import LANDMARK_NAMES, localize_landmarks
from misen_app.core.landmarks.candidates import canthus_candidates, tragus_candidates
from misen_app.core.landmarks.clustering import assign_region
from misen_app.core.landmarks.curvature import compute_curvature
from misen_app.core.landmarks.synthetic import make_synthetic_head
from misen_app.core.surface import extract_isosurface
from misen_app.core.volume import Volume
from misen_app.pipelines.progress import CancelToken, Cancelled


@pytest.fixture(scope="module")
def posed_head():
    return make_synthetic_head(1.0, yaw_deg=25.0, pitch_deg=12.0, roll_deg=-8.0, noise_hu=15.0, seed=3)


def test_pipeline_finds_all_four(posed_head):
    res = localize_landmarks(posed_head.volume)
    assert set(res.landmarks) == set(LANDMARK_NAMES)
    assert res.missing == {}
    for name, truth in posed_head.landmarks.items():
        lm = res.landmarks[name]
        err = np.linalg.norm(lm.position_lps - truth)
        # the analytic groove has no pit where the lids meet, so the canthus's final corner refinement
        # may slide along it (canthus.refine_corner); the head phantom is the accuracy reference
        assert err < (1.2 if "tragus" in name else 2.5), (name, err)
        assert lm.status == "auto"
        if "tragus" in name:
            assert lm.confidence >= 0.5 and not lm.flagged
        else:
            # the analytic head has grooves for eyes and no eyeballs: its canthi cannot be confirmed by a
            # globe, so they are flagged with that reason (never confidently placed on curvature alone)
            assert lm.flagged and "eyeball" in lm.evidence["flag_reason"], lm.evidence.get("flag_reason")
        assert lm.evidence["step"] in ("canthus", "tragus")
    for step in ("segmentation", "orientation", "ear_canals", "surface", "curvature", "canthus", "tragus"):
        assert res.timings_s[step] >= 0
    d = res.to_dict()
    assert set(d) >= {"landmarks", "missing", "timings_s"}
    assert len(d["landmarks"]["left_tragus"]["position"]) == 3
    # head frame: lateral axis from the ear canals matches the pose within a few degrees
    cos = abs(float(res.head_to_lps[:, 0] @ posed_head.head_to_lps[:, 0]))
    assert cos > np.cos(np.radians(3.0))


def test_missing_ears_are_reported_not_invented():
    head = make_synthetic_head(1.0, ears=False)
    res = localize_landmarks(head.volume)
    assert "right_tragus" in res.missing and "left_tragus" in res.missing
    assert "canal" in res.missing["right_tragus"]
    for name in ("right_medial_canthus", "left_medial_canthus"):
        assert np.linalg.norm(res.landmarks[name].position_lps - head.landmarks[name]) < 2.5


def test_cancel_and_bad_input(posed_head):
    tok = CancelToken()
    tok.cancel()
    with pytest.raises(Cancelled):
        localize_landmarks(posed_head.volume, cancel=tok)
    with pytest.raises(TypeError):
        localize_landmarks(np.zeros((10, 10, 10)))


def test_candidate_signs_on_bump_and_groove():
    # a plane with a 5 mm bump (tragus-like) and a 2 mm-radius groove (canthus-like)
    n = 64
    ax = np.arange(n) - (n - 1) / 2
    z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")
    surf = -10.0 + 4.0 * np.exp(-((x - 12) ** 2 + y ** 2) / (2 * 2.5 ** 2))
    groove = np.sqrt((x + 12) ** 2 + (z - (-10.0)) ** 2) - 2.0
    sdf = -np.maximum(z - surf, -groove)  # solid below the surface, groove cut into it
    vol = Volume.from_spacing(np.clip(sdf * 1000, -1000, 1000).astype(np.float32), (1, 1, 1), (ax[0],) * 3)
    mesh = extract_isosurface(vol, 0.0)
    c = compute_curvature(mesh, radius_mm=2.0)
    p = mesh.points
    top = (np.abs(p[:, 0] - 12) < 1.5) & (np.abs(p[:, 1]) < 1.5) & (p[:, 2] > -7)
    assert np.all(c.mean[top] > 0) and np.all(c.gaussian[top] > 0.01)
    assert tragus_candidates(c, 0.012)[top].mean() > 0.9
    floor = (np.abs(p[:, 0] + 12) < 0.8) & (np.abs(p[:, 1]) < 20) & (p[:, 2] < -11)
    assert floor.sum() > 10
    assert canthus_candidates(c, 0.045)[floor].mean() > 0.9
    flat = (np.abs(p[:, 0]) < 3) & (np.abs(p[:, 1]) < 20) & (np.abs(p[:, 2] + 10) < 0.6)
    assert not canthus_candidates(c, 0.045)[flat].any() and not tragus_candidates(c, 0.012)[flat].any()


def test_region_assignment():
    assert assign_region(np.array([-75.0, 0.0, 0.0]), 80, 100) == "right_ear"
    assert assign_region(np.array([74.0, -5.0, 0.0]), 80, 100) == "left_ear"
    assert assign_region(np.array([-25.0, -85.0, 0.0]), 80, 100) == "right_eye"
    assert assign_region(np.array([25.0, -85.0, 0.0]), 80, 100) == "left_eye"
    assert assign_region(np.array([2.0, -95.0, 0.0]), 80, 100) == "nose"


def test_local_skin_mesh_is_native_resolution_on_the_same_surface():
    from misen_app.core.landmarks.pipeline import _local_skin_mesh_fn

    n, sp, radius = 72, 0.5, 14.0
    g = (np.arange(n) - (n - 1) / 2) * sp
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    arr = np.where(np.sqrt(x * x + y * y + z * z) < radius, 40.0, -1000.0).astype(np.float32)
    vol = Volume.from_spacing(arr, (sp, sp, sp), origin_lps=(g[0], g[0], g[0]))
    stride = np.array([2, 2, 2])
    mask_c = arr[::2, ::2, ::2] > -400.0
    assert _local_skin_mesh_fn(vol, mask_c, stride, -400.0, 1) is None      # mesh already native
    local = _local_skin_mesh_fn(vol, mask_c, stride, -400.0, 2)
    mesh = local(np.array([radius, 0.0, 0.0]))
    p = np.asarray(mesh.points)
    assert mesh.n_points > 200
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), radius, atol=0.35)
    assert np.max(np.linalg.norm(p - [radius, 0.0, 0.0], axis=1)) < 16.0 * np.sqrt(3) + 1.0
    edges = mesh.extract_all_edges().compute_cell_sizes(length=True, area=False, volume=False)["Length"]
    assert float(np.mean(edges)) < 0.7      # native 0.5 mm voxels (the strided mesh: ~1 mm)


def test_canthus_fallback_from_the_other_side_lands_on_the_face_flagged():
    """A canthus with no eyeball and no lid cluster is placed 32 mm from the other one along the head's
    lateral axis, on the most anterior skin point there, and flagged (regression: an index error
    crashed the whole finder, and with it the batch rows, on small phantoms without eyeballs)."""
    from misen_app.core.landmarks.pipeline import (FALLBACK_LINE_MM, INTERCANTHAL_TYPICAL_MM, Landmark,
                                                   _fallback_from_other_side, _Frame)

    x, z = np.meshgrid(np.arange(-40.0, 40.5, 1.0), np.arange(-10.0, 10.5, 1.0))
    face = np.c_[x.ravel(), np.full(x.size, -80.0), z.ravel()]           # anterior skin (LPS: -y)
    back = face * np.array([1.0, -1.0, 1.0])                              # posterior skin
    pts = np.r_[back, face]
    left = Landmark("left_medial_canthus", np.array([16.0, -83.0, 2.0]), 0.9, "auto", {})
    landmarks, missing = {"left_medial_canthus": left}, {"right_medial_canthus": "no eyeball"}
    unexplained = {"right_medial_canthus": "no eyeball and no cluster"}
    _fallback_from_other_side(landmarks, missing, unexplained, pts, _Frame(np.eye(3), np.zeros(3)))
    right = landmarks["right_medial_canthus"]
    p = right.position_lps
    assert p[1] == -80.0 and np.hypot(p[0] - (16.0 - INTERCANTHAL_TYPICAL_MM), p[2] - 2.0) <= FALLBACK_LINE_MM
    assert right.evidence["flagged"] and "intercanthal" in right.evidence["flag_reason"]
    assert 3.0 <= right.evidence["snap_mm"] <= np.hypot(3.0, FALLBACK_LINE_MM) and right.confidence < 0.5
    assert "right_medial_canthus" not in missing
