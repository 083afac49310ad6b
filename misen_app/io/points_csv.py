"""Point files: ``id,x,y,z`` CSV (mm) for ``misen register``, ``misen tre``, ``misen report registration``
and the registration panel's patient-point import. Every point file the app reads goes through here.

Rules (each violation raises :class:`PointFileError`, a ValueError naming the file and line):

- Only a regular file up to 10 MB is read (UTF-8, an optional BOM). ``#`` starts a comment (whole or
  end of line); blank lines are skipped.
- The column separator is detected, never guessed from one line: ``csv.Sniffer`` proposes one, and a
  separator is used only if it gives every row the columns the file needs (id,x,y,z, or the header's)
  and numbers in the coordinate columns of every data row; two separators that both read the file
  but give different points are refused as ambiguous. Candidates are the sniffed one, then ``,`` ``;`` tab.
  With ``;`` or tab as separator, decimal commas (``71,5``) are read as decimal points (the
  spreadsheet export of comma-decimal locales); with ``,`` they cannot occur. A file no candidate reads
  consistently (``71,186;179,116``: is that x=71.186 or x=71?) is refused, not read half-way.
- A header row is recognised by its names: it must name ``x``, ``y`` and ``z`` columns (case-insensitive;
  ``x_mm``, ``x (mm)`` also); the id column may be ``id``, ``name``, ``label``, ``landmark`` or ``point``
  (absent: ids 1, 2, ...). Columns are taken by name, so ``id,z,y,x`` works. Without a header the columns
  are ``id,x,y,z`` in that order (extra columns after z are ignored). A first row that is neither a
  header nor numbers is refused (it is not silently dropped as a header).
- Every coordinate must be a finite number; ids must be non-empty and unique.

Why hand-written: ``csv`` splits fields but knows nothing of headers by name, decimal commas or
per-cell validation; pandas would add a heavy dependency for one small file format.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import stat
from pathlib import Path

import numpy as np

MAX_BYTES = 10 << 20
_ID_NAMES = ("id", "name", "label", "landmark", "point", "marker")
_SEPARATORS = (",", ";", "\t")
_DECIMAL_COMMA = re.compile(r"^[+-]?\d+,\d*(?:[eE][+-]?\d+)?$")


class PointFileError(ValueError):
    """A point file that cannot be read unambiguously (the message names the file and line)."""


def _norm(name: str) -> str:
    n = name.strip().lower()
    n = re.sub(r"\s*\(mm\)$", "", n)
    n = re.sub(r"[_ ]?mm$", "", n)
    return n.strip()


def _number(text: str, sep: str) -> float | None:
    t = text.strip()
    if sep != "," and _DECIMAL_COMMA.match(t):
        t = t.replace(",", ".")
    try:
        v = float(t)
    except ValueError:
        return None
    return v


def _header_columns(fields: list[str]) -> tuple[int | None, int, int, int] | None:
    names = [_norm(f) for f in fields]
    try:
        ix, iy, iz = names.index("x"), names.index("y"), names.index("z")
    except ValueError:
        return None
    iid = next((names.index(n) for n in _ID_NAMES if n in names), None)
    return iid, ix, iy, iz


def _read_text(path: Path) -> str:
    try:
        st = os.stat(path)
    except OSError as exc:
        raise PointFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise PointFileError(f"{path}: not a regular file")
    if st.st_size > MAX_BYTES:
        raise PointFileError(f"{path}: {st.st_size} bytes is too large for a point file")
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise PointFileError(f"{path.name}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def _rows(lines: list[tuple[int, str]], sep: str) -> list[tuple[int, list[str]]]:
    out = []
    for lineno, line in lines:
        fields = next(csv.reader(io.StringIO(line), delimiter=sep, skipinitialspace=True), [])
        out.append((lineno, [f.strip() for f in fields]))
    return out


def _try(name: str, rows: list[tuple[int, list[str]]], sep: str) -> tuple[dict[str, np.ndarray] | None, str]:
    """Points if ``sep`` reads every row consistently, else (None, why)."""
    width = min(len(f) for _, f in rows)
    if width < 3:
        return None, f"{width} field(s) in a row with separator {sep!r}"
    header = _header_columns(rows[0][1])
    data = rows[1:] if header is not None else rows
    if header is None:
        if width < 4:
            return None, f"no header naming x, y, z and only {width} columns (expected id,x,y,z)"
        header = (0, 1, 2, 3)
    iid, ix, iy, iz = header
    need = max(i for i in header if i is not None) + 1
    short = next(((ln, f) for ln, f in data if len(f) < need), None)
    if short is not None:
        return None, f"{name}:{short[0]}: {len(short[1])} field(s) with separator {sep!r}, {need} needed"
    out: dict[str, np.ndarray] = {}
    for n, (lineno, fields) in enumerate(data, start=1):
        vals = [_number(fields[i], sep) for i in (ix, iy, iz)]
        if any(v is None for v in vals):
            bad = next(fields[i] for i, v in zip((ix, iy, iz), vals) if v is None)
            return None, f"{name}:{lineno}: coordinate {bad!r} is not a number"
        if not all(math.isfinite(v) for v in vals):
            shown = ", ".join(fields[i] for i in (ix, iy, iz))
            raise PointFileError(f"{name}:{lineno}: coordinates are not finite ({shown})")
        pid = fields[iid] if iid is not None else str(n)
        if not pid:
            raise PointFileError(f"{name}:{lineno}: empty id")
        if pid in out:
            raise PointFileError(f"{name}:{lineno}: duplicate id {pid!r}")
        out[pid] = np.array(vals, dtype=float)
    if not out:
        raise PointFileError(f"{name}: no points")
    return out, ""


def read_points_csv(path) -> dict[str, np.ndarray]:
    """Points by id (mm) from a point CSV (see the module docstring). Raises :class:`PointFileError`."""
    path = Path(path)
    name = path.name
    text = _read_text(path)
    lines = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if line:
            lines.append((lineno, line))
    if not lines:
        raise PointFileError(f"{name}: no points")
    sample = "\n".join(line for _, line in lines[:50])
    candidates: list[str] = []
    try:
        sniffed = csv.Sniffer().sniff(sample, delimiters="".join(_SEPARATORS)).delimiter
        candidates.append(sniffed)
    except csv.Error:
        pass
    candidates += [s for s in _SEPARATORS if s not in candidates]
    reasons = []
    found: list[tuple[str, dict[str, np.ndarray]]] = []
    for sep in candidates:
        pts, why = _try(name, _rows(lines, sep), sep)
        if pts is not None:
            found.append((sep, pts))
        else:
            reasons.append(why)
    if not found:
        first = lines[0]
        raise PointFileError(f"{name}: cannot read the points unambiguously (line {first[0]}: {first[1][:60]!r}); "
                             f"expected id,x,y,z rows separated by ',' (or ';' / tab), e.g. '1,12.5,-3,40'. "
                             f"Tried: {'; '.join(reasons[:3])}")
    sep, pts = found[0]
    # Two separators that both read the file but disagree: refuse rather than pick one.
    for other_sep, other in found[1:]:
        same = other.keys() == pts.keys() and all(np.array_equal(other[k], pts[k]) for k in pts)
        if not same:
            raise PointFileError(f"{name}: ambiguous separator ({sep!r} and {other_sep!r} give different points)")
    return pts
