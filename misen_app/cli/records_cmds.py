"""CLI commands for patient data and records: ``misen export --deidentify``, ``misen audit verify|show``
and ``misen cache clear``."""

from __future__ import annotations

from pathlib import Path


def register(sub, bench) -> None:
    p = sub.add_parser("export", help="export images; --deidentify applies the PS3.15 Basic profile")
    p.add_argument("src", help="DICOM file or folder")
    p.add_argument("outdir", help="output folder (created)")
    p.add_argument("--deidentify", action="store_true", required=True,
                   help="de-identify (PS3.15 Basic Application Confidentiality Profile, modified dates)")
    p.add_argument("--allow-burned-in", action="store_true",
                   help="also export instances flagged BurnedInAnnotation=YES (their pixels may show names)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)

    a = sub.add_parser("audit", help="the append-only audit log (hash chain)")
    asub = a.add_subparsers(dest="audit_command", metavar="AUDIT_COMMAND")
    a.set_defaults(func=lambda args: (a.print_help(), 2)[1])
    v = asub.add_parser("verify", help="check the hash chain of LOG (exit 1 if a line was removed or edited)")
    v.add_argument("log", nargs="?", help="audit log (default: the app's own)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_audit_verify)
    s = asub.add_parser("show", help="print the last events")
    s.add_argument("log", nargs="?")
    s.add_argument("--last", type=int, default=20)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_audit_show)

    c = sub.add_parser("cache", help="cached data in the app's data folder")
    csub = c.add_subparsers(dest="cache_command", metavar="CACHE_COMMAND")
    c.set_defaults(func=lambda args: (c.print_help(), 2)[1])
    cc = csub.add_parser("clear", help="delete re-creatable cached data (demo phantoms, thumbnails); keeps "
                                       "plans, autosaves, settings, the audit log and received images")
    cc.add_argument("--json", action="store_true")
    cc.set_defaults(func=cmd_cache_clear)


def cmd_export(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.io.deidentify import export_deidentified

    res = export_deidentified(args.src, args.outdir, allow_burned_in=args.allow_burned_in)
    d = res.to_dict()

    def text():
        lines = [f"wrote {len(res.written)} de-identified instance(s) to {args.outdir}"]
        lines += [f"refused {r['path']}: {r['reason']}" for r in res.refused]
        lines += [f"skipped {r['path']}: {r['reason']}" for r in res.skipped]
        return "\n".join(lines)

    emit(args, d, text)
    return 0 if res.written or not (res.refused or res.skipped) else 1


def cmd_audit_verify(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.model import audit

    res = audit.verify(args.log)

    def text():
        note = (f"\n  line {res.interrupted['line']}: interrupted append -- {res.interrupted['detail']}"
                if res.interrupted else "")
        if res.ok:
            return (f"{res.path}: {res.lines} line(s), chain intact" + ("" if res.head_checked else
                                                                        " (no head file: the end is unchecked)")
                    + note)
        return "\n".join([f"{res.path}: TAMPERED or damaged ({len(res.problems)} problem(s))"] +
                         [f"  line {p['line']}: {p['problem']}" for p in res.problems]) + note

    emit(args, res.to_dict(), text)
    return 0 if res.ok else 1


def cmd_audit_show(args) -> int:
    import json

    from misen_app.cli._output import emit
    from misen_app.model import audit

    path = Path(args.log) if args.log else audit.log_path()
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise OSError(f"cannot read audit log {path}: {exc.strerror or exc}") from None
    events = []
    for line in lines[-max(1, args.last):]:
        try:
            events.append(json.loads(line))
        except ValueError:
            events.append({"unreadable": line[:80]})
    emit(args, {"path": str(path), "events": events},
         lambda: "\n".join(f"{e.get('seq')} {e.get('at')} {e.get('who')} {e.get('event')} "
                           f"{json.dumps(e.get('fields', {}))[:120]}" for e in events))
    return 0


def cmd_cache_clear(args) -> int:
    from misen_app.cli._output import emit
    from misen_app.paths import clear_cache

    freed = clear_cache()
    emit(args, freed, f"removed {freed['files']} cached file(s), {freed['bytes'] / 1e6:.1f} MB")
    return 0
