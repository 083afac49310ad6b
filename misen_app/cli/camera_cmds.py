"""CLI commands of the camera area: ``misen cameras list``, ``misen calibrate``, ``misen triangulate``,
``misen demo rig`` and ``misen bench cameras`` (contracts: names and JSON keys are fixed; see issue 10)."""

from __future__ import annotations

import json
from pathlib import Path

from misen_app.cli._output import emit


def cmd_cameras_list(args) -> int:
    from misen_app.io.cameras.opencv_source import list_sources

    payload = list_sources(max_devices=args.max_devices, folders=args.folder or [], files=args.file or [])

    def text():
        lines = []
        for kind in ("devices", "files", "folders", "simulated"):
            for s in payload[kind]:
                lines.append(f"{kind[:-1] if kind != 'simulated' else 'simulated'}: {s['id']}  {s.get('description', '')}")
        return "\n".join(lines) or "no camera sources found"

    emit(args, payload, text)
    return 0


def _read_folder_images(folders: list[str]) -> dict[str, dict[str, object]]:
    import cv2

    from misen_app.io.cameras.base import IMAGE_SUFFIXES

    out: dict[str, dict[str, object]] = {}
    ids = []
    for i, d in enumerate(folders):
        p = Path(d)
        if not p.is_dir():
            raise ValueError(f"{p}: not a folder (give one folder of images per camera)")
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{p}: no images ({', '.join(IMAGE_SUFFIXES)})")
        cid = f"cam{i}"
        ids.append(cid)
        views = {}
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"{f}: not a readable image")
            views[f.stem] = img
        out[cid] = views
    return out


def cmd_calibrate(args) -> int:
    from misen_app.core.photogrammetry.boards import BoardSpec
    from misen_app.core.photogrammetry.calibrate import calibrate_from_images
    from misen_app.core.photogrammetry.calibration_file import write_calibration

    board = BoardSpec(args.board, BoardSpec.parse_squares(args.squares), args.square_mm,
                      args.marker_mm if args.marker_mm is not None else 0.75 * args.square_mm,
                      args.dictionary, legacy=args.legacy_pattern)
    images = _read_folder_images(args.images)
    res = calibrate_from_images(images, board)
    summary = res.summary()
    for cam, folder in zip(summary["cameras"], args.images):
        cam["folder"] = str(folder)
    summary["board"] = board.describe()
    if args.out:
        write_calibration(args.out, res.cameras, board=board.describe(),
                          folders={c["id"]: c["folder"] for c in summary["cameras"]}, rig_rms_px=res.rig_rms_px)
        summary["out"] = str(args.out)

    def text():
        lines = [f"rig reprojection RMS {res.rig_rms_px:.3f} px (reference {res.reference})"]
        for c in summary["cameras"]:
            lines.append(f"{c['id']}: {c['rms_px']:.3f} px, {c['views_used']} views used, "
                         f"{c['views_rejected']} rejected, coverage {100 * c['coverage_fraction']:.0f} %"
                         + ("" if c["enough_views"] else "  (more views would help)"))
            for k, why in c["rejected"].items():
                lines.append(f"    rejected {k}: {why}")
        if args.out:
            lines.append(f"written {args.out}")
        return "\n".join(lines)

    emit(args, summary, text)
    return 0


def cmd_triangulate(args) -> int:
    from misen_app.core.photogrammetry.calibration_file import read_calibration
    from misen_app.core.photogrammetry.triangulation import triangulate

    cams = read_calibration(args.calibration)
    path = Path(args.points)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("points"), dict):
        raise ValueError(f'{path}: expected {{"points": {{"NAME": {{"cam0": [u, v], ...}}}}, "sigma_px": 0.5}}')
    sigma = doc.get("sigma_px", 0.5) if args.sigma_px is None else args.sigma_px
    try:
        sigma = float(sigma)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: sigma_px must be a number") from None
    try:
        res = triangulate(cams, doc["points"], sigma_px=sigma)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    payload = res.to_dict()

    def text():
        lines = []
        for k, p in res.points.items():
            if p.ok:
                x = p.position
                lines.append(f"{k}: ({x[0]:.2f}, {x[1]:.2f}, {x[2]:.2f}) mm  sigma {p.sigma_mm:.2f} mm  "
                             f"reprojection {p.reprojection_rms_px:.2f} px  {p.views} views")
            else:
                lines.append(f"{k}: not triangulated ({p.message})")
        return "\n".join(lines)

    emit(args, payload, text)
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise ValueError(f"--size: expected WxH such as 1280x720, got {text!r}") from None


def cmd_demo_rig(args) -> int:
    from misen_app.core.photogrammetry.rig_demo import run_demo_rig

    payload = run_demo_rig(cameras=args.cameras, seed=args.seed, noise_px=args.noise_px, size=_size(args.size),
                           n_views=args.views, monitor_s=args.monitor_s, images_out=args.images_out)

    def text():
        t, r, m = payload["triangulation_error_mm"], payload["registration"], payload["movement"]
        return "\n".join([
            f"calibration RMS {payload['calibration_rms_px']:.3f} px",
            f"triangulation error mean {t['mean']:.2f} mm, max {t['max']:.2f} mm",
            f"registration FRE {r['fre_rms_mm']:.2f} mm; TRE at ventricle targets mean {r['tre_mean_mm']:.2f} mm,"
            f" max {r['tre_max_mm']:.2f} mm",
            f"movement: {m['noise_run_alarm_samples']} alarm samples in {m['noise_run_s']:.0f} s of noise; "
            f"{m['shift_mm']:.1f} mm shift -> alarm {m['alarm']} after {m['alarm_delay_s']} s"])

    emit(args, payload, text)
    return 0


def cmd_bench_cameras(args) -> int:
    from misen_app.pipelines.camera_bench import run_camera_bench

    payload = run_camera_bench(n_cameras=args.cameras, size=_size(args.size), seconds=args.seconds,
                               pane_size=_size(args.pane))
    if args.gui:
        from misen_app.gui.camera_grid import bench_grid

        g = bench_grid(args.cameras, _size(args.size), args.seconds)
        on, off = g["overlays_on"]["fps_per_pane_min"], g["overlays_off"]["fps_per_pane_min"]
        payload["gui_grid"] = {**g, "ratio_on_off": on / off if off else None, "target_met": on >= 15.0,
                               "note": "frames painted per second per pane of the Qt camera grid (1500x620 window)"}

    def text():
        on, off = payload["overlays_on"], payload["overlays_off"]
        return (f"{payload['cameras']} simulated {payload['image_size'][0]}x{payload['image_size'][1]} cameras: "
                f"{on['fps_per_pane_min']:.1f} fps per pane (min) with overlays, "
                f"{off['fps_per_pane_min']:.1f} without (ratio {payload['ratio_on_off']:.2f}); "
                f"target {payload['target_fps']} fps: {'met' if payload['target_met'] else 'NOT met'}"
                + ("" if "gui_grid" not in payload else
                   f"\nQt grid: {payload['gui_grid']['overlays_on']['fps_per_pane_min']:.1f} fps per pane (min) with "
                   f"overlays, {payload['gui_grid']['overlays_off']['fps_per_pane_min']:.1f} without"))

    emit(args, payload, text)
    return 0


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
    from misen_app.cli._parsers import command_group, subparsers_of

    p = sub.add_parser("cameras", help="camera sources (devices, video files, image folders, simulated rig)")
    cs = p.add_subparsers(dest="cameras_command", metavar="NAME")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    q = cs.add_parser("list", help="list the camera sources")
    q.add_argument("--max-devices", type=int, default=8, help="V4L2 device indices to probe (default 8)")
    q.add_argument("--folder", action="append", help="also list this image folder (repeatable)")
    q.add_argument("--file", action="append", help="also list this video file (repeatable)")
    q.add_argument("--json", action="store_true", help="JSON output")
    q.set_defaults(func=cmd_cameras_list)

    p = sub.add_parser("calibrate", help="camera intrinsics and rig extrinsics from board images")
    p.add_argument("--images", nargs="+", required=True, metavar="DIR",
                   help="one folder per camera; files with the same name across folders are simultaneous views")
    p.add_argument("--board", choices=("charuco", "chessboard"), default="charuco")
    p.add_argument("--squares", default="7x5", help="squares COLSxROWS (default 7x5)")
    p.add_argument("--square-mm", type=float, default=30.0, help="square side (mm)")
    p.add_argument("--marker-mm", type=float, default=None, help="ArUco marker side (mm, ChArUco)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary (default DICT_5X5_100)")
    p.add_argument("--legacy-pattern", action="store_true",
                   help="ChArUco board printed with the pre-4.6 OpenCV layout (setLegacyPattern(True))")
    p.add_argument("--out", help="write the calibration JSON here")
    p.add_argument("--json", action="store_true", help="JSON output")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("triangulate", help="N-view triangulation of picked points with 3D covariances")
    p.add_argument("--calibration", required=True, help="calibration JSON (or OpenCV YAML)")
    p.add_argument("--points", required=True, help='VIEWS.json: {"points": {"NAME": {"cam0": [u, v]}}, "sigma_px": 0.5}')
    p.add_argument("--sigma-px", type=float, default=None, help="pixel noise SD (overrides the file's sigma_px)")
    p.add_argument("--json", action="store_true", help="JSON output")
    p.set_defaults(func=cmd_triangulate)

    demo_sub = subparsers_of(command_group(sub, "demo", "built-in demonstrations"), "demo_command")
    p = demo_sub.add_parser("rig", help="the simulated camera rig end to end against ground truth")
    p.add_argument("--cameras", type=int, default=5, help="number of cameras on the arc (default 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-px", type=float, default=0.5, help="picking noise SD per axis (px, default 0.5)")
    p.add_argument("--size", default="1280x720", help="image size WxH (default 1280x720)")
    p.add_argument("--views", type=int, default=30, help="calibration board poses (default 30)")
    p.add_argument("--monitor-s", type=float, default=60.0, help="simulated noise-only monitoring time (s)")
    p.add_argument("--images-out", help="also write each camera's head image with picks and reprojections here")
    p.add_argument("--json", action="store_true", help="JSON output")
    p.set_defaults(func=cmd_demo_rig)
    register_skull(demo_sub)

    b = bench.add_parser("cameras", help="camera grid: fps per pane with overlays on vs off (simulated cameras)")
    b.add_argument("--cameras", type=int, default=5)
    b.add_argument("--size", default="1280x720")
    b.add_argument("--pane", default="640x360", help="pane size WxH the frames are shown at")
    b.add_argument("--seconds", type=float, default=4.0, help="measuring time per mode")
    b.add_argument("--gui", action="store_true", help="also measure the Qt camera grid itself (needs a display)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_cameras)


def cmd_demo_skull_cameras(args) -> int:
    from misen_app.core.photogrammetry.skull_route import run_skull_cameras_demo

    payload = run_skull_cameras_demo(cameras=args.cameras, seed=args.seed, size=_size(args.size),
                                     calibrate=not args.true_calibration)

    def text():
        c, m = payload["cameras"], payload["cmm"]
        lines = [f"CMM route:    FRE mean {m['fre_mean']:.2f} mm, TRE mean {m['tre_mean']:.2f} mm (thesis Table 2)",
                 f"camera route: FRE mean {c['fre_mean']:.2f} mm, TRE mean {c['tre_mean']:.2f} mm over "
                 f"{len(c['markers_paired'])} markers seen (TRE vs truth {c['tre_vs_truth_mean']:.2f} mm)",
                 "marker  role      CMM mm  cameras mm"]
        for k, r in payload["per_marker"].items():
            cm = "-" if r["cameras_mm"] is None else f"{r['cameras_mm']:.2f}"
            lines.append(f"{k:>6}  {r['role']:<8}  {r['cmm_mm']:.2f}    {cm}")
        return "\n".join(lines)

    emit(args, payload, text)
    return 0


def register_skull(demo_sub) -> None:
    p = demo_sub.add_parser("skull-cameras", help="the phantom-skull experiment through the simulated cameras, "
                                                  "beside the CMM route")
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="1280x720")
    p.add_argument("--true-calibration", action="store_true",
                   help="use the rig's known calibration instead of calibrating from rendered ChArUco views")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo_skull_cameras)
