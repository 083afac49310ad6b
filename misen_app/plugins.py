"""Plugin discovery: third-party packages extend MISEN Planner through entry points (napari/npe2 style).

A plugin package declares, in its ``pyproject.toml``::

    [project.entry-points."misen_app.plugins"]
    my_plugin = "my_package.misen:manifest"

``manifest()`` returns a dict with any of these keys (:data:`MANIFEST_KEYS`), each naming
``"module:callable"`` references that are imported only when used:

- ``"commands"``: ``register(sub, bench)`` callables adding ``misen`` sub-commands (same contract as the
  modules in :data:`misen_app.cli.COMMAND_MODULES`);
- ``"panels"``: ``create_panel(window) -> QWidget`` callables docked by the main window like the built-in
  panels in :data:`misen_app.gui.panels.PANEL_MODULES`;
- ``"landmark_detectors"``: ``detect(volume, progress=None, cancel=None) ->
  misen_app.core.landmarks.LandmarkResult`` (the built-in finder's contract), chosen by name with
  ``misen landmarks --detector NAME`` and ``misen batch landmarks --detector NAME`` (:func:`landmark_detector`);
- ``"camera_sources"``: ``factory(spec: str, **kw) -> misen_app.io.cameras.CameraSource``;
- ``"inspection_classifiers"``: ``factory(**kw) -> classifier`` (the visual-inspection contract);
- ``"readers"``: ``read(path, progress=None, cancel=None) -> misen_app.core.volume.Volume`` for formats the
  built-in loader does not read, named by the file suffix they read (``{".mnc": "pkg.io:read_minc"}``);
  ``misen_app.io.loader.load_volume`` uses one for a file with that suffix (:func:`reader_for`).

``commands`` and ``panels`` are lists of references. The named kinds (detectors, camera sources,
classifiers, readers) are a dict ``{name: "module:callable"}``, or a list whose items are then named by
the callable (``"pkg.mod:detect"`` -> ``detect``). :func:`contributions` lists everything with the
plugin's package, version and origin (the About > Plugins dialog, ``misen plugins``).

A broken plugin is logged and reported (:func:`plugin_errors`), never fatal. No Qt here.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Callable

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "misen_app.plugins"
LIST_KINDS = ("commands", "panels")
NAMED_KINDS = ("landmark_detectors", "camera_sources", "inspection_classifiers", "readers")
MANIFEST_KEYS = LIST_KINDS + NAMED_KINDS
BUILTIN_DETECTOR = "builtin"   # misen_app.core.landmarks.localize_landmarks (thesis Chapter 4)


@dataclass(frozen=True)
class PluginManifest:
    """What one plugin contributes; every item a ``"module:callable"`` reference (named kinds: ``(name, ref)``)."""

    name: str
    commands: tuple[str, ...] = field(default_factory=tuple)
    panels: tuple[str, ...] = field(default_factory=tuple)
    landmark_detectors: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    camera_sources: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    inspection_classifiers: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    readers: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    package: str = ""      # the distribution that installed it ("" when unknown)
    version: str = ""
    origin: str = ""       # the entry point ("my_package.misen:manifest") and where the package lives


def _check_ref(kind: str, ref: str) -> str:
    ref = str(ref)
    if ":" not in ref:
        raise ValueError(f"{kind} entries must be 'module:callable', got {ref!r}")
    return ref


def _named(kind: str, raw) -> tuple[tuple[str, str], ...]:
    if isinstance(raw, dict):
        pairs = [(str(k), _check_ref(kind, v)) for k, v in raw.items()]
    else:
        pairs = [(_check_ref(kind, r).rpartition(":")[2].rsplit(".", 1)[-1], str(r)) for r in raw]
    return tuple(pairs)


def _origin(ep) -> tuple[str, str, str]:
    """(package, version, origin) of an entry point; blanks for test doubles without a distribution."""
    dist = getattr(ep, "dist", None)
    package = version = where = ""
    if dist is not None:
        try:
            package = dist.metadata["Name"] or ""
            version = dist.version or ""
            where = str(dist.locate_file(""))
            direct = dist.read_text("direct_url.json")   # pip: where an editable / local install came from
            if direct:
                import json

                info = json.loads(direct)
                if info.get("url"):
                    editable = info.get("dir_info", {}).get("editable")
                    where = info["url"].removeprefix("file://") + (" (editable)" if editable else "")
        except Exception:  # noqa: BLE001 - metadata of a broken install: still list the plugin
            pass
    value = getattr(ep, "value", "")
    origin = " in ".join(x for x in (value, where) if x)
    return package, version, origin


_errors: dict[str, str] = {}


def plugin_errors() -> dict[str, str]:
    """Plugins (or their items) that failed to load: ``{name: reason}``."""
    return dict(_errors)


def _entry_points():
    return metadata.entry_points(group=ENTRY_POINT_GROUP)


def discover() -> list[PluginManifest]:
    """Load every installed plugin's manifest (not the items it names)."""
    manifests = []
    for ep in sorted(_entry_points(), key=lambda e: e.name):
        try:
            raw = ep.load()
            data = raw() if callable(raw) else raw
            if not isinstance(data, dict):
                raise TypeError(f"manifest must be a dict, got {type(data).__name__}")
            unknown = set(data) - set(MANIFEST_KEYS)
            if unknown:
                log.warning("plugin %s: unknown manifest keys %s ignored", ep.name, sorted(unknown))
            items: dict[str, Any] = {}
            for key in LIST_KINDS:
                refs = tuple(str(r) for r in data.get(key, ()))
                bad = [r for r in refs if ":" not in r]
                if bad:
                    raise ValueError(f"{key} entries must be 'module:callable', got {bad}")
                items[key] = refs
            for key in NAMED_KINDS:
                items[key] = _named(key, data.get(key, ()))
            package, version, origin = _origin(ep)
            manifests.append(PluginManifest(name=ep.name, package=package, version=version, origin=origin,
                                            **items))
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop the app
            if ep.name not in _errors:  # once, not at every discovery
                log.warning("plugin %s failed to load: %s", ep.name, exc)
            _errors[ep.name] = f"{type(exc).__name__}: {exc}"
    return manifests


def resolve(reference: str) -> Callable[..., Any]:
    """Import ``"package.module:callable"`` and return the callable."""
    module_name, _, attr = reference.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    if not callable(obj):
        raise TypeError(f"{reference} is not callable")
    return obj


def items(kind: str) -> list[tuple[str, str]]:
    """``[(plugin_name, "module:callable"), ...]`` for ``kind`` in :data:`MANIFEST_KEYS`."""
    if kind not in MANIFEST_KEYS:
        raise ValueError(f"unknown plugin item kind {kind!r}")
    if kind in NAMED_KINDS:
        return [(m.name, ref) for m in discover() for _n, ref in getattr(m, kind)]
    return [(m.name, ref) for m in discover() for ref in getattr(m, kind)]


def named_items(kind: str) -> dict[str, tuple[str, str]]:
    """``{item_name: (plugin_name, "module:callable")}`` for a named kind (:data:`NAMED_KINDS`). Two plugins
    giving the same name: the first (by plugin name) wins and the clash is reported in :func:`plugin_errors`."""
    if kind not in NAMED_KINDS:
        raise ValueError(f"{kind!r} is not a named plugin kind {NAMED_KINDS}")
    out: dict[str, tuple[str, str]] = {}
    for m in discover():
        for name, ref in getattr(m, kind):
            if name in out:
                _errors[f"{m.name}:{name}"] = f"{kind} name {name!r} already given by plugin {out[name][0]!r}"
                continue
            out[name] = (m.name, ref)
    return out


def contributions() -> list[dict[str, Any]]:
    """Every installed plugin with what it contributes, for About > Plugins and ``misen plugins``:
    ``[{"plugin", "package", "version", "origin", "status", "error", "items": [{"kind", "name", "ref"}]}]``;
    a plugin that failed to load is listed with status ``"error"`` and the reason."""
    rows = []
    manifests = discover()
    errors = plugin_errors()
    for m in manifests:
        entries = [{"kind": k, "name": r.partition(":")[0].rsplit(".", 1)[-1], "ref": r}
                   for k in LIST_KINDS for r in getattr(m, k)]
        entries += [{"kind": k, "name": n, "ref": r} for k in NAMED_KINDS for n, r in getattr(m, k)]
        item_errors = {k: v for k, v in errors.items() if k.startswith(f"{m.name}:")}
        rows.append({"plugin": m.name, "package": m.package, "version": m.version, "origin": m.origin,
                     "status": "error" if item_errors else "ok",
                     "error": "; ".join(f"{k.partition(':')[2]}: {v}" for k, v in item_errors.items()),
                     "items": entries})
    loaded = {m.name for m in manifests}
    for name, reason in errors.items():
        if ":" not in name and name not in loaded:
            ep = next((e for e in _entry_points() if e.name == name), None)
            package, version, origin = _origin(ep) if ep is not None else ("", "", "")
            rows.append({"plugin": name, "package": package, "version": version, "origin": origin,
                         "status": "error", "error": reason, "items": []})
    return rows


def get(kind: str, name: str) -> Callable[..., Any]:
    """The callable a plugin gives as ``name`` in the named ``kind`` (e.g. a camera source factory or an
    inspection classifier). Raises ``ValueError`` naming what there is when ``name`` is unknown."""
    found = named_items(kind)
    if name not in found:
        raise ValueError(f"no {kind.replace('_', ' ')[:-1]} {name!r} in the installed plugins"
                         f" (there are: {', '.join(sorted(found)) or 'none'})")
    plugin, ref = found[name]
    try:
        return resolve(ref)
    except Exception as exc:  # noqa: BLE001
        _errors[f"{plugin}:{ref}"] = f"{type(exc).__name__}: {exc}"
        raise ValueError(f"{kind} {name!r} of plugin {plugin!r} ({ref}) cannot be loaded: "
                         f"{type(exc).__name__}: {exc}") from exc


def reader_for(path) -> Callable[..., Any] | None:
    """A plugin reader for ``path``'s suffix (the longest matching, e.g. ``.nii.mnc`` before ``.mnc``), or
    None. Never raises: a plugin that cannot be listed or imported is recorded in :func:`plugin_errors`."""
    name = str(path).lower()
    try:
        found = named_items("readers")
    except Exception as exc:  # noqa: BLE001
        _errors["readers"] = f"{type(exc).__name__}: {exc}"
        return None
    for suffix in sorted((s for s in found if s.startswith(".")), key=len, reverse=True):
        if name.endswith(suffix.lower()):
            try:
                return get("readers", suffix)
            except ValueError as exc:
                log.warning("%s", exc)
                return None
    return None


def detector_names() -> list[str]:
    """Landmark detectors to choose from: the built-in finder first, then the plugins' ones."""
    return [BUILTIN_DETECTOR, *sorted(n for n in named_items("landmark_detectors") if n != BUILTIN_DETECTOR)]


def landmark_detector(name: str | None = None) -> Callable[..., Any]:
    """The detector called ``name`` (default/``"builtin"``: the thesis's curvature finder), as
    ``detect(volume, progress=None, cancel=None) -> LandmarkResult``. Raises ``ValueError`` naming the
    detectors there are when ``name`` is unknown, or why a plugin's detector could not be imported."""
    if not name or name == BUILTIN_DETECTOR:
        from misen_app.core.landmarks import localize_landmarks

        def builtin(volume, progress=None, cancel=None):
            return localize_landmarks(volume, progress=progress, cancel=cancel, keep_mesh=False)

        builtin.detector_name = BUILTIN_DETECTOR  # type: ignore[attr-defined]
        return builtin
    found = named_items("landmark_detectors")
    if name not in found:
        raise ValueError(f"unknown landmark detector {name!r}; installed: {', '.join(detector_names())}")
    plugin, ref = found[name]
    try:
        fn = resolve(ref)
    except Exception as exc:  # noqa: BLE001 - a clear message naming the plugin, not a traceback
        _errors[f"{plugin}:{ref}"] = f"{type(exc).__name__}: {exc}"
        raise ValueError(f"landmark detector {name!r} of plugin {plugin!r} ({ref}) cannot be loaded: "
                         f"{type(exc).__name__}: {exc}") from exc
    return fn


def register_commands(sub, bench) -> None:
    """Let each plugin's ``commands`` add sub-commands; failures are recorded, not raised."""
    for name, ref in items("commands"):
        try:
            resolve(ref)(sub, bench)
        except Exception as exc:  # noqa: BLE001
            log.warning("plugin %s: command %s failed: %s", name, ref, exc)
            _errors[f"{name}:{ref}"] = f"{type(exc).__name__}: {exc}"
