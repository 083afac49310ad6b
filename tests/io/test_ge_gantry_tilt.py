"""The real GE HiSpeed head CT (../shared): 18.5 deg gantry tilt, 4 mm then 7 mm slices with a 1.08 mm gap.

HU sampled at LPS points lying on the original tilted slices must equal the original pixel values
(median error a few HU); stacking the slices along the normal while ignoring the shear is off by hundreds
of HU in the head.
"""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.volume import Volume
from misen_app.io.loader import load_volume, scan_path

pytestmark = pytest.mark.shared_data


@pytest.fixture(scope="module")
def ge_folder(shared_data):
    path = shared_data / "dicom" / "ge_trauma_head_gantry_tilt"
    if not path.is_dir():
        pytest.skip("GE gantry tilt series not present")
    return path


@pytest.fixture(scope="module")
def original_slices(ge_folder):
    """(IPP, r, c, pixel spacing, HU) per original file, read independently of the loader."""
    import pydicom

    out = []
    for f in sorted(ge_folder.glob("*.dcm")):
        ds = pydicom.dcmread(f)
        iop = np.array(ds.ImageOrientationPatient, float)
        r, c = iop[:3] / np.linalg.norm(iop[:3]), iop[3:] / np.linalg.norm(iop[3:])
        hu = ds.pixel_array.astype(np.float32) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        out.append((np.array(ds.ImagePositionPatient, float), r, c, [float(v) for v in ds.PixelSpacing], hu))
    out.sort(key=lambda s: float(s[0] @ np.cross(s[1], s[2])))
    return out


def _points_on_slices(slices, rng, per_slice=300):
    pts, vals = [], []
    for ipp, r, c, ps, hu in slices:
        i = rng.integers(0, hu.shape[1], per_slice)
        j = rng.integers(0, hu.shape[0], per_slice)
        pts.append(ipp + i[:, None] * ps[1] * r + j[:, None] * ps[0] * c)
        vals.append(hu[j, i])
    return np.concatenate(pts), np.concatenate(vals)


def test_ge_scan_reports_tilt_and_spacing(ge_folder):
    scan = scan_path(ge_folder)
    assert len(scan.series) == 1
    info = scan.series[0]
    assert info.n_slices == 28 and (info.rows, info.columns) == (512, 512)
    assert info.gantry_tilt_deg == pytest.approx(18.5, abs=0.05)
    assert not info.uniform_spacing and info.resample
    sp = np.array(info.slice_spacings)
    assert np.sum(np.isclose(sp, 4.0, atol=0.01)) == 13 and np.sum(np.isclose(sp, 7.0, atol=0.01)) == 13
    assert np.isclose(sp, 1.08, atol=0.01).sum() == 1
    assert [s.path.rsplit("/", 1)[-1] for s in scan.skipped_files] == ["LICENSE"]


def test_ge_hu_on_original_tilted_slices(ge_folder, original_slices):
    vol = load_volume(ge_folder)
    assert any("gantry tilt 18.50" in w for w in vol.warnings)
    assert any("resampled onto an orthogonal grid" in w for w in vol.warnings)
    np.testing.assert_allclose(vol.direction, np.eye(3), atol=1e-6)  # an axial grid along the table
    pts, truth = _points_on_slices(original_slices, np.random.default_rng(0))
    got = vol.sample(pts)
    assert np.all(np.isfinite(got))
    head = truth > -500  # points inside the head (not air)
    err = np.abs(got - truth)
    assert np.median(err) < 2.0
    assert np.median(err[head]) < 5.0

    # A shear-ignoring reader puts each slice at its true distance along the normal but at IPP0's in-plane
    # origin, i.e. shifted in-plane by the shear (up to ~99 rows here): the same pixels, misplaced.
    from scipy import ndimage

    ipp0, r, c, ps, _ = original_slices[0]
    n = np.cross(r, c)
    naive_err, ours_err, big_shear = [], [], []
    per = 300
    for k, (ipp, _, _, _, hu) in enumerate(original_slices):
        delta = ipp - ipp0
        delta = delta - (delta @ n) * n
        p_k = pts[k * per:(k + 1) * per]
        ij = np.stack([(p_k - ipp) @ c / ps[0], (p_k - ipp) @ r / ps[1]])  # (row, column) on slice k
        val = ndimage.map_coordinates(hu, ij + np.array([[delta @ c / ps[0]], [delta @ r / ps[1]]]), order=1,
                                      mode="constant", cval=np.nan)
        naive_err.append(np.abs(val - truth[k * per:(k + 1) * per]))
        ours_err.append(err[k * per:(k + 1) * per])
        big_shear.append(np.full(per, np.linalg.norm(delta) > 20.0))
    naive_err, ours_err, big_shear = map(np.concatenate, (naive_err, ours_err, big_shear))
    # Measured: ours median 0.5 HU (3.1 HU on head points, mean 17 HU there, from edges of bone);
    # shear-ignoring: median 61 HU and mean ~360 HU on head points.
    assert np.nanmean(naive_err[head]) > 200.0  # hundreds of HU
    assert np.mean(ours_err[head]) < 30.0
    assert np.nanmedian(naive_err[head]) > 10 * np.median(ours_err[head])
    assert np.median(ours_err[head & big_shear]) < 5.0
    assert np.nanpercentile(naive_err[head & big_shear & np.isfinite(naive_err)], 75) > 500.0
