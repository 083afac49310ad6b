"""Argparse helpers shared by the command modules: command groups (``demo``, ``phantom``, ``report``,
``inspect``, ...) that several areas add sub-commands to, whichever registers first."""

from __future__ import annotations

import argparse


def command_group(sub, name: str, help_: str) -> argparse.ArgumentParser:
    """The ``misen NAME`` parser, created once (printing its help when given no sub-command)."""
    choices = getattr(sub, "choices", {})
    if name in choices:
        return choices[name]
    p = sub.add_parser(name, help=help_)
    p.set_defaults(func=lambda args, _p=p: (_p.print_help(), 2)[1])
    return p


def subparsers_of(parser: argparse.ArgumentParser, dest: str):
    """The sub-parser set of ``parser`` (created once; other areas may add to it too)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return parser.add_subparsers(dest=dest, metavar="NAME")
