"""Every command names its CT the same way (``--volume``/PATH and ``--series``, misen_app.cli._ct), and
``misen gate --volume`` remembers the CT's identity while its files are unchanged
(misen_app.io.identity_cache).

Before: ``misen register --volume`` had no ``--series`` (a folder with a bone and a soft-tissue series
stamped the registration with the largest, and a plan of the other refused it); ``misen gate`` loaded
and hashed the whole CT at every transition."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.cli import build_parser
from misen_app.core.volume import Volume

UID_BIG, UID_SMALL = "1.2.826.0.1.3680043.8.498.11", "1.2.826.0.1.3680043.8.498.12"


def _vol(n, value):
    a = np.full((n, 10, 12), value, np.int16)
    a[:, 4:6, 5:7] = 900
    m = np.diag([1.0, 1.0, 2.0, 1.0])
    return Volume(array=a, voxel_to_lps=m)


@pytest.fixture(scope="module")
def two_series(tmp_path_factory):
    """A study folder named after its patient with two series: 8 slices (the default) and 5."""
    from misen_app.io.dicom_writer import write_ct_series

    folder = tmp_path_factory.mktemp("ct") / "DOE JOHN 1961"
    write_ct_series(_vol(8, 20), folder / "soft", series_description="soft", series_instance_uid=UID_BIG)
    write_ct_series(_vol(5, 30), folder / "bone", series_description="bone", series_instance_uid=UID_SMALL,
                    study_instance_uid=None)
    return folder


def _points(tmp_path):
    pts = {"a": (0, 0, 0), "b": (40, 0, 0), "c": (0, 40, 0), "d": (0, 0, 40)}
    for name, shift in (("moving.csv", 0.0), ("fixed.csv", 5.0)):
        (tmp_path / name).write_text("id,x,y,z\n" + "".join(f"{k},{x + shift},{y},{z}\n" for k, (x, y, z) in pts.items()))
    return tmp_path / "moving.csv", tmp_path / "fixed.csv"


def test_register_chooses_the_series_as_the_plan_commands_do(two_series, misen_json, tmp_path):
    moving, fixed = _points(tmp_path)
    base = ("register", "--moving", moving, "--fixed", fixed, "--volume", two_series)
    code, out = misen_json(*base)
    assert code == 0 and out["volume"]["series_uid"] == UID_BIG        # default: the largest
    code, out = misen_json(*base, "--series", UID_SMALL)
    assert code == 0 and out["volume"]["series_uid"] == UID_SMALL
    code, out = misen_json("register", "--moving", moving, "--fixed", fixed, "--series", UID_SMALL)
    assert code == 1 and "--series needs --volume" in out["error"]
    # the registration of the small series goes with a plan of it and is refused by a plan of the other
    plan = tmp_path / "plan.json"
    reg = tmp_path / "reg.json"
    reg.write_text(json.dumps(misen_json(*base, "--series", UID_SMALL)[1]))
    assert misen_json("plan", "new", "--volume", two_series, "--series", UID_BIG, "--name", "A",
                "--entry=0,0,0", "--target=5,5,5", "--out", plan)[0] == 0
    code, out = misen_json("plan", "check", plan, "--volume", two_series, "--registration", reg)
    assert code == 1 and "series UID differs" in out["error"] and "reg.json" in out["error"]


def test_every_command_that_opens_a_ct_has_the_same_series_option():
    from misen_app.cli._ct import SERIES_HELP

    parser = build_parser()

    def sub(p, name):
        for a in p._actions:
            if a.choices and name in getattr(a, "choices", {}):
                return a.choices[name]
        raise KeyError(name)

    commands = [("register",), ("landmarks",), ("sample",), ("plan", "new"), ("plan", "check"),
                ("plan", "kocher"), ("plan", "haematoma"), ("gate", "new"), ("gate", "start"), ("gate", "verdict")]
    for path in commands:
        p = parser
        for name in path:
            p = sub(p, name)
        opt = next((a for a in p._actions if "--series" in a.option_strings), None)
        assert opt is not None, path
        assert opt.help.startswith(SERIES_HELP[:-1]), (path, opt.help)


def test_gate_binds_the_series_asked_for(two_series, misen_json, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    st = tmp_path / "g.json"
    code, out = misen_json("gate", "new", st, "--sensors", "vision", "--volume", two_series, "--series", UID_SMALL)
    assert code == 0 and out["case"]["series_uid"] == UID_SMALL
    code, out = misen_json("gate", "start", st, "--volume", two_series)   # the default series is another CT
    assert code == 1 and "the open CT is" in out["error"]
    assert misen_json("gate", "start", st, "--volume", two_series, "--series", UID_SMALL)[0] == 0


def _mha(vol, path):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(vol.array)
    img.SetSpacing((1.0, 1.0, 2.0))
    sitk.WriteImage(img, str(path))
    return path


def test_gate_hashes_the_ct_once_and_again_when_its_file_changes(misen_json, tmp_path, monkeypatch):
    import os

    from misen_app.cli import _ct

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    loads = []
    real = _ct.load_ct
    monkeypatch.setattr(_ct, "load_ct", lambda *a, **k: loads.append(a) or real(*a, **k))
    (tmp_path / "DOE JOHN").mkdir()
    ct = _mha(_vol(6, 20), tmp_path / "DOE JOHN" / "smith_jane_1961.mha")  # the file name is a patient's
    st = tmp_path / "g.json"
    code, first = misen_json("gate", "new", st, "--sensors", "vision", "--volume", ct)
    assert code == 0 and len(loads) == 1
    assert misen_json("gate", "start", st, "--volume", ct)[0] == 0
    assert len(loads) == 1                                   # the identity came from the cache
    cache = (tmp_path / "data" / "cache" / "identities.json").read_text()
    assert first["case"]["sha256"] in cache
    assert "DOE" not in cache and str(tmp_path) not in cache  # no path in it
    assert "smith" not in cache.lower()  # nor the description (a MetaImage's is its file name)
    # the file is rewritten with other voxels (same size): re-hashed, and the procedure refuses that CT
    st_before = ct.stat()
    _mha(_vol(6, 21), ct)
    os.utime(ct, ns=(st_before.st_atime_ns, st_before.st_mtime_ns + 1_000_000))
    assert ct.stat().st_size == st_before.st_size
    code, out = misen_json("gate", "finish", st, "--volume", ct)
    assert len(loads) == 2 and code == 1 and "the open CT is" in out["error"]
    # the same voxels written again (touched): hashed again, the same CT
    _mha(_vol(6, 20), ct)
    os.utime(ct, ns=(st_before.st_atime_ns, st_before.st_mtime_ns + 2_000_000))
    code, out = misen_json("gate", "finish", st, "--volume", ct)
    assert len(loads) == 3 and code == 0, out


def test_a_dicom_folder_is_hashed_again_when_a_file_is_added_or_changed(two_series, tmp_path):
    import os
    import shutil

    from misen_app.io.identity_cache import identity_key

    folder = tmp_path / "DOE JOHN 1961"
    shutil.copytree(two_series, folder)
    k0 = identity_key(folder, None)
    assert k0 == identity_key(folder, None) and k0 != identity_key(folder, UID_SMALL)
    some = sorted((folder / "bone").iterdir())[0]
    (folder / "bone" / "extra.dcm").write_bytes(some.read_bytes())
    k1 = identity_key(folder, None)
    assert k1 != k0
    st = some.stat()
    os.utime(some, ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    assert identity_key(folder, None) != k1
    assert identity_key(tmp_path / "missing", None) is None


def test_a_detached_header_is_keyed_with_its_data_file_and_a_dicom_file_alone(two_series, tmp_path):
    """Review: the key of a .mhd covered the header only (its .raw rewritten: the old voxel hash served),
    and one DICOM file walked its whole parent folder (the loader reads that file alone)."""
    import os

    from misen_app.io.identity_cache import identity_key

    (tmp_path / "ct").mkdir()
    hdr = _mha(_vol(6, 20), tmp_path / "ct" / "head.mhd")
    raw = tmp_path / "ct" / "head.raw"
    assert raw.is_file()
    k0 = identity_key(hdr, None)
    st = raw.stat()
    os.utime(raw, ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    assert identity_key(hdr, None) != k0
    one = sorted((two_series / "bone").iterdir())[0]
    k1 = identity_key(one, None)
    (one.parent.parent / "unrelated.txt").write_text("x")     # beside the folder: not read for one file
    (one.parent / "other.dcm").write_bytes(one.read_bytes())  # beside the file: not read either
    assert identity_key(one, None) == k1
    assert identity_key(two_series, None) != identity_key(one, None)
