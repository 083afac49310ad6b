"""The identity of a volume, which every result (landmarks, registration, trajectory, overlay) carries.

A result computed on one CT must never be shown on, or saved with, another: a job that finishes after the
user opened a different series would otherwise draw its landmarks (or plan its trajectory) on the wrong
images. :class:`VolumeIdentity` is what a result remembers about the volume it was computed on: the series
UID (when the volume came from DICOM) and the SHA-256 over voxels and geometry that plan files already
store (:meth:`misen_app.core.volume.Volume.content_sha256`). Two identities match when their hashes are
equal and, where both have one, their series UIDs too.

Hashing a 512 x 512 x 300 CT takes about a second, so :func:`identity_of` caches the identity on the
volume object (keyed by the array object, so replacing ``volume.array`` recomputes it). Nothing here
imports Qt.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

_UID_KEYS = ("series_instance_uid", "series_uid", "SeriesInstanceUID")
_STUDY_KEYS = ("study_instance_uid", "study_uid", "StudyInstanceUID")
_CACHE_ATTR = "_misen_identity_cache"


class VolumeMismatchError(ValueError):
    """A result was made on another volume than the one it is being attached to."""

    def __init__(self, what: str, result_identity: "VolumeIdentity | None", volume_identity: "VolumeIdentity | None"):
        self.what = what
        self.result_identity = result_identity
        self.volume_identity = volume_identity
        got = result_identity.describe() if result_identity is not None else "an unknown volume"
        have = volume_identity.describe() if volume_identity is not None else "no volume"
        super().__init__(f"{what} was computed on {got}, not on the open volume ({have}): not applied")


@dataclass(frozen=True)
class VolumeIdentity:
    """Series UID (or None), study UID (or None), SHA-256 of voxels + geometry, shape and description."""

    series_uid: str | None
    sha256: str
    study_uid: str | None = None
    shape: tuple[int, ...] = ()
    description: str = ""

    def matches(self, other: "VolumeIdentity | None") -> bool:
        if other is None:
            return False
        if self.series_uid and other.series_uid and self.series_uid != other.series_uid:
            return False
        return self.sha256 == other.sha256

    def matches_plan_volume(self, stored: dict | None) -> bool:
        """Does a plan file's ``volume`` block (``series_uid``, ``sha256``) describe this volume?"""
        stored = stored or {}
        uid, sha = stored.get("series_uid"), stored.get("sha256")
        if uid and self.series_uid and uid != self.series_uid:
            return False
        return not sha or sha == self.sha256

    def describe(self) -> str:
        name = f"'{self.description}' " if self.description else ""
        uid = f"series …{self.series_uid[-12:]}" if self.series_uid else "no series UID"
        return f"{name}({uid}, voxel hash {self.sha256[:10]})"

    def to_dict(self) -> dict[str, Any]:
        return {"series_uid": self.series_uid, "study_uid": self.study_uid, "sha256": self.sha256,
                "shape": list(self.shape), "description": self.description}

    @classmethod
    def from_dict(cls, d: dict) -> "VolumeIdentity":
        return cls(d.get("series_uid"), str(d.get("sha256", "")), d.get("study_uid"),
                   tuple(d.get("shape") or ()), str(d.get("description") or ""))


def identity_of(volume) -> VolumeIdentity:
    """The identity of ``volume`` (cached on the object; recomputed if ``volume.array`` was replaced)."""
    cached = getattr(volume, _CACHE_ATTR, None)
    if cached is not None and cached[0] is volume.array:
        return cached[1]
    md = volume.metadata or {}
    uid = next((str(md[k]) for k in _UID_KEYS if md.get(k)), None)
    study = next((str(md[k]) for k in _STUDY_KEYS if md.get(k)), None)
    desc = str(md.get("series_description") or md.get("description") or "")
    sha = volume.identity_sha256() if hasattr(volume, "identity_sha256") else volume.content_sha256()
    ident = VolumeIdentity(uid, sha, study, tuple(volume.shape), desc)
    try:
        object.__setattr__(volume, _CACHE_ATTR, (volume.array, ident))
    except AttributeError:  # a volume type with slots: no cache
        pass
    return ident


def identity_attr(result) -> VolumeIdentity | None:
    """The ``volume_identity`` a result carries (None when it carries none)."""
    ident = getattr(result, "volume_identity", None)
    return ident if isinstance(ident, VolumeIdentity) else None


def check_result(result, target, what: str = "the result") -> None:
    """Refuse ``result`` (:class:`VolumeMismatchError`) unless the ``volume_identity`` it carries names
    ``target``: a volume, a :class:`VolumeIdentity` or a plan's ``volume`` block. A result that carries
    no identity is refused too: it cannot be shown to belong to this CT."""
    ident = identity_attr(result)
    if isinstance(target, VolumeIdentity) or target is None:
        have = target
        ok = ident is not None and ident.matches(have)
    elif isinstance(target, dict):
        have = VolumeIdentity.from_dict(target)
        ok = ident is not None and bool(target.get("sha256")) and ident.matches_plan_volume(target)
    else:
        have = identity_of(target)
        ok = ident is not None and ident.matches(have)
    if not ok:
        raise VolumeMismatchError(what, ident, have)


def stamp(result, identity: VolumeIdentity | None):
    """Give ``result`` a ``volume_identity`` attribute (returns it); objects that refuse attributes are
    returned unchanged."""
    if result is not None and identity is not None:
        try:
            result.volume_identity = identity
        except (AttributeError, TypeError):
            pass
    return result


class KeptByVolume:
    """Session memory of results by the volume they belong to (the SHA-256 of its identity), so that a
    user who opens another series and comes back finds the landmarks, validations, registration and plan
    of this CT as they left them instead of having to redo them. Holds the last ``size`` volumes (results
    are small; nothing of the image itself is kept). Never hands a result to another volume: the key is
    the voxel hash."""

    def __init__(self, size: int = 8) -> None:
        from collections import OrderedDict

        self.size = int(size)
        self._items: "OrderedDict[str, Any]" = OrderedDict()

    @staticmethod
    def _key(identity) -> str | None:
        if identity is None:
            return None
        if isinstance(identity, VolumeIdentity):
            return identity.sha256 or None
        if isinstance(identity, dict):
            return str(identity.get("sha256") or "") or None
        return str(identity) or None

    def keep(self, identity, value) -> None:
        """Remember ``value`` for the volume ``identity`` (a VolumeIdentity, a plan's volume dict or a hash)."""
        key = self._key(identity)
        if key is None or value is None:
            return
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)

    def take(self, identity) -> Any:
        """The value kept for ``identity`` (removed from the memory), or None."""
        key = self._key(identity)
        return None if key is None else self._items.pop(key, None)

    def __len__(self) -> int:
        return len(self._items)
