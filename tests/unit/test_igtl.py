"""OpenIGTLink hand-off against a real pyigtl server in another process (loopback, bounded timeouts)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from misen_app.core.planning.igtl import IGTLSendError, send_plan
from misen_app.core.planning.patient_space import PlanRegistration
from misen_app.core.planning.plan_file import Plan
from misen_app.core.planning.trajectory import Trajectory

RECEIVER = r"""
import json, socket, sys, time
import pyigtl
s = socket.socket(); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
srv = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
print(port, flush=True)
got, t0 = {}, time.time()
wait_s = float(sys.argv[2]) if len(sys.argv) > 2 else 15.0
while time.time() - t0 < wait_s and len(got) < int(sys.argv[1]):
    for m in srv.get_latest_messages():
        d = {"type": m._message_type}
        if m._message_type == "TRANSFORM": d["matrix"] = m.matrix.tolist()
        if m._message_type == "POINT":
            d["positions"] = [[float(v) for v in p] for p in m.positions]; d["names"] = list(m.names)
        if m._message_type == "STRING": d["string"] = m.string
        got[m.device_name] = d
    time.sleep(0.01)
print(json.dumps(got), flush=True)
srv.stop()
"""


def _receiver(n_messages):
    proc = subprocess.Popen([sys.executable, "-c", RECEIVER, str(n_messages)], stdout=subprocess.PIPE, text=True)
    port = int(proc.stdout.readline())
    return proc, port


def _plan():
    m = np.eye(4)
    m[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    m[:3, 3] = [100, 0, -20]
    return Plan(trajectories=[Trajectory("Kocher right", [-30, -20, 80], [-4, 10, 10], diameter_mm=3.0)],
                registration=PlanRegistration(m))


@pytest.mark.parametrize("frame", ["ct", "patient"])
def test_send_plan_to_real_peer(frame):
    proc, port = _receiver(3)
    try:
        plan = _plan()
        rep = send_plan(plan, "127.0.0.1", port, frame=frame, connect_timeout_s=5, send_timeout_s=5)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    got = json.loads(out.strip().splitlines()[-1])
    assert rep.messages == ("TRANSFORM:CTToPatient", "POINT:Plan", "STRING:PlanInfo")
    np.testing.assert_allclose(got["CTToPatient"]["matrix"], plan.registration.ct_to_patient, atol=1e-5)
    pts = np.array(got["Plan"]["positions"])
    want = np.array([[-30, -20, 80], [-4, 10, 10.0]])
    if frame == "patient":
        want = plan.registration.to_patient(want)
    np.testing.assert_allclose(pts, want, atol=1e-4)
    assert got["Plan"]["names"] == ["Kocher right:entry", "Kocher right:target"]
    info = json.loads(got["PlanInfo"]["string"])
    assert info["frame"] == frame and info["coordinates"] == "LPS"


def test_no_peer_times_out():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens here
    with pytest.raises(IGTLSendError, match="no OpenIGTLink peer"):
        send_plan(_plan(), "127.0.0.1", port, connect_timeout_s=0.5)


def test_patient_frame_needs_registration():
    plan = Plan(trajectories=[Trajectory("a", [0, 0, 0], [0, 0, 10])])
    with pytest.raises(IGTLSendError, match="registration"):
        send_plan(plan, "127.0.0.1", 1, frame="patient", connect_timeout_s=0.2)
