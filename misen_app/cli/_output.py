"""Shared output helpers for CLI commands: JSON for machines, readable text otherwise."""

from __future__ import annotations

import json
import math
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


def emit(args: Any, payload: dict, text: str | Callable[[], str] | None = None) -> None:
    """Print ``payload`` as JSON if ``args.json``, else ``text`` (or an indented JSON fallback)."""
    if getattr(args, "json", False):
        json.dump(to_jsonable(payload), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        body = text() if callable(text) else text
        if body is None:
            body = json.dumps(to_jsonable(payload), indent=2)
        sys.stdout.write(body.rstrip("\n") + "\n")
    sys.stdout.flush()


def fail(args: Any, exc: BaseException, code: int = 1) -> int:
    """Report an error: ``{"error": ...}`` on stdout with ``--json``, one line on stderr always."""
    message = f"{type(exc).__name__}: {exc}" if not isinstance(exc, (ValueError, OSError)) else str(exc)
    if getattr(args, "json", False):
        json.dump({"error": message, "error_type": type(exc).__name__}, sys.stdout)
        sys.stdout.write("\n")
    sys.stderr.write(f"misen: error: {message}\n")
    return code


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
