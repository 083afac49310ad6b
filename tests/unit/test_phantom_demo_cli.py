"""Demo-case cache and the ``misen phantom`` commands."""

from __future__ import annotations

import json

import numpy as np

from misen_app.cli import main
from misen_app.phantoms import demo
from misen_app.phantoms.head import HeadPhantomParams


def test_demo_case_is_generated_once_then_cached(monkeypatch):
    small = HeadPhantomParams(spacing_mm=2.5, rows=96, columns=96, noise_hu=2.0)
    monkeypatch.setattr(demo, "demo_head_params", lambda: small)
    from misen_app import paths

    stale = paths.cache_dir() / "head_phantom_head-0_0123456789abcdef.npz"  # an older phantom version
    stale.write_bytes(b"old")
    other = paths.cache_dir() / "unrelated_file.npz"
    other.write_bytes(b"keep")
    seen = []
    vol, extras = demo.load_demo_case(progress=lambda f, m: seen.append(m))
    assert not stale.exists() and other.exists()  # stale versions are dropped, nothing else is touched
    other.unlink()
    assert extras["kind"] == "head_phantom"
    assert set(extras["ground_truth"]["landmarks"]) >= {"left_tragus", "right_medial_canthus"}
    assert extras["labels"].shape == vol.shape and extras["label_names"][2] == "skin"
    assert any("generat" in m or "evaluat" in m for m in seen)
    seen.clear()
    vol2, extras2 = demo.load_demo_case(progress=lambda f, m: seen.append(m))
    assert any("cached" in m for m in seen)
    np.testing.assert_array_equal(vol2.array, vol.array)
    np.testing.assert_allclose(vol2.voxel_to_lps, vol.voxel_to_lps)
    assert extras2["ground_truth"] == extras["ground_truth"]
    np.testing.assert_array_equal(extras2["labels"], extras["labels"])
    # the cache is deflated: well under the raw int16 HU + uint8 labels
    import zipfile
    from pathlib import Path

    path = Path(extras["cache_path"])
    with zipfile.ZipFile(path) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
    assert path.stat().st_size < 0.5 * (vol.array.size * 3)


def test_cli_head_json(tmp_path, capsys):
    out = tmp_path / "head"
    rc = main(["phantom", "head", str(out), "--spacing", "2.5", "--rows", "96", "--columns", "96",
               "--eyes", "closed", "--yaw", "15", "--scan-range=-20,140", "--haematoma=20,0,60,12", "--json"])
    assert rc == 0
    payload = json.loads(capsys.readouterr().out)
    assert (out / "dicom").is_dir() and (out / "ground_truth.json").is_file() and (out / "labels.nii.gz").is_file()
    assert len(payload["landmarks"]["left_tragus"]) == 3
    gt = json.loads((out / "ground_truth.json").read_text())
    assert gt["parameters"]["eyes"] == "closed" and gt["parameters"]["yaw_deg"] == 15.0
    assert "haematoma_centroid" in gt["points"]
    assert payload["landmarks"] == gt["landmarks"]


def test_cli_rejects_bad_options(tmp_path, capsys):
    rc = main(["phantom", "head", str(tmp_path / "x"), "--yaw", "80", "--json"])
    assert rc == 1
    assert "yaw" in json.loads(capsys.readouterr().out)["error"]


def test_cli_skull_json(tmp_path, capsys):
    out = tmp_path / "skull"
    rc = main(["phantom", "skull", str(out), "--spacing", "1.5", "--json"])
    assert rc == 0
    payload = json.loads(capsys.readouterr().out)
    assert len(payload["markers"]) == 16
    for name in ("markers_cmm.csv", "markers_ct_truth.csv", "ground_truth.json"):
        assert (out / name).is_file()
    assert payload["landmarks"]["right_tragus"] == [71.186, 179.116, 33.125]
