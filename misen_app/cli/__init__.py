"""The ``misen`` console script. Every GUI capability has a command here, each with ``--json``.

Each area registers its commands from its own module (``register(sub, bench)``, where ``bench`` is the
sub-parser set of ``misen bench``). Handlers import their heavy modules lazily so ``misen --help`` is quick.
Coordinate options take ``--opt=x,y,z`` so negative numbers are never mistaken for options.
"""

from __future__ import annotations

import argparse
import logging
import sys

from misen_app import __version__

COMMAND_MODULES = (
    "misen_app.cli.io_cmds",
    "misen_app.cli.gui_cmds",
    "misen_app.cli.phantom_cmds",
    "misen_app.cli.registration_cmds",
    "misen_app.cli.landmark_cmds",
    "misen_app.cli.planning_cmds",
    "misen_app.cli.camera_cmds",
    "misen_app.cli.batch_cmds",
    "misen_app.cli.plugin_cmds",
    "misen_app.cli.records_cmds",
    "misen_app.cli.dicom_cmds",
    "misen_app.cli.inspection_cmds",
    "misen_app.cli.gate_cmds",
)


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = argparse.ArgumentParser(prog="misen", description="MISEN Planner command line")
    parser.add_argument("--version", action="version", version=f"misen {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    bench_parser = sub.add_parser("bench", help="benchmarks (speed and memory against named alternatives)")
    bench = bench_parser.add_subparsers(dest="bench_command", metavar="BENCH")
    bench_parser.set_defaults(func=lambda args: (bench_parser.print_help(), 2)[1])
    for name in COMMAND_MODULES:
        module = importlib.import_module(name)
        module.register(sub, bench)
    from misen_app.plugins import register_commands

    register_commands(sub, bench)  # entry-point plugins (group "misen_app.plugins")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from misen_app.logs import setup as _setup_logs

    _setup_logs(file=False)  # no user paths or patient data in log lines (issue 14)
    if not getattr(args, "func", None):
        # No command: the GUI on the built-in demo case.
        from misen_app.cli.gui_cmds import run_gui

        return run_gui(argparse.Namespace(path=None, screenshot=None, quit_after=None, series=None))
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - a clear one-line message, not a traceback
        from misen_app.cli._output import fail

        if args.verbose:
            raise
        return fail(args, exc)


if __name__ == "__main__":
    sys.exit(main())
