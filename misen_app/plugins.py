"""Plugin discovery: third-party packages extend MISEN Planner through entry points (napari/npe2 style).

A plugin package declares, in its ``pyproject.toml``::

    [project.entry-points."misen_app.plugins"]
    my_plugin = "my_package.misen:manifest"

``manifest()`` returns a dict with any of these keys, each a list of ``"module:callable"`` strings that
are imported only when used:

- ``"commands"``: ``register(sub, bench)`` callables adding ``misen`` sub-commands (same contract as the
  modules in :data:`misen_app.cli.COMMAND_MODULES`);
- ``"panels"``: ``create_panel(window) -> QWidget`` callables docked by the main window like the built-in
  panels in :data:`misen_app.gui.panels.PANEL_MODULES`.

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
MANIFEST_KEYS = ("commands", "panels")


@dataclass(frozen=True)
class PluginManifest:
    """What one plugin contributes; every item a ``"module:callable"`` reference."""

    name: str
    commands: tuple[str, ...] = field(default_factory=tuple)
    panels: tuple[str, ...] = field(default_factory=tuple)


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
            items = {}
            for key in MANIFEST_KEYS:
                refs = tuple(str(r) for r in data.get(key, ()))
                bad = [r for r in refs if ":" not in r]
                if bad:
                    raise ValueError(f"{key} entries must be 'module:callable', got {bad}")
                items[key] = refs
            manifests.append(PluginManifest(name=ep.name, **items))
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop the app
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
    return [(m.name, ref) for m in discover() for ref in getattr(m, kind)]


def register_commands(sub, bench) -> None:
    """Let each plugin's ``commands`` add sub-commands; failures are recorded, not raised."""
    for name, ref in items("commands"):
        try:
            resolve(ref)(sub, bench)
        except Exception as exc:  # noqa: BLE001
            log.warning("plugin %s: command %s failed: %s", name, ref, exc)
            _errors[f"{name}:{ref}"] = f"{type(exc).__name__}: {exc}"
