"""Real DICOM peers on loopback for the networking (and network GUI) tests: Orthanc (Debian ``orthanc``) as the PACS and
dcmtk's ``storescu``/``echoscu`` (Debian ``dcmtk``) as the scanner. Everything binds 127.0.0.1, every
process is bounded in time and stopped at the end; the tests skip with the reason when a binary is missing
(``packaging/setup_env.sh`` installs both)."""

from __future__ import annotations

import contextlib
import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from misen_app.core.volume import Volume

ORTHANC_AET = "ORTHANC"
OUR_AET = "MISEN"
PATIENT_ID = "NETPID4711"
PATIENT_NAME = "NETWORK^PATIENT"


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def need(binary: str) -> str:
    path = shutil.which(binary)
    if path is None:
        pytest.skip(f"{binary} is not installed (Debian packages orthanc, dcmtk: packaging/setup_env.sh)")
    return path


def wait_echo(port: int, aet: str, timeout: float = 20.0) -> None:
    from misen_app.io.dicom_net.scu import DicomNetError, echo

    deadline = time.monotonic() + timeout
    while True:
        try:
            if echo("127.0.0.1", port, aet, timeout=2)["ok"]:
                return
        except DicomNetError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{aet} did not answer C-ECHO on port {port} within {timeout} s")
        time.sleep(0.2)


def make_volume() -> Volume:
    """5 slices of 64 x 64, 0.8 x 0.8 x 2.5 mm, a known HU ramp (every voxel value is checkable)."""
    k, j, i = np.indices((5, 64, 64))
    arr = (-1000 + 7 * i + 11 * j + 97 * k).astype(np.float32)
    return Volume.from_spacing(arr, (0.8, 0.8, 2.5), (-25.0, -25.0, 10.0))



def write_series(out: Path) -> dict:
    from misen_app.io.dicom_writer import write_ct_series
    import pydicom

    vol = make_volume()
    files = write_ct_series(vol, out, patient_name=PATIENT_NAME, patient_id=PATIENT_ID,
                            series_description="NET HEAD", study_description="NET STUDY")
    ds = pydicom.dcmread(files[0], stop_before_pixels=True)
    return {"dir": out, "files": files, "volume": vol, "study_uid": str(ds.StudyInstanceUID),
            "series_uid": str(ds.SeriesInstanceUID)}


@contextlib.contextmanager
def running_orthanc(root: Path, files):
    """An Orthanc PACS on 127.0.0.1 holding ``files`` (sent with dcmtk's storescu). It knows our AE
    title MISEN at 127.0.0.1:``move_port`` as a C-MOVE destination and allows it find/move/get."""
    exe = need("Orthanc")
    storescu = need("storescu")
    port, http_port, move_port = free_port(), free_port(), free_port()
    config = {
        "Name": "MISEN-TEST-PACS", "StorageDirectory": str(root / "storage"), "IndexDirectory": str(root / "index"),
        "DicomAet": ORTHANC_AET, "DicomPort": port, "HttpPort": http_port, "HttpServerEnabled": False,
        "RemoteAccessAllowed": False, "AuthenticationEnabled": False, "DicomServerEnabled": True,
        "DicomCheckCalledAet": False, "DicomAlwaysAllowEcho": True, "DicomAlwaysAllowStore": True,
        "DicomModalities": {"misen": {"AET": OUR_AET, "Host": "127.0.0.1", "Port": move_port, "AllowEcho": True,
                                      "AllowFind": True, "AllowMove": True, "AllowGet": True, "AllowStore": True}},
        "Plugins": [], "StorageCompression": False, "DicomScuTimeout": 10, "SaveJobs": False,
        "DicomAssociationCloseDelay": 0,
    }
    cfg = root / "orthanc.json"
    cfg.write_text(json.dumps(config))
    log = open(root / "orthanc.log", "wb")
    proc = subprocess.Popen([exe, str(cfg)], stdout=log, stderr=subprocess.STDOUT, cwd=root)
    try:
        wait_echo(port, ORTHANC_AET)
        r = subprocess.run([storescu, "-aet", "SCANNER", "-aec", ORTHANC_AET, "127.0.0.1", str(port),
                            *map(str, files)], capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        yield {"port": port, "aet": ORTHANC_AET, "move_port": move_port, "root": root}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        log.close()


def load_indexed(row) -> Volume:
    from misen_app.io.loader import load_volume

    return load_volume(Path(row["source_path"]), series_uid=row["series_instance_uid"])
