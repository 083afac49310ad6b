"""Shared fixtures. Tests that read ``../shared`` skip cleanly without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: ``../shared`` next to the clone; MISEN_SHARED_DIR points elsewhere (e.g. from a git worktree).
SHARED = Path(os.environ.get("MISEN_SHARED_DIR") or REPO.parent / "shared")


@pytest.fixture(scope="session", autouse=True)
def _isolated_data_dir(tmp_path_factory):
    """Point the app's data folder at a temporary folder unless the runner already chose one."""
    if "MISEN_DATA_DIR" not in os.environ:
        os.environ["MISEN_DATA_DIR"] = str(tmp_path_factory.mktemp("misen-data"))
    yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` or skip."""
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip("../shared/data is not present (a user's clone has no shared folder)")
    return path


@pytest.fixture(scope="session")
def thesis_text() -> str:
    """The thesis text from ``../shared/seed`` or skip."""
    seed = SHARED / "seed"
    files = sorted(seed.glob("*.txt")) if seed.is_dir() else []
    if not files:
        pytest.skip("../shared/seed is not present")
    return files[0].read_text(encoding="utf-8", errors="replace")


@pytest.fixture(autouse=True)
def _own_landmark_store(tmp_path_factory, monkeypatch):
    """Each test keeps its reviewed landmarks in a folder of its own (``misen_app.model.landmark_store``):
    the synthetic heads have the same voxels in every test, and a set validated in one test must not be
    restored into the next one's window. A test of the store across restarts reuses one folder itself."""
    from misen_app.model import landmark_store

    folder = tmp_path_factory.mktemp("landmark-store")
    monkeypatch.setattr(landmark_store, "store_dir", lambda: folder)
