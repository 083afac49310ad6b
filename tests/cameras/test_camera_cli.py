"""The CLI contracts of issue 10: cameras list, calibrate, triangulate, demo rig (small)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from misen_app.cli import main


def _run(capsys, argv):
    code = main(argv)
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_cameras_list(capsys):
    code, doc = _run(capsys, ["cameras", "list", "--json"])
    assert code == 0
    assert set(doc) >= {"devices", "files", "folders", "simulated"}
    assert len(doc["simulated"]) == 5


def test_calibrate_and_triangulate_contract(tmp_path, capsys, rendered_rig):
    import cv2

    rig, board, images = rendered_rig
    dirs = []
    for cid, views in images.items():
        d = tmp_path / cid
        d.mkdir()
        for k, img in views.items():
            cv2.imwrite(str(d / k), img)
        dirs.append(str(d))
    cal = tmp_path / "cal.json"
    code, doc = _run(capsys, ["calibrate", "--images", *dirs, "--board", "charuco", "--squares", "7x5",
                              "--square-mm", "30", "--marker-mm", "22", "--dictionary", "DICT_5X5_100",
                              "--out", str(cal), "--json"])
    assert code == 0
    assert doc["rig_rms_px"] < 0.5
    assert [c["id"] for c in doc["cameras"]] == ["cam0", "cam1", "cam2"]
    for c in doc["cameras"]:
        assert set(c) >= {"id", "rms_px", "K", "dist", "views_used", "views_rejected"}
        assert c["rms_px"] < 0.5 and c["views_used"] >= 8
    written = json.loads(cal.read_text())
    assert written["format"] == "misen-calibration" and len(written["cameras"]) == 3
    # triangulate a known point (rig frame = cam0's calibrated frame; truth mapped through the true poses)
    from misen_app.core.photogrammetry.calibration_file import read_calibration
    from misen_app.core.photogrammetry.rig_demo import world_to_rig

    cams = read_calibration(cal)
    w2r = world_to_rig(rig.cameras, cams)
    X = np.array([10.0, -60.0, 20.0])
    views = {"p": {c.id: [float(v) for v in c.project(X)[0]] for c in rig.cameras},
             "alone": {"cam1": [300.0, 200.0]}}
    vf = tmp_path / "views.json"
    vf.write_text(json.dumps({"points": views, "sigma_px": 0.5}))
    code, doc = _run(capsys, ["triangulate", "--calibration", str(cal), "--points", str(vf), "--json"])
    assert code == 0
    p = doc["points"]["p"]
    assert set(p) >= {"position", "covariance", "reprojection_rms_px", "views"}
    assert p["views"] == 3 and np.array(p["covariance"]).shape == (3, 3)
    assert np.linalg.norm(np.array(p["position"]) - (w2r[:3, :3] @ X + w2r[:3, 3])) < 1.0
    assert doc["points"]["alone"]["position"] is None and doc["points"]["alone"]["views"] == 1


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "cal.json"
    bad.write_text('{"format": "misen-calibration", "version": 1, "cameras": []}')
    vf = tmp_path / "v.json"
    vf.write_text('{"points": {}}')
    code = main(["triangulate", "--calibration", str(bad), "--points", str(vf), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and "cal.json" in out["error"] and "cameras" in out["error"]


def test_demo_rig_small(capsys):
    code, doc = _run(capsys, ["demo", "rig", "--cameras", "5", "--seed", "3", "--noise-px", "0.5",
                              "--size", "480x270", "--views", "15", "--monitor-s", "5", "--json"])
    assert code == 0
    assert set(doc) >= {"calibration_rms_px", "triangulation_error_mm", "registration", "movement"}
    assert set(doc["triangulation_error_mm"]) >= {"mean", "max"}
    assert set(doc["registration"]) >= {"fre_rms_mm", "tre_mean_mm", "tre_max_mm"}
    assert set(doc["movement"]) >= {"shift_mm", "alarm"}
    assert doc["calibration_rms_px"] < 0.5
    # low resolution (480x270): looser than the 1280x720 acceptance figures
    assert doc["triangulation_error_mm"]["max"] < 2.5
    assert doc["registration"]["tre_max_mm"] < 3.0
    assert doc["movement"]["alarm"] is True and doc["movement"]["alarm_delay_s"] < 1.0
    assert doc["movement"]["noise_run_alarm_samples"] == 0
