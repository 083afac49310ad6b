"""Issue 15: no silent wrong answer from bad input. One test (or more) per numbered case, each built from
small pydicom series (``dicom_factory``: HU a known linear function of the LPS position) or from the real
GE gantry-tilt CT in ../shared (skipped without it). Before the fix each of these loaded a plausible,
wrong volume, hung, or printed a traceback; see the loader's module docstring ("Bad input")."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest

from misen_app.io.loader import LoadError, load_volume, scan_path

REPO = Path(__file__).resolve().parents[2]


def _skipped(scan) -> dict[str, str]:
    return {Path(s.path.split("#")[0]).name: s.reason for s in scan.skipped_files}


def _edit(path: Path, **values) -> None:
    ds = pydicom.dcmread(path)
    for k, v in values.items():
        if v is None:
            if k in ds:
                delattr(ds, k)
        else:
            setattr(ds, k, v)
    ds.save_as(path)


def _series(f, tmp_path, n=8, **kw):
    return f.write_series(tmp_path, f.positions_along((-5.0, -6.0, 10.0), (0, 0, 1), np.arange(n) * 2.0), **kw)


def _assert_matches_field(f, vol, paths):
    """Every voxel of the loaded stack equals the known field at its LPS position (within rounding)."""
    k, j, i = np.meshgrid(*[np.arange(s) for s in vol.shape], indexing="ij")
    idx = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1).astype(float)
    lps = vol.voxel_to_lps_points(idx)
    np.testing.assert_allclose(vol.array[k.ravel(), j.ravel(), i.ravel()], f.linear_field(lps), atol=0.26)


# ------------------------------------------------------------------------------------------------
# 1, 5, 8: outlier slice positions are excluded and named; the rest loads correctly
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset_mm", [500.0, 10_000.0, 1e6])
def test_slice_moved_along_normal_is_excluded(tmp_path, dicom_factory, offset_mm):
    f = dicom_factory
    paths = _series(f, tmp_path)
    ds = pydicom.dcmread(paths[3])
    ds.ImagePositionPatient = [float(v) for v in np.array(ds.ImagePositionPatient, float) + [0, 0, offset_mm]]
    ds.save_as(paths[3])
    scan = scan_path(tmp_path)
    info = scan.find()
    assert info.n_slices == 7 and info.shape[0] <= 8  # never 3,330 or 165,551 slices
    assert paths[3].name in _skipped(scan)
    vol = load_volume(tmp_path)
    _assert_matches_field(f, vol, paths)
    assert any(paths[3].name in w for w in info.warnings) or "out of range" in _skipped(scan)[paths[3].name]


@pytest.mark.parametrize("shift", [(100.0, 0, 0), (1000.0, 0, 0), (0, 50.0, 0)])
def test_slice_shifted_in_plane_is_excluded(tmp_path, dicom_factory, shift):
    f = dicom_factory
    paths = _series(f, tmp_path)
    ds = pydicom.dcmread(paths[5])
    ds.ImagePositionPatient = [float(v) for v in np.array(ds.ImagePositionPatient, float) + shift]
    ds.save_as(paths[5])
    scan = scan_path(tmp_path)
    info = scan.find()
    assert "off the line" in _skipped(scan)[paths[5].name]
    assert info.n_slices == 7 and not info.errors
    assert not any("true LPS position" in w and "projected" in w for w in info.warnings)
    _assert_matches_field(f, load_volume(tmp_path), paths)


def test_position_1e308_and_duplicate_position_element(tmp_path, dicom_factory):
    f = dicom_factory
    paths = _series(f, tmp_path)
    _edit(paths[2], ImagePositionPatient=[1e308, 0.0, 0.0])
    # A second (0020,0032) element right after the first, with another value: pydicom keeps one silently.
    data = paths[6].read_bytes()
    at = data.index(b"\x20\x00\x32\x00DS")
    length = struct.unpack_from("<H", data, at + 6)[0]
    elem = bytearray(data[at:at + 8 + length])
    elem[8:8 + length] = b"9".ljust(length, b" ")[:length]
    paths[6].write_bytes(data[:at + 8 + length] + bytes(elem) + data[at + 8 + length:])
    scan = scan_path(tmp_path)
    skipped = _skipped(scan)
    assert "out of range" in skipped[paths[2].name]
    assert "appears twice" in skipped[paths[6].name]
    info = scan.find()
    assert info.n_slices == 6 and not info.errors  # the good files load; none listed as skipped
    assert set(skipped) == {paths[2].name, paths[6].name}
    _assert_matches_field(f, load_volume(tmp_path), paths)


def test_second_copy_of_series_is_split(tmp_path, dicom_factory):
    """A second copy shifted 50 mm along the stack under the same SeriesInstanceUID (the same
    InstanceNumbers, overlapping positions): two stacks, not one interleaved volume."""
    f = dicom_factory
    from pydicom.uid import generate_uid

    uid, study = generate_uid(), generate_uid()
    offsets = np.arange(40) * 2.0
    a = f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), offsets), series_uid=uid,
                       study_uid=study)
    b = f.write_series(tmp_path / "b", f.positions_along((0, 0, 51.0), (0, 0, 1), offsets), series_uid=uid,
                       study_uid=study)
    scan = scan_path(tmp_path)
    assert len(scan.series) == 2 and [s.n_slices for s in scan.series] == [40, 40]
    assert {tuple(sorted({Path(s.path).parent.name for s in st.slices})) for st in scan.series} == {("a",), ("b",)}
    assert all(s.uniform_spacing and not s.resample for s in scan.series)
    assert any("2 copies" in w for w in scan.series[0].warnings)
    assert not scan.skipped_files
    vol = load_volume(tmp_path)
    _assert_matches_field(f, vol, a)


def test_series_with_restarting_instance_numbers_stays_one_stack(tmp_path, dicom_factory):
    """Two acquisitions one after the other with InstanceNumbers restarting at 1 are one stack."""
    f = dicom_factory
    from pydicom.uid import generate_uid

    uid = generate_uid()
    pos = f.positions_along((0, 0, 0), (0, 0, 1), np.arange(20) * 2.0)
    f.write_series(tmp_path, pos, series_uid=uid, instance_numbers=list(range(1, 11)) * 2)
    scan = scan_path(tmp_path)
    assert len(scan.series) == 1 and scan.series[0].n_slices == 20 and not scan.skipped_files


# ------------------------------------------------------------------------------------------------
# 1 on the real GE CT: a slice moved 500 mm / 10 m / 1 km along its normal
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ge_folder(shared_data):
    path = shared_data / "dicom" / "ge_trauma_head_gantry_tilt"
    if not path.is_dir():
        pytest.skip("GE gantry tilt series not present")
    return path


def _ge_slices(folder):
    out = []
    for p in sorted(folder.glob("*.dcm")):
        ds = pydicom.dcmread(p)
        iop = np.array(ds.ImageOrientationPatient, float)
        hu = ds.pixel_array.astype(np.float32) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        out.append((p.name, np.array(ds.ImagePositionPatient, float), iop[:3], iop[3:],
                    [float(v) for v in ds.PixelSpacing], hu))
    return out


@pytest.mark.shared_data
@pytest.mark.parametrize("offset_mm", [500.0, 10_000.0, 1e6])
def test_ge_outlier_slice_excluded_rest_correct(tmp_path, ge_folder, offset_mm):
    import shutil

    for p in ge_folder.glob("*.dcm"):
        shutil.copy(p, tmp_path / p.name)
    ds = pydicom.dcmread(tmp_path / "10.dcm")
    iop = np.array(ds.ImageOrientationPatient, float)
    n = np.cross(iop[:3], iop[3:])
    ds.ImagePositionPatient = [float(v) for v in np.array(ds.ImagePositionPatient, float) + offset_mm * n]
    ds.save_as(tmp_path / "10.dcm")
    t0 = time.perf_counter()
    scan = scan_path(tmp_path)
    info = scan.find()
    assert "10.dcm" in _skipped(scan)
    assert info.n_slices == 27 and info.gantry_tilt_deg == pytest.approx(18.5, abs=0.05)
    assert info.shape[0] < 120  # 111 output slices for the intact series; 3,330 / 165,551 before
    vol = load_volume(tmp_path)
    assert time.perf_counter() - t0 < 30
    rng = np.random.default_rng(0)
    errs, head = [], []
    for name, ipp, r, c, ps, hu in _ge_slices(ge_folder):
        if name == "10.dcm":
            continue
        i = rng.integers(0, hu.shape[1], 200)
        j = rng.integers(0, hu.shape[0], 200)
        got = vol.sample(ipp + i[:, None] * ps[1] * r + j[:, None] * ps[0] * c)
        errs.append(np.abs(got - hu[j, i]))
        head.append(hu[j, i] > -500)
    errs, head = np.concatenate(errs), np.concatenate(head)
    assert np.median(errs[head]) < 8.0  # 78.6 HU before, with 47 % of in-head points off by > 100 HU
    # The rest never pays for it: the same volume as with the file simply absent.
    (tmp_path / "10.dcm").unlink()
    without = load_volume(tmp_path)
    np.testing.assert_array_equal(without.voxel_to_lps, vol.voxel_to_lps)
    np.testing.assert_array_equal(without.array, vol.array)


# ------------------------------------------------------------------------------------------------
# 2: pixel decoding agrees with pydicom or the file is refused by name
# ------------------------------------------------------------------------------------------------
def _one_file(f, tmp_path, bits=16, signed=True, values=None, rows=6, cols=5, intercept=-1024.0, slope=1.0):
    p = f.write_series(tmp_path, [np.zeros(3)], rows=rows, cols=cols)[0]
    ds = pydicom.dcmread(p)
    if values is None:
        values = np.arange(rows * cols).reshape(rows, cols) * 997 - 9000
    dtype = np.dtype(f"<{'i' if signed else 'u'}{bits // 8}")
    ds.BitsAllocated = bits
    ds.BitsStored = bits
    ds.HighBit = bits - 1
    ds.PixelRepresentation = int(signed)
    ds.RescaleSlope = slope
    ds.RescaleIntercept = intercept
    ds.PixelData = np.asarray(values).astype(dtype).tobytes()
    ds.save_as(p)
    return p


def _pydicom_hu(p):
    ds = pydicom.dcmread(p)
    return ds.pixel_array.astype(np.float64) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)


def test_32bit_signed_file_matches_pydicom(tmp_path, dicom_factory):
    p = _one_file(dicom_factory, tmp_path, bits=32, values=np.arange(30).reshape(6, 5) * 70001 - 1_000_000)
    vol = load_volume(p)
    np.testing.assert_allclose(vol.array[0], _pydicom_hu(p), rtol=1e-6)  # read as 16-bit before


def test_8bit_file_matches_pydicom(tmp_path, dicom_factory):
    p = _one_file(dicom_factory, tmp_path, bits=8, signed=False, values=np.arange(30).reshape(6, 5) * 8)
    vol = load_volume(p)  # OverflowError "-1024 out of bounds for uint8" before
    np.testing.assert_array_equal(vol.array[0], _pydicom_hu(p))


@pytest.mark.parametrize("case", ["bits32_over_16", "bits64_over_16", "bits8_over_16", "no_pixrep",
                                  "encapsulated_native", "longer", "shorter"])
def test_inconsistent_pixel_module_refused(tmp_path, dicom_factory, case):
    p = _one_file(dicom_factory, tmp_path)
    ds = pydicom.dcmread(p)
    if case == "bits32_over_16":
        ds.BitsAllocated = 32  # all-zero slice before
    elif case == "bits64_over_16":
        ds.BitsAllocated = 64
    elif case == "bits8_over_16":
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = 8, 8, 7  # garbage before
    elif case == "no_pixrep":
        del ds.PixelRepresentation  # 0..65535 HU before
    elif case == "encapsulated_native":
        from pydicom.encaps import encapsulate

        ds.PixelData = encapsulate([ds.PixelData])  # shifted pixels before
        ds["PixelData"].is_undefined_length = True
    elif case == "longer":
        ds.PixelData = ds.PixelData + b"\0" * 20
    elif case == "shorter":
        ds.PixelData = ds.PixelData[:-20]
    ds.save_as(p)
    scan = scan_path(p)
    assert not scan.series
    assert p.name in _skipped(scan)
    with pytest.raises(LoadError, match=p.name):
        load_volume(p)


# ------------------------------------------------------------------------------------------------
# 3: rescale NaN / inf / missing
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("attr,value", [("RescaleSlope", "NaN"), ("RescaleIntercept", "NaN"),
                                        ("RescaleIntercept", "inf"), ("RescaleIntercept", None),
                                        ("RescaleSlope", "0")])
def test_bad_rescale_slice_excluded_by_name(tmp_path, dicom_factory, attr, value):
    f = dicom_factory
    paths = _series(f, tmp_path)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _edit(paths[4], **{attr: value})
    scan = scan_path(tmp_path)
    assert attr in _skipped(scan)[paths[4].name]
    vol = load_volume(tmp_path)  # "cannot convert float NaN to integer" (no file named) before
    assert vol.shape[0] == 8  # one missing slice interpolated over a regular grid
    assert np.all(np.isfinite(vol.array))
    _assert_matches_field(f, vol, paths)


# ------------------------------------------------------------------------------------------------
# 4: Rows written with VR DS
# ------------------------------------------------------------------------------------------------
def test_rows_with_vr_ds_read_like_pydicom(tmp_path, dicom_factory):
    f = dicom_factory
    paths = _series(f, tmp_path, n=3)
    for p in paths:
        ds = pydicom.dcmread(p)
        from pydicom.dataelem import DataElement

        ds[0x00280010] = DataElement(0x00280010, "DS", "12")
        ds.save_as(p)
    scan = scan_path(tmp_path)
    info = scan.find()
    assert info.rows == 12  # 12597 ("12" read as a US) before
    _assert_matches_field(f, load_volume(tmp_path), paths)


# ------------------------------------------------------------------------------------------------
# 6, 7: absurd headers and non-regular files are refused at once, by name
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("frames", ["2147483647", "999999999999", "1e9"])
def test_absurd_number_of_frames_refused_fast(tmp_path, dicom_factory, frames):
    from pydicom.dataelem import DataElement

    f = dicom_factory
    paths = _series(f, tmp_path)
    ds = pydicom.dcmread(paths[1])
    ds[0x00280008] = DataElement(0x00280008, "IS", frames.encode() + (b" " if len(frames) % 2 else b""),
                                 already_converted=False)
    ds.save_as(paths[1])
    t0 = time.perf_counter()
    one = scan_path(paths[1])
    folder = scan_path(tmp_path)
    assert time.perf_counter() - t0 < 5  # past 60 s and 4-5 GB before (a guard against a hang, not a benchmark)
    assert not one.series and "NumberOfFrames" in _skipped(one)[paths[1].name]
    assert folder.find().n_slices == 7
    _assert_matches_field(f, load_volume(tmp_path), paths)


@pytest.mark.parametrize("size", [(32768, 32768), (65535, 65535)])
def test_huge_image_header_refused_before_allocation(tmp_path, dicom_factory, size):
    p = dicom_factory.write_series(tmp_path, [np.zeros(3)], rows=4, cols=4)[0]
    _edit(p, Rows=size[0], Columns=size[1], NumberOfFrames=1000 if size[0] == 65535 else None)
    scan = scan_path(p)
    assert not scan.series and "refused before" in _skipped(scan)[p.name]


@pytest.mark.skipif(sys.platform != "linux", reason="FIFOs and /dev links")
def test_fifo_device_links_and_sparse_file_not_read(tmp_path, dicom_factory):
    f = dicom_factory
    paths = _series(f, tmp_path, n=4)
    os.mkfifo(tmp_path / "pipe")
    os.symlink("/dev/zero", tmp_path / "zero")
    os.symlink("/dev/urandom", tmp_path / "random")
    with open(tmp_path / "sparse", "wb") as fh:
        fh.truncate(2 << 30)  # 2 GiB of zeros, no blocks on disk
    t0 = time.perf_counter()
    scan = scan_path(tmp_path)
    assert time.perf_counter() - t0 < 10  # hung before (past 6 GB in 27 s for /dev/urandom)
    skipped = _skipped(scan)
    assert "named pipe" in skipped["pipe"] and "device" in skipped["zero"] and "device" in skipped["random"]
    assert skipped["sparse"] == "not a DICOM file"
    assert scan.find().n_slices == 4


# ------------------------------------------------------------------------------------------------
# 12: tracebacks, DICOMDIR
# ------------------------------------------------------------------------------------------------
def _cli(args, **kw):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "misen_app", *args], capture_output=True, text=True, env=env,
                          timeout=120, **kw)


def test_garbage_jpeg_fragments_no_traceback(tmp_path, dicom_factory):
    from pydicom.encaps import encapsulate
    from pydicom.uid import JPEG2000Lossless

    f = dicom_factory
    paths = f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 0, 1), range(5)), rows=32, cols=32,
                           compress=JPEG2000Lossless)
    ds = pydicom.dcmread(paths[1])
    ds.PixelData = encapsulate([np.random.default_rng(0).bytes(300)])  # no codestream at all
    ds.save_as(paths[1])
    ds = pydicom.dcmread(paths[3])
    frag = pydicom.encaps.generate_fragments(ds.PixelData)
    next(frag)  # basic offset table
    first = next(frag)
    ds.PixelData = encapsulate([first[:40] + np.random.default_rng(1).bytes(200)])  # a header, then garbage
    ds.save_as(paths[3])
    info = _cli(["info", str(tmp_path)])
    sample = _cli(["sample", str(tmp_path), "--points=1,1,1"])
    for r in (info, sample):
        assert r.returncode == 0, r.stderr
        assert "Traceback" not in r.stderr + r.stdout
    assert "im0001.dcm" in info.stdout and "garbage" in info.stdout
    assert "im0003.dcm" in sample.stdout  # left out, by name


def test_broken_pipe_and_full_device_no_traceback(tmp_path, dicom_factory):
    _series(dicom_factory, tmp_path, n=3)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "misen_app", "info", str(tmp_path), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    proc.stdout.close()  # the reader is gone before anything is written (`| head -1` finishing early)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert "Traceback" not in err and "BrokenPipe" not in err
    if os.path.exists("/dev/full"):
        with open("/dev/full", "w") as full:
            r = subprocess.run([sys.executable, "-m", "misen_app", "info", str(tmp_path), "--json"],
                               stdout=full, stderr=subprocess.PIPE, text=True, env=env, timeout=120)
        assert r.returncode == 1 and "Traceback" not in r.stderr
        assert "cannot write the output" in r.stderr


def _dicomdir(tmp_path, dicom_factory, n=6):
    from pydicom.fileset import FileSet

    src = tmp_path / "src"
    paths = _series(dicom_factory, src, n=n)
    fs = FileSet()
    for p in paths:
        fs.add(p)
    media = tmp_path / "media"
    fs.write(media)
    return media


def test_dicomdir_reference_outside_folder_refused(tmp_path, dicom_factory):
    media = _dicomdir(tmp_path, dicom_factory)
    (tmp_path / "outside.dcm").write_bytes((tmp_path / "src" / "im0000.dcm").read_bytes())
    ds = pydicom.dcmread(media / "DICOMDIR")
    images = [r for r in ds.DirectoryRecordSequence if r.DirectoryRecordType == "IMAGE"]
    images[0].ReferencedFileID = ["..", "outside.dcm"]
    images[1].ReferencedFileID = ["..", "..", "..", "etc", "passwd"]
    ds.save_as(media / "DICOMDIR")
    scan = scan_path(media / "DICOMDIR")
    refused = [s for s in scan.skipped_files if "outside the DICOMDIR" in s.reason]
    assert len(refused) == 2
    assert scan.find().n_slices == 4
    assert all(str(media) in s.path for info in scan.series for s in info.slices)


def test_truncated_dicomdir_reads_its_folder(tmp_path, dicom_factory):
    media = _dicomdir(tmp_path, dicom_factory)
    data = (media / "DICOMDIR").read_bytes()
    (media / "DICOMDIR").write_bytes(data[:len(data) // 2])
    scan = scan_path(media / "DICOMDIR")
    assert scan.find().n_slices == 6  # half the series, silently, before
    assert any("DICOMDIR" in s.path and "scanned its folder" in s.reason for s in scan.skipped_files)
