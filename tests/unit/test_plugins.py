"""Entry-point plugins: commands and panels named by a manifest, loaded lazily; broken plugins reported."""

from __future__ import annotations

import sys
import types

import pytest

from misen_app import plugins


class _EP:
    def __init__(self, name, obj):
        self.name = name
        self._obj = obj

    def load(self):
        if isinstance(self._obj, Exception):
            raise self._obj
        return self._obj


@pytest.fixture
def fake_plugin(monkeypatch):
    mod = types.ModuleType("misen_test_plugin")
    calls = []

    def register(sub, bench):
        p = sub.add_parser("hello-plugin", help="a plugin command")
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=lambda args: (calls.append("ran"), 0)[1])

    mod.register = register
    mod.create_panel = lambda window: ("panel for", window)
    monkeypatch.setitem(sys.modules, "misen_test_plugin", mod)
    eps = [
        _EP("good", lambda: {"commands": ["misen_test_plugin:register"],
                             "panels": ["misen_test_plugin:create_panel"]}),
        _EP("broken", ImportError("no module named nowhere")),
        _EP("bad_ref", {"commands": ["no_colon_here"]}),
    ]
    monkeypatch.setattr(plugins, "_entry_points", lambda: eps)
    monkeypatch.setattr(plugins, "_errors", {})
    return calls


def test_discover_reads_manifests_and_reports_broken_ones(fake_plugin):
    found = plugins.discover()
    assert [m.name for m in found] == ["good"]
    assert found[0].commands == ("misen_test_plugin:register",)
    errs = plugins.plugin_errors()
    assert "broken" in errs and "ImportError" in errs["broken"]
    assert "bad_ref" in errs and "module:callable" in errs["bad_ref"]


def test_plugin_command_runs_through_the_cli(fake_plugin):
    from misen_app.cli import main

    assert main(["hello-plugin"]) == 0
    assert fake_plugin == ["ran"]


def test_plugin_panel_reference_resolves(fake_plugin):
    [(name, ref)] = plugins.items("panels")
    assert name == "good"
    assert plugins.resolve(ref)("W") == ("panel for", "W")
    with pytest.raises(ValueError):
        plugins.items("nonsense")


def test_named_kinds_readers_and_clashes(monkeypatch, tmp_path):
    """Named kinds: dict or list manifests; a plugin reader is used by load_volume for its suffix; two
    plugins giving one name: the first wins and the clash is reported."""
    import numpy as np

    from misen_app.core.volume import Volume
    from misen_app.io.loader import load_volume

    mod = types.ModuleType("misen_reader_plugin")
    mod.read_foo = lambda path, progress=None, cancel=None: Volume.from_spacing(np.full((4, 5, 6), 7.0, np.float32))
    mod.make_cam = lambda spec, **kw: ("camera", spec)
    monkeypatch.setitem(sys.modules, "misen_reader_plugin", mod)
    eps = [_EP("a_readers", {"readers": {".foo": "misen_reader_plugin:read_foo"},
                             "camera_sources": ["misen_reader_plugin:make_cam"]}),
           _EP("b_clash", {"camera_sources": {"make_cam": "misen_reader_plugin:nothing"}})]
    monkeypatch.setattr(plugins, "_entry_points", lambda: eps)
    monkeypatch.setattr(plugins, "_errors", {})
    assert plugins.get("camera_sources", "make_cam")("usb:0") == ("camera", "usb:0")
    assert "b_clash:make_cam" in plugins.plugin_errors()
    with pytest.raises(ValueError, match="no camera source 'x'"):
        plugins.get("camera_sources", "x")
    f = tmp_path / "scan.FOO"
    f.write_bytes(b"anything")
    vol = load_volume(f)
    assert vol.shape == (4, 5, 6) and float(vol.array.max()) == 7.0
    assert plugins.reader_for(tmp_path / "scan.bar") is None
    rows = {r["plugin"]: r for r in plugins.contributions()}
    assert rows["a_readers"]["status"] == "ok" and rows["b_clash"]["status"] == "error"
    assert {"kind": "readers", "name": ".foo", "ref": "misen_reader_plugin:read_foo"} in rows["a_readers"]["items"]
