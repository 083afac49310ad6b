"""Review debts of the core (session 8), each pinned by a test: one comparison of volume identities with
the sides named by the caller (no string rewriting of its sentences), the label-grid check through it,
``plan check``/``plan send`` reading each file once."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from misen_app.cli import main
from misen_app.core.planning.plan_file import ForeignResultError, compare_identity


def _ident(sha="a" * 64, uid="1.2.3", shape=(4, 5, 6), origin=0.0):
    m = np.eye(4)
    m[:3, 3] = origin
    return {"series_uid": uid, "study_uid": "9", "sha256": sha, "shape": list(shape), "spacing_mm": [1.0, 1.0, 1.0],
            "voxel_to_lps": m.tolist()}


def test_compare_identity_names_the_sides_it_is_given():
    assert compare_identity(_ident(), _ident()) == []
    d = compare_identity(_ident(uid="1.2.3"), _ident(uid="1.2.4"))
    assert d == ["series UID differs (plan 1.2.3, volume 1.2.4)"]
    d = compare_identity(_ident(uid="1.2.3", shape=(4, 5, 7)), _ident(uid="1.2.4"), labels=("file", "CT"))
    assert d == ["series UID differs (file 1.2.3, CT 1.2.4)", "shape differs (file [4, 5, 7], CT [4, 5, 6])"]
    d = compare_identity(_ident(sha="b" * 64), _ident(), labels=("labels", "CT"))
    assert d == [f"voxel values differ (SHA-256 {'b' * 12}... in the labels, {'a' * 12}... in the CT)"]
    d = compare_identity(_ident(origin=0.5), _ident(), labels=("labels", "CT"))
    assert len(d) == 1 and d[0].startswith("geometry differs (origin moved 0.87 mm")
    # the error of a foreign result takes the sentences as they are (before: "(plan " rewritten to "(file ")
    err = ForeignResultError("landmarks", "lm.json", ["series UID differs (plan a, volume b)"])
    assert err.differences == ["series UID differs (plan a, volume b)"]


@pytest.fixture
def ct_and_plan(tmp_path, capsys, write_mha):
    from misen_app.core.volume import Volume

    a = np.zeros((20, 22, 24), np.int16)
    a[5:15, 6:16, 7:17] = 40
    ct = write_mha(Volume(array=a, voxel_to_lps=np.diag([1.0, 1.0, 1.0, 1.0])), tmp_path / "ct.mha")
    plan = tmp_path / "plan.json"
    assert main(["plan", "new", "--volume", str(ct), "--name", "A", "--entry=2,2,2", "--target=10,10,10",
                 "--out", str(plan), "--json"]) == 0
    capsys.readouterr()
    return ct, plan


def test_plan_check_reads_the_plan_and_the_registration_once(ct_and_plan, tmp_path, capsys, monkeypatch):
    ct, plan = ct_and_plan
    reg = tmp_path / "reg.json"
    pts = "id,x,y,z\n" + "".join(f"{k},{x},{y},{z}\n" for k, (x, y, z) in
                                 {"a": (0, 0, 0), "b": (20, 0, 0), "c": (0, 20, 0), "d": (0, 0, 18)}.items())
    (tmp_path / "m.csv").write_text(pts)
    (tmp_path / "f.csv").write_text(pts)
    assert main(["register", "--moving", str(tmp_path / "m.csv"), "--fixed", str(tmp_path / "f.csv"),
                 "--volume", str(ct), "--json"]) == 0
    reg.write_text(capsys.readouterr().out)
    reads = []
    for method in ("read_text", "read_bytes"):
        def counting(self, *a, _real=getattr(Path, method), **k):
            reads.append(self.name)
            return _real(self, *a, **k)

        monkeypatch.setattr(Path, method, counting)
    assert main(["plan", "check", str(plan), "--volume", str(ct), "--registration", str(reg), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["registration"] == "reg.json" and out["trajectories"][0]["predicted_tre_at_target_mm"] is not None
    assert reads.count("plan.json") == 1 and reads.count("reg.json") == 1, reads


def test_critical_labels_off_the_grid_are_named_with_the_plans_own_geometry_sentences(ct_and_plan, tmp_path,
                                                                                      capsys):
    import SimpleITK as sitk

    ct, plan = ct_and_plan
    labels = np.zeros((20, 22, 24), np.uint8)
    labels[8:12, 8:12, 8:12] = 3
    for name, origin, size in (("moved.nii.gz", (0.3, 0.0, 0.0), labels), ("small.nii.gz", (0, 0, 0), labels[:-1])):
        img = sitk.GetImageFromArray(size)
        img.SetOrigin(origin)
        sitk.WriteImage(img, str(tmp_path / name))
    code = main(["plan", "check", str(plan), "--volume", str(ct), "--critical-labels", str(tmp_path / "moved.nii.gz"),
                 "--critical-label-values", "3", "--json"])
    err = json.loads(capsys.readouterr().out)["error"]
    assert code == 1 and "moved.nii.gz is not on the CT's grid (geometry differs (origin moved 0.30 mm" in err
    code = main(["plan", "check", str(plan), "--volume", str(ct), "--critical-labels", str(tmp_path / "small.nii.gz"),
                 "--critical-label-values", "3", "--json"])
    err = json.loads(capsys.readouterr().out)["error"]
    assert code == 1 and "shape differs (labels [19, 22, 24], CT [20, 22, 24])" in err, err
