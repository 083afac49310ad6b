"""CLI commands for DICOM networking: ``misen dicom listen|echo|find|retrieve``.

``listen`` runs a Storage SCP until SIGINT/SIGTERM; once the port is bound it prints exactly one line
``listening on PORT as AET`` (flushed) on stdout -- notices of filed series go to stderr -- and files
received series into the study index of the data folder (``MISEN_DATA_DIR``) when they have been quiet
for ``--quiet-seconds``. Defaults for the AE title, port, bind address, allowed callers and storage
folder come from the network settings (:mod:`misen_app.io.dicom_net.settings`). ``retrieve --method
move`` starts our SCP for the duration of the retrieve (the peer must know our AE title at this host and
``--listen-port``); if a ``misen dicom listen`` already holds that port, it receives instead.
"""

from __future__ import annotations


def register(sub, bench) -> None:
    d = sub.add_parser("dicom", help="DICOM networking: receive (Storage SCP), echo, find, retrieve")
    ds = d.add_subparsers(dest="dicom_command", metavar="DICOM_COMMAND")
    d.set_defaults(func=lambda args: (d.print_help(), 2)[1])

    p = ds.add_parser("listen", help="receive images (C-STORE, C-ECHO) until SIGINT/SIGTERM")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: settings, 11112)")
    p.add_argument("--aet", default=None, help="our AE title (default: settings, MISEN)")
    p.add_argument("--allow", default=None, metavar="AET@HOST,...",
                   help="only these callers (calling AE title at host; host * = any); default: settings")
    p.add_argument("--bind", default=None, help="address to listen on (default: settings, 0.0.0.0)")
    p.add_argument("--storage", default=None, help="folder for received files (default: <data folder>/dicom/received)")
    p.add_argument("--quiet-seconds", type=float, default=None,
                   help="a series is complete after this long without a new instance (default 3)")
    p.add_argument("--json", action="store_true", help="a JSON line per filed series on stderr")
    p.set_defaults(func=cmd_listen)

    def peer(p):
        p.add_argument("host")
        p.add_argument("port", type=int)
        p.add_argument("--called-aet", required=True, help="the peer's AE title")
        p.add_argument("--aet", default=None, help="our (calling) AE title (default: settings, MISEN)")
        p.add_argument("--timeout", type=float, default=10.0, help="seconds per network step (default 10)")
        p.add_argument("--json", action="store_true")

    p = ds.add_parser("echo", help="C-ECHO a DICOM node")
    peer(p)
    p.set_defaults(func=cmd_echo)

    p = ds.add_parser("find", help="C-FIND patients, studies or series")
    peer(p)
    p.add_argument("--level", choices=["patient", "study", "series"], default="study")
    p.add_argument("--patient-id", default=None)
    p.add_argument("--study", default=None, metavar="UID", help="series level: only this study")
    p.set_defaults(func=cmd_find)

    p = ds.add_parser("retrieve", help="C-MOVE (to our SCP) or C-GET a study or series into the study index")
    peer(p)
    p.add_argument("--study", required=True, metavar="UID")
    p.add_argument("--series", default=None, metavar="UID")
    p.add_argument("--method", choices=["move", "get"], default="move")
    p.add_argument("--listen-port", type=int, default=None, help="C-MOVE: our SCP's port (default: settings)")
    p.add_argument("--bind", default=None, help="C-MOVE: address our SCP listens on (default: settings)")
    p.set_defaults(func=cmd_retrieve)


def _settings():
    import logging

    from misen_app.io.dicom_net.settings import load_settings

    if not logging.getLogger().isEnabledFor(logging.DEBUG):  # our messages say it; pynetdicom's repeat it
        logging.getLogger("pynetdicom").setLevel(logging.CRITICAL)

    return load_settings()


def cmd_listen(args) -> int:
    import json
    import signal
    import sys
    import threading

    from misen_app.io.dicom_net.scp import StorageSCP
    from misen_app.io.dicom_net.settings import parse_callers

    st = _settings()
    allowed = parse_callers(args.allow) if args.allow is not None else st.callers()
    stop = threading.Event()

    def filed(series_uid, ids):  # stdout carries only the "listening on" line; notices go to stderr
        if args.json:
            sys.stderr.write(json.dumps({"filed": series_uid, "stack_ids": ids}) + "\n")
        else:
            sys.stderr.write(f"misen: filed series {series_uid} ({len(ids)} stack(s))\n")
        sys.stderr.flush()

    scp = StorageSCP(aet=args.aet or st.aet, port=args.port if args.port is not None else st.port,
                     bind=args.bind or st.bind, allowed=allowed, storage_dir=args.storage or st.storage_path(),
                     quiet_seconds=args.quiet_seconds if args.quiet_seconds is not None else st.quiet_seconds,
                     on_filed=filed)
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *a: stop.set())
    try:
        try:
            scp.start()
        except OSError as exc:
            raise OSError(f"cannot listen on port {scp.port}: {exc.strerror or exc}") from None
        sys.stdout.write(f"listening on {scp.port} as {scp.aet}\n")
        sys.stdout.flush()
        while not stop.wait(0.2):
            pass
    finally:
        scp.stop()
        for sig, h in previous.items():
            signal.signal(sig, h)
    return 0


def cmd_echo(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.io.dicom_net.scu import echo

    r = echo(args.host, args.port, args.called_aet, calling_aet=args.aet or _settings().aet, timeout=args.timeout)
    emit(args, r, f"C-ECHO {args.called_aet} at {args.host}:{args.port}: "
                  f"{'OK' if r['ok'] else 'status ' + r['status']} ({r['seconds'] * 1000:.0f} ms)")
    return 0 if r["ok"] else 1


def cmd_find(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.io.dicom_net.scu import find

    rows = find(args.host, args.port, args.called_aet, level=args.level, patient_id=args.patient_id,
                study_uid=args.study, calling_aet=args.aet or _settings().aet, timeout=args.timeout)

    def text():
        if not rows:
            return "no matches"
        if args.level == "series":
            return "\n".join(f"{r.get('Modality', '')!s:3} {r.get('SeriesNumber') or '':>4} "
                             f"{r.get('SeriesDescription', '')!s:30.30} {r.get('NumberOfSeriesRelatedInstances') or '?'} "
                             f"images  {r.get('SeriesInstanceUID', '')}" for r in rows)
        if args.level == "patient":
            return "\n".join(f"{r.get('PatientName', '')!s:30.30} {r.get('PatientID', '')}" for r in rows)
        return "\n".join(f"{r.get('StudyDate', '')!s:8} {r.get('PatientName', '')!s:24.24} "
                         f"{r.get('StudyDescription', '')!s:30.30} {r.get('StudyInstanceUID', '')}" for r in rows)

    emit(args, {"level": args.level, "count": len(rows), "results": rows}, text)
    return 0


def cmd_retrieve(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.io.dicom_net.scp import StorageSCP
    from misen_app.io.dicom_net.scu import retrieve

    st = _settings()
    aet = args.aet or st.aet
    scp = None
    note = None
    if args.method == "move":
        scp = StorageSCP(aet=aet, port=args.listen_port if args.listen_port is not None else st.port,
                         bind=args.bind or st.bind, allowed=[], storage_dir=st.storage_path(),
                         quiet_seconds=1e9)
        try:
            scp.start()
        except OSError:
            note = f"port {scp.port} is in use: a running listener receives the images"
            scp = _RemoteListener(aet)
    try:
        res = retrieve(args.host, args.port, args.called_aet, args.study, args.series, method=args.method,
                       calling_aet=aet, scp=scp, storage_dir=st.storage_path(),
                       timeout=max(args.timeout, 10.0))
    finally:
        if isinstance(scp, StorageSCP):
            scp.stop()
    d = res.to_dict()
    if note:
        d["note"] = note
    emit(args, d, f"C-{args.method.upper()}: {res.completed} instance(s) retrieved, {res.failed} failed"
                  + (", cancelled" if res.cancelled else "") + (f" ({note})" if note else "")
                  + "".join(f"\n  series {s}: stacks {', '.join(ids)}" for s, ids in res.indexed.items()))
    return 0 if res.failed == 0 and not res.cancelled else 1


class _RemoteListener:
    """Stands in for our SCP when a separate ``misen dicom listen`` receives the C-MOVE."""

    def __init__(self, aet: str) -> None:
        self.aet = aet
        self.received = 0

    def flush(self) -> dict:
        return {}
