"""``misen info`` / ``misen sample`` / ``misen studies`` through ``misen_app.cli.main``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.cli import main

INFO_KEYS = {"series_instance_uid", "modality", "description", "n_slices", "rows", "columns", "pixel_spacing",
             "slice_positions", "uniform_spacing", "gantry_tilt_deg", "shape", "voxel_to_lps", "warnings", "errors"}


@pytest.fixture
def tilted_folder(tmp_path, dicom_factory):
    f = dicom_factory
    th = np.radians(15.0)
    iop = (1, 0, 0, 0, np.cos(th), -np.sin(th))
    pos = f.positions_along((-20.0, -30.0, -40.0), (0, 0, 1), np.arange(8) * 2.0 / np.cos(th))
    f.write_series(tmp_path / "ct", pos, iop=iop, rows=16, cols=12)
    (tmp_path / "ct" / "readme.txt").write_text("not dicom")
    return tmp_path / "ct", pos, iop


def test_info_json(tilted_folder, capsys):
    folder, pos, _ = tilted_folder
    assert main(["info", str(folder), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"series", "skipped_files"}
    assert len(out["series"]) == 1
    s = out["series"][0]
    assert INFO_KEYS <= set(s)
    assert s["n_slices"] == 8 and s["rows"] == 16 and s["columns"] == 12 and s["modality"] == "CT"
    assert s["gantry_tilt_deg"] == pytest.approx(15.0, abs=1e-3)
    assert s["uniform_spacing"] is True
    np.testing.assert_allclose(np.diff(s["slice_positions"]), 2.0, atol=1e-6)
    assert np.asarray(s["voxel_to_lps"]).shape == (4, 4) and len(s["shape"]) == 3
    assert out["skipped_files"] == [{"path": str(folder / "readme.txt"), "reason": "not a DICOM file"}]


def test_info_text(tilted_folder, capsys):
    folder, _, _ = tilted_folder
    assert main(["info", str(folder)]) == 0
    text = capsys.readouterr().out
    assert "gantry tilt 15.00 deg" in text and "skipped" in text and "readme.txt" in text


def test_sample_negative_coordinates(tilted_folder, capsys, dicom_factory):
    folder, pos, iop = tilted_folder
    inside = dicom_factory.slice_points(pos[3], iop, (1, 1), 16, 12)[5, 4]  # negative LPS coordinates
    assert np.all(inside < 0)
    arg = f"--points={inside[0]:.6f},{inside[1]:.6f},{inside[2]:.6f};-500,-500,-500"
    assert main(["sample", str(folder), arg, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["values"][1] is None
    assert out["values"][0] == pytest.approx(float(dicom_factory.linear_field(inside)[0]), abs=0.3)
    assert main(["sample", str(folder), arg]) == 0
    assert "outside" in capsys.readouterr().out


def test_sample_bad_series_is_a_clean_error(tilted_folder, capsys):
    folder, _, _ = tilted_folder
    assert main(["sample", str(folder), "--points=0,0,0", "--series", "1.2.3", "--json"]) == 1
    captured = capsys.readouterr()
    assert "not found" in json.loads(captured.out)["error"] and "not found" in captured.err


def test_info_nifti(tmp_path, capsys):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(np.zeros((4, 5, 6), np.int16))
    img.SetSpacing((0.5, 0.6, 2.0))
    sitk.WriteImage(img, str(tmp_path / "v.nrrd"))
    assert main(["info", str(tmp_path / "v.nrrd"), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["series"][0]
    assert INFO_KEYS <= set(s) and s["shape"] == [4, 5, 6] and s["pixel_spacing"] == pytest.approx([0.6, 0.5])


def test_studies_commands(tilted_folder, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    folder, _, _ = tilted_folder
    assert main(["studies", "add", str(folder), "--json"]) == 0
    added = json.loads(capsys.readouterr().out)["added"]
    assert len(added) == 1
    assert main(["studies", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["series"]
    assert [r["stack_id"] for r in rows] == added and rows[0]["n_slices"] == 8
    assert main(["studies", "remove", added[0], "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["removed"] == 1
    assert (tmp_path / "data" / "studies.sqlite").is_file()


def test_studies_add_says_when_a_worse_copy_is_kept_aside(tilted_folder, capsys, tmp_path, monkeypatch):
    """A copy of an indexed series with slices missing, added from another folder, does not replace the entry;
    the CLI says so (``kept_aside``, with the folder that still opens and what is wrong), as the browser does."""
    import shutil

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    folder, _, _ = tilted_folder
    assert main(["studies", "add", str(folder), "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["kept_aside"] == [] and first["took_over"] == []
    copy = tmp_path / "usb"
    shutil.copytree(folder, copy)
    for f in sorted(p for p in copy.iterdir() if p.is_file())[2:4]:
        f.unlink()
    assert main(["studies", "add", str(copy), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["added"] == first["added"] and len(out["kept_aside"]) == 1
    kept = out["kept_aside"][0]
    assert kept["source_path"].endswith("usb") and kept["opens"] == _source_of(first["added"][0])
    assert any("6 of 8" in p for p in kept["problems"]), kept["problems"]
    assert main(["studies", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["series"]
    assert rows[0]["n_slices"] == 8 and not rows[0]["source_path"].endswith("usb")
    assert main(["studies", "add", str(copy)]) == 0
    assert "kept aside" in capsys.readouterr().out


def _source_of(stack_id):
    from misen_app.io.study_index import StudyIndex

    return next(r["source_path"] for r in StudyIndex().list_series() if r["stack_id"] == stack_id)
