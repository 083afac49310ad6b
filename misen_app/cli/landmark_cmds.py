"""CLI commands of the landmark area.

- ``misen landmarks PATH [--json]``: automatic medial canthi and tragi of a CT (anything
  ``misen_app.io.loader.load_volume`` reads), ``{"landmarks": {name: {"position", "confidence",
  "status", "evidence"}}, "missing": {name: reason}, "timings_s": {step: s}}``.
- ``misen bench landmarks [--cases N]``: head phantoms over poses (+-30 deg), spacings (0.5-1.0 mm),
  noise and eye states; error per landmark against the phantoms' ground truth (mean, max), how many
  errors > 5 mm were flagged, time per step and peak memory.
"""

from __future__ import annotations

import argparse


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
    p = sub.add_parser("landmarks", help="find the medial canthi and tragi automatically (thesis ch. 4)")
    p.add_argument("path", help="CT: DICOM folder/file/DICOMDIR, NIfTI, NRRD or MHA")
    p.add_argument("--series", default=None, help="series instance UID when PATH holds several")
    p.add_argument("--detector", default=None,
                   help="landmark detector from a plugin (default: the built-in finder; see `misen plugins`)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_landmarks)

    b = bench.add_parser("landmarks", help="landmark accuracy vs phantom ground truth, time per step")
    b.add_argument("--cases", type=int, default=20, help="number of phantoms (default 20)")
    b.add_argument("--seed", type=int, default=0, help="seed of the case parameters")
    b.add_argument("--rows", type=int, default=None,
                   help="rows = columns of every phantom (default: 512 at 0.5 mm, scaled to the FOV)")
    b.add_argument("--timing", action="store_true",
                   help="instead: one 512x512x300 phantom at 0.5 mm, time per step and peak memory of the "
                        "pipeline (own process), against the named alternative of a native-resolution mesh")
    b.add_argument("--json", action="store_true", help="machine-readable output")
    b.set_defaults(func=_bench)


def _landmarks(args: argparse.Namespace) -> int:
    from misen_app.cli._output import emit
    from misen_app.core.landmarks import localize_landmarks
    from misen_app.io.loader import load_volume

    detector = getattr(args, "detector", None)
    if detector:  # a plugin's detector (misen_app.plugins, kind "landmark_detectors"); same result type
        from misen_app.plugins import landmark_detector

        detect = landmark_detector(detector)
    else:
        detect = lambda vol: localize_landmarks(vol, keep_mesh=False)  # noqa: E731
    volume = load_volume(args.path, series_uid=args.series)
    res = detect(volume)
    payload = res.to_dict()
    for w in getattr(volume, "warnings", []) or []:
        payload["warnings"].insert(0, f"input: {w}")

    def text() -> str:
        lines = [f"{'landmark':22s} {'x':>8s} {'y':>8s} {'z':>8s}  conf  status  rule"]
        for name, lm in res.landmarks.items():
            x, y, z = lm.position_lps
            flag = "  LOW CONFIDENCE" if lm.flagged else ""
            lines.append(f"{name:22s} {x:8.2f} {y:8.2f} {z:8.2f}  {lm.confidence:4.2f}  {lm.status:6s}  "
                         f"{lm.evidence.get('rule', '')}{flag}")
        for name, reason in res.missing.items():
            lines.append(f"{name:22s} MISSING: {reason}")
        lines.append("time per step (s): " + ", ".join(f"{k} {v:.2f}" for k, v in res.timings_s.items()))
        lines.extend(f"warning: {w}" for w in payload["warnings"])
        return "\n".join(lines)

    emit(args, payload, text)
    return 0


SCAN_RANGE_MM = (-45.0, 75.0)  # LPS z of the scanned slab: skull base to above the orbits (keeps the bench short)


def bench_cases(n: int, seed: int = 0, rows: int | None = None) -> list[dict]:
    """Varied phantom parameters: yaw within +-30 deg, pitch +-20, roll +-15, spacing 0.5-1.0 mm,
    noise 2-20 HU, eye states open/closed/partial in turn, a 120 mm slab (``SCAN_RANGE_MM``)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    eyes = ("open", "closed", "partial")
    out = []
    for i in range(int(n)):
        spacing = float(rng.choice([0.5, 0.6, 0.7, 0.8, 1.0]))
        fov = 256.0
        r = int(rows) if rows else int(round(fov / spacing))
        out.append(dict(seed=int(seed * 1000 + i), yaw_deg=float(rng.uniform(-30, 30)),
                        pitch_deg=float(rng.uniform(-20, 20)), roll_deg=float(rng.uniform(-15, 15)),
                        spacing_mm=spacing, rows=r, columns=r, noise_hu=float(rng.uniform(2, 20)),
                        eyes=eyes[i % 3], scan_range=SCAN_RANGE_MM))
    return out


_TIMING_CHILD = """
import json, resource, sys, time
import numpy as np
from misen_app.core.volume import Volume
import misen_app.core.landmarks.pipeline as PL
arr = np.load(sys.argv[1], mmap_mode="r")
m = np.load(sys.argv[2])
grid = float(sys.argv[3])
vol = Volume(array=np.ascontiguousarray(arr), voxel_to_lps=m)
PL.MESH_GRID_MM = grid
t0 = time.perf_counter()
res = PL.localize_landmarks(vol, keep_mesh=False)
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "timings_s": res.timings_s, "found": sorted(res.landmarks),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def _timing(args: argparse.Namespace) -> int:
    """512x512x300 at 0.5 mm. The pipeline runs in a fresh process per variant so the peak memory is its
    own (not the phantom generator's); module imports are outside the timed call."""
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import numpy as np

    from misen_app.cli._output import emit
    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom

    ph = generate_head_phantom(HeadPhantomParams(seed=1, spacing_mm=0.5, rows=512, columns=512, n_slices=300,
                                                 yaw_deg=12.0, pitch_deg=-6.0, roll_deg=4.0, noise_hu=8.0))
    out = {"shape": list(ph.volume.shape), "spacing_mm": ph.volume.spacing.tolist()}
    with tempfile.TemporaryDirectory() as tmp:
        a, m = Path(tmp) / "hu.npy", Path(tmp) / "m.npy"
        np.save(a, ph.volume.array.astype(np.float32))
        np.save(m, ph.volume.voxel_to_lps)
        del ph
        for label, grid in (("ours (1 mm mesh grid)", 1.0), ("alternative: native 0.5 mm mesh", 0.5)):
            r = subprocess.run([sys.executable, "-c", _TIMING_CHILD, str(a), str(m), str(grid)], capture_output=True,
                               text=True, check=True)
            out[label] = json.loads(r.stdout.strip().splitlines()[-1])
    ours, alt = out["ours (1 mm mesh grid)"], out["alternative: native 0.5 mm mesh"]
    out["speedup_vs_alternative"] = alt["wall_s"] / ours["wall_s"]
    out["targets"] = {"wall_s": 10.0, "peak_rss_mb": 4096.0}

    def text() -> str:
        lines = [f"volume {out['shape']} (slices, rows, columns) at {out['spacing_mm']} mm"]
        for label in ("ours (1 mm mesh grid)", "alternative: native 0.5 mm mesh"):
            r = out[label]
            lines.append(f"{label:34s} {r['wall_s']:6.2f} s  peak {r['peak_rss_mb']:6.0f} MB  found {len(r['found'])}/4")
            lines.append("    " + ", ".join(f"{k} {v:.2f}" for k, v in r["timings_s"].items()))
        lines.append(f"speed-up vs the alternative: {out['speedup_vs_alternative']:.2f}x; targets < 10 s, < 4096 MB")
        return "\n".join(lines)

    emit(args, out, text)
    return 0


def _bench(args: argparse.Namespace) -> int:
    if getattr(args, "timing", False):
        return _timing(args)
    import resource
    import time

    import numpy as np

    from misen_app.cli._output import emit
    from misen_app.core.landmarks import LANDMARK_NAMES, localize_landmarks
    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom

    cases = bench_cases(args.cases, args.seed, args.rows)
    rows = []
    errors: dict[str, list[float]] = {n: [] for n in LANDMARK_NAMES}
    steps: dict[str, list[float]] = {}
    unflagged_gross = 0
    flagged_gross = 0
    missing_count = 0
    flagged_total = 0
    for i, kw in enumerate(cases):
        ph = generate_head_phantom(HeadPhantomParams(**kw))
        t0 = time.perf_counter()
        res = localize_landmarks(ph.volume, keep_mesh=False)
        wall = time.perf_counter() - t0
        for k, v in res.timings_s.items():
            steps.setdefault(k, []).append(v)
        truth = ph.ground_truth["landmarks"]
        row = {"case": i, **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in kw.items()},
               "shape": list(ph.volume.shape), "time_s": round(wall, 2), "errors_mm": {}, "missing": dict(res.missing)}
        for name in LANDMARK_NAMES:
            if name not in res.landmarks:
                missing_count += 1
                continue
            err = float(np.linalg.norm(res.landmarks[name].position_lps - np.asarray(truth[name], float)))
            flagged_total += int(res.landmarks[name].flagged)
            errors[name].append(err)
            row["errors_mm"][name] = round(err, 2)
            if err > 5.0:
                if res.landmarks[name].flagged:
                    flagged_gross += 1
                else:
                    unflagged_gross += 1
        rows.append(row)
        if not args.json:
            errs = " ".join(f"{n.split('_')[0][0]}{'t' if 'tragus' in n else 'c'} {row['errors_mm'].get(n, float('nan')):5.2f}"
                            for n in LANDMARK_NAMES)
            print(f"case {i:2d}  {kw['spacing_mm']:.1f} mm  yaw {kw['yaw_deg']:+5.1f} pitch {kw['pitch_deg']:+5.1f} "
                  f"roll {kw['roll_deg']:+5.1f}  eyes {kw['eyes']:7s} {wall:5.2f} s   {errs}", flush=True)
    table = {}
    for name, e in errors.items():
        a = np.asarray(e)
        table[name] = {"n": int(a.size), "mean_mm": float(a.mean()) if a.size else float("nan"),
                       "max_mm": float(a.max()) if a.size else float("nan"),
                       "within_2mm": float(np.mean(a <= 2.0)) if a.size else float("nan")}
    canthi = np.asarray(errors["right_medial_canthus"] + errors["left_medial_canthus"])
    tragi = np.asarray(errors["right_tragus"] + errors["left_tragus"])
    summary = {
        "canthi_mean_mm": float(canthi.mean()) if canthi.size else float("nan"),
        "canthi_max_mm": float(canthi.max()) if canthi.size else float("nan"),
        "tragi_mean_mm": float(tragi.mean()) if tragi.size else float("nan"),
        "tragi_max_mm": float(tragi.max()) if tragi.size else float("nan"),
        "gross_errors_flagged": flagged_gross, "gross_errors_unflagged": unflagged_gross,
        "missing": missing_count, "flagged": flagged_total,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    step_stats = {k: {"mean_s": float(np.mean(v)), "max_s": float(np.max(v))} for k, v in steps.items()}
    payload = {"cases": rows, "errors": table, "summary": summary, "timings_s": step_stats,
               "targets": {"canthi_mean_mm": 1.0, "tragi_mean_mm": 0.6, "max_mm": 2.5}}

    def text() -> str:
        lines = ["", f"{'landmark':22s} {'n':>3s} {'mean mm':>8s} {'max mm':>8s} {'<=2mm':>6s}"]
        for name, t in table.items():
            lines.append(f"{name:22s} {t['n']:3d} {t['mean_mm']:8.2f} {t['max_mm']:8.2f} {t['within_2mm']:6.2f}")
        lines.append(f"canthi mean {summary['canthi_mean_mm']:.2f} max {summary['canthi_max_mm']:.2f} mm (target 1.0 / 2.5); "
                     f"tragi mean {summary['tragi_mean_mm']:.2f} max {summary['tragi_max_mm']:.2f} mm (target 0.6 / 2.5)")
        lines.append(f"errors > 5 mm: {flagged_gross} flagged, {unflagged_gross} NOT flagged; missing {missing_count}; "
                     f"landmarks flagged low-confidence: {flagged_total}")
        lines.append("time per step (mean / max s): " + ", ".join(f"{k} {v['mean_s']:.2f}/{v['max_s']:.2f}"
                                                              for k, v in step_stats.items()))
        lines.append(f"peak memory (RSS, incl. phantom generation): {summary['peak_rss_mb']:.0f} MB")
        return "\n".join(lines)

    emit(args, payload, text)
    return 0
