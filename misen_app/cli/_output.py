"""Shared output helpers for CLI commands: JSON for machines, readable text otherwise.

Output errors never print a traceback: a closed pipe (``misen info X --json | head -1``) ends the command
quietly with exit status 141 (128 + SIGPIPE, what a shell tool killed by SIGPIPE reports); a full device
(``> /dev/full``) or another write error gives one ``misen: error: cannot write the output: ...`` line
on stderr and status 1. In both cases stdout is pointed at /dev/null afterwards, so the interpreter's
final flush of the unwritten buffer cannot raise again.
"""

from __future__ import annotations

import errno
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, paths, dataclasses and NaN (-> null) into JSON-ready values."""
    import dataclasses

    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return None if not math.isfinite(f) else f
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    return obj


class OutputClosed(SystemExit):
    """stdout went away (closed pipe) or cannot be written (full device): the command ends, quietly."""


def _stdout_to_devnull() -> None:
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):
        pass


def output_failed(exc: OSError) -> OutputClosed:
    """The exit for a failed write to stdout (see the module docstring)."""
    _stdout_to_devnull()
    if isinstance(exc, BrokenPipeError) or exc.errno == errno.EPIPE:
        return OutputClosed(141)
    try:
        sys.stderr.write(f"misen: error: cannot write the output: {exc.strerror or exc}\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    return OutputClosed(1)


def write_stdout(text: str) -> None:
    """Write and flush ``text`` to stdout; raises :class:`OutputClosed` if that fails."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except OSError as exc:
        raise output_failed(exc) from None


def emit(args: Any, payload: dict, text: str | Callable[[], str] | None = None) -> None:
    """Print ``payload`` as JSON if ``args.json``, else ``text`` (or an indented JSON fallback)."""
    if getattr(args, "json", False):
        out = json.dumps(to_jsonable(payload), indent=2) + "\n"
    else:
        body = text() if callable(text) else text
        if body is None:
            body = json.dumps(to_jsonable(payload), indent=2)
        out = body.rstrip("\n") + "\n"
    write_stdout(out)


def fail(args: Any, exc: BaseException, code: int = 1) -> int:
    """Report an error: ``{"error": ...}`` on stdout with ``--json``, one line on stderr always."""
    if isinstance(exc, OSError) and (isinstance(exc, BrokenPipeError) or exc.errno in (errno.EPIPE, errno.ENOSPC)):
        raise output_failed(exc)  # a print() to a closed pipe or full device inside a command
    message = f"{type(exc).__name__}: {exc}" if not isinstance(exc, (ValueError, OSError)) else str(exc)
    if getattr(args, "json", False):
        write_stdout(json.dumps({"error": message, "error_type": type(exc).__name__}) + "\n")
    try:
        sys.stderr.write(f"misen: error: {message}\n")
    except (OSError, ValueError):
        pass
    return code


def finite_float(text: str) -> float:
    """argparse ``type=`` for a number option that must be finite (``nan``/``inf`` would silently switch
    checks off)."""
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def parse_point(text: str) -> np.ndarray:
    """``"x,y,z"`` -> array(3). Raises ValueError naming the bad text."""
    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    if len(parts) != 3:
        raise ValueError(f"expected a point as x,y,z, got {text!r}")
    try:
        p = np.array([float(v) for v in parts])
    except ValueError:
        raise ValueError(f"expected numbers in point {text!r}") from None
    if not np.all(np.isfinite(p)):
        raise ValueError(f"point {text!r} is not finite")
    return p


def parse_points(text: str) -> np.ndarray:
    """``"x,y,z;x,y,z;..."`` -> array(N, 3)."""
    items = [t for t in text.split(";") if t.strip()]
    if not items:
        raise ValueError("no points given")
    return np.stack([parse_point(t) for t in items])
