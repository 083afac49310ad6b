"""Issue 9 section 1-2: the varied phantom population and its ground truth by anatomy (phantoms.truth)."""

from __future__ import annotations

import ast
from dataclasses import replace
from pathlib import Path

import numpy as np

from misen_app.phantoms.anatomy import HeadModel, Side, sample_anatomy, sample_varied_anatomy
from misen_app.phantoms.truth import landmarks_head, medial_commissure, tragus_apex


def _skin(m, p):
    return float(m.skin(*(np.array([v], np.float32) for v in p))[0])


def test_truth_is_defined_by_the_construction_not_the_finder():
    src = Path(__file__).resolve().parents[2] / "misen_app" / "phantoms" / "truth.py"
    names = {n.module for n in ast.walk(ast.parse(src.read_text())) if isinstance(n, ast.ImportFrom) and n.module}
    assert not any(n.startswith("misen_app.core") for n in names), names


def test_medial_commissure_is_where_the_lid_margins_meet():
    m = HeadModel(sample_varied_anatomy(7, "open"))
    for side, sx in (("left", 1.0), ("right", -1.0)):
        geo = m.geo[side]
        p = medial_commissure(m, side)
        assert abs(_skin(m, p)) < 1e-3                          # on the skin surface
        q = p * np.array([sx, 1.0, 1.0])                        # into left-side (|x|) coordinates
        d = q - np.array(geo.eye_c)
        az = np.arctan2(d[0], -d[1])
        el = np.arctan2(d[2], np.hypot(d[0], d[1]))
        # the margins meet at the fissure's nasal end: azimuth -theta_m, elevation centre(-1) = 0
        assert abs(np.degrees(az + geo.theta_m)) < 3.0, np.degrees(az + geo.theta_m)
        assert abs(np.degrees(el)) < 4.0
        c, up, lo = m.fissure_margins(geo, np.float32(-1.0))
        assert float(up) == float(lo) == float(c)               # the two margins meet there


def test_tragus_apex_is_the_most_lateral_point_of_the_tragus():
    m = HeadModel(sample_varied_anatomy(11))
    for side, sx in (("left", 1.0), ("right", -1.0)):
        p = tragus_apex(m, side)
        assert abs(_skin(m, p)) < 1e-3
        geo = m.geo[side]
        # skin points on the tragus's own surface around the apex: none lies more lateral
        rng = np.random.default_rng(0)
        c = geo.tragus_c * np.array([sx, 1.0, 1.0])
        pts = c + rng.uniform(-1, 1, (4000, 3)) * np.array([8.0, 4.5, 6.0])
        f = m.skin(*(pts[:, i].astype(np.float32) for i in range(3)))
        on = np.abs(f) < 0.15
        own = np.abs(m._tragus(np.abs(pts[:, 0]).astype(np.float32), pts[:, 1].astype(np.float32),
                               pts[:, 2].astype(np.float32), geo)) < 0.6
        sel = pts[on & own]
        assert sel.shape[0] > 20
        assert np.max(sx * sel[:, 0]) <= sx * p[0] + 0.3


def test_sides_vary_independently_and_asymmetry_is_on():
    a = sample_varied_anatomy(3)
    assert a.left != a.right
    lm = landmarks_head(HeadModel(a))
    mirror = np.array([-1.0, 1.0, 1.0])
    assert np.linalg.norm(lm["left_medial_canthus"] - lm["right_medial_canthus"] * mirror) > 0.3
    assert np.linalg.norm(lm["left_tragus"] - lm["right_tragus"] * mirror) > 0.3
    # changing only the right side leaves the left landmarks exactly where they were
    b = replace(a, right=replace(a.right, theta_m=a.right.theta_m + 0.05, tragus_d=(0.5, 0.5, 0.5)))
    lm2 = landmarks_head(HeadModel(b))
    np.testing.assert_allclose(lm2["left_medial_canthus"], lm["left_medial_canthus"], atol=1e-6)
    np.testing.assert_allclose(lm2["left_tragus"], lm["left_tragus"], atol=1e-6)
    assert np.linalg.norm(lm2["right_medial_canthus"] - lm["right_medial_canthus"]) > 0.3
    # without asymmetry both sides share the person's values
    s = sample_varied_anatomy(3, asymmetry=False)
    assert s.left.theta_m == s.right.theta_m and s.left.eye_d == s.right.eye_d


def test_population_covers_the_variations():
    pop = [sample_varied_anatomy(s) for s in range(60)]
    sides = [a.left for a in pop] + [a.right for a in pop]
    assert sum(sd.hood_mm > 0 for sd in sides) >= 8
    assert sum(sd.epicanthus_mm > 0 for sd in sides) >= 2
    assert sum(sd.swelling_mm > 0 for sd in sides) >= 4
    depth = [sd.eye_d[1] for sd in sides]
    assert min(depth) < -2.0 and max(depth) > 2.0                     # prominent and deep-set eyes
    assert np.ptp([sd.lateral_rise_mm for sd in sides]) > 4.0         # fissure tilt
    assert np.ptp([sd.ear_tilt_deg for sd in sides]) > 8.0            # ear protrusion
    assert np.ptp([a.nasal_bridge_mm for a in pop]) > 4.0
    # the classic phantom is unchanged by all this: symmetric, default sides
    c = sample_anatomy(5)
    assert c.left == c.right == Side()


def test_artefacts_and_field_of_view(tmp_path):
    from misen_app.phantoms.head import HeadPhantomParams, PhantomError, generate_head_phantom

    kw = dict(seed=4, spacing_mm=2.5, rows=100, columns=100, noise_hu=0.0, scan_range=(-100.0, 60.0), varied=True,
              vessels=False)
    plain = generate_head_phantom(HeadPhantomParams(**kw)).volume
    art = generate_head_phantom(HeadPhantomParams(**kw, artefacts=("bandage", "collar", "dental", "motion"))).volume
    diff = np.abs(art.array - plain.array)
    assert diff.max() > 500                               # streaks / metal
    assert (diff > 50).mean() > 0.002
    shifted = generate_head_phantom(HeadPhantomParams(**{**kw, "rows": 76, "columns": 76}, fov_shift_mm=(60.0, 0.0)))
    vis = shifted.ground_truth["landmark_visibility"]
    assert not vis["right_tragus"] and shifted.ground_truth["landmark_notes"]["right_tragus"] == "outside the field of view"
    try:
        HeadPhantomParams(artefacts=("smoke",)).validate()
        raise AssertionError("unknown artefact accepted")
    except PhantomError:
        pass


def _ct_skin_distance(m, p, sp=1.0, half=8.0, offset=0.0):
    """Distance (mm) from ``p`` (head coordinates) to the CT's skin of the head around it: the block
    rasterised as the phantom paints it (skin tissue, outside air, partial volume) at ``sp`` mm voxels,
    the -400 HU surface of the head's own tissue (the largest component; islands of partial volume in
    the air are not the head's skin)."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    from misen_app.phantoms.raster import Layer, rasterize

    n = int(round(2 * half / sp)) + 1
    v2h = np.eye(4)
    v2h[:3, :3] *= sp
    v2h[:3, 3] = np.asarray(p) - half + offset
    layers = [Layer("skin", 2, 40.0, "skin", 0.0, solid=True), Layer("outside", 0, -1000.0, "skin", 0.0, sign=-1.0)]
    hu, _, _ = rasterize({"skin": m.skin}, layers, v2h, (n, n, n), block=8)
    lab, nl = ndimage.label(hu > -400.0)
    big = 1 + int(np.argmax(ndimage.sum(np.ones_like(hu), lab, range(1, nl + 1))))
    verts, *_ = marching_cubes(np.where((lab == big) | (hu <= -400.0), hu, -1000.0), -400.0)
    return float(np.min(np.linalg.norm(verts[:, ::-1] * sp + v2h[:3, 3] - p, axis=1)))


def test_medial_canthus_truth_lies_on_the_ct_skin_of_the_lids():
    """The commissure is on the skin the CT shows: for varied heads (open, closed, partly open eyes;
    hooded lids, epicanthic folds, swelling) within 0.85 mm of the head's -400 HU surface at 1 mm voxels
    (two grid offsets). Head-5 failed this on bench seeds 13 (a hood's sliver in air, 1.5-1.8 mm) and
    37 (the back of an epicanthic web, 1.0-1.5 mm)."""
    from misen_app.phantoms.anatomy import _ear_offset

    seen = {"hood": 0, "epicanthus": 0, "swelling": 0, "plain": 0}
    for seed in (1, 2, 4, 6, 13, 21, 37, 40):          # landmark bench tuning seeds (eyes: seed % 3)
        eyes = ("open", "closed", "partial")[seed % 3]
        m = HeadModel(replace(sample_varied_anatomy(seed, eyes), right_ear_offset=_ear_offset(seed, 2.0)))
        for side in ("left", "right"):
            sd = m.geo[side].sd
            kind = ("hood" if sd.hood_mm > 0 else "epicanthus" if sd.epicanthus_mm > 0
                    else "swelling" if sd.swelling_mm > 0 else "plain")
            seen[kind] += 1
            p = medial_commissure(m, side)
            assert abs(_skin(m, p)) < 1e-3
            d = max(_ct_skin_distance(m, p), _ct_skin_distance(m, p, offset=0.37))
            assert d < 0.85, (seed, side, kind, d)
    assert all(v >= 2 for v in seen.values()), seen
