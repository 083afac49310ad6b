"""The landmark sets the user reviewed, kept on disk per CT, so that quitting (or a crash) loses no
validation or correction.

Before, a validated and corrected landmark set lived only in memory: Quit did not mention it, and after a
restart the same CT opened with no landmarks at all (the finder ran again and every check and drag had to
be redone, and a hurried user could validate the finder's uncorrected positions instead). Now every edit is
written (atomically, :mod:`misen_app.io.atomic`) to ``<data folder>/landmarks/<voxel sha256>-<series hash>.json`` with
the volume's identity, and :func:`load` hands a set back only to a volume whose identity matches (the key
is the voxel hash and the series UID is compared too): never to another CT.

File: ``{"format": "misen-landmarks", "version": 1, "volume": VolumeIdentity.to_dict(),
"landmarks": LandmarkSet.to_dict()["landmarks"]}``. No Qt here.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

from misen_app.model.identity import VolumeIdentity
from misen_app.model.landmarks import LandmarkEditError, LandmarkSet

log = logging.getLogger(__name__)
FORMAT = "misen-landmarks"
VERSION = 1


def store_dir() -> Path:
    from misen_app import paths

    d = paths.data_dir() / "landmarks"
    d.mkdir(parents=True, exist_ok=True)
    return d


def path_for(identity: VolumeIdentity) -> Path | None:
    """``<voxel sha256>-<sha256 of the series UID, 12 hex>.json``: two series with the same voxels (a
    de-identified export, a re-send from PACS) keep two sets (before: the voxel hash alone named the file,
    and a finder run on the copy overwrote the original's validated set)."""
    import hashlib

    sha = str(getattr(identity, "sha256", "") or "")
    if not re.fullmatch(r"[0-9a-fA-F]{16,128}", sha):
        return None
    series = hashlib.sha256(str(getattr(identity, "series_uid", "") or "").encode()).hexdigest()[:12]
    return store_dir() / f"{sha.lower()}-{series}.json"


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def save(lmset: LandmarkSet) -> Path | None:
    """Write ``lmset`` for the volume it belongs to (nothing without an identity). Returns the file."""
    ident = getattr(lmset, "volume_identity", None)
    if not isinstance(ident, VolumeIdentity):
        return None
    path = path_for(ident)
    if path is None:
        return None
    from misen_app.io.atomic import atomic_write_text

    doc = {"format": FORMAT, "version": VERSION, "volume": ident.to_dict(), "landmarks": lmset.to_dict()["landmarks"]}
    return atomic_write_text(path, json.dumps(doc, indent=1, default=_plain))


def load(identity: VolumeIdentity | None) -> LandmarkSet | None:
    """The set last saved for the volume ``identity`` (stamped with it), or None: none kept, one kept for
    another volume, or an unreadable file or one of another format version (logged and renamed aside, so
    the next save cannot write over it)."""
    if not isinstance(identity, VolumeIdentity):
        return None
    path = path_for(identity)
    if path is None or not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != VERSION:
            raise LandmarkEditError("not a misen-landmarks file of version 1")
        stored = VolumeIdentity.from_dict(doc.get("volume") or {})
        if not identity.matches(stored):
            log.info("kept landmarks not restored: they belong to another volume")
            return None
        out = LandmarkSet.from_dict(doc)
    except (OSError, ValueError, TypeError, LandmarkEditError) as exc:
        aside = _set_aside(path)   # the next save must not destroy what could not be read (a newer version's)
        log.warning("kept landmarks %s not read (%s); %s", path.name, exc,
                    f"kept as {aside.name}" if aside else "left in place")
        return None
    out.volume_identity = identity
    return out


def _set_aside(path: Path) -> Path | None:
    """Rename an unreadable store file to ``<name>.unreadable-<UTC time>`` (None if that fails)."""
    import datetime

    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    aside = path.with_name(f"{path.name}.unreadable-{stamp}")
    try:
        path.rename(aside)
    except OSError:
        return None
    return aside


def discard(identity: VolumeIdentity | None) -> None:
    path = path_for(identity) if isinstance(identity, VolumeIdentity) else None
    if path is not None:
        try:
            path.unlink()
        except OSError:
            pass
