"""The PlanInfo a robot gets names the plan's warnings and a simulated registration (before: frame, ids and
lengths only, so a plan from unvalidated landmarks and simulated patient points looked like any other)."""

from __future__ import annotations

import json

import numpy as np

from misen_app.core.planning.igtl import SIMULATED_REGISTRATION, build_messages, plan_cautions
from misen_app.core.planning.patient_space import PlanRegistration
from misen_app.core.planning.plan_file import Plan
from misen_app.core.planning.trajectory import Trajectory


def _info(plan, frame="patient"):
    return json.loads(next(m for m in build_messages(plan, frame=frame) if m.device_name == "PlanInfo").string)


def test_plan_info_carries_warnings_and_whether_the_registration_was_simulated():
    reg = PlanRegistration(np.eye(4), np.array([[0.0, 0, 0], [50, 0, 0], [0, 50, 0]]), 1.5, 0.9,
                           "registration panel (SIMULATED patient points)")
    plan = Plan(trajectories=[Trajectory("K", [-30, -20, 80], [-4, 10, 10])], registration=reg)
    plan.registration_info = {"simulated": True}
    plan.add_warning("PLANNED FROM UNVALIDATED LANDMARKS (the user insisted): left_tragus")
    info = _info(plan)
    assert info["registration"] == {"source": reg.source, "simulated": True, "fre_mm": 0.9, "fle_mm": 1.5}
    assert info["warnings"][0].startswith("PLANNED FROM UNVALIDATED") and SIMULATED_REGISTRATION in info["warnings"]
    assert plan_cautions(plan) == info["warnings"]
    clean = Plan(trajectories=[Trajectory("K", [-30, -20, 80], [-4, 10, 10])],
                 registration=PlanRegistration(np.eye(4), source="misen register"))
    info = _info(clean)
    assert info["warnings"] == [] and info["registration"]["simulated"] is False
    assert _info(Plan(trajectories=[Trajectory("K", [-30, -20, 80], [-4, 10, 10])]), "ct")["registration"] is None


def test_plan_send_refuses_a_simulated_registration_in_the_patient_frame(tmp_path, capsys):
    """Before: `misen plan send --frame patient` sent the positions of a simulated registration (a plan saved
    after 'Simulate measurement') like measured ones, exit 0."""
    from misen_app.cli import main
    from misen_app.core.planning.plan_file import save_plan

    reg = PlanRegistration(np.eye(4), np.array([[0.0, 0, 0], [50, 0, 0], [0, 50, 0]]), 1.5, 0.9,
                           "registration panel (SIMULATED patient points)")
    plan = Plan(volume={"study_uid": "1.2", "series_uid": "1.2.3", "shape": [2, 3, 4], "spacing_mm": [1.0, 1.0, 1.0],
                        "voxel_to_lps": np.eye(4).tolist(), "sha256": "ab" * 32},
                trajectories=[Trajectory("K", [-30, -20, 80], [-4, 10, 10])], registration=reg)
    plan.registration_info = {"simulated": True}
    path = save_plan(plan, tmp_path / "p.json")
    code = main(["plan", "send", str(path), "--frame", "patient", "--port", "1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 3 and out["refused"] is True and "SIMULATED" in out["error"]
    # a measured registration given instead is not taken for simulated (the plan's record was of the other)
    (tmp_path / "reg.json").write_text(json.dumps({"ct_to_patient": np.eye(4).tolist(), "fiducials_ct": [],
                                                    "fle_mm": 1.0}))
    code = main(["plan", "send", str(path), "--frame", "patient", "--registration", str(tmp_path / "reg.json"),
                 "--port", "1", "--timeout", "0.2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and "no OpenIGTLink peer" in out["error"]  # it tried to send: nothing listens on port 1
    code = main(["plan", "send", str(path), "--frame", "patient", "--allow-simulated", "--port", "1",
                 "--timeout", "0.2", "--json"])
    assert code == 1 and "no OpenIGTLink peer" in json.loads(capsys.readouterr().out)["error"]
