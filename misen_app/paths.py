"""The app's own folders (platformdirs). Nothing is written anywhere else but the user's chosen folders.

``MISEN_DATA_DIR`` overrides the data folder (tests point it at a temporary folder).
"""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

APP_NAME = "misen-planner"


def data_dir() -> Path:
    """The app's data folder (study index, demo-case cache, autosaves); created on demand."""
    override = os.environ.get("MISEN_DATA_DIR")
    path = Path(override) if override else Path(platformdirs.user_data_dir(APP_NAME, appauthor=False))
    path.mkdir(parents=True, exist_ok=True)
    return path


def cache_dir() -> Path:
    """Generated, re-creatable data (demo phantoms). Lives under the data folder."""
    path = data_dir() / "cache"
    path.mkdir(parents=True, exist_ok=True)
    return path


def clear_cache() -> dict:
    """Delete the re-creatable data in :func:`cache_dir` (demo phantoms, thumbnails, ...). Plans,
    autosaves, settings, the study index, received images and the audit log are elsewhere and kept.
    Returns ``{"files": n, "bytes": b}``."""
    import shutil

    path = data_dir() / "cache"
    files = size = 0
    if path.is_dir():
        for p in path.rglob("*"):
            try:
                if p.is_file() and not p.is_symlink():
                    files += 1
                    size += p.stat().st_size
            except OSError:
                pass
        shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True, exist_ok=True)
    return {"files": files, "bytes": size, "path": str(path)}


def resources_dir() -> Path:
    """Files shipped with the app (published tables, icons). In a source tree: ``<repo>/resources``;
    installed: ``misen_app/_resources`` if present."""
    here = Path(__file__).resolve().parent
    installed = here / "_resources"
    if installed.is_dir():
        return installed
    return here.parent / "resources"
