"""CLI commands of the registration area: ``misen register``, ``misen tre``, ``misen demo skull``,
``misen report registration`` and the ``misen bench tre-overlay`` benchmark."""

from __future__ import annotations

import argparse

from misen_app.cli._ct import add_series_option
from misen_app.cli._parsers import command_group, subparsers_of


def _parse_ids(text: str | None) -> list[str] | None:
    if text is None:
        return None
    ids = [t.strip() for t in text.split(",") if t.strip()]
    if not ids:
        raise ValueError("--fiducials is empty")
    return ids


def _fle_mm(text: str) -> float:
    """argparse type of ``--fle``: a finite, non-negative number of mm."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v >= 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite non-negative number of mm, got {text!r}")
    return v


def _parse_weights(text: str | None) -> dict[str, float] | None:
    if not text:
        return None
    out = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"--weights expects id=w pairs, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"weight for {k.strip()!r} is not a number: {v!r}") from None
        if not (out[k.strip()] >= 0 and out[k.strip()] != float("inf")):
            raise ValueError(f"weight for {k.strip()!r} must be a finite non-negative number, got {v!r}")
    return out


def _fmt_register(p: dict) -> str:
    lines = ["Rigid registration (moving -> fixed)"]
    lines.append("fiducial  FRE mm   leave-one-out mm")
    for k, v in p["fre"]["per_fiducial"].items():
        loo = p["leave_one_out"].get(k)
        lines.append(f"  {k:<8}{v:7.3f}   {'' if loo is None or loo != loo else f'{loo:7.3f}'}")
    lines.append(f"FRE mean {p['fre']['mean']:.3f} mm, RMS {p['fre']['rms']:.3f} mm; "
                 f"FLE estimate {p['fle_estimate']:.3f} mm")
    if p["tre"]["per_target"]:
        lines.append("target    TRE mm   predicted mm")
        for k, v in p["tre"]["per_target"].items():
            pr = p["predicted_tre"]["per_target"].get(k)
            lines.append(f"  {k:<8}{v:7.3f}   {'' if pr is None else f'{pr:7.3f}'}")
        t = p["tre"]
        lines.append(f"TRE mean {t['mean']:.3f} mm (sd {t['sd']:.3f}, range {t['min']:.3f}-{t['max']:.3f})")
    for w in p["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def cmd_register(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.core.registration.analysis import analyse, read_points_csv

    from misen_app.cli._ct import series_needs_volume

    series_needs_volume(args)
    moving, moving_volume, notes = _read_moving(args.moving)
    fixed, camera_session, fixed_fle, fixed_notes = _read_fixed(args.fixed)
    notes = notes + fixed_notes
    volume_block = moving_volume
    if getattr(args, "volume", None):  # the CT the moving points are on: stamped, checked against a JSON's
        from misen_app.cli._ct import load_ct
        from misen_app.cli.planning_cmds import check_result_volume
        from misen_app.core.planning.plan_file import volume_identity

        volume = load_ct(args.volume, args.series)
        if moving_volume is not None:
            check_result_volume({"volume": moving_volume}, args.moving, volume, "moving points")
        volume_block = volume_identity(volume)
    an = analyse(moving, fixed, _parse_ids(args.fiducials), _parse_weights(args.weights),
                 fle_mm=args.fle)
    payload = an.payload()
    payload["warnings"] = notes + payload["warnings"]
    # the CT the registration belongs to (None: CSV points without --volume); `misen plan check|send
    # --registration` refuse it on another CT's plan
    payload["volume"] = volume_block
    if camera_session is not None:  # patient points triangulated by the cameras: their session and FLE
        payload["camera_session"] = camera_session
        payload["fle_per_fiducial_mm"] = {k: v for k, v in fixed_fle.items() if k in payload["fiducials"]}
    if args.report:
        from misen_app.core.registration.report import write_registration_report

        write_registration_report(args.report, an)
        payload["report"] = str(args.report)
    emit(args, payload, lambda: _fmt_register(payload))
    return 0


def _read_moving(path):
    """(points, volume block or None, notes): a point CSV, or a landmarks JSON (``misen landmarks --json``,
    a plan file) whose ``volume`` block names the CT the points are on; its unvalidated landmarks are
    named in the notes (they enter the registration as given)."""
    from pathlib import Path

    from misen_app.core.registration.analysis import read_points_csv

    if Path(path).suffix.lower() != ".json":
        return read_points_csv(path), None, []
    from misen_app.cli.planning_cmds import _parse_landmarks_file, _read_landmarks_json, _statuses_of, named_volume

    d = _read_landmarks_json(path)
    pts = _parse_landmarks_file(d, path)
    stored = named_volume(d.get("volume") if isinstance(d, dict) else None)
    notes = [] if stored else [f"moving points {Path(path).name} name no CT (no 'volume' block)"]
    st = _statuses_of(d)
    bad = [f"{k} ({v['status']}{', flagged' if v['flagged'] else ''})" for k, v in st.items()
           if k in pts and v["status"] not in ("validated", "truth", "supplied")]
    if bad:
        notes.append("moving points not validated: " + ", ".join(bad))
    return pts, stored, notes


def _read_fixed(path):
    """(points, camera session or None, {id: FLE mm}, notes): a point CSV, or the JSON of ``misen
    triangulate --json`` (the positions of the triangulated points in the rig frame; those not triangulated
    are named in the notes, never guessed; each point's FLE is the RMS of its covariance)."""
    from pathlib import Path

    from misen_app.core.registration.analysis import read_points_csv

    if Path(path).suffix.lower() != ".json":
        return read_points_csv(path), None, {}, []
    import json

    import numpy as np

    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read patient points {Path(path).name}: {exc}") from None
    pts_in = d.get("points") if isinstance(d, dict) else None
    if not isinstance(pts_in, dict):
        raise ValueError(f"{Path(path).name}: expected the JSON of `misen triangulate --json` "
                         "({\"points\": {NAME: {\"position\": [x, y, z], ...}}, \"session\": {...}}) or a CSV")
    pts, fle, skipped = {}, {}, []
    for name, v in pts_in.items():
        pos = v.get("position") if isinstance(v, dict) else v
        if pos is None:
            skipped.append(f"{name} ({v.get('message') or v.get('status') or 'no position'})"
                           if isinstance(v, dict) else str(name))
            continue
        arr = np.asarray(pos, dtype=float).reshape(-1)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{Path(path).name}: point {name!r}: position must be 3 finite numbers")
        pts[str(name)] = arr
        cov = v.get("covariance") if isinstance(v, dict) else None
        if cov is not None:
            fle[str(name)] = float(np.sqrt(np.trace(np.asarray(cov, float))))
    notes = [f"patient points not triangulated (left out): {', '.join(skipped)}"] if skipped else []
    session = d.get("session") if isinstance(d.get("session"), dict) else None
    if session is None:
        notes.append(f"patient points {Path(path).name} name no camera session")
    return pts, session, fle, notes   # no session: no camera_session key (before: an empty one)


def cmd_tre(args) -> int:
    from misen_app.cli._output import emit, parse_points
    from misen_app.core.registration.analysis import read_points_csv
    from misen_app.core.registration.errors import tre_model

    fid = read_points_csv(args.fiducials)
    pts = parse_points(args.points)
    if not args.fle >= 0:
        raise ValueError("--fle must be a non-negative number of mm")
    model = tre_model(list(fid.values()), 1.0)
    tre = [float(v) for v in model.tre_rms_mm(pts, args.fle)]
    payload = {"tre": tre, "fle": args.fle, "points": pts.tolist(), "fiducials": list(fid),
               "fre_expected": float(args.fle) * (1 - 2 / len(fid)) ** 0.5}
    emit(args, payload, lambda: "\n".join(
        f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f})  predicted RMS TRE {t:.3f} mm" for p, t in zip(pts, tre)))
    return 0


def _fmt_skull(p: dict) -> str:
    lines = []
    a = p["published"]
    lines.append(f"(a) published Table 2: FRE mean {a['fre_mean']:.3f} mm ({a['fre_min']:.2f}-{a['fre_max']:.2f}); "
                 f"TRE mean {a['tre_mean']:.3f} mm (sd {a['tre_sd']:.3f}, {a['tre_min']:.2f}-{a['tre_max']:.2f}); "
                 "thesis 0.18 / 0.28 mm")
    d = p["detected"]
    if "error" in d:
        lines.append(f"(b) detected markers: unavailable ({d['error']})")
    else:
        lines.append(f"(b) detected markers ({d['n_detected']} found): FRE mean {d['fre_mean']:.3f} mm; "
                     f"TRE mean {d['tre_mean']:.3f} mm (sd {d['tre_sd']:.3f}, {d['tre_min']:.2f}-{d['tre_max']:.2f})")
    c = p["fle_experiment"]
    lines.append(f"(c) FLE {c['fle_mm']:g} mm, {c['trials']} trials: FRE mean {c['fre_mean']:.2f} mm "
                 f"(RMS {c['fre_rms']:.2f}, analytic {c['analytic']['fre_rms']:.2f}); TRE mean {c['tre_mean']:.2f} mm "
                 f"(RMS {c['tre_rms']:.2f}, analytic {c['analytic']['tre_rms']:.2f}); thesis one trial 3.4 / 3.4 mm")
    ft = c["first_trial"]
    lines.append(f"    first trial: FRE mean {ft['fre_mean']:.2f}, TRE mean {ft['tre_mean']:.2f} "
                 f"({ft['tre_min']:.2f}-{ft['tre_max']:.2f})")
    return "\n".join(lines)


def cmd_demo_skull(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.core.registration.skull_demo import run_skull_demo

    payload = run_skull_demo(fle_mm=args.fle, trials=args.trials, seed=args.seed)
    if args.report:
        from misen_app.core.registration.report import write_skull_report

        write_skull_report(args.report, payload)
        payload["report"] = str(args.report)
    emit(args, payload, lambda: _fmt_skull(payload))
    return 0


def cmd_report_registration(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.core.registration.analysis import analyse, read_points_csv
    from misen_app.core.registration.report import write_registration_report

    an = analyse(read_points_csv(args.moving), read_points_csv(args.fixed), _parse_ids(args.fiducials),
                 _parse_weights(args.weights), fle_mm=args.fle)
    write_registration_report(args.output, an, title=args.title)
    emit(args, {"report": str(args.output), "fre_mean": an.result.fre_mean_mm,
                "tre_mean": an.tre_stats()["mean"]}, f"wrote {args.output}")
    return 0


def bench_tre_overlay(args) -> int:
    """Time the overlay's per-slider-move work on a 512x512 plane: the cached geometry factor times the
    FLE versus recomputing the first-order model and evaluating it."""
    import time

    import numpy as np

    from misen_app.cli._output import emit
    from misen_app.core.registration.analysis import load_skull_table
    from misen_app.core.registration.errors import TreField, tre_fitzpatrick_1998, tre_model

    _r, ct, _c = load_skull_table()
    fid = np.array([ct[k] for k in ("1", "3", "4", "7")])
    u = np.linspace(0, 250, args.size)
    g = np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)
    plane = np.column_stack([g[:, 0], g[:, 1], np.full(len(g), 80.0)])
    field = TreField(tre_model(fid, 1.0), 5.0)

    def timeit(fn, n):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts) * 1000)

    field(plane)
    fles = iter(np.linspace(1, 10, 10 ** 6))

    def slider_move():
        field.fle_scale = next(fles)
        return field(plane)

    cached = timeit(slider_move, args.repeat)
    uncached = timeit(lambda: tre_model(fid, 1.0).tre_rms_mm(plane, 5.0), args.repeat)
    formula98 = timeit(lambda: tre_fitzpatrick_1998(fid, 5.0, plane), args.repeat)
    payload = {"plane": [args.size, args.size], "slider_move_cached_ms": cached,
               "recompute_model_and_evaluate_ms": uncached, "fitzpatrick_1998_evaluate_ms": formula98,
               "speedup_cached_vs_recompute": uncached / cached if cached > 0 else None}
    emit(args, payload, "\n".join(f"{k}: {v}" for k, v in payload.items()))
    return 0


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
    p = sub.add_parser("register", help="point-based rigid registration with FRE/FLE/TRE analysis")
    p.add_argument("--moving", required=True, help="CSV id,x,y,z of image (CT, LPS mm) points, or a landmarks "
                   "JSON (misen landmarks --json, a plan file): its 'volume' block goes into the result")
    p.add_argument("--fixed", required=True, help="CSV id,x,y,z of patient-space points (mm), or the JSON of "
                   "`misen triangulate --json` (its camera session and per-point FLE go into the result)")
    p.add_argument("--fiducials", help="comma-separated ids to register on (default: all common ids)")
    p.add_argument("--weights", help="per-fiducial weights omega (thesis Eq. 3.8) as id=w,...")
    p.add_argument("--fle", type=_fle_mm, default=None,
                   help="RMS FLE (mm) for the predicted TRE (default: estimated from FRE)")
    p.add_argument("--report", help="also write an HTML registration report to this file")
    p.add_argument("--volume", default=None, metavar="CT",
                   help="the CT the moving points are on: its identity goes into the result ('volume'), so "
                        "`misen plan check|send --registration` refuses it on another CT")
    add_series_option(p)
    p.add_argument("--json", action="store_true", help="JSON output")
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("tre", help="predicted RMS TRE (Fitzpatrick 1998) at points for a fiducial set and FLE")
    p.add_argument("--fiducials", required=True, help="CSV id,x,y,z of fiducial positions (mm)")
    p.add_argument("--fle", type=_fle_mm, required=True, help="RMS FLE in mm (isotropic)")
    p.add_argument("--points", required=True, help='target points "x,y,z;x,y,z" (use --points=...)')
    p.add_argument("--json", action="store_true", help="JSON output")
    p.set_defaults(func=cmd_tre)

    demo_sub = subparsers_of(command_group(sub, "demo", "built-in demonstrations"), "demo_command")
    p = demo_sub.add_parser("skull", help="the thesis phantom-skull registration experiment (Table 2)")
    p.add_argument("--fle", type=_fle_mm, default=5.0, help="FLE magnitude for the experiment (mm, default 5)")
    p.add_argument("--trials", type=int, default=1000, help="Monte Carlo trials (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--report", help="also write an HTML report with the bar charts to this file")
    p.add_argument("--json", action="store_true", help="JSON output")
    p.set_defaults(func=cmd_demo_skull)

    report_sub = subparsers_of(command_group(sub, "report", "write reports"), "report_command")
    p = report_sub.add_parser("registration", help="HTML registration report from two point CSVs")
    p.add_argument("--moving", required=True)
    p.add_argument("--fixed", required=True)
    p.add_argument("--fiducials")
    p.add_argument("--weights")
    p.add_argument("--fle", type=_fle_mm, default=None)
    p.add_argument("--title", default="Registration report")
    p.add_argument("--output", "-o", required=True, help="HTML file to write")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_report_registration)

    b = bench.add_parser("tre-overlay", help="TRE overlay redraw on a 512x512 plane: cached vs recomputed")
    b.add_argument("--size", type=int, default=512)
    b.add_argument("--repeat", type=int, default=20)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=bench_tre_overlay)
