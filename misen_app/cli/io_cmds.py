"""CLI commands of the io area: ``misen info``, ``misen sample``, ``misen studies``, ``misen bench load`` and
``misen bench fuzz-dicom``."""

from __future__ import annotations

from pathlib import Path


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
    p = sub.add_parser("info", help="list the image series at PATH (DICOM folder/DICOMDIR/file, NIfTI/NRRD/MHA)")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("sample", help="HU at LPS points (trilinear; null outside the volume)")
    p.add_argument("path")
    p.add_argument("--points", required=True, metavar="X,Y,Z;X,Y,Z",
                   help='LPS mm, e.g. --points="-12.5,30,4;0,0,0" (use the = form for negative numbers)')
    from misen_app.cli._ct import add_series_option

    add_series_option(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("studies", help="the study index (SQLite in the app's data folder)")
    p.add_argument("action", choices=("list", "add", "remove"))
    p.add_argument("target", nargs="?", help="add: a path to scan; remove: a SeriesInstanceUID or stack id")
    p.add_argument("--copy", action="store_true", help="add: copy the files into the app's data folder")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_studies)

    b = bench.add_parser("load", help="load a generated 512x512x300 CT series: ours vs SimpleITK (time, peak memory)")
    b.add_argument("--slices", type=int, default=300)
    b.add_argument("--size", type=int, default=512)
    b.add_argument("--repeat", type=int, default=3)
    b.add_argument("--workdir", default=None, help="folder for the temporary series (default: system temp)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_load)

    b = bench.add_parser("fuzz-dicom", help="mutated DICOM files through scan + load: crashes (must be 0), "
                                            "rejections naming the file, HU against pydicom, slowest rejection")
    b.add_argument("--n", type=int, default=10000, help="number of mutated files (default 10000)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--classes", default=None, help="comma-separated mutation classes (default: all)")
    b.add_argument("--workdir", default=None, help="folder for the temporary files (default: system temp)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_fuzz_dicom)


def cmd_bench_fuzz_dicom(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.pipelines.dicom_fuzz import MUTATIONS, run_fuzz

    classes = [c.strip() for c in args.classes.split(",")] if args.classes else None
    unknown = [c for c in classes or [] if c not in MUTATIONS]
    if unknown:
        raise ValueError(f"unknown mutation class(es) {unknown}; known: {', '.join(MUTATIONS)}")
    if args.n < 1:
        raise ValueError("--n must be at least 1")
    res = run_fuzz(n=args.n, seed=args.seed, workdir=args.workdir, classes=classes)
    d = res.to_dict()

    def text() -> str:
        lines = [f"fuzz-dicom: {d['files_tried']} mutated files in {d['seconds']:.1f} s "
                 f"({1000 * d['seconds'] / max(1, d['files_tried']):.1f} ms each): {d['loaded']} loaded, "
                 f"{d['rejected']} rejected with the file named",
                 f"  crashes (tracebacks): {d['crashes']}   unnamed rejections: {d['unnamed_rejections']}   "
                 f"HU mismatches against pydicom: {d['mismatches_with_pydicom']}",
                 f"  slowest rejection {d['slowest_rejection_s'] * 1000:.1f} ms re-timed, best of 3 "
                 f"({d['slowest_rejection_first_run_s'] * 1000:.1f} ms as first measured) "
                 f"({d['slowest_rejection'].get('seed', '')} {d['slowest_rejection'].get('mutations', '')}: "
                 f"{d['slowest_rejection'].get('detail', '')[:120]})",
                 f"  slowest file {d['slowest_file_s'] * 1000:.1f} ms; "
                 f"peak memory of the process {d['peak_rss_mb']:.0f} MB",
                 "  class           tried  loaded rejected failures"]
        for name, b in sorted(d["by_class"].items()):
            lines.append(f"  {name:14s} {b['tried']:6d} {b['loaded']:7d} {b['rejected']:8d} {b['failures']:8d}")
        for ex in d["crash_examples"] + d["unnamed_examples"] + d["mismatch_examples"]:
            lines.append(f"  FAILURE #{ex['index']} {ex['seed']} {ex['mutations']}: {ex['detail'][:300]}")
        return "\n".join(lines)

    emit(args, d, text)
    return 0 if not (d["crashes"] or d["unnamed_rejections"] or d["mismatches_with_pydicom"]) else 1


def _sitk_record(path: Path) -> dict:
    from misen_app.io.loader import load_sitk

    vol = load_sitk(path)
    k, j, i = vol.shape
    sp = vol.spacing
    positions = [float(v) for v in (vol.voxel_to_lps_points([[0, 0, kk] for kk in range(k)]) @ vol.direction[:, 2])]
    return {"series_instance_uid": "", "stack_id": str(path), "modality": "", "description": path.name,
            "n_slices": k, "rows": j, "columns": i, "pixel_spacing": [float(sp[1]), float(sp[0])],
            "slice_positions": positions, "slice_spacings": [float(sp[2])] * max(0, k - 1),
            "uniform_spacing": True, "gantry_tilt_deg": 0.0, "shape": list(vol.shape),
            "voxel_to_lps": vol.voxel_to_lps.tolist(), "warnings": list(vol.warnings), "errors": []}


def cmd_info(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.io.loader import _is_sitk_path, scan_path

    path = Path(args.path)
    if path.is_file() and _is_sitk_path(path):
        payload = {"path": str(path), "series": [_sitk_record(path)], "skipped_files": []}
    else:
        payload = scan_path(path).to_dict()

    def text() -> str:
        lines = [f"{path}: {len(payload['series'])} series, {len(payload['skipped_files'])} skipped file(s)"]
        for s in payload["series"]:
            sp = s["pixel_spacing"]
            lines.append(f"- {s.get('stack_id') or s['series_instance_uid']}")
            lines.append(f"    {s['modality'] or '?'} '{s['description']}': {s['n_slices']} slices of "
                         f"{s['rows']}x{s['columns']}, pixel {sp[0]:.4g} x {sp[1]:.4g} mm")
            spacings = s.get("slice_spacings") or []
            if spacings:
                lines.append(f"    slice spacing {min(spacings):.4g}..{max(spacings):.4g} mm"
                             f" ({'uniform' if s['uniform_spacing'] else 'NON-UNIFORM'}), "
                             f"gantry tilt {s['gantry_tilt_deg']:.2f} deg")
            lines.append(f"    volume shape (slices, rows, columns) {tuple(s['shape'])}")
            for w in s["warnings"]:
                lines.append(f"    warning: {w}")
            for e in s["errors"]:
                lines.append(f"    error: {e}")
        for f in payload["skipped_files"]:
            lines.append(f"skipped {f['path']}: {f['reason']}")
        return "\n".join(lines)

    emit(args, payload, text)
    return 0


def cmd_sample(args) -> int:
    from misen_app.cli._ct import load_ct
    from misen_app.cli._output import emit, parse_points

    points = parse_points(args.points)
    vol = load_ct(args.path, args.series)
    values = vol.sample(points)
    payload = {"values": [None if v != v else float(v) for v in values], "points_lps": points.tolist(),
               "series_instance_uid": vol.metadata.get("series_instance_uid", ""),
               "stack_id": vol.metadata.get("stack_id", ""), "warnings": list(vol.warnings),
               "skipped_files": list(vol.metadata.get("skipped_files", []))}

    def text() -> str:
        rows = [f"LPS ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm: " + ("outside" if v != v else f"{v:.1f} HU")
                for p, v in zip(points, values)]
        rows += [f"warning: {w}" for w in vol.warnings]
        rows += [f"skipped {f['path']}: {f['reason']}" for f in vol.metadata.get("skipped_files", [])]
        return "\n".join(rows)

    emit(args, payload, text)
    return 0


def cmd_studies(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.io.study_index import StudyIndex

    index = StudyIndex()
    if args.action == "add":
        if not args.target:
            raise ValueError("studies add needs a PATH")
        from misen_app.io.loader import scan_path

        scan = scan_path(args.target)
        report = index.file_scan(scan, copy_files=args.copy)
        added = report["stack_ids"]
        payload = {"added": added, "skipped_files": [{"path": s.path, "reason": s.reason}
                                                      for s in scan.skipped_files],
                   # a worse copy of a series indexed from another folder: the entry still opens that folder
                   "kept_aside": report["kept_aside"], "took_over": report["took_over"],
                   # the entry's own folder re-scanned with slices lost: updated, and what is now wrong
                   "got_worse": report["got_worse"]}
        lines = [f"indexed {len(added)} series from {args.target}"]
        lines += [f"kept aside (a more complete copy is indexed, in {k['opens']}): {k['source_path']}: "
                  + "; ".join(k["problems"]) for k in report["kept_aside"] if not k.get("equal")]
        lines += [f"another complete copy (the entry still opens {k['opens']}): {k['source_path']}"
                  for k in report["kept_aside"] if k.get("equal")]
        lines += [f"now opened from {t['source_path']} (was {t['previous_source_path']})" for t in report["took_over"]]
        lines += [f"changed since it was indexed: {g['source_path']}: " + "; ".join(g["problems"])
                  for g in report["got_worse"]]
        emit(args, payload, "\n".join(lines))
        return 0
    if args.action == "remove":
        if not args.target:
            raise ValueError("studies remove needs a series UID")
        n = index.remove(args.target)
        emit(args, {"removed": n}, f"removed {n} series")
        return 0
    rows = index.list_series()
    for r in rows:
        r.pop("thumbnail_png", None)

    def text() -> str:
        if not rows:
            return "the study index is empty"
        return "\n".join(f"{r['study_date'] or '-':8} {r['modality'] or '?':3} {r['n_slices']:4d} sl  "
                         f"{r['description']!s:30.30} {r['source_path']}" for r in rows)

    payload = {"series": rows}
    receiving = index.list_receiving()
    if receiving:  # series still arriving over the network (not openable yet)
        payload["receiving"] = receiving
    emit(args, payload, text)
    return 0


def cmd_bench_load(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.pipelines.load_bench import run_load_bench

    res = run_load_bench(n_slices=args.slices, size=args.size, repeat=args.repeat, workdir=args.workdir)
    d = res.to_dict()

    def text() -> str:
        lines = [f"load {d['columns']}x{d['rows']}x{d['n_slices']} CT series ({d['volume_mb']:.0f} MB int16), "
                 f"median of {args.repeat} runs, one process per run"]
        for name, r in d["readers"].items():
            lines.append(f"  {name:10s} {r['median_seconds']:6.2f} s   peak +{r['median_peak_extra_mb']:6.0f} MB "
                         f"({r['peak_over_volume']:.2f}x volume)")
        lines.append(f"  ratio misen/SimpleITK: time {d['time_ratio_misen_over_simpleitk']:.2f}, "
                     f"peak memory {d['peak_memory_ratio_misen_over_simpleitk']:.2f}")
        lines.append(f"  max |HU difference| between readers: {d['max_abs_difference_hu']:g}")
        return "\n".join(lines)

    emit(args, d, text)
    return 0
