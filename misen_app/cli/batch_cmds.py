"""CLI commands of the batch area (landmarks over a CT database on a Dask cluster).

- ``misen batch landmarks INPUT --out RESULTS.csv [--scheduler tcp://HOST:PORT] [--workers N]
  [--detector NAME] [--truth TRUTH.csv] [--memory-limit 4GiB] [--json]``: one row per case
  (``misen_app.pipelines.batch``); a progress bar on stderr (done, failed, ETA) and the Dask dashboard link;
  Parquet when ``--out`` ends in ``.parquet``; resumable. ``--json``: ``{"out", "cases", "ran", "skipped",
  "failed", "status_counts", "dashboard", "scheduler", "workers", "summary", "seconds"}``.
- ``misen batch truth INPUT --out TRUTH.csv``: the ground truth of generated phantoms (their
  ``ground_truth.json``) as the CSV ``--truth`` reads.
- ``misen bench batch [--cases 6]``: throughput with 1 and 2 local workers on the same cases, memory per
  worker, speed-up, the scheduler's per-task overhead and the scaling to expect on a cluster.
"""

from __future__ import annotations

import argparse
import sys


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
    p = sub.add_parser("batch", help="run the landmark finder over many CTs on a Dask cluster")
    ps = p.add_subparsers(dest="batch_command", metavar="JOB")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    lm = ps.add_parser("landmarks", help="landmarks of every case of INPUT, one row per case")
    lm.add_argument("input", help="folder whose sub-folders (DICOM) or files (NIfTI/NRRD/MHA) are the cases, "
                                  "or a text file with one path per line")
    lm.add_argument("--out", required=True, help="results: CSV, or Parquet when the name ends in .parquet; "
                                                 "rerunning with the same file skips the finished cases")
    lm.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                    help="an existing Dask scheduler (address or scheduler JSON file); default: a local cluster")
    lm.add_argument("--workers", type=int, default=2, help="local cluster: worker processes, one thread each (default 2)")
    lm.add_argument("--memory-limit", default="auto",
                    help="local cluster: memory limit per worker, e.g. 4GiB (default auto: RAM / workers)")
    lm.add_argument("--detector", default=None,
                    help="landmark detector (default: the built-in finder; plugins add more, see `misen plugins`)")
    lm.add_argument("--truth", default=None, metavar="TRUTH.csv",
                    help="ground truth (case, <landmark>_x/_y/_z): adds <landmark>_error_mm and a summary")
    lm.add_argument("--no-progress", action="store_true", help="no progress bar")
    lm.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    lm.set_defaults(func=_landmarks)

    tr = ps.add_parser("truth", help="TRUTH.csv from generated phantoms' ground_truth.json")
    tr.add_argument("input", help="same INPUT as `misen batch landmarks`")
    tr.add_argument("--out", required=True, help="TRUTH.csv to write")
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=_truth)

    b = bench.add_parser("batch", help="batch landmarks throughput: 1 vs 2 local Dask workers, scheduler overhead")
    b.add_argument("--cases", type=int, default=6, help="generated head phantoms (default 6)")
    b.add_argument("--rows", type=int, default=128, help="rows = columns of each phantom (default 128)")
    b.add_argument("--spacing", type=float, default=2.0, help="pixel spacing, mm (default 2.0)")
    b.add_argument("--noop-tasks", type=int, default=200, help="empty tasks for the scheduler overhead (default 200)")
    b.add_argument("--rounds", type=int, default=2, help="interleaved rounds of 1 and 2 workers (default 2; median wall)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_bench)


def _quiet_dask(verbose: bool) -> None:
    import logging

    try:
        import distributed  # noqa: F401 - configures its loggers on import; then turn them down
    except ImportError:
        raise RuntimeError("misen batch needs dask[distributed], which is not installed here (the desktop "
                           "build leaves it out): run it from a Python environment with misen-planner "
                           "installed (pip install misen-planner)") from None

    if not verbose:
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.ERROR)


class _Bar:
    """A progress line on stderr: redrawn in place on a terminal, one line per case otherwise."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()

    def __call__(self, state, row) -> None:
        if not self.enabled:
            return
        from misen_app.pipelines.batch import format_progress

        line = format_progress(state)
        if row is not None and row.get("status") == "error":
            line += f"  ({row['case']}: error)"
        if self.tty:
            sys.stderr.write("\r" + line.ljust(100)[:120])
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _close(client) -> None:
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def _landmarks(args: argparse.Namespace) -> int:
    from misen_app.cli._output import emit
    from misen_app.pipelines import batch
    from misen_app.plugins import landmark_detector

    _quiet_dask(getattr(args, "verbose", False))
    cases = batch.discover_cases(args.input)
    truth = batch.read_truth(args.truth) if args.truth else None
    landmark_detector(args.detector)  # an unknown detector fails here, not in every case
    if not args.scheduler and args.workers < 1:
        raise ValueError("--workers must be at least 1")
    client = batch.start_client(args.scheduler, workers=args.workers, memory_limit=args.memory_limit)
    try:
        info = client.scheduler_info()
        workers = sorted(info.get("workers", {}))
        dashboard = client.dashboard_link
        if not args.no_progress:
            sys.stderr.write(f"misen batch: {len(cases)} cases on {len(workers)} workers "
                             f"({info.get('address', args.scheduler)}); dashboard {dashboard}\n")
        bar = _Bar(not args.no_progress)
        try:
            res = batch.run_batch(cases, args.out, client, detector=args.detector, truth=truth, progress=bar)
        finally:
            bar.close()
    finally:
        _close(client)
    counts: dict[str, int] = {}
    for r in res["rows"]:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    payload = {"out": res["out"], "cases": len(res["rows"]), "ran": res["ran"], "skipped": res["skipped"],
               "failed": res["failed"], "status_counts": counts, "dashboard": dashboard,
               "scheduler": info.get("address", args.scheduler), "workers": workers,
               "detector": args.detector or "builtin", "summary": res["summary"], "seconds": round(res["seconds"], 2)}

    def text() -> str:
        lines = [f"{payload['cases']} cases in {res['out']}: ran {res['ran']}, skipped {res['skipped']} finished, "
                 f"{res['failed']} failed; {payload['seconds']:.1f} s"]
        for r in res["rows"]:
            if r["status"] == "error":
                lines.append(f"  {r['case']}: ERROR {r['error']}")
        if res["summary"]:
            lines.append(f"{'landmark':22s} {'n':>3s} {'mean mm':>8s} {'p95 mm':>8s} {'max mm':>8s} {'flagged':>7s}")
            for n, s in res["summary"].items():
                f = (lambda v: f"{v:8.2f}" if v is not None else f"{'-':>8s}")
                lines.append(f"{n:22s} {s['n']:3d} {f(s['mean_mm'])} {f(s['p95_mm'])} {f(s['max_mm'])} {s['flagged']:7d}")
        return "\n".join(lines)

    emit(args, payload, text)
    return 0


def _truth(args: argparse.Namespace) -> int:
    from misen_app.cli._output import emit
    from misen_app.pipelines import batch

    cases = batch.discover_cases(args.input)
    n = batch.write_phantom_truth(cases, args.out)
    if n == 0:
        raise ValueError(f"{args.input}: no ground_truth.json found next to any case")
    emit(args, {"out": args.out, "cases": n, "without_truth": len(cases) - n},
         f"{n} of {len(cases)} cases with ground truth written to {args.out}")
    return 0


def _noop(i: int) -> int:
    return i


def _bench(args: argparse.Namespace) -> int:
    """Same generated cases through a 1-worker and a 2-worker local cluster, in interleaved rounds (the
    median wall time per cluster size is reported). Worker start-up and the first import of the landmark
    modules are timed separately (a warm-up task on every worker), so the throughput is that of a running
    cluster; the scheduler's own cost per task is measured with empty tasks. ``cpu_share`` (CPU time over
    wall time of the cases) says how much of a core each case really had on this shared machine."""
    import statistics
    import tempfile
    import time
    from pathlib import Path

    from misen_app.cli._output import emit
    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom, write_head_phantom
    from misen_app.pipelines import batch

    import os

    _quiet_dask(getattr(args, "verbose", False))
    out: dict = {"cases": args.cases, "rows": args.rows, "spacing_mm": args.spacing, "runs": {},
                 "cpus": os.cpu_count(), "load_average_start": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="misen-bench-batch-") as tmp:
        root = Path(tmp) / "cases"
        t0 = time.perf_counter()
        for i in range(args.cases):
            ph = generate_head_phantom(HeadPhantomParams(seed=i, rows=args.rows, columns=args.rows,
                                                         spacing_mm=args.spacing, yaw_deg=(-1) ** i * 4.0 * i,
                                                         scan_range=(-45.0, 75.0)))
            write_head_phantom(ph, root / f"case{i:02d}")
        out["generate_s"] = round(time.perf_counter() - t0, 2)
        cases = batch.discover_cases(root)
        clients = {}
        startup: dict[int, float] = {}
        warm: dict[int, float] = {}
        results: dict[int, list] = {1: [], 2: []}
        overhead = float("nan")
        try:
            for n_workers in (1, 2):       # both clusters up first; idle workers cost no CPU
                t0 = time.perf_counter()
                clients[n_workers] = batch.start_client(workers=n_workers, memory_limit="4GiB")
                clients[n_workers].wait_for_workers(n_workers)
                startup[n_workers] = time.perf_counter() - t0
                t0 = time.perf_counter()
                clients[n_workers].run(_warm_up)
                warm[n_workers] = time.perf_counter() - t0
            # interleaved rounds (1, 2, 1, 2, ...) so a change in the machine's load hits both alike
            for rnd in range(args.rounds):
                for n_workers in (1, 2):
                    res = batch.run_batch(cases, Path(tmp) / f"w{n_workers}_r{rnd}.csv", clients[n_workers])
                    results[n_workers].append(res)
            c2 = clients[2]
            t0 = time.perf_counter()
            c2.gather(c2.map(_noop, range(args.noop_tasks), pure=False))
            overhead = (time.perf_counter() - t0) / args.noop_tasks
        finally:
            for c in clients.values():
                _close(c)
        for n_workers in (1, 2):
            runs = results[n_workers]
            rows = [r for res in runs for r in res["rows"]]
            per_worker: dict[str, float] = {}
            for r in rows:
                per_worker[r["worker"]] = max(per_worker.get(r["worker"], 0.0), float(r["peak_mb"] or 0.0))
            secs = [float(r["seconds"]) for r in rows]
            cpu = [float(r["cpu_seconds"]) for r in rows]
            walls = [res["seconds"] for res in runs]
            wall = statistics.median(walls)
            run = {"workers": n_workers, "startup_s": round(startup[n_workers], 2),
                   "warm_up_s": round(warm[n_workers], 2), "wall_s": round(wall, 2),
                   "wall_s_rounds": [round(w, 2) for w in walls],
                   "cases_per_min": round(60.0 * len(cases) / wall, 2),
                   "case_s_mean": round(statistics.mean(secs), 2), "case_s_max": round(max(secs), 2),
                   "case_cpu_s_mean": round(statistics.mean(cpu), 2),
                   "cpu_share": round(sum(cpu) / sum(secs), 2),   # 1.0: every case had a core to itself
                   "peak_mb_per_worker": {k: round(v, 0) for k, v in sorted(per_worker.items())},
                   "failed": sum(res["failed"] for res in runs)}
            if n_workers == 2:
                run["scheduler_overhead_ms_per_task"] = round(1000.0 * overhead, 2)
            out["runs"][str(n_workers)] = run
    out["load_average_end"] = round(os.getloadavg()[0], 2)
    r1, r2 = out["runs"]["1"], out["runs"]["2"]
    out["speedup_2_vs_1"] = round(r1["wall_s"] / r2["wall_s"], 2)
    out["speedup_2_vs_1_best_rounds"] = round(min(r1["wall_s_rounds"]) / min(r2["wall_s_rounds"]), 2)
    # cluster model: N cases of t seconds on W workers; the scheduler handles tasks one after the other at
    # o seconds each, so T(W) = max(N t / W, N o) + t (the last case) and the speed-up S(W) = N t / T(W).
    # t is the CPU time per case (what a worker with a core to itself takes), not the contended wall time
    t = r1["case_cpu_s_mean"]
    o = r2["scheduler_overhead_ms_per_task"] / 1000.0
    n = 1000
    model = {}
    for w in (8, 32, 128, 512):
        tw = max(n * t / w, n * o) + t
        model[str(w)] = {"speedup": round(n * t / tw, 1), "efficiency": round(n * t / tw / w, 2)}
    out["expected_cluster_scaling"] = {"cases": n, "case_s": t, "scheduler_overhead_s": o,
                                       "workers_saturating_scheduler": int(t / o) if o > 0 else None,
                                       "by_workers": model}

    def text() -> str:
        lines = [f"{args.cases} head phantoms {args.rows}x{args.rows} at {args.spacing} mm (generated in {out['generate_s']} s)"]
        for k in ("1", "2"):
            r = out["runs"][k]
            mem = ", ".join(f"{v:.0f}" for v in r["peak_mb_per_worker"].values())
            lines.append(f"{k} worker{'s' if k != '1' else ' '}: wall {r['wall_s']:6.2f} s (rounds {r['wall_s_rounds']})  "
                         f"{r['cases_per_min']:6.2f} cases/min  "
                         f"case {r['case_s_mean']:.2f} s (max {r['case_s_max']:.2f}, CPU {r['case_cpu_s_mean']:.2f} s, "
                         f"CPU share {r['cpu_share']:.2f})  peak MB per worker [{mem}]  "
                         f"start-up {r['startup_s']:.1f} s + warm-up {r['warm_up_s']:.1f} s")
        lines.append(f"speed-up 2 vs 1 worker: {out['speedup_2_vs_1']:.2f}x median, {out['speedup_2_vs_1_best_rounds']:.2f}x "
                     f"best rounds ({out['cpus']} cores shared; load average "
                     f"{out['load_average_start']} -> {out['load_average_end']})")
        lines.append(f"scheduler overhead: {r2['scheduler_overhead_ms_per_task']:.2f} ms per task "
                     f"({args.noop_tasks} empty tasks); one scheduler keeps ~{out['expected_cluster_scaling']['workers_saturating_scheduler']} "
                     f"workers busy at {t:.1f} s per case")
        lines.append(f"expected on a cluster (1000 cases of {t:.1f} s CPU, I/O not included): " + ", ".join(
            f"{w} workers {m['speedup']}x ({m['efficiency']:.0%})" for w, m in model.items()))
        return "\n".join(lines)

    emit(args, out, text)
    return 0


def _warm_up() -> bool:
    import misen_app.core.landmarks  # noqa: F401 - first import of scipy/skimage/vtk on the worker
    import misen_app.io.loader  # noqa: F401

    return True
