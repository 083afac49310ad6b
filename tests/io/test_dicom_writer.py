"""The CT series writer: SimpleITK and our loader read back the same HU and LPS geometry."""

from __future__ import annotations

import numpy as np
import pydicom
import pytest

from misen_app.core.volume import Volume
from misen_app.io.dicom_writer import DicomWriteError, write_ct_series
from misen_app.phantoms.sdf import rot_x, rot_z


def _volume(direction=None):
    rng = np.random.default_rng(5)
    arr = rng.integers(-1024, 3000, size=(5, 12, 10)).astype(np.float32)
    return Volume.from_spacing(arr, spacing_ijk=(0.5, 0.6, 1.25), origin_lps=(-40.0, 12.5, -7.0), direction=direction)


@pytest.mark.parametrize("direction", [None, rot_z(20.0) @ rot_x(-15.0)])
def test_simpleitk_round_trip(tmp_path, direction):
    import SimpleITK as sitk

    vol = _volume(direction)
    paths = write_ct_series(vol, tmp_path / "ct", series_description="test")
    assert len(paths) == 5
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(tmp_path / "ct")))
    img = reader.Execute()
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), vol.array, atol=0.5)
    np.testing.assert_allclose(img.GetSpacing(), vol.spacing, atol=1e-5)
    np.testing.assert_allclose(img.GetOrigin(), vol.origin_lps, atol=1e-4)
    np.testing.assert_allclose(np.array(img.GetDirection()).reshape(3, 3), vol.direction, atol=1e-6)


def test_tags_and_uids(tmp_path):
    vol = _volume()
    paths = write_ct_series(vol, tmp_path / "ct", patient_name="PHANTOM^TEST")
    dss = [pydicom.dcmread(p) for p in paths]
    assert {ds.SeriesInstanceUID for ds in dss} == {dss[0].SeriesInstanceUID}
    assert len({ds.SOPInstanceUID for ds in dss}) == len(dss)
    ds = dss[0]
    assert ds.Modality == "CT" and ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.2"
    assert ds.PixelRepresentation == 1 and ds.BitsAllocated == 16
    assert float(ds.RescaleSlope) == 1.0 and float(ds.RescaleIntercept) == -1024.0
    assert float(ds.SliceThickness) == pytest.approx(1.25)
    np.testing.assert_allclose([float(v) for v in ds.PixelSpacing], [0.6, 0.5])
    hu = pydicom.pixels.apply_rescale(ds.pixel_array, ds)
    np.testing.assert_allclose(hu, vol.array[0], atol=0.5)


def test_our_loader_reads_it(tmp_path):
    loader = pytest.importorskip("misen_app.io.loader")
    vol = _volume(rot_z(-30.0))
    write_ct_series(vol, tmp_path / "ct")
    got = loader.load_volume(tmp_path / "ct")
    np.testing.assert_allclose(got.voxel_to_lps, vol.voxel_to_lps, atol=1e-4)
    np.testing.assert_allclose(got.array, vol.array, atol=0.5)


def test_out_of_range_values_refused(tmp_path):
    vol = Volume.from_spacing(np.full((1, 4, 4), 40000.0, dtype=np.float32))
    with pytest.raises(DicomWriteError):
        write_ct_series(vol, tmp_path / "ct")


def test_head_phantom_written_and_read_back(tmp_path):
    """write_head_phantom: DICOM (SimpleITK and our loader), labels.nii.gz with the same geometry,
    ground_truth.json."""
    import json

    import SimpleITK as sitk

    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom, write_head_phantom

    ph = generate_head_phantom(HeadPhantomParams(spacing_mm=2.0, rows=128, columns=128, noise_hu=3.0, yaw_deg=10))
    files = write_head_phantom(ph, tmp_path / "out")
    gt = json.loads(files["ground_truth"].read_text())
    assert set(gt["landmarks"]) == {"right_tragus", "right_medial_canthus", "left_medial_canthus", "left_tragus"}
    for key in ("nasion", "foramen_of_monro_left", "foramen_of_monro_right", "kocher_point_left",
                "kocher_point_right", "ventricle_centroid"):
        assert len(gt["points"][key]) == 3
    lab = sitk.ReadImage(str(files["labels"]))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(lab), ph.labels)
    np.testing.assert_allclose(lab.GetOrigin(), ph.volume.origin_lps, atol=1e-4)
    loader = pytest.importorskip("misen_app.io.loader")
    got = loader.load_volume(files["dicom"])
    np.testing.assert_allclose(got.voxel_to_lps, ph.volume.voxel_to_lps, atol=1e-4)
    np.testing.assert_allclose(got.array, np.round(ph.volume.array), atol=0.51)
