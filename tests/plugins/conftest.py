"""The example plugin (plugins/misen_geometric_landmarks) made discoverable without installing it: a
dist-info with its entry point in a temporary folder put on sys.path (and on PYTHONPATH for commands run
as subprocesses, Dask workers included)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PLUGIN_SRC = REPO / "plugins" / "misen_geometric_landmarks"


def make_site(root: Path) -> Path:
    site = root / "site"
    info = site / "misen_geometric_landmarks-0.1.0.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: misen-geometric-landmarks\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text("[misen_app.plugins]\n"
                                           "geometric_landmarks = misen_geometric_landmarks:manifest\n")
    return site


@pytest.fixture(scope="session")
def plugin_site(tmp_path_factory) -> Path:
    return make_site(tmp_path_factory.mktemp("plugin"))


@pytest.fixture
def geometric_plugin(plugin_site, monkeypatch):
    """The example plugin installed for this test (in-process)."""
    from misen_app import plugins

    monkeypatch.syspath_prepend(str(PLUGIN_SRC))
    monkeypatch.syspath_prepend(str(plugin_site))
    monkeypatch.setattr(plugins, "_errors", {})
    return plugin_site


def plugin_env(site: Path, data_dir: Path) -> dict:
    env = dict(os.environ)
    parts = [str(site), str(PLUGIN_SRC), str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])
    env["PYTHONPATH"] = os.pathsep.join(parts)
    env["MISEN_DATA_DIR"] = str(data_dir)
    return env


def run_misen(site: Path, data_dir: Path, *args: str, timeout: float = 240):
    import subprocess

    return subprocess.run([sys.executable, "-m", "misen_app", *args], capture_output=True, text=True,
                          env=plugin_env(site, data_dir), timeout=timeout)
