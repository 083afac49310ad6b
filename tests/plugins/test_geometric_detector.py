"""The example plugin: a curvature-free geometric landmark detector, found through the entry point, run
from `misen landmarks --detector geometric` and `misen batch landmarks --detector geometric`.
Tuned on head phantom seed 0 (1 mm, neutral pose); checked here on held-out seeds and poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app import plugins
from misen_app.core.landmarks import LANDMARK_NAMES, LandmarkResult
from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom, write_head_phantom

from .conftest import run_misen


@pytest.fixture(scope="module")
def held_out_phantoms():
    return [generate_head_phantom(HeadPhantomParams(seed=s, rows=256, columns=256, spacing_mm=1.0, noise_hu=6.0,
                                                    yaw_deg=yaw, scan_range=(-45.0, 75.0)))
            for s, yaw in ((11, 8.0), (12, -12.0))]


def test_found_through_the_entry_point(geometric_plugin):
    assert plugins.detector_names() == ["builtin", "geometric"]
    [row] = [r for r in plugins.contributions() if r["plugin"] == "geometric_landmarks"]
    assert row["status"] == "ok" and row["version"] == "0.1.0" and row["package"] == "misen-geometric-landmarks"
    assert "misen_geometric_landmarks:manifest" in row["origin"]
    assert row["items"] == [{"kind": "landmark_detectors", "name": "geometric",
                             "ref": "misen_geometric_landmarks.detector:detect"}]
    assert plugins.landmark_detector("geometric").__module__ == "misen_geometric_landmarks.detector"
    with pytest.raises(ValueError, match="builtin, geometric"):
        plugins.landmark_detector("nope")


def test_geometric_detector_on_held_out_phantoms(geometric_plugin, held_out_phantoms):
    detect = plugins.landmark_detector("geometric")
    for ph in held_out_phantoms:
        res = detect(ph.volume)
        assert isinstance(res, LandmarkResult) and res.skin_mesh is None     # no mesh: a different method
        assert list(res.landmarks) == list(LANDMARK_NAMES) and not res.missing
        truth = ph.ground_truth["landmarks"]
        err = {n: float(np.linalg.norm(lm.position_lps - np.asarray(truth[n]))) for n, lm in res.landmarks.items()}
        assert err["right_tragus"] < 3.0 and err["left_tragus"] < 3.0, err
        assert err["right_medial_canthus"] < 8.0 and err["left_medial_canthus"] < 8.0, err
        for name, lm in res.landmarks.items():
            assert lm.evidence["detector"] == "geometric" and lm.confidence <= 0.7
            assert lm.evidence["bilateral_checks_passed"]
            # the fissure tip is not the canthal corner: the canthi are always flagged, the tragi are not
            assert lm.flagged == ("canthus" in name), (name, lm.confidence)


def test_coarse_slices_flag_everything(geometric_plugin):
    ph = generate_head_phantom(HeadPhantomParams(seed=11, rows=96, columns=96, spacing_mm=2.5,
                                                 scan_range=(-45.0, 75.0)))
    res = plugins.landmark_detector("geometric")(ph.volume)
    assert res.landmarks and all(lm.flagged for lm in res.landmarks.values())
    assert any("flagged" in w for w in res.warnings)


def test_cli_landmarks_and_batch_with_the_plugin_detector(plugin_site, tmp_path):
    db = tmp_path / "db"
    for i, seed in enumerate((13, 14)):
        ph = generate_head_phantom(HeadPhantomParams(seed=seed, rows=128, columns=128, spacing_mm=2.0,
                                                     scan_range=(-45.0, 75.0), yaw_deg=5.0 * i))
        write_head_phantom(ph, db / f"case{i}")
    r = run_misen(plugin_site, tmp_path / "data", "landmarks", str(db / "case0"), "--detector", "geometric", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert sorted(out["landmarks"]) == sorted(LANDMARK_NAMES)
    assert {v["evidence"]["detector"] for v in out["landmarks"].values()} == {"geometric"}
    truth = json.loads((db / "case0" / "ground_truth.json").read_text())["landmarks"]
    tragus = np.linalg.norm(np.array(out["landmarks"]["left_tragus"]["position"]) - truth["left_tragus"])
    assert tragus < 4.0

    r = run_misen(plugin_site, tmp_path / "data", "landmarks", str(db / "case0"), "--detector", "nope", "--json")
    assert r.returncode == 1 and "unknown landmark detector 'nope'" in r.stderr and "geometric" in r.stderr

    res = tmp_path / "res.csv"
    r = run_misen(plugin_site, tmp_path / "data", "batch", "landmarks", str(db), "--out", str(res),
                  "--workers", "1", "--detector", "geometric", "--json")
    assert r.returncode == 0, r.stderr
    from misen_app.pipelines.batch import read_results

    rows = read_results(res)
    assert sorted(rows) == ["case0", "case1"]
    assert {r["detector"] for r in rows.values()} == {"geometric"} and {r["status"] for r in rows.values()} == {"ok"}
    assert rows["case0"]["left_tragus_x"] == pytest.approx(out["landmarks"]["left_tragus"]["position"][0], abs=1e-6)
