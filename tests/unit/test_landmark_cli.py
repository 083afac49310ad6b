"""``misen landmarks PATH --json`` on a small analytic head written as NRRD; data-quality flag."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.core.landmarks.pipeline import _data_quality
from misen_app.core.landmarks.synthetic import make_synthetic_head
from misen_app.core.volume import Volume


def _write_nrrd(volume: Volume, path):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(volume.array.astype(np.float32))  # (k, j, i) -> x=i, y=j, z=k
    img.SetSpacing(tuple(float(v) for v in volume.spacing))
    img.SetOrigin(tuple(float(v) for v in volume.origin_lps))
    img.SetDirection(tuple(float(v) for v in volume.direction.ravel()))
    sitk.WriteImage(img, str(path))


def test_cli_json(tmp_path, capsys):
    from misen_app.cli import main

    head = make_synthetic_head(1.0, yaw_deg=-15.0, noise_hu=10.0, seed=4)
    path = tmp_path / "head.nrrd"
    _write_nrrd(head.volume, path)
    assert main(["landmarks", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"landmarks", "missing", "timings_s"}
    assert out["missing"] == {}
    for name, truth in head.landmarks.items():
        lm = out["landmarks"][name]
        assert set(lm) >= {"position", "confidence", "status", "evidence"}
        assert lm["status"] == "auto"
        assert np.linalg.norm(np.asarray(lm["position"]) - truth) < (1.5 if "tragus" in name else 2.5)
    assert out["timings_s"]["curvature"] >= 0


def test_cli_missing_file_is_one_line_error(tmp_path, capsys):
    from misen_app.cli import main

    assert main(["landmarks", str(tmp_path / "nope.nrrd"), "--json"]) == 1
    assert "error" in json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("spacing,warnings,flag", [
    ((0.5, 0.5, 0.5), [], False),
    ((0.5, 0.5, 2.5), [], True),
    ((0.5, 0.5, 1.0), ["non-uniform slice spacing (1.08, 4, 7 mm along the normal)"], True),
])
def test_data_quality(spacing, warnings, flag):
    v = Volume.from_spacing(np.zeros((4, 4, 4), np.float32), spacing)
    v.warnings = list(warnings)
    assert bool(_data_quality(v)) == flag
