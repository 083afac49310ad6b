"""DICOM geometry: every voxel at its true LPS position, for each orientation and stacking case.

The synthetic slices carry a linear function of the LPS position (see ``conftest.linear_field``);
trilinear interpolation reproduces a linear function exactly, so any error in orientation, order,
spacing, shear or resampling shows up as a value error far above the storage quantisation (0.25 HU).
"""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.io.loader import load_volume, scan_path

ATOL_HU = 0.3  # storage quantisation: slope 0.5 -> rounding error <= 0.25 HU


def _random_points_in_slab(positions, iop, spacing, rows, cols, n, rng, t_margin=0.0, px_margin=0.0):
    """Random LPS points inside the slab spanned by the slices (between first and last slice), at least
    ``t_margin`` mm from the outer slices and ``px_margin`` pixels from the image edges."""
    pos = np.asarray(positions, float)
    r, c = np.asarray(iop[:3], float), np.asarray(iop[3:], float)
    order = np.argsort(pos @ np.cross(r, c))
    pos = pos[order]
    s = pos[-1] - pos[0]
    length = np.linalg.norm(s)
    s = s / length
    i = rng.uniform(px_margin, cols - 1 - px_margin, n)
    j = rng.uniform(px_margin, rows - 1 - px_margin, n)
    t = rng.uniform(t_margin, length - t_margin, n)
    return pos[0] + i[:, None] * spacing[1] * r + j[:, None] * spacing[0] * c + t[:, None] * s


def _check_linear(vol, points, field, atol=ATOL_HU):
    got = vol.sample(points)
    assert np.all(np.isfinite(got)), "points inside the slab must sample inside the volume"
    np.testing.assert_allclose(got, field(points), atol=atol)


def test_axial_series_geometry(tmp_path, dicom_factory):
    f = dicom_factory
    pos = f.positions_along((-20.0, -30.0, 40.0), (0, 0, 1), np.arange(8) * 2.5)
    f.write_series(tmp_path, pos, spacing=(0.8, 0.7))
    scan = scan_path(tmp_path)
    assert len(scan.series) == 1 and scan.skipped_files == []
    info = scan.series[0]
    assert info.uniform_spacing and info.gantry_tilt_deg == 0.0 and not info.resample
    np.testing.assert_allclose(info.slice_positions, 40.0 + np.arange(8) * 2.5, atol=1e-6)
    vol = load_volume(tmp_path)
    assert vol.shape == (8, 12, 10)
    expected = np.array([[0.7, 0, 0, -20], [0, 0.8, 0, -30], [0, 0, 2.5, 40], [0, 0, 0, 1]])
    np.testing.assert_allclose(vol.voxel_to_lps, expected, atol=1e-9)
    # Voxel (i, j, k) holds the value written for pixel (row j, column i) of slice k.
    np.testing.assert_allclose(vol.array[3, 5, 7], f.linear_field(np.array([-20 + 7 * 0.7, -30 + 5 * 0.8, 47.5])),
                               atol=ATOL_HU)
    _check_linear(vol, _random_points_in_slab(pos, (1, 0, 0, 0, 1, 0), (0.8, 0.7), 12, 10, 200,
                                              np.random.default_rng(1)), f.linear_field)


def test_coronal_series_geometry(tmp_path, dicom_factory):
    f = dicom_factory
    iop = (1, 0, 0, 0, 0, -1)  # rows run inferior: normal r x c = +y (posterior)
    pos = f.positions_along((-10.0, -5.0, 30.0), (0, 1, 0), np.arange(6) * 3.0)
    f.write_series(tmp_path, pos, iop=iop)
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.direction, np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), atol=1e-9)
    np.testing.assert_allclose(vol.spacing, [1, 1, 3], atol=1e-9)
    assert vol.metadata["gantry_tilt_deg"] == 0.0
    _check_linear(vol, _random_points_in_slab(pos, iop, (1, 1), 12, 10, 200, np.random.default_rng(2)),
                  f.linear_field)


def test_oblique_series_geometry(tmp_path, dicom_factory):
    f = dicom_factory
    rot = f.rotation((0.3, -0.5, 0.8), 37.0)
    r, c = rot[:, 0], rot[:, 1]
    n = np.cross(r, c)
    iop = (*r, *c)
    pos = f.positions_along((5.0, 7.0, -9.0), n, np.arange(7) * 1.5)
    f.write_series(tmp_path, pos, iop=iop, spacing=(0.9, 1.1))
    info = scan_path(tmp_path).series[0]
    assert info.gantry_tilt_deg == 0.0 and info.uniform_spacing and not info.resample
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.direction, rot, atol=1e-6)
    _check_linear(vol, _random_points_in_slab(pos, iop, (0.9, 1.1), 12, 10, 200, np.random.default_rng(3)),
                  f.linear_field)


def test_reversed_files_and_shuffled_instance_numbers(tmp_path, dicom_factory):
    """Order comes from the position along the normal, never from file names or InstanceNumber."""
    f = dicom_factory
    pos = f.positions_along((0.0, 0.0, 0.0), (0, 0, 1), np.arange(9) * 2.0)
    rng = np.random.default_rng(4)
    names = [f"z{8 - k:02d}.dcm" for k in range(9)]  # file names sort in reverse
    inst = rng.permutation(9) + 1
    f.write_series(tmp_path, pos, names=names, instance_numbers=inst)
    vol = load_volume(tmp_path)
    assert vol.voxel_to_lps[2, 2] == pytest.approx(2.0) and vol.origin_lps[2] == pytest.approx(0.0)
    for k in range(9):
        assert vol.array[k, 0, 0] == pytest.approx(f.linear_field(np.array([0, 0, 2.0 * k]))[0], abs=ATOL_HU)


@pytest.mark.parametrize("tilt_deg", [18.5, -12.0])
def test_gantry_tilt_resampled(tmp_path, dicom_factory, tilt_deg):
    f = dicom_factory
    th = np.radians(tilt_deg)
    iop = (1, 0, 0, 0, np.cos(th), -np.sin(th))  # rows tilted about the x axis
    dz = 2.0 / np.cos(th)  # 2 mm along the normal, stacked along z (the table)
    pos = f.positions_along((-5.0, -6.0, 10.0), (0, 0, 1), np.arange(10) * dz)
    rows, cols = 14, 10
    f.write_series(tmp_path, pos, iop=iop, rows=rows, cols=cols)
    info = scan_path(tmp_path).series[0]
    assert info.gantry_tilt_deg == pytest.approx(abs(tilt_deg), abs=1e-3)
    assert info.resample and info.uniform_spacing
    np.testing.assert_allclose(info.slice_spacings, 2.0, atol=1e-6)
    assert any("gantry tilt" in w for w in info.warnings)
    vol = load_volume(tmp_path)
    assert any("resampled onto an orthogonal grid" in w for w in vol.warnings)
    # Output axes: orthogonal, third one along the stacking direction (z).
    np.testing.assert_allclose(vol.direction.T @ vol.direction, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(vol.direction[:, 2], [0, 0, 1], atol=1e-9)
    _check_linear(vol, _random_points_in_slab(pos, iop, (1, 1), rows, cols, 300, np.random.default_rng(5),
                                              t_margin=dz / 2), f.linear_field)
    # Points on the original tilted slices (inner slices) give back the stored values.
    pts = f.slice_points(pos[4], iop, (1, 1), rows, cols).reshape(-1, 3)
    _check_linear(vol, pts, f.linear_field)
    assert vol.metadata["gantry_tilt_deg"] == pytest.approx(abs(tilt_deg), abs=1e-3)


def test_gap_missing_slice(tmp_path, dicom_factory):
    f = dicom_factory
    offsets = [0, 2, 4, 8, 10, 12]  # slice at 6 mm missing
    pos = f.positions_along((0.0, 0.0, -20.0), (0, 0, 1), offsets)
    f.write_series(tmp_path, pos)
    info = scan_path(tmp_path).series[0]
    assert not info.uniform_spacing and info.missing_slices == 1 and info.resample
    assert any("missing slice" in w for w in info.warnings)
    vol = load_volume(tmp_path)
    assert vol.shape[0] == 7
    np.testing.assert_allclose(vol.spacing, [1, 1, 2], atol=1e-9)
    _check_linear(vol, _random_points_in_slab(pos, (1, 0, 0, 0, 1, 0), (1, 1), 12, 10, 200,
                                              np.random.default_rng(6)), f.linear_field)


def test_non_uniform_spacing(tmp_path, dicom_factory):
    f = dicom_factory
    offsets = [0, 2, 4, 6, 9, 12, 15, 18]  # 2 mm then 3 mm
    pos = f.positions_along((1.0, 2.0, 3.0), (0, 0, 1), offsets)
    f.write_series(tmp_path, pos)
    info = scan_path(tmp_path).series[0]
    assert not info.uniform_spacing and info.missing_slices == 0 and info.resample
    np.testing.assert_allclose(info.slice_spacings, np.diff(offsets), atol=1e-6)
    vol = load_volume(tmp_path)
    assert any("non-uniform slice spacing" in w for w in vol.warnings)
    _check_linear(vol, _random_points_in_slab(pos, (1, 0, 0, 0, 1, 0), (1, 1), 12, 10, 200,
                                              np.random.default_rng(7)), f.linear_field)


def test_duplicates_reported_and_ignored(tmp_path, dicom_factory):
    import shutil

    f = dicom_factory
    pos = f.positions_along((0.0, 0.0, 0.0), (0, 0, 1), np.arange(5) * 2.0)
    paths = f.write_series(tmp_path, pos)
    shutil.copy(paths[2], tmp_path / "copy_of_im0002.dcm")
    scan = scan_path(tmp_path)
    info = scan.series[0]
    assert info.n_slices == 5 and info.uniform_spacing and not info.resample
    dup = [s for s in scan.skipped_files if "duplicate" in s.reason]
    assert len(dup) == 1 and "im0002" in dup[0].reason + dup[0].path
    assert load_volume(tmp_path).shape == (5, 12, 10)


def test_two_series_in_one_folder(tmp_path, dicom_factory):
    f = dicom_factory
    a = f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 0, 1), np.arange(6) * 2.0),
                       description="axial A", names=[f"a{k}.dcm" for k in range(6)])
    iop = (1, 0, 0, 0, 0, -1)
    f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 1, 0), np.arange(4) * 3.0), iop=iop,
                   description="coronal B", names=[f"b{k}.dcm" for k in range(4)], series_number=2)
    scan = scan_path(tmp_path)
    assert [s.n_slices for s in scan.series] == [6, 4]
    assert [s.description for s in scan.series] == ["axial A", "coronal B"]
    import pydicom

    uid_b = scan.series[1].series_instance_uid
    assert uid_b != pydicom.dcmread(a[0]).SeriesInstanceUID
    vol_b = load_volume(tmp_path, series_uid=uid_b)
    assert vol_b.shape == (4, 12, 10) and vol_b.metadata["description"] == "coronal B"
    vol_default = load_volume(tmp_path)
    assert vol_default.metadata["description"] == "axial A"
    assert any("2 series found" in w for w in vol_default.warnings)


def test_mixed_sizes_in_one_series_split(tmp_path, dicom_factory):
    from pydicom.uid import generate_uid

    f = dicom_factory
    uid, study = generate_uid(), generate_uid()
    f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 0, 1), np.arange(6) * 2.0), series_uid=uid,
                   study_uid=study, names=[f"a{k}.dcm" for k in range(6)])
    f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 0, 1), np.arange(2) * 2.0), series_uid=uid,
                   study_uid=study, rows=6, cols=6, names=["small0.dcm", "small1.dcm"])
    scan = scan_path(tmp_path)
    assert [(s.stack_id, s.n_slices) for s in scan.series] == [(uid, 6), (f"{uid}#2", 2)]
    assert all("split into 2 stacks" in " ".join(s.warnings) for s in scan.series)
    assert load_volume(tmp_path, series_uid=uid).shape == (6, 12, 10)
    assert load_volume(tmp_path, series_uid=f"{uid}#2").shape == (2, 6, 6)


def test_sheared_stack_along_both_axes(tmp_path, dicom_factory):
    """A stack sheared along rows and columns (general trilinear path), oblique orientation."""
    f = dicom_factory
    rot = f.rotation((1.0, 2.0, 0.5), 25.0)
    r, c = rot[:, 0], rot[:, 1]
    n = np.cross(r, c)
    s = n + 0.25 * r - 0.3 * c
    s /= np.linalg.norm(s)
    iop = (*r, *c)
    pos = f.positions_along((3.0, -4.0, 5.0), s, np.arange(8) * 2.0)
    f.write_series(tmp_path, pos, iop=iop, rows=14, cols=12)
    info = scan_path(tmp_path).series[0]
    expected_tilt = np.degrees(np.arccos(s @ n))
    assert info.gantry_tilt_deg == pytest.approx(expected_tilt, abs=1e-3) and info.resample
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.direction[:, 2], s, atol=1e-9)
    np.testing.assert_allclose(vol.direction.T @ vol.direction, np.eye(3), atol=1e-9)
    # Away from the slab's edges, which cut the output grid obliquely (edge voxels hold edge values).
    _check_linear(vol, _random_points_in_slab(pos, iop, (1, 1), 14, 12, 300, np.random.default_rng(9),
                                              t_margin=2.0, px_margin=1.5), f.linear_field)


def test_progress_and_cancel(tmp_path, dicom_factory):
    from misen_app.pipelines.progress import CancelToken, Cancelled

    f = dicom_factory
    f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 0, 1), np.arange(20) * 1.0))
    seen = []
    load_volume(tmp_path, progress=lambda frac, msg: seen.append(frac))
    assert seen and seen[-1] == 1.0 and all(0.0 <= v <= 1.0 for v in seen)
    assert all(b >= a - 1e-9 for a, b in zip(seen, seen[1:]))
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled):
        load_volume(tmp_path, cancel=token)


def test_cancel_during_scan_stops_early(tmp_path, dicom_factory, monkeypatch):
    import time

    from misen_app.io import loader
    from misen_app.pipelines.progress import CancelToken, Cancelled

    f = dicom_factory
    f.write_series(tmp_path, f.positions_along((0, 0, 0), (0, 0, 1), np.arange(120) * 1.0), rows=4, cols=4)
    token = CancelToken()
    scanned = []
    real = loader._scan_file

    def slow_scan(path):
        scanned.append(path)
        time.sleep(0.005)
        return real(path)

    monkeypatch.setattr(loader, "_scan_file", slow_scan)

    def progress(frac, msg):
        if msg.startswith("reading headers"):
            token.cancel()

    with pytest.raises(Cancelled):
        scan_path(tmp_path, progress=progress, cancel=token)
    assert len(scanned) < 60  # queued files are dropped, not all 120 read
