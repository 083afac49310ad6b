"""The identity of a CT file or folder, remembered across runs while its files are unchanged.

``misen gate ... --volume CT`` runs once per transition of a procedure, and each run needs the identity of
the open CT (:func:`misen_app.model.identity.identity_of`: the SHA-256 of all voxels and the geometry).
Loading and hashing a 512 x 512 x 300 CT again at every call costs seconds; its identity is the same as
long as its files are. :func:`cached_identity` keeps it in ``<data folder>/cache/identities.json``, keyed
by a SHA-256 over the path, the series asked for and the (relative name, size, modification time in ns)
of every file the loader may read (:func:`_files`: the loader's own folder listing; a single file alone;
a detached header with the files beside it, where its voxels are). A file
added, removed, rewritten or touched changes the key, so the CT is loaded and hashed again. Keys are hashes:
the cache file holds no path, folder or file name (no patient name), only identities (series UID, study UID,
voxel hash, shape; not the description, which for a NIfTI/NRRD/MetaImage file is its file name). The key
also covers the app's version and the key format, so an upgraded loader never serves an older hash.

The standard library does the work (``os.scandir``, ``hashlib``, ``json``); what is written here is only
what the key covers.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Callable

from misen_app.model.identity import VolumeIdentity, identity_of

_FILE = "identities.json"
_MAX_ENTRIES = 256
_KEY_FORMAT = 3  # bumped whenever the key or what the loader hashes changes
_DETACHED = (".mhd", ".nhdr", ".hdr")  # headers whose voxels are in another file beside them
_TOUCH_S = 86400.0  # a hit's "used" time is rewritten at most daily (not a write at every gate call)


def _files(p: Path):
    """(relative name, size, mtime_ns) of every file the loader may read for ``p``, sorted: the loader's
    own listing (:func:`misen_app.io.loader._list_files`, dot-files skipped) of a folder, or of a
    DICOMDIR's folder; a single-file image or a plain DICOM file alone; a detached header (.mhd, .nhdr,
    .hdr) with every file beside it (its data file may have any name)."""
    from misen_app.io.loader import _is_dicomdir, _list_files

    if p.is_dir():
        root, paths = p, _list_files(p)
    elif _is_dicomdir(p):
        root = p.parent
        paths = _list_files(root)
    elif p.name.lower().endswith(_DETACHED):
        root = p.parent
        paths = [e.path for e in os.scandir(root) if e.is_file() and not e.name.startswith(".")]
    else:  # NIfTI, NRRD, MetaImage, or one DICOM file (the loader reads only that file)
        root, paths = p.parent, [str(p)]
    out = []
    for f in paths:
        st = os.stat(f)
        out.append((os.path.relpath(f, root), st.st_size, st.st_mtime_ns))
    return sorted(out)


def identity_key(path, series: str | None = None) -> str | None:
    """The cache key of the CT at ``path`` (``series`` as asked for), or None when it cannot be listed."""
    p = Path(path)
    if not p.exists():
        return None  # the loader says what is wrong with it
    try:
        from misen_app import __version__

        h = hashlib.sha256()
        h.update(f"{_KEY_FORMAT}\0{__version__}\0".encode())
        h.update(f"{p.resolve()}\0{series or ''}\0".encode("utf-8", "surrogateescape"))
        for name, size, mtime in _files(p):
            h.update(f"{name}\0{size}\0{mtime}\n".encode("utf-8", "surrogateescape"))
        return h.hexdigest()
    except OSError:
        return None


def _cache_file() -> Path:
    from misen_app import paths

    return paths.cache_dir() / _FILE


def _read() -> dict:
    try:
        d = json.loads(_cache_file().read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    entries = d.get("entries") if isinstance(d, dict) else None
    return entries if isinstance(entries, dict) else {}


def _write(entries: dict) -> None:
    from misen_app.io.atomic import atomic_write_text

    if len(entries) > _MAX_ENTRIES:  # the least recently used go
        keep = sorted(entries.items(), key=lambda kv: kv[1].get("used", 0), reverse=True)[:_MAX_ENTRIES]
        entries = dict(keep)
    try:
        atomic_write_text(_cache_file(), json.dumps({"version": 1, "entries": entries}, indent=1))
    except OSError:
        pass  # a cache: not writing it only costs the next call a hash


def cached_identity(path, series: str | None, load: Callable[[], object]) -> tuple[VolumeIdentity, bool]:
    """(identity of the CT at ``path``, whether it came from the cache). ``load()`` loads the volume
    (the caller's loader, with its series choice), called only when the files changed or were never seen."""
    key = identity_key(path, series)
    entries = _read() if key else {}
    hit = entries.get(key) if key else None
    if isinstance(hit, dict) and isinstance(hit.get("identity"), dict) and hit["identity"].get("sha256"):
        ident = VolumeIdentity.from_dict(hit["identity"])
        if time.time() - float(hit.get("used", 0)) > _TOUCH_S:  # for the least-recently-used trim only
            hit["used"] = time.time()
            _write(entries)
        return ident, True
    ident = identity_of(load())
    if key:
        entries = _read()  # another process may have written meanwhile
        kept = {k: v for k, v in ident.to_dict().items() if k != "description"}  # a file name may name the patient
        entries[key] = {"identity": kept, "used": time.time()}
        _write(entries)
    return ident, False
