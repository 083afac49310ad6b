"""Load benchmark: our DICOM loader against SimpleITK's ImageSeriesReader on the same generated series.

A 512x512x300 CT series (int16, explicit VR little endian, one file per slice) is written to a temporary
folder; each reader then runs in its own fresh Python process (so peak RSS is its own), ``repeat`` times,
alternating. Reported per reader: the median wall time of the load (file discovery included: our
``scan_path`` + load, SimpleITK's ``GetGDCMSeriesFileNames`` + ``Execute``) and the peak resident memory
above the process's memory just before loading, also as a multiple of the volume size.

Run as ``misen bench load``; this module is also the per-reader child (``python -m`` with ``--child``).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from misen_app.pipelines.progress import CancelToken, ProgressFn, check_cancel, report

READERS = ("misen", "simpleitk")


@dataclass(frozen=True)
class ReaderResult:
    reader: str
    seconds: list[float]
    peak_extra_mb: list[float]
    shape: tuple[int, int, int]

    @property
    def median_seconds(self) -> float:
        return float(statistics.median(self.seconds))

    @property
    def median_peak_extra_mb(self) -> float:
        return float(statistics.median(self.peak_extra_mb))


@dataclass(frozen=True)
class LoadBenchResult:
    n_slices: int
    size: int
    volume_mb: float
    results: dict[str, ReaderResult] = field(default_factory=dict)
    max_abs_difference_hu: float = float("nan")

    def to_dict(self) -> dict:
        ours, ref = self.results["misen"], self.results["simpleitk"]
        return {
            "n_slices": self.n_slices, "rows": self.size, "columns": self.size,
            "volume_mb": self.volume_mb,
            "readers": {name: {"seconds": r.seconds, "median_seconds": r.median_seconds,
                               "peak_extra_mb": r.peak_extra_mb, "median_peak_extra_mb": r.median_peak_extra_mb,
                               "peak_over_volume": r.median_peak_extra_mb / self.volume_mb, "shape": list(r.shape)}
                        for name, r in self.results.items()},
            "time_ratio_misen_over_simpleitk": ours.median_seconds / ref.median_seconds,
            "peak_memory_ratio_misen_over_simpleitk": ours.median_peak_extra_mb / max(ref.median_peak_extra_mb, 1e-9),
            "misen_peak_over_volume": ours.median_peak_extra_mb / self.volume_mb,
            "max_abs_difference_hu": self.max_abs_difference_hu,
        }


def write_bench_series(outdir: Path, n_slices: int = 300, size: int = 512, spacing_mm: float = 0.5,
                       slice_mm: float = 1.0, seed: int = 0, progress: ProgressFn | None = None,
                       cancel: CancelToken | None = None) -> list[Path]:
    """A CT-like axial series (an elliptic 'head' of soft tissue inside a bone rim, with noise), one file
    per slice, written with pydicom. Slices are written in shuffled order under shuffled names."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    rng = np.random.default_rng(seed)
    outdir.mkdir(parents=True, exist_ok=True)
    study, series, frame = generate_uid(), generate_uid(), generate_uid()
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    c = (size - 1) / 2.0
    paths = []
    for n, k in enumerate(rng.permutation(n_slices)):
        if n % 16 == 0:
            check_cancel(cancel)
            report(progress, n / n_slices, f"writing slice {n}/{n_slices}")
        z = (k - n_slices / 2) / (n_slices / 2)
        scale = max(0.05, np.sqrt(max(0.0, 1 - 0.8 * z * z)))
        rr = np.sqrt(((xx - c) / (0.40 * size)) ** 2 + ((yy - c) / (0.46 * size)) ** 2) / scale
        hu = np.full((size, size), -1000.0, np.float32)
        hu[rr < 1.0] = 1200.0
        hu[rr < 0.93] = 35.0
        hu += rng.normal(0, 8, hu.shape).astype(np.float32)
        stored = np.clip(np.round(hu + 1024.0), 0, 4095).astype(np.uint16)
        sop = generate_uid()
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        meta.MediaStorageSOPInstanceUID = sop
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = sop
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study, series, frame
        ds.Modality = "CT"
        ds.PatientName = "BENCH^LOAD"
        ds.PatientID = "BENCH"
        ds.SeriesDescription = "misen load benchmark"
        ds.InstanceNumber = int(k) + 1
        ds.ImagePositionPatient = [-c * spacing_mm, -c * spacing_mm, float(k) * slice_mm]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.PixelSpacing = [spacing_mm, spacing_mm]
        ds.SliceThickness = slice_mm
        ds.Rows = ds.Columns = size
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
        ds.RescaleSlope, ds.RescaleIntercept = 1, -1024
        ds.PixelData = stored.tobytes()
        path = outdir / f"f{rng.integers(1 << 30):09d}_{n:04d}.dcm"
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    report(progress, 1.0, "series written")
    return paths


def _current_rss_mb() -> float:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def _child(reader: str, folder: str, dump: str | None) -> dict:
    """One timed load in this (fresh) process."""
    if reader == "misen":
        import pydicom  # noqa: F401 - library import is not load time (SimpleITK is imported too)

        from misen_app.io.loader import load_volume

        before = _current_rss_mb()
        t0 = time.perf_counter()
        arr = load_volume(folder).array
    else:
        import SimpleITK as sitk

        before = _current_rss_mb()
        t0 = time.perf_counter()
        r = sitk.ImageSeriesReader()
        r.SetFileNames(r.GetGDCMSeriesFileNames(folder))
        img = r.Execute()
        arr = sitk.GetArrayViewFromImage(img)
    seconds = time.perf_counter() - t0
    peak = _peak_rss_mb()
    out = {"reader": reader, "seconds": seconds, "peak_extra_mb": peak - before, "shape": list(arr.shape),
           "dtype": str(arr.dtype)}
    if dump:
        np.save(dump, np.asarray(arr))
    return out


def _run_child(reader: str, folder: Path, dump: Path | None = None) -> dict:
    cmd = [sys.executable, "-m", "misen_app.pipelines.load_bench", "--child", reader, str(folder)]
    if dump is not None:
        cmd += ["--dump", str(dump)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{reader} reader failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_load_bench(n_slices: int = 300, size: int = 512, repeat: int = 3, workdir: str | None = None,
                   progress: ProgressFn | None = None, cancel: CancelToken | None = None) -> LoadBenchResult:
    """Generate the series, load it with both readers ``repeat`` times each, compare values once."""
    if n_slices < 2 or size < 8 or repeat < 1:
        raise ValueError("need n_slices >= 2, size >= 8, repeat >= 1")
    with tempfile.TemporaryDirectory(prefix="misen-bench-", dir=workdir) as tmp:
        folder = Path(tmp) / "series"
        write_bench_series(folder, n_slices, size, progress=lambda f, m: report(progress, 0.3 * f, m),
                           cancel=cancel)
        runs: dict[str, list[dict]] = {r: [] for r in READERS}
        total = repeat * len(READERS)
        done = 0
        for rep in range(repeat):
            for reader in (READERS if rep % 2 == 0 else READERS[::-1]):
                check_cancel(cancel)
                report(progress, 0.3 + 0.65 * done / total, f"{reader} load {rep + 1}/{repeat}")
                runs[reader].append(_run_child(reader, folder))
                done += 1
        # Values: both readers must give the same HU array.
        a_path, b_path = Path(tmp) / "misen.npy", Path(tmp) / "sitk.npy"
        _run_child("misen", folder, a_path)
        _run_child("simpleitk", folder, b_path)
        a, b = np.load(a_path, mmap_mode="r"), np.load(b_path, mmap_mode="r")
        diff = float(max(np.abs(a[k].astype(np.int32) - b[k].astype(np.int32)).max() for k in range(a.shape[0]))) \
            if a.shape == b.shape else float("inf")
    results = {r: ReaderResult(r, [x["seconds"] for x in v], [x["peak_extra_mb"] for x in v], tuple(v[0]["shape"]))
               for r, v in runs.items()}
    report(progress, 1.0, "done")
    return LoadBenchResult(n_slices=n_slices, size=size, volume_mb=n_slices * size * size * 2 / 2**20,
                           results=results, max_abs_difference_hu=diff)


if __name__ == "__main__":  # the per-reader child process
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--child", choices=READERS, required=True)
    ap.add_argument("folder")
    ap.add_argument("--dump")
    ns = ap.parse_args()
    print(json.dumps(_child(ns.child, ns.folder, ns.dump)))
