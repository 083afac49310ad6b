"""``misen plan ...`` end to end on the synthetic head written as a MetaImage file."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from misen_app.cli import main

_spec = importlib.util.spec_from_file_location("_synth_head", Path(__file__).with_name("test_planning_presets.py"))
synth = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(synth)


@pytest.fixture(scope="module")
def case(tmp_path_factory, write_mha):
    d = tmp_path_factory.mktemp("plancli")
    vol, lm, truth = synth.build_head(spacing=1.5, yaw_deg=0.0)
    ct = write_mha(vol, d / "head.mha")
    other = vol.array.copy()
    other[0, 0, 0] += 5
    from misen_app.core.volume import Volume

    ct2 = write_mha(Volume(other, vol.voxel_to_lps), d / "other.mha")
    lm_file = d / "landmarks.json"
    lm_file.write_text(json.dumps({"landmarks": {k: list(map(float, v)) for k, v in lm.items()}}))
    return d, ct, ct2, lm_file, truth


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_new_add_check(case, capsys, tmp_path):
    d, ct, ct2, lm_file, truth = case
    plan = tmp_path / "plan.json"
    code, out, _ = run(capsys, "plan", "new", "--volume", str(ct), "--name", "through", f"--entry={synth.VESSEL_X},-20,80",
                       f"--target={synth.VESSEL_X},-20,10", "--out", str(plan), "--json")
    assert code == 0 and json.loads(out)["trajectories"][0]["name"] == "through"
    code, _, _ = run(capsys, "plan", "add", str(plan), "--name", "beside", f"--entry={synth.VESSEL_X + 12},-20,80",
                     f"--target={synth.VESSEL_X + 12},-20,10", "--diameter", "2")
    assert code == 0
    reg = tmp_path / "reg.json"
    reg.write_text(json.dumps({"ct_to_patient": np.eye(4).tolist(),
                               "fiducials_ct": [[60, 0, 0], [-60, 0, 0], [0, -80, 0], [0, 0, 80]], "fle_mm": 1.0}))
    code, out, _ = run(capsys, "plan", "check", str(plan), "--volume", str(ct), "--registration", str(reg),
                       "--critical-threshold", "150", "--landmarks", str(lm_file), "--json")
    assert code == 0
    rows = {r["name"]: r for r in json.loads(out)["trajectories"]}
    for key in ("name", "entry", "target", "length_mm", "direction", "angles_deg", "min_distance_to_critical_mm",
                "warnings", "predicted_tre_at_target_mm"):
        assert key in rows["through"]
    assert rows["through"]["length_mm"] == pytest.approx(70.0, abs=1e-9)
    # the landmark head frame: the tragi -> canthi line rises atan(5 / 90.7), tilted down by the nominal
    # canthomeatal angle (15 deg)
    from misen_app.core.planning.presets import CANTHOMEATAL_PITCH_DEG

    tilt = CANTHOMEATAL_PITCH_DEG - np.degrees(np.arctan2(5, 90.7))
    assert rows["through"]["angles_deg"]["axial"] == pytest.approx(90.0 - tilt, abs=0.1)
    assert rows["through"]["angles_deg"]["midsagittal"] == pytest.approx(0.0, abs=1e-6)
    assert rows["through"]["min_distance_to_critical_mm"] < 0
    assert any("passes through" in w for w in rows["through"]["warnings"])
    # beside: 12 mm from the vessel axis (radius 2) with a 1 mm instrument radius -> ~9 mm
    assert rows["beside"]["min_distance_to_critical_mm"] == pytest.approx(9.0, abs=1.0)
    assert not any("critical" in w or "passes" in w for w in rows["beside"]["warnings"])
    assert 0.3 < rows["through"]["predicted_tre_at_target_mm"] < 2.0
    # depths: vertical line at x=20, y=-20 through the scalp and a 6 mm skull
    assert rows["through"]["depth_from_skin_mm"] - rows["through"]["depth_from_outer_table_mm"] == pytest.approx(5.0, abs=1.0)


def test_check_refuses_other_volume(case, capsys, tmp_path):
    d, ct, ct2, lm_file, _ = case
    plan = tmp_path / "plan.json"
    assert run(capsys, "plan", "new", "--volume", str(ct), "--name", "a", "--entry=0,0,80", "--target=0,0,0",
               "--out", str(plan))[0] == 0
    code, out, err = run(capsys, "plan", "check", str(plan), "--volume", str(ct2), "--json")
    assert code == 1 and "voxel values differ" in err and json.loads(out)["error_type"] == "PlanMismatchError"
    assert f"plan plan.json was not made on {ct2}" in err  # both files named (session 6: neither was)


def test_kocher_cli(case, capsys, tmp_path):
    d, ct, _, lm_file, truth = case
    nasion = synth.nasion_truth(np.eye(3))
    code, out, _ = run(capsys, "plan", "kocher", str(ct), "--side", "left", "--landmarks", str(lm_file), "--json",
                       "--nasion=%.3f,%.3f,%.3f" % tuple(nasion), "--out", str(tmp_path / "k.json"))
    assert code == 0
    r = json.loads(out)
    entry_true, _ = synth.kocher_truth("left", np.eye(3))
    assert np.linalg.norm(np.array(r["entry"]) - entry_true) < 3.0
    assert np.linalg.norm(np.array(r["target"]) - truth["foramen_left"]) < 2.5
    assert set(r) >= {"entry", "target", "nasion", "midsagittal_plane", "evidence", "warnings"}
    assert r["landmark_source"].startswith("file")


def test_send_cli(case, capsys, tmp_path):
    d, ct, _, _, _ = case
    plan = tmp_path / "plan.json"
    run(capsys, "plan", "new", "--volume", str(ct), "--name", "a", "--entry=0,0,80", "--target=0,0,0", "--out", str(plan))
    receiver = Path(__file__).with_name("test_igtl.py")
    spec = importlib.util.spec_from_file_location("_igtl_test", receiver)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    proc = subprocess.Popen([sys.executable, "-c", mod.RECEIVER, "2"], stdout=subprocess.PIPE, text=True)
    try:
        port = int(proc.stdout.readline())
        code, out, _ = run(capsys, "plan", "send", str(plan), "--host", "127.0.0.1", "--port", str(port), "--json")
        got = json.loads(proc.communicate(timeout=20)[0].strip().splitlines()[-1])
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0 and json.loads(out)["messages"] == ["POINT:Plan", "STRING:PlanInfo"]
    np.testing.assert_allclose(got["Plan"]["positions"], [[0, 0, 80], [0, 0, 0]], atol=1e-5)


def test_haematoma_cli(case, capsys):
    d, ct, _, lm_file, truth = case
    seed = truth["haematoma_centroid"]
    code, out, _ = run(capsys, "plan", "haematoma", str(ct), "--seed=%.2f,%.2f,%.2f" % tuple(seed),
                       "--critical-threshold", "150", "--landmarks", str(lm_file), "--json")
    r = json.loads(out)
    assert code == 0 and np.linalg.norm(np.array(r["target"]) - seed) < 2.0
    assert r["min_distance_to_critical_mm"] >= 3.0 and r["haematoma_volume_ml"] > 3.0


def test_a_bad_landmarks_file_is_named(case, capsys, tmp_path):
    """Session 6: a landmarks entry that is not a number said only "could not convert string to float: 'a'"."""
    _d, ct, _ct2, _lm_file, _truth = case
    bad = tmp_path / "lm_bad.json"
    bad.write_text('{"landmarks": [{"name": "right_tragus", "position_lps": [1, 2, "a"]}]}')
    code, _out, err = run(capsys, "plan", "kocher", str(ct), "--landmarks", str(bad), "--json")
    assert code != 0 and "lm_bad.json" in err and "'a'" in err
