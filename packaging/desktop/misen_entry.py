"""Entry point of the desktop build (PyInstaller). Same as the ``misen`` command, except that
without a command (no argument, a path, or only GUI options such as ``--screenshot FILE``) it opens
the GUI: ``misen-planner``, ``misen-planner CT_FOLDER``, ``misen-planner --screenshot shot.png``."""

import multiprocessing
import sys


def _argv(argv: list[str]) -> list[str]:
    from misen_app.cli import build_parser

    parser = build_parser()
    commands = set()
    for action in parser._actions:  # noqa: SLF001 - the sub-command names of the real parser
        if getattr(action, "choices", None) and isinstance(action.choices, dict):
            commands |= set(action.choices)
    if argv and (argv[0] in commands or argv[0] in ("-h", "--help", "--version", "-v", "--verbose")):
        return argv
    return ["gui", *argv]


if __name__ == "__main__":
    multiprocessing.freeze_support()
    from misen_app.cli import main

    sys.exit(main(_argv(sys.argv[1:])))
