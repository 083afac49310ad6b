"""The ``misen register --json`` document is a registration that planning can use as it is."""

from __future__ import annotations

import json

import numpy as np

from misen_app.cli import main
from misen_app.core.planning.patient_space import registration_from_json


def test_register_json_carries_fiducials_for_plan_tre(tmp_path, capsys):
    rng = np.random.default_rng(3)
    ct = {"1": [0, 0, 0], "2": [100, 0, 0], "3": [0, 100, 0], "4": [0, 0, 100], "5": [40, 40, 40]}
    theta = np.deg2rad(20)
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    shift = np.array([10.0, -20.0, 5.0])
    (tmp_path / "ct.csv").write_text("id,x,y,z\n" + "".join(f"{k},{v[0]},{v[1]},{v[2]}\n" for k, v in ct.items()))
    pat = {k: rot @ np.asarray(v, float) + shift + rng.normal(scale=0.5, size=3) for k, v in ct.items()}
    (tmp_path / "pat.csv").write_text("id,x,y,z\n" + "".join(f"{k},{v[0]},{v[1]},{v[2]}\n" for k, v in pat.items()))
    assert main(["register", "--moving", str(tmp_path / "ct.csv"), "--fixed", str(tmp_path / "pat.csv"),
                 "--fiducials", "1,2,3,4", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(doc["fiducials_ct"], [ct[k] for k in ("1", "2", "3", "4")], atol=1e-9)
    (tmp_path / "reg.json").write_text(json.dumps(doc))
    reg = registration_from_json(tmp_path / "reg.json")
    assert reg.fiducials_ct.shape == (4, 3)
    assert np.isclose(reg.fle_mm, doc["fle_estimate"], atol=1e-12)
    np.testing.assert_allclose(reg.ct_to_patient, doc["matrix"], atol=1e-12)
    # The prediction at the target is the one ``misen register`` printed.
    pred = float(reg.predicted_tre_mm(np.asarray(ct["5"], float))[0])
    assert np.isclose(pred, doc["predicted_tre"]["per_target"]["5"], rtol=1e-6)
