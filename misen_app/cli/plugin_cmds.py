"""CLI commands of the plugin area: ``misen plugins [--json]`` lists the installed entry-point plugins
(group ``misen_app.plugins``) with package, version, origin, status and what each contributes -- the same
list as the GUI's Help > Plugins dialog. ``--json``: ``{"plugins": [...], "landmark_detectors": [...]}``."""

from __future__ import annotations

import argparse


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers."""
    p = sub.add_parser("plugins", help="installed plugins: version, origin, contributions, errors")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_plugins)


def _plugins(args: argparse.Namespace) -> int:
    from misen_app import plugins
    from misen_app.cli._output import emit

    rows = plugins.contributions()
    payload = {"plugins": rows, "landmark_detectors": plugins.detector_names()}

    def text() -> str:
        if not rows:
            lines = [f"no plugins installed (entry-point group {plugins.ENTRY_POINT_GROUP!r})"]
        else:
            lines = []
            for r in rows:
                head = f"{r['plugin']} {r['version'] or '?'} ({r['package'] or 'unknown package'})"
                lines.append(head + ("" if r["status"] == "ok" else f"  BROKEN: {r['error']}"))
                lines.append(f"    from {r['origin'] or '?'}")
                lines.extend(f"    {i['kind']}: {i['name']} = {i['ref']}" for i in r["items"])
        lines.append("landmark detectors: " + ", ".join(payload["landmark_detectors"]))
        return "\n".join(lines)

    emit(args, payload, text)
    return 0
