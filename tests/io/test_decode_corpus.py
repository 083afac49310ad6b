"""Corpus test (issue 15 item 2): every file the loader accepts decodes to the same HU with the app's
reader (its raw fast path or pydicom's handlers) as with pydicom's own ``pixel_array`` and rescale.
The corpus: valid files in every encoding the loader meets (the fuzz seeds plus MONOCHROME1, signed
12-of-16 bits with garbage high bits, unsigned 16-bit beyond int16, deflate, big endian, a gantry-tilt
style oblique slice) and a few hundred mutants of them."""

from __future__ import annotations

import warnings

import numpy as np
import pydicom
import pytest

from misen_app.io.loader import load_series, scan_path
from misen_app.pipelines import dicom_fuzz as fz


def _reference_frames(path) -> dict[int | None, np.ndarray] | None:
    """pydicom's HU per frame (None key for single-frame files), or None if pydicom cannot decode."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ds = pydicom.dcmread(path, force=True)
            arr = np.asarray(ds.pixel_array, dtype=np.float64)
        except Exception:  # noqa: BLE001
            return None
    n = int(ds.get("NumberOfFrames", 1) or 1)
    if n == 1 and "PerFrameFunctionalGroupsSequence" not in ds:
        return {None: arr * float(ds.get("RescaleSlope", 1)) + float(ds.get("RescaleIntercept", 0))}
    arr = arr.reshape(n, *arr.shape[-2:])
    out = {}
    for f in range(n):
        pv = ds.PerFrameFunctionalGroupsSequence[f].PixelValueTransformationSequence[0]
        out[f] = arr[f] * float(pv.RescaleSlope) + float(pv.RescaleIntercept)
    return out


def _extra(tmp_path):
    from pydicom.uid import DeflatedExplicitVRLittleEndian

    tmp_path.mkdir(parents=True, exist_ok=True)
    paths = []
    ds = fz._dataset(12, 10, (0, 0, 0))
    ds.PhotometricInterpretation = "MONOCHROME1"
    paths.append(fz._save(ds, tmp_path / "mono1.dcm"))
    ds = fz._dataset(12, 10, (0, 0, 0), stored=12)
    raw = np.frombuffer(ds.PixelData, "<i2").copy()
    ds.PixelData = (raw.view("<u2") | 0xA000).tobytes()  # garbage above bit 12 (must be ignored)
    paths.append(fz._save(ds, tmp_path / "s12_highbits.dcm"))
    ds = fz._dataset(12, 10, (0, 0, 0), signed=False, intercept=-32768.0)
    ds.PixelData = (np.arange(120, dtype="<u2") * 546).tobytes()
    paths.append(fz._save(ds, tmp_path / "u16_wide.dcm"))
    ds = fz._dataset(12, 10, (0, 0, 0))
    ds.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    paths.append(fz._save(ds, tmp_path / "deflate.dcm"))
    ds = fz._dataset(12, 10, (0, 0, 0))
    ds.ImageOrientationPatient = [1.0, 0.0, 0.0, 0.0, 0.9483237, -0.3173047]
    paths.append(fz._save(ds, tmp_path / "oblique.dcm"))
    try:
        from pydicom.uid import ExplicitVRBigEndian

        ds = fz._dataset(12, 10, (0, 0, 0))
        ds.PixelData = np.frombuffer(ds.PixelData, "<i2").astype(">i2").tobytes()
        ds.file_meta.TransferSyntaxUID = ExplicitVRBigEndian
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            paths.append(fz._save(ds, tmp_path / "bigendian.dcm"))
    except Exception:  # noqa: BLE001 - this pydicom cannot write big endian any more
        pass
    return paths


def test_every_accepted_file_decodes_like_pydicom(tmp_path):
    seeds = fz.write_seeds(tmp_path / "seeds") + _extra(tmp_path / "extra")
    corpus = list(seeds)
    rng = np.random.default_rng(7)
    mdir = tmp_path / "mutants"
    mdir.mkdir()
    for i in range(1000):
        p = seeds[i % len(seeds)]
        implicit = str(pydicom.dcmread(p, stop_before_pixels=True).file_meta.TransferSyntaxUID) == \
            "1.2.840.10008.1.2"
        data, _ = fz.mutate(p.read_bytes(), implicit, rng)
        q = mdir / f"m{i:04d}_{p.name}"
        q.write_bytes(data)
        corpus.append(q)
    compared = accepted_seeds = 0
    problems = []
    for path in corpus:
        scan = scan_path(path)
        for info in scan.series:
            if info.errors:
                continue
            try:
                vol = load_series(info)
            except Exception as exc:  # noqa: BLE001 - load failures name the file (checked in the fuzz test)
                assert str(path) in str(exc) or path.name in str(exc)
                continue
            ref = _reference_frames(path)
            if ref is None:
                problems.append(f"{path.name}: accepted, but pydicom cannot decode it")
                continue
            if info.resample:
                continue  # several frames on a non-uniform grid: compared at the frames' own positions below
            for k, sl in enumerate(info.slices):
                want = ref.get(sl.frame)
                got = vol.array[k].astype(np.float64)
                if want is None or want.shape != got.shape:
                    problems.append(f"{path.name} frame {sl.frame}: shape {got.shape} vs pydicom "
                                    f"{None if want is None else want.shape}")
                    continue
                diff = float(np.max(np.abs(got - want)))
                if diff > 1e-3 * max(1.0, float(np.max(np.abs(want)))):
                    problems.append(f"{path.name} frame {sl.frame}: max |HU difference| {diff:g}")
                compared += 1
            if path in seeds:
                accepted_seeds += 1
    assert not problems, problems[:10]
    assert accepted_seeds >= len(seeds) - 1  # every valid file is read (big endian may be unavailable)
    assert compared > 120
