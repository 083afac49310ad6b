"""Plan-file hardening (issue 15 item 10, issue 14 "never lose work"): schema validation with reasons, complete
volume identity, no NaN thresholds, no Python internals in messages, orphan temp files cleaned, file mode kept,
and SIGKILL during a save always leaves the old or the new complete plan."""

from __future__ import annotations

import json
import os
import random
import signal
import stat
import subprocess
import sys
import time

import numpy as np
import pytest

from misen_app.core.planning import plan_file as pf
from misen_app.core.planning.trajectory import Trajectory
from misen_app.core.volume import Volume

INTERNALS = ("string indices", "UFuncTypeError", "Traceback", "NoneType", "object is not", "KeyError",
             "TypeError", "not subscriptable", "unhashable", "has no attribute")


@pytest.fixture()
def volume():
    rng = np.random.default_rng(2)
    v = Volume.from_spacing(rng.normal(0, 10, (6, 8, 9)).astype(np.float32), (0.5, 0.5, 2.0), (-3, -2, 1))
    v.metadata.update(series_instance_uid="1.2.3.4", study_instance_uid="1.2.3")
    return v


def _saved(volume, tmp_path, name="p.json"):
    plan = pf.Plan.for_volume(volume)
    plan.add(Trajectory("a", [0, 0, 0], [0, 0, 50]))
    return pf.save_plan(plan, tmp_path / name)


def _doc(path):
    return json.loads(path.read_text())


@pytest.mark.parametrize("drop", ["sha256", "series_uid", "study_uid", "shape", "voxel_to_lps", "spacing_mm"])
def test_plan_without_complete_volume_identity_is_refused(volume, tmp_path, drop):
    path = _saved(volume, tmp_path)
    d = _doc(path)
    del d["volume"][drop]
    path.write_text(json.dumps(d))
    with pytest.raises(pf.PlanFileError, match=f"volume lacks {drop}"):
        pf.load_plan(path, volume=volume)


def test_plan_check_refuses_identity_less_plan_against_another_series(volume, tmp_path):
    """The reported case: volume section without SHA-256 and UIDs passed `plan check` on another series."""
    from misen_app.cli import main

    path = _saved(volume, tmp_path)
    d = _doc(path)
    for k in ("sha256", "series_uid", "study_uid"):
        d["volume"].pop(k)
    path.write_text(json.dumps(d))
    other = Volume(volume.array + 5, volume.voxel_to_lps, {**volume.metadata, "series_instance_uid": "9.9"})
    other_path = tmp_path / "other.nii.gz"
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(other.array)
    img.SetSpacing([0.5, 0.5, 2.0])
    img.SetOrigin([-3, -2, 1])
    sitk.WriteImage(img, str(other_path))
    rc = main(["plan", "check", str(path), "--volume", str(other_path), "--json"])
    assert rc == 1


def test_identity_for_volume_without_dicom_uids(tmp_path):
    v = Volume.from_spacing(np.zeros((3, 4, 5), np.float32), (1, 1, 1), (0, 0, 0))
    plan = pf.Plan.for_volume(v)
    assert plan.volume["series_uid"].startswith("sha256:") and plan.volume["uid_source"] == "content"
    plan.add(Trajectory("a", [0, 0, 0], [0, 0, 3]))
    p = pf.save_plan(plan, tmp_path / "n.json")
    pf.load_plan(p, volume=v)
    w = Volume(v.array + 1, v.voxel_to_lps, {})
    with pytest.raises(pf.PlanMismatchError):
        pf.load_plan(p, volume=w)


@pytest.mark.parametrize("mutate,reason", [
    (lambda d: d.__setitem__("version", True), "version"),
    (lambda d: d.__setitem__("version", "1"), "version"),
    (lambda d: d.__setitem__("trajectories", "abc"), "trajectories must be an array"),
    (lambda d: d["trajectories"][0].__setitem__("entry_lps", [1, 2]), r"trajectories\[0\].entry_lps has 2"),
    (lambda d: d["trajectories"][0].__setitem__("entry_lps", "abc"), r"trajectories\[0\].entry_lps must be"),
    (lambda d: d["trajectories"][0].__setitem__("diameter_mm", -1), "diameter_mm must be >"),
    (lambda d: d["trajectories"][0].__setitem__("target_lps", [0, 0, 0]), "entry"),
    (lambda d: d["volume"].__setitem__("sha256", "xyz"), "SHA-256"),
    (lambda d: d["volume"].__setitem__("shape", [0, 1, 2]), "shape"),
    (lambda d: d.__setitem__("landmarks", [{"name": "x", "position_lps": ["a", 1, 2]}]), "landmarks"),
    (lambda d: d.__setitem__("registration", {"ct_to_patient": "eye"}), "registration"),
    (lambda d: d.__setitem__("registration", [1, 2]), "registration"),
    (lambda d: d.__setitem__("coronal_suture_lps", [[1, 2, None]]), "coronal_suture_lps"),
    (lambda d: d.__setitem__("volume", None), "volume must be"),
])
def test_schema_invalid_plans_are_refused_with_reason(volume, tmp_path, mutate, reason):
    path = _saved(volume, tmp_path)
    d = _doc(path)
    mutate(d)
    path.write_text(json.dumps(d))
    with pytest.raises(pf.PlanFileError, match=reason) as info:
        pf.read_plan(path)
    msg = str(info.value)
    assert "p.json" in msg and not any(s in msg for s in INTERNALS), msg


def test_nan_and_truncation_and_garbage(volume, tmp_path):
    path = _saved(volume, tmp_path)
    text = path.read_text()
    path.write_text(text.replace('"diameter_mm": 3.0', '"diameter_mm": NaN'))
    with pytest.raises(pf.PlanFileError, match="NaN"):
        pf.read_plan(path)
    for cut in (1, len(text) // 3, len(text) - 2):
        path.write_text(text[:cut])
        with pytest.raises(pf.PlanFileError, match="truncated|not valid JSON"):
            pf.read_plan(path)
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(pf.PlanFileError, match="UTF-8"):
        pf.read_plan(path)
    path.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(pf.PlanFileError):
        pf.read_plan(path)
    path.write_text("")
    with pytest.raises(pf.PlanFileError, match="empty"):
        pf.read_plan(path)
    with pytest.raises(pf.PlanFileError, match="not a regular file"):
        pf.read_plan(tmp_path)


def test_critical_threshold_nan_refused(tmp_path, capsys):
    from misen_app.cli import main

    with pytest.raises(SystemExit) as info:
        main(["plan", "check", "x.json", "--volume", "y", "--critical-threshold", "nan"])
    assert info.value.code == 2
    assert "finite" in capsys.readouterr().err


def test_save_keeps_file_mode_and_new_files_follow_umask(volume, tmp_path):
    path = _saved(volume, tmp_path)
    old = os.umask(0o022)
    try:
        fresh = _saved(volume, tmp_path, "fresh.json")
        assert stat.S_IMODE(fresh.stat().st_mode) == 0o644
    finally:
        os.umask(old)
    os.chmod(path, 0o640)
    plan = pf.read_plan(path)
    plan.notes = "again"
    pf.save_plan(plan, path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def test_orphan_temp_files_cleaned_on_next_save_and_load(volume, tmp_path):
    path = _saved(volume, tmp_path)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    orphan = tmp_path / f".p.json.{dead}.abcd.tmp"
    orphan.write_bytes(b"x" * 1000)
    live = tmp_path / f".p.json.{os.getppid()}.efgh.tmp"  # a live process (our parent): maybe mid-save
    live.write_bytes(b"y")
    pf.read_plan(path)
    assert not orphan.exists() and live.exists()
    orphan.write_bytes(b"x")
    pf.save_plan(pf.read_plan(path), path)
    assert not orphan.exists() and live.exists()
    live.unlink()


def _save_forever(path, audit_log, ready_fd) -> None:  # runs in the forked child; never returns
    try:
        os.environ["MISEN_AUDIT_LOG"] = str(audit_log)
        plan = pf.read_plan(path)
        big = "n" * 900_000
        i = os.getpid() * 1000
        os.write(ready_fd, b"r")
        while True:
            i += 1
            plan.notes = f"gen {i} " + (big if i % 2 else "")
            pf.save_plan(plan, path)
    finally:
        os._exit(0)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork (POSIX)")
def test_sigkill_during_save_always_leaves_a_complete_plan(volume, tmp_path):
    """SIGKILL a process that saves a plan in a loop, at random moments, many times: the plan on disk always
    loads whole (the old or the new one), and the dead writer's temp file is cleaned on the next read."""
    path = _saved(volume, tmp_path)
    probe = pf.read_plan(path)
    probe.notes = "n" * 900_000
    t0 = time.perf_counter()
    pf.save_plan(probe, tmp_path / "probe.json")  # how long one big save takes on this (loaded) machine
    t_save = max(0.005, time.perf_counter() - t0)
    rng = random.Random(7)
    kills, mid_save, generations = 0, 0, set()
    # Until the evidence is there (>= 30 kills, >= 3 inside a save, >= 3 saved generations), not for a fixed
    # time: on a loaded machine saves slow down, so when no new generation lands the kills wait longer.
    scale, seen_before = 1.0, 0
    start = time.monotonic()
    while kills < 400 and time.monotonic() - start < 240:
        evidence = kills >= 30 and mid_save >= 3 and len(generations) >= 3
        if evidence and (kills >= 60 or time.monotonic() - start > 20):
            break
        if kills and kills % 10 == 0:
            if len(generations) == seen_before:
                scale = min(scale * 1.6, 50.0)
            seen_before = len(generations)
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            _save_forever(path, tmp_path / "audit.jsonl", w)
        os.close(w)
        os.read(r, 1)  # the child has read the plan and starts saving
        os.close(r)
        time.sleep(rng.uniform(0.0, 2 * t_save * scale))  # kills land before, during and between saves
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        kills += 1
        mid_save += bool(list(tmp_path.glob(".p.json.*.tmp")))
        plan = pf.read_plan(path)  # must be complete (old or new); also removes the dead writer's temp file
        assert plan.names() == ["a"]
        assert plan.notes == "" or plan.notes.startswith("gen ")
        if plan.notes.startswith("gen "):
            gen = int(plan.notes.split()[1])
            assert len(plan.notes) == len(f"gen {gen} ") + (900_000 if gen % 2 else 0)
            generations.add(gen)
        assert not list(tmp_path.glob(".p.json.*.tmp"))
    print(f"kill-during-save (one save {t_save * 1000:.0f} ms): {kills} SIGKILLs, {mid_save} landed while a temp file existed, "
          f"{len(generations)} distinct saved generations seen, every read complete")
    assert kills >= 30 and mid_save >= 3 and len(generations) >= 3
