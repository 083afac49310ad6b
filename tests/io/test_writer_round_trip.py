"""Our reader on the app's own DICOM writer (``misen_app.io.dicom_writer``): same HU, same geometry."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.volume import Volume
from misen_app.io.loader import load_volume


def test_written_oblique_volume_reads_back(tmp_path, dicom_factory):
    writer = pytest.importorskip("misen_app.io.dicom_writer")
    rng = np.random.default_rng(11)
    arr = rng.integers(-1000, 1500, size=(6, 9, 11)).astype(np.float32)
    rot = dicom_factory.rotation((0.2, 1.0, -0.4), 30.0)
    vol = Volume.from_spacing(arr, spacing_ijk=(0.6, 0.7, 1.25), origin_lps=(-50.0, 20.0, -10.0), direction=rot)
    writer.write_ct_series(vol, tmp_path / "ct")
    got = load_volume(tmp_path / "ct")
    np.testing.assert_allclose(got.voxel_to_lps, vol.voxel_to_lps, atol=1e-4)
    np.testing.assert_allclose(got.array, arr, atol=0.5)
    assert got.metadata["gantry_tilt_deg"] == 0.0 and not got.metadata["resampled"]
