"""What the app persists about itself -- log lines and crash reports -- never names a patient (issue 14).

A folder named after a patient (``/data/DOE_JOHN/CT``) would otherwise leak the name into a log line
("Could not load /data/DOE_JOHN/CT: ...") or into a crash report's traceback. :func:`scrub` rewrites a
text for persisting:

- every absolute path (POSIX, ``~/...``, ``C:\\...``) that is not the app's own code or the Python
  installation becomes ``<path#1a2b3c4d>`` (the first 8 hex digits of the SHA-256 of the path, stable so
  that lines about the same file can be matched; a short extension such as ``.dcm`` is kept). Folder
  names hold spaces (``/home/u/Studies/DOE JOHN 1961/CT/IM0001.dcm``), and an unquoted path does not say
  where it ends, so a path runs on over spaces to the end of its clause (the next ``": "``, comma,
  semicolon, bracket, quote, line end or another absolute path) -- except that it stops after a word
  with a file extension when no later word of the clause holds a path separator ("... IM1.dcm loaded in
  3 s" keeps "loaded in 3 s"). It may swallow a few words after a folder ("/data/ct in 3 s" becomes one
  tag): more is hidden than needed, never less;
- every string registered with :func:`register_sensitive` (the paths the user opened, with their last
  folder names, and the patient name and ID of an opened series) becomes ``<redacted#1a2b3c4d>``,
  case-insensitively, wherever it appears (also in a relative path or a job title).

:class:`ScrubFilter` applies it to every record a logging handler writes (message, traceback, stack);
:func:`setup` puts it on the root handlers and adds the rotating log file ``<data folder>/logs/misen.log``;
:func:`write_crash_report` writes a scrubbed report of an uncaught exception to ``<data folder>/crash/``.
What is shown on screen (the GUI's message boxes, the CLI's error line) is not scrubbed: the user needs to
see which file failed.

The standard library does the work (``logging`` filters and handlers, ``re``, ``hashlib``); what is
written here is only which strings count as identifying.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import logging
import logging.handlers
import os
import re
import sys
import threading
import traceback
from pathlib import Path

_PATH = re.compile(r"""(?<![\w.~/\\-])((?:~|[A-Za-z]:)?[/\\][^\s'"<>|,;:*?()\[\]{}]+)""")
#: the words after an unquoted path's first space-free piece that may still belong to it: each one space
#: away, none starting a new absolute path, none crossing a clause's end (": ", comma, quote, bracket)
_PATH_WORD = re.compile(r"""[ ]+(?![/\\~]|[A-Za-z]:[/\\])[^\s'"<>|,;:*?()\[\]{}]+""")
_TAG = re.compile(r"<path#[0-9a-f]{8}(?:\.[A-Za-z0-9]{1,6})?>")
#: the file types a tag keeps (a known list: any dotted last part kept before, so a folder "jane.smith" or a
#: file "ct.SMITH" left the name's last part in the tag)
_SUFFIX = re.compile(r"\.(?:dcm|dicom|ima|img|nii|nii\.gz|gz|nrrd|nhdr|mha|mhd|raw|json|csv|tsv|txt|log|png|jpe?g"
                     r"|tiff?|bmp|html?|pdf|zip|npy|npz|mp4|avi|mkv|db|sqlite|xml|ya?ml|toml|ini|cfg|py)$", re.I)
#: a path in quotes, as an OSError or a repr() writes it: up to the closing quote, spaces included (a folder
#: "SMITH JANE" would otherwise be cut at the space and leave "JANE ..." in the report)
_QUOTED_PATH = re.compile(r"""(?<=['"])((?:~|[A-Za-z]:)?[/\\][^'"\n<>|]*)(?=['"])""")
_lock = threading.Lock()
_sensitive: set[str] = set()
_sensitive_re: re.Pattern | None = None
_MIN_LEN = 3  # shorter strings (initials, "CT") would redact half of every line


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8", "surrogateescape")).hexdigest()[:8]


def _code_roots() -> tuple[str, ...]:
    roots = {str(Path(__file__).resolve().parent), sys.prefix, sys.base_prefix, sys.exec_prefix,
             "/usr/lib", "/usr/share", "/usr/local/lib", "/proc", "/dev/null"}
    return tuple(sorted(r for r in roots if r and r != "/"))


_CODE_ROOTS = _code_roots()


def register_sensitive(*values) -> None:
    """Redact these strings (paths, names, IDs) from everything persisted from now on, for the life of
    the process. A path also registers its absolute form and its last two components; a DICOM person
    name (``DOE^JOHN``) also its components. Strings shorter than 3 characters are ignored."""
    global _sensitive_re
    add: set[str] = set()
    for v in values:
        if v is None:
            continue
        s = str(v).strip()
        if len(s) < _MIN_LEN:
            continue
        add.add(s)
        if "^" in s:
            parts = [p for p in s.split("^") if p.strip()]
            add.update(p.strip() for p in parts)
            add.add(" ".join(p.strip() for p in parts))
        if "/" in s or "\\" in s or os.sep in s:
            p = Path(s)
            try:
                add.add(str(p.expanduser().absolute()))
            except (OSError, RuntimeError, ValueError):
                pass
            add.update(part for part in p.parts[-2:] if part not in ("/", "\\"))
    add = {a for a in add if len(a) >= _MIN_LEN}
    with _lock:
        if add <= _sensitive:
            return
        _sensitive.update(add)
        alternatives = sorted(_sensitive, key=len, reverse=True)
        _sensitive_re = re.compile("|".join(re.escape(a) for a in alternatives), re.IGNORECASE)


def clear_sensitive() -> None:
    """Forget the registered strings (tests)."""
    global _sensitive_re
    with _lock:
        _sensitive.clear()
        _sensitive_re = None


def _path_sub(m: re.Match) -> str:
    return _path_tag(m.group(1))


def _path_tag(raw: str) -> str:
    """``raw`` (a path, perhaps with a sentence's full stop) as its tag, unless it is the app's code."""
    path = raw.rstrip(".")
    tail = raw[len(path):]
    if not path or path in ("/", "\\") or path.startswith(_CODE_ROOTS) or path.startswith("<"):
        return raw
    suffix = _SUFFIX.search(path)
    return f"<path#{_digest(path)}{suffix.group(0) if suffix else ''}>{tail}"


def _unquoted_paths(s: str) -> str:
    """Every unquoted absolute path in ``s`` replaced, with the words after its first piece that belong
    to it (see the module docstring for where it ends)."""
    out, pos = [], 0
    while (m := _PATH.search(s, pos)) is not None:
        end, words = m.end(), []
        while (w := _PATH_WORD.match(s, end)) is not None:
            words.append(w)
            end = w.end()
        keep = 0  # how many of the words are part of the path
        for i, w in enumerate(words):
            if "/" in w.group(0) or "\\" in w.group(0):
                keep = i + 1
        last = words[keep - 1].group(0) if keep else m.group(1)
        if keep < len(words) and not _SUFFIX.search(last.rstrip(".")):
            keep = len(words)  # a folder whose name may run on: hide the rest of the clause too
        end = words[keep - 1].end() if keep else m.end()
        out.append(s[pos:m.start()])
        out.append(_path_tag(s[m.start():end]))
        pos = end
    out.append(s[pos:])
    return "".join(out)


def scrub(text) -> str:
    """``text`` with user paths and registered patient data replaced (see the module docstring)."""
    s = str(text)
    # paths first, whole: a registered string redacted inside one first would cut it into pieces, and the
    # piece after the last one ("/SMITH JANE 1950/x.dcm") would lose its words after a space. Quoted paths
    # with spaces end at their quote; unquoted ones are found by _unquoted_paths.
    s = _QUOTED_PATH.sub(lambda m: _path_sub(m) if " " in m.group(1) else m.group(1), s)
    s = _unquoted_paths(s)
    pattern = _sensitive_re
    if pattern is None:
        return s
    # registered strings everywhere but inside the path tags ("path" may be a folder name the user opened)
    parts = _TAG.split(s)
    tags = _TAG.findall(s)
    red = [pattern.sub(lambda m: f"<redacted#{_digest(m.group(0).lower())}>", p) for p in parts]
    return "".join(x for pair in zip(red, tags + [""]) for x in pair)


class ScrubFilter(logging.Filter):
    """Rewrites each record it passes so that its message, traceback and stack are :func:`scrub`\\ bed."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # noqa: BLE001 - a bad format string: keep what we can
            msg = str(record.msg)
        record.msg, record.args = scrub(msg), None
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = scrub(record.exc_text)
        if record.stack_info:
            record.stack_info = scrub(record.stack_info)
        return True


def scrub_handlers(logger: logging.Logger | None = None) -> None:
    """Put a :class:`ScrubFilter` on every handler of ``logger`` (the root logger by default)."""
    logger = logger or logging.getLogger()
    for h in logger.handlers:
        if not any(isinstance(f, ScrubFilter) for f in h.filters):
            h.addFilter(ScrubFilter())


def log_file() -> Path:
    from misen_app import paths

    return paths.data_dir() / "logs" / "misen.log"


def setup(file: bool = True, level: int = logging.INFO) -> Path | None:
    """Scrub the root handlers and (``file``) add the rotating log file (1 MB x 3) at ``level``.
    Idempotent. Returns the log file's path (None without ``file``)."""
    root = logging.getLogger()
    target = None
    if file:
        target = log_file()
        have = [h for h in root.handlers if isinstance(h, logging.handlers.RotatingFileHandler)
                and Path(getattr(h, "baseFilename", "")) == target.absolute()]
        if not have:
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                h = logging.handlers.RotatingFileHandler(target, maxBytes=1_000_000, backupCount=3,
                                                         encoding="utf-8", delay=True)
                h.setLevel(level)
                h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
                root.addHandler(h)
                if root.level > level or root.level == logging.NOTSET:
                    root.setLevel(level)
            except OSError as exc:
                logging.getLogger(__name__).warning("no log file (%s)", exc.strerror or exc)
                target = None
    scrub_handlers(root)
    return target


def write_crash_report(exc_type, exc, tb, thread: str | None = None) -> Path | None:
    """Write a scrubbed report of an uncaught exception to ``<data folder>/crash/crash-<UTC>-<pid>.txt``
    (atomically); returns its path, or None if it could not be written (never raises)."""
    try:
        from misen_app import __version__ as version
    except ImportError:  # pragma: no cover
        version = "?"
    try:
        from misen_app import paths
        from misen_app.io.atomic import atomic_write_text

        now = _dt.datetime.now(_dt.timezone.utc)
        folder = paths.data_dir() / "crash"
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"crash-{now:%Y%m%dT%H%M%S.%f}-{os.getpid()}.txt"
        text = "".join([
            "MISEN Planner crash report (user paths and patient data are redacted)\n",
            f"when: {now.isoformat(timespec='seconds')}\n",
            f"version: {version}\npython: {sys.version.split()[0]}\nplatform: {sys.platform}\n",
            f"thread: {thread}\n" if thread else "",
            "\n", *traceback.format_exception(exc_type, exc, tb)])
        atomic_write_text(target, scrub(text))
        return target
    except Exception as err:  # noqa: BLE001 - a crash report must never cause another crash
        logging.getLogger(__name__).warning("crash report not written: %s", type(err).__name__)
        return None
