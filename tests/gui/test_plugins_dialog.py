"""Help > About plugins: installed plugins with version, origin and contributions; a broken plugin is
listed in red with its reason and the app goes on."""

from __future__ import annotations

import sys
import types

import pytest

from misen_app import plugins


class _Dist:
    version = "2.3.4"
    metadata = {"Name": "misen-demo-plugin"}

    def locate_file(self, _):
        return "/opt/site-packages"


class _EP:
    def __init__(self, name, obj, value):
        self.name, self._obj, self.value, self.dist = name, obj, value, _Dist()

    def load(self):
        if isinstance(self._obj, Exception):
            raise self._obj
        return self._obj


@pytest.fixture
def two_plugins(monkeypatch):
    mod = types.ModuleType("misen_demo_plugin")
    mod.detect = lambda volume, progress=None, cancel=None: None
    monkeypatch.setitem(sys.modules, "misen_demo_plugin", mod)
    eps = [_EP("demo", {"landmark_detectors": {"fast": "misen_demo_plugin:detect"},
                        "readers": ["misen_demo_plugin:read_foo"]}, "misen_demo_plugin:manifest"),
           _EP("broken", ImportError("No module named 'numpyy'"), "broken_pkg:manifest")]
    monkeypatch.setattr(plugins, "_entry_points", lambda: eps)
    monkeypatch.setattr(plugins, "_errors", {})


def test_about_plugins_lists_versions_origins_and_broken_ones(qtbot, shared_window, two_plugins):
    window = shared_window
    from misen_app.gui.plugins_dialog import PluginsDialog

    help_menu = window._menu("&Help")
    [action] = [a for a in help_menu.actions() if a.text() == "About plugins…"]
    action.trigger()
    dlg = window.findChild(PluginsDialog)
    assert dlg is not None and dlg.isVisible()
    rows = dlg.rows()
    demo = next(r for r in rows if r[0] == "demo")
    assert demo[1:4] == ["plugin", "2.3.4", "misen-demo-plugin"] and demo[5] == "OK"
    assert "misen_demo_plugin:manifest" in demo[4] and "/opt/site-packages" in demo[4]
    assert ["fast", "landmark detectors", "", "", "misen_demo_plugin:detect", ""] in rows
    assert ["read_foo", "readers", "", "", "misen_demo_plugin:read_foo", ""] in rows
    broken = next(r for r in rows if r[0] == "broken")
    assert broken[5] == "BROKEN"
    assert any("numpyy" in r[0] for r in rows)
    assert "1 broken" in dlg.summary.text() and "builtin, fast" in dlg.summary.text()
    dlg.close()
    assert window.isVisible()   # the broken plugin did not take the app down
