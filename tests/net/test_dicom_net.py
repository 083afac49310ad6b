"""DICOM networking against real peers on loopback: dcmtk's storescu/echoscu as the scanner sending to
`misen dicom listen`, Orthanc as the PACS for C-FIND, C-MOVE and C-GET (issue 14)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from misen_app.io.study_index import StudyIndex

from .peers import OUR_AET, PATIENT_ID, PATIENT_NAME, free_port, load_indexed, need

REPO = Path(__file__).resolve().parents[2]


def _env(data_dir: Path) -> dict:
    env = dict(os.environ)
    env["MISEN_DATA_DIR"] = str(data_dir)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _assert_same_volume(vol, expected):
    assert vol.shape == expected.shape
    np.testing.assert_allclose(vol.voxel_to_lps, expected.voxel_to_lps, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(vol.array, np.float32), expected.array)


def test_storescu_to_misen_listen_files_series_and_refuses_unknown_caller(tmp_path, monkeypatch, capsys, ct_series):
    from misen_app.cli import main

    storescu, echoscu = need("storescu"), need("echoscu")
    data = tmp_path / "data"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "misen_app", "dicom", "listen", "--port", str(port), "--aet",
                             OUR_AET, "--allow", "SCANNER@127.0.0.1", "--bind", "127.0.0.1", "--quiet-seconds", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(data))
    try:
        line = proc.stdout.readline()
        assert line.strip() == f"listening on {port} as {OUR_AET}", (line, proc.stderr.read() if proc.poll() else "")
        assert subprocess.run([echoscu, "-aet", "SCANNER", "-aec", OUR_AET, "127.0.0.1", str(port)],
                              capture_output=True, timeout=20).returncode == 0
        # an unknown calling AE title is rejected before anything is stored
        bad = subprocess.run([storescu, "-aet", "INTRUDER", "-aec", OUR_AET, "127.0.0.1", str(port),
                              str(ct_series["files"][0])], capture_output=True, text=True, timeout=20)
        assert bad.returncode != 0 and "Calling AE Title Not Recognized" in bad.stderr, bad.stderr
        ok = subprocess.run([storescu, "-aet", "SCANNER", "-aec", OUR_AET, "127.0.0.1", str(port),
                             *map(str, ct_series["files"])], capture_output=True, text=True, timeout=30)
        assert ok.returncode == 0, ok.stderr
        index = StudyIndex(data / "studies.sqlite")
        row = _wait(lambda: next((r for r in index.list_series()
                                  if r["series_instance_uid"] == ct_series["series_uid"]), None), 15, "filing")
        # the contract: `misen studies list --json` lists the received series by series_instance_uid
        monkeypatch.setenv("MISEN_DATA_DIR", str(data))
        capsys.readouterr()
        assert main(["studies", "list", "--json"]) == 0
        listed = json.loads(capsys.readouterr().out)
        assert ct_series["series_uid"] in [r["series_instance_uid"] for r in listed["series"]]
        assert row["n_slices"] == 5 and row["patient_id"] == PATIENT_ID
        _assert_same_volume(load_indexed(row), ct_series["volume"])
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        err = proc.stderr.read()
        proc.stdout.close()
        proc.stderr.close()
    assert rc == 0
    assert "INTRUDER" in err  # the refusal is logged (AE title and host; no patient data)
    assert PATIENT_NAME.split("^")[0] not in err and PATIENT_ID not in err


def test_series_is_receiving_until_quiet_then_filed_whole(tmp_path, ct_series):
    """Three of five slices arrive: the series is listed as receiving and is not openable; after the quiet
    period it is filed; the late two slices re-file it with all five."""
    storescu = need("storescu")
    from misen_app.io.dicom_net.scp import StorageSCP

    index = StudyIndex(tmp_path / "s.sqlite")
    with StorageSCP(port=0, bind="127.0.0.1", storage_dir=tmp_path / "rx", index=index, quiet_seconds=1.0,
                    thumbnails=False) as scp:
        files = [str(f) for f in ct_series["files"]]
        assert subprocess.run([storescu, "-aec", OUR_AET, "127.0.0.1", str(scp.port), *files[:3]],
                              capture_output=True, timeout=20).returncode == 0
        receiving = index.list_receiving()
        assert [r["series_instance_uid"] for r in receiving] == [ct_series["series_uid"]]
        assert index.list_series() == []  # not openable while it is arriving
        row = _wait(lambda: index.list_series(), 10, "quiet filing")[0]
        assert row["n_slices"] == 3 and index.list_receiving() == []
        assert subprocess.run([storescu, "-aec", OUR_AET, "127.0.0.1", str(scp.port), *files[3:]],
                              capture_output=True, timeout=20).returncode == 0
        _wait(lambda: index.list_series() and index.list_series()[0]["n_slices"] == 5, 10, "re-filing")
    assert not list((tmp_path / "rx" / ".incoming").iterdir())  # no partial files left


def test_find_then_move_and_get_from_orthanc(tmp_path, monkeypatch, capsys, orthanc, ct_series):
    from misen_app.cli import main

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    common = ["127.0.0.1", str(orthanc["port"]), "--called-aet", orthanc["aet"], "--timeout", "10"]
    assert main(["dicom", "echo", *common, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True

    assert main(["dicom", "find", *common, "--level", "study", "--patient-id", PATIENT_ID, "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert found["count"] == 1
    study = found["results"][0]
    assert study["StudyInstanceUID"] == ct_series["study_uid"] and study["PatientName"] == PATIENT_NAME
    assert main(["dicom", "find", *common, "--level", "study", "--patient-id", "NOBODY", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["count"] == 0
    assert main(["dicom", "find", *common, "--level", "series", "--json"]) == 0
    series = json.loads(capsys.readouterr().out)["results"]
    assert [s["SeriesInstanceUID"] for s in series] == [ct_series["series_uid"]]
    assert series[0]["NumberOfSeriesRelatedInstances"] == 5

    index = StudyIndex(tmp_path / "data" / "studies.sqlite")
    # C-MOVE to our SCP (started by the command on the port Orthanc knows for MISEN)
    assert main(["dicom", "retrieve", *common, "--study", study["StudyInstanceUID"], "--method", "move",
                 "--listen-port", str(orthanc["move_port"]), "--bind", "127.0.0.1", "--json"]) == 0
    moved = json.loads(capsys.readouterr().out)
    assert moved["completed"] == 5 and moved["failed"] == 0 and moved["received"] == 5
    assert [s["series_instance_uid"] for s in moved["series"]] == [ct_series["series_uid"]]
    row = index.get(ct_series["series_uid"])
    _assert_same_volume(load_indexed(row), ct_series["volume"])
    index.remove(ct_series["series_uid"])

    # C-GET of one series on the same association
    assert main(["dicom", "retrieve", *common, "--study", study["StudyInstanceUID"], "--series",
                 ct_series["series_uid"], "--method", "get", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["completed"] == 5 and got["received"] == 5 and got["method"] == "get"
    _assert_same_volume(load_indexed(index.get(ct_series["series_uid"])), ct_series["volume"])


def test_move_to_unknown_destination_and_closed_port_give_reasons(tmp_path, orthanc, ct_series):
    from misen_app.io.dicom_net.scp import StorageSCP
    from misen_app.io.dicom_net.scu import DicomNetError, echo, retrieve

    with pytest.raises(DicomNetError, match="no DICOM node answered"):
        echo("127.0.0.1", free_port(), "NOBODY", timeout=2)
    index = StudyIndex(tmp_path / "s.sqlite")
    with StorageSCP(aet="UNKNOWNDEST", port=0, bind="127.0.0.1", storage_dir=tmp_path / "rx", index=index) as scp:
        with pytest.raises(DicomNetError, match="move destination"):
            retrieve("127.0.0.1", orthanc["port"], orthanc["aet"], ct_series["study_uid"], method="move",
                     calling_aet=OUR_AET, scp=scp, timeout=10)
    assert index.list_series() == []


def test_retrieve_progress_and_cancel(tmp_path, orthanc, ct_series):
    """Progress comes from the pending responses; a cancel sends C-CANCEL and the retrieve ends as cancelled
    (or complete, if the peer had already finished) without an error."""
    from misen_app.io.dicom_net.scu import retrieve
    from misen_app.pipelines.progress import CancelToken

    seen = []
    res = retrieve("127.0.0.1", orthanc["port"], orthanc["aet"], ct_series["study_uid"], method="get",
                   storage_dir=tmp_path / "rx", index=StudyIndex(tmp_path / "a.sqlite"), timeout=10,
                   progress=lambda f, m: seen.append(f))
    assert res.completed == 5 and seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)
    assert any(0 < f < 1 for f in seen)
    token = CancelToken()
    token.cancel()
    res = retrieve("127.0.0.1", orthanc["port"], orthanc["aet"], ct_series["study_uid"], method="get",
                   storage_dir=tmp_path / "rx2", index=StudyIndex(tmp_path / "b.sqlite"), timeout=10, cancel=token)
    assert res.cancelled or res.completed == 5
    assert res.completed + res.failed + res.warning <= 5


def test_settings_round_trip_and_caller_parsing(tmp_path, monkeypatch):
    from misen_app.io.dicom_net import settings as st

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    assert [str(c) for c in st.parse_callers("CT1@127.0.0.1, PACS")] == ["CT1@127.0.0.1", "PACS@*"]
    with pytest.raises(st.NetworkSettingsError, match="AE title"):
        st.parse_callers("THIS_AE_TITLE_IS_TOO_LONG@h")
    s = st.NetworkSettings(aet="WS1", port=11113, allowed_callers=["CT1@127.0.0.1"],
                           remote_nodes=[st.RemoteNode("PACS", "ORTHANC", "127.0.0.1", 4242)])
    st.save_settings(s)
    back = st.load_settings()
    assert back.aet == "WS1" and back.node("PACS").port == 4242 and back.callers()[0].aet == "CT1"
    (tmp_path / "network.json").write_text("{broken")
    assert st.load_settings().aet == "MISEN"  # a broken file falls back to the defaults
    with pytest.raises(st.NetworkSettingsError, match="port"):
        st.RemoteNode("x", "A", "h", 70000)


def _send_with_pynetdicom(port: int, files) -> None:
    import pydicom
    from pynetdicom import AE
    from pynetdicom.sop_class import CTImageStorage

    ae = AE(ae_title="SCANNER")
    ae.add_requested_context(CTImageStorage, ["1.2.840.10008.1.2.1", "1.2.840.10008.1.2"])
    assoc = ae.associate("127.0.0.1", port, ae_title=OUR_AET)
    assert assoc.is_established
    try:
        for f in files:
            status = assoc.send_c_store(pydicom.dcmread(f))
            assert status and status.Status == 0
    finally:
        assoc.release()


def test_listener_killed_mid_series_is_settled_on_next_start(tmp_path, ct_series):
    """SIGKILL of `misen dicom listen` with 3 of 5 slices received (long before its quiet period): the
    series stays "receiving"; the next listener files what arrived, with an 'interrupted' warning, and a
    row of which nothing survived is marked interrupted with its reason (before: "receiving" forever)."""
    from misen_app.io.dicom_net.scp import StorageSCP

    data = tmp_path / "data"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "misen_app", "dicom", "listen", "--port", str(port), "--aet",
                             OUR_AET, "--bind", "127.0.0.1", "--quiet-seconds", "600", "--storage",
                             str(tmp_path / "rx")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(data))
    try:
        assert proc.stdout.readline().strip() == f"listening on {port} as {OUR_AET}"
        _send_with_pynetdicom(port, ct_series["files"][:3])
    finally:
        proc.kill()  # SIGKILL: no flush, no filing
        proc.wait(timeout=15)
        proc.stdout.close()
        proc.stderr.close()
    index = StudyIndex(data / "studies.sqlite")
    rows = index.list_receiving()
    assert [r["series_instance_uid"] for r in rows] == [ct_series["series_uid"]] and index.list_series() == []
    # a second stale row whose folder is gone (nothing to file)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    index.mark_receiving("1.2.3.999", "1.2.3", 7, tmp_path / "gone", "SCANNER", pid=dead.pid)
    assert len(index.stale_receiving()) == 2

    with StorageSCP(port=0, bind="127.0.0.1", storage_dir=tmp_path / "rx", index=index, quiet_seconds=600,
                    thumbnails=False) as scp:
        assert scp.settling_done.wait(30)
        by_uid = {r["series_instance_uid"]: r for r in scp.settled}
    assert by_uid[ct_series["series_uid"]]["status"] == "filed"
    assert by_uid["1.2.3.999"]["status"] == "interrupted"
    series = index.list_series()
    assert len(series) == 1 and series[0]["n_slices"] == 3
    assert any("interrupted" in w and "incomplete" in w for w in series[0]["warnings"])
    left = index.list_receiving()
    assert [(r["series_instance_uid"], r["status"]) for r in left] == [("1.2.3.999", "interrupted")]
    assert "7 image(s)" in left[0]["reason"] and "send it again" in left[0]["reason"]
    assert index.stale_receiving() == []  # settled once, not again at every start
