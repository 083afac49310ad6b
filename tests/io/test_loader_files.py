"""File-level robustness and formats: corrupt and non-DICOM files, missing pixel data, multi-frame
enhanced CT, compressed transfer syntaxes, DICOMDIR, single files, NIfTI/NRRD/MetaImage."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.io.loader import LoadError, load_volume, scan_path

ATOL_HU = 0.3


def _axial(f, outdir, n=6, **kw):
    pos = f.positions_along((-4.0, -5.0, 10.0), (0, 0, 1), np.arange(n) * 2.0)
    return pos, f.write_series(outdir, pos, **kw)


def _expected_stack(f, pos, iop=(1, 0, 0, 0, 1, 0), rows=12, cols=10):
    return np.stack([f.linear_field(f.slice_points(p, iop, (1, 1), rows, cols).reshape(-1, 3)).reshape(rows, cols)
                     for p in pos])


def test_corrupt_and_non_dicom_files_reported(tmp_path, dicom_factory):
    f = dicom_factory
    pos, paths = _axial(f, tmp_path / "series")
    (tmp_path / "notes.txt").write_text("not an image\n")
    (tmp_path / "random.bin").write_bytes(np.random.default_rng(0).bytes(3000))
    data = paths[0].read_bytes()
    (tmp_path / "series" / "truncated.dcm").write_bytes(data[: len(data) - 100])  # pixel data cut short
    (tmp_path / "series" / "header_only.dcm").write_bytes(data[:200])  # cut inside the header
    bad = bytearray(data)
    bad[128:132] = b"XXXX"  # broken DICM prefix
    (tmp_path / "series" / "badmagic.dcm").write_bytes(bytes(bad[:600]))
    scan = scan_path(tmp_path)
    reasons = {p.rsplit("/", 1)[-1]: r for p, r in ((s.path, s.reason) for s in scan.skipped_files)}
    assert set(reasons) == {"notes.txt", "random.bin", "truncated.dcm", "header_only.dcm", "badmagic.dcm"}
    assert reasons["notes.txt"] == "not a DICOM file"
    assert "truncated pixel data" in reasons["truncated.dcm"]
    assert all(r for r in reasons.values())
    vol = load_volume(tmp_path)
    assert vol.shape == (6, 12, 10)
    np.testing.assert_allclose(vol.array, _expected_stack(f, pos), atol=ATOL_HU)
    assert len(vol.metadata["skipped_files"]) == 5


def test_missing_pixel_data_reported(tmp_path, dicom_factory):
    import pydicom

    f = dicom_factory
    _, paths = _axial(f, tmp_path)
    ds = pydicom.dcmread(paths[0])
    del ds.PixelData
    from pydicom.uid import generate_uid

    ds.SOPInstanceUID = generate_uid()
    ds.save_as(tmp_path / "nopixels.dcm")
    ds2 = pydicom.dcmread(paths[1])
    del ds2.ImagePositionPatient
    ds2.save_as(tmp_path / "noposition.dcm")
    scan = scan_path(tmp_path)
    reasons = {s.path.rsplit("/", 1)[-1]: s.reason for s in scan.skipped_files}
    assert reasons["nopixels.dcm"].startswith("no pixel data")
    assert "ImagePositionPatient" in reasons["noposition.dcm"]
    assert scan.series[0].n_slices == 6


def test_nothing_loadable_raises_load_error(tmp_path):
    (tmp_path / "a.txt").write_text("x")
    scan = scan_path(tmp_path)
    assert scan.series == [] and len(scan.skipped_files) == 1
    with pytest.raises(LoadError, match="no loadable image series"):
        load_volume(tmp_path)
    with pytest.raises(LoadError, match="no such file"):
        scan_path(tmp_path / "missing")


def test_unknown_series_uid(tmp_path, dicom_factory):
    _axial(dicom_factory, tmp_path)
    with pytest.raises(LoadError, match="not found"):
        load_volume(tmp_path, series_uid="1.2.3.4")


def test_single_file(tmp_path, dicom_factory):
    f = dicom_factory
    pos, paths = _axial(f, tmp_path)
    vol = load_volume(paths[2])
    assert vol.shape == (1, 12, 10)
    np.testing.assert_allclose(vol.array[0], _expected_stack(f, pos)[2], atol=ATOL_HU)
    np.testing.assert_allclose(vol.origin_lps, pos[2], atol=1e-9)


def test_multiframe_enhanced_ct(tmp_path, dicom_factory):
    """Per-frame positions (stored in shuffled order) and per-frame rescale from functional groups."""
    f = dicom_factory
    pos = f.positions_along((2.0, 3.0, -7.0), (0, 0, 1), np.arange(7) * 1.5)
    path = f.write_enhanced(tmp_path / "enhanced.dcm", pos, frame_order=[3, 0, 6, 1, 5, 2, 4])
    scan = scan_path(path)
    info = scan.series[0]
    assert info.n_slices == 7 and info.uniform_spacing and not info.resample
    np.testing.assert_allclose(info.slice_positions, -7.0 + np.arange(7) * 1.5, atol=1e-6)
    vol = load_volume(path)
    assert vol.array.dtype == np.float32  # slopes 0.5 and 1 -> float HU
    # Odd frames are stored with slope 1 (rounding error <= 0.5 HU), even ones with slope 0.5.
    np.testing.assert_allclose(vol.array, _expected_stack(f, pos), atol=0.51)
    np.testing.assert_allclose(vol.spacing, [1, 1, 1.5], atol=1e-9)


@pytest.mark.parametrize("syntax", ["RLELossless", "JPEG2000Lossless"])
def test_compressed_transfer_syntax(tmp_path, dicom_factory, syntax):
    import pydicom.uid

    f = dicom_factory
    uid = getattr(pydicom.uid, syntax)
    pos, paths = _axial(f, tmp_path, compress=uid, rows=32, cols=32)  # J2K needs >= 32 px tiles
    import pydicom

    assert pydicom.dcmread(paths[0], stop_before_pixels=True).file_meta.TransferSyntaxUID == uid
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.array, _expected_stack(f, pos, rows=32, cols=32), atol=ATOL_HU)


def test_implicit_vr_and_unsigned_pixels(tmp_path, dicom_factory):
    """The raw fast path also reads implicit VR little endian and unsigned 12-bit pixels."""
    import pydicom
    from pydicom.uid import ImplicitVRLittleEndian

    f = dicom_factory
    pos, paths = _axial(f, tmp_path)
    for p in paths:
        ds = pydicom.dcmread(p)
        hu = ds.pixel_array * 0.5 - 1024.0
        stored = np.round(hu + 1024.0).astype(np.uint16)  # slope 1, intercept -1024, 12 bits stored
        ds.PixelRepresentation = 0
        ds.BitsStored = 12
        ds.HighBit = 11
        ds.RescaleSlope = 1
        ds.RescaleIntercept = -1024
        ds.PixelData = (stored | np.uint16(0xF000)).tobytes()  # garbage in the unused high bits
        ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
        ds.save_as(p, implicit_vr=True, little_endian=True)
    vol = load_volume(tmp_path)
    assert vol.array.dtype == np.int16
    np.testing.assert_allclose(vol.array, np.round(_expected_stack(f, pos)), atol=1.0)


def test_dicomdir(tmp_path, dicom_factory):
    from pydicom import dcmread
    from pydicom.fileset import FileSet

    f = dicom_factory
    pos, paths = _axial(f, tmp_path / "src")
    fs = FileSet()
    for p in paths:
        fs.add(dcmread(p))
    out = tmp_path / "media"
    fs.write(out)
    scan = scan_path(out / "DICOMDIR")
    assert len(scan.series) == 1 and scan.series[0].n_slices == 6 and scan.skipped_files == []
    vol = load_volume(out / "DICOMDIR")
    np.testing.assert_allclose(vol.array, _expected_stack(f, pos), atol=ATOL_HU)
    # The folder holding the DICOMDIR scans to the same series (the index file itself is not reported).
    scan2 = scan_path(out)
    assert scan2.series[0].n_slices == 6 and scan2.skipped_files == []


@pytest.mark.parametrize("suffix", [".nii.gz", ".nrrd", ".mha"])
def test_sitk_formats_round_trip(tmp_path, suffix):
    import SimpleITK as sitk

    from misen_app.core.volume import Volume

    rng = np.random.default_rng(8)
    arr = rng.integers(-1000, 2000, size=(5, 7, 9)).astype(np.int16)  # (k, j, i)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # i -> +y, j -> -x
    vol = Volume.from_spacing(arr, spacing_ijk=(0.5, 0.75, 2.0), origin_lps=(10.0, -20.0, 30.0), direction=rot)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((0.5, 0.75, 2.0))
    img.SetOrigin((10.0, -20.0, 30.0))
    img.SetDirection(rot.ravel().tolist())
    path = tmp_path / f"vol{suffix}"
    sitk.WriteImage(img, str(path))
    got = load_volume(path)
    np.testing.assert_array_equal(got.array, arr)
    np.testing.assert_allclose(got.voxel_to_lps, vol.voxel_to_lps, atol=1e-5)
    # Voxel (i=8, j=6, k=4) is array[4, 6, 8] and sits at origin + R @ (8*0.5, 6*0.75, 4*2).
    np.testing.assert_allclose(got.voxel_to_lps_points([[8, 6, 4]])[0],
                               np.array([10.0, -20.0, 30.0]) + rot @ [4.0, 4.5, 8.0], atol=1e-5)


def test_nifti_ras_header_read_as_lps(tmp_path):
    """A NIfTI written by hand (sform in RAS, as the format defines) comes out in LPS: x and y negated."""
    import gzip
    import struct

    arr = np.arange(4 * 3 * 2, dtype=np.int16).reshape(2, 3, 4)  # (k, j, i); NIfTI stores i fastest
    affine_ras = np.array([[-1.0, 0, 0, 40.0], [0, 2.0, 0, -10.0], [0, 0, 3.0, 5.0], [0, 0, 0, 1]])
    hdr = bytearray(348)
    struct.pack_into("<i", hdr, 0, 348)
    struct.pack_into("<8h", hdr, 40, 3, 4, 3, 2, 1, 1, 1, 1)  # dim
    struct.pack_into("<h", hdr, 70, 4)  # datatype int16
    struct.pack_into("<h", hdr, 72, 16)  # bitpix
    struct.pack_into("<8f", hdr, 76, 1.0, 1.0, 2.0, 3.0, 1, 1, 1, 1)  # pixdim (qfac 1)
    struct.pack_into("<f", hdr, 108, 352.0)  # vox_offset
    struct.pack_into("<f", hdr, 112, 1.0)  # scl_slope
    struct.pack_into("<h", hdr, 252, 0)  # qform_code
    struct.pack_into("<h", hdr, 254, 1)  # sform_code (scanner)
    for row, off in zip(affine_ras[:3], (280, 296, 312)):
        struct.pack_into("<4f", hdr, off, *row)
    hdr[344:348] = b"n+1\0"
    path = tmp_path / "hand.nii.gz"
    path.write_bytes(gzip.compress(bytes(hdr) + b"\0" * 4 + arr.tobytes()))
    vol = load_volume(path)
    np.testing.assert_array_equal(vol.array, arr)
    expected = np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine_ras
    np.testing.assert_allclose(vol.voxel_to_lps, expected, atol=1e-5)


@pytest.mark.filterwarnings("ignore:The number of bytes of compressed pixel data")
def test_undecodable_slice_left_out_and_gap_interpolated(tmp_path, dicom_factory):
    """A slice whose compressed pixel data cannot be decoded is reported; the rest loads, the gap is
    interpolated (linear field -> exact)."""
    import pydicom
    from pydicom.uid import RLELossless

    f = dicom_factory
    pos, paths = _axial(f, tmp_path, n=7, compress=RLELossless)
    ds = pydicom.dcmread(paths[3])
    ds.PixelData = ds.PixelData[:40]  # broken RLE stream
    ds.save_as(paths[3])
    vol = load_volume(tmp_path)
    # Named either by the scan (the cut stream has no sequence delimiter) or at load ("left out").
    assert any(paths[3].name in w and "left out" in w for w in vol.warnings) or \
        any(s["path"].endswith(paths[3].name) for s in vol.metadata.get("skipped_files", []))
    assert any("missing slice" in w for w in vol.warnings)
    assert vol.shape == (7, 12, 10)
    np.testing.assert_allclose(vol.array, _expected_stack(f, pos), atol=ATOL_HU)


def test_dicomdir_with_missing_file(tmp_path, dicom_factory):
    from pydicom import dcmread
    from pydicom.fileset import FileSet

    f = dicom_factory
    _, paths = _axial(f, tmp_path / "src")
    fs = FileSet()
    for p in paths:
        fs.add(dcmread(p))
    fs.write(tmp_path / "media")
    victim = next(p for p in sorted((tmp_path / "media").rglob("*")) if p.is_file() and p.name != "DICOMDIR")
    victim.unlink()
    scan = scan_path(tmp_path / "media" / "DICOMDIR")
    assert scan.series[0].n_slices == 5
    assert [s.reason for s in scan.skipped_files] == ["referenced by DICOMDIR but missing"]


def test_file_without_preamble(tmp_path, dicom_factory):
    """Old files without the 128-byte preamble and 'DICM' are read; plain text is still 'not DICOM'."""
    import pydicom
    from pydicom.filewriter import write_dataset

    f = dicom_factory
    pos, paths = _axial(f, tmp_path, n=4)
    ds = pydicom.dcmread(paths[1])
    paths[1].unlink()
    with open(tmp_path / "old_style", "wb") as fh:
        ds.file_meta = pydicom.dataset.FileMetaDataset()
        out = pydicom.filebase.DicomFileLike(fh)
        out.is_little_endian, out.is_implicit_VR = True, False
        write_dataset(out, ds)
    (tmp_path / "plain.txt").write_text("Rows Columns\n" * 20)
    scan = scan_path(tmp_path)
    assert scan.series[0].n_slices == 4
    assert [(s.path.rsplit("/", 1)[-1], s.reason) for s in scan.skipped_files] == [("plain.txt", "not a DICOM file")]
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.array, _expected_stack(f, pos), atol=ATOL_HU)


def test_degenerate_orientation_reported_as_series_error(tmp_path, dicom_factory):
    f = dicom_factory
    _axial(f, tmp_path / "good")
    f.write_series(tmp_path / "bad", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(3) * 2.0),
                   iop=(1, 0, 0, 1, 0, 0), description="broken")
    scan = scan_path(tmp_path)
    bad = next(s for s in scan.series if s.description == "broken")
    assert bad.errors and "degenerate ImageOrientationPatient" in bad.errors[0]
    assert sum("degenerate" in s.reason for s in scan.skipped_files) == 3
    assert bad.to_dict()["errors"] == bad.errors
    assert load_volume(tmp_path).shape == (6, 12, 10)  # the good series still loads
    with pytest.raises(LoadError, match="degenerate"):
        load_volume(tmp_path, series_uid=bad.stack_id)


def test_positions_moving_in_plane_are_not_a_stack(tmp_path, dicom_factory):
    f = dicom_factory
    f.write_series(tmp_path, f.positions_along((0, 0, 0), (1, 0, 0), np.arange(3) * 20.0))  # side by side
    scan = scan_path(tmp_path)
    assert scan.series[0].errors and "do not form a stack" in scan.series[0].errors[0]
    with pytest.raises(LoadError, match="do not form a stack"):
        load_volume(tmp_path)
