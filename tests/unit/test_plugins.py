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
