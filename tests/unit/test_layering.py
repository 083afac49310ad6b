"""The layering contract: algorithms and data models never import Qt or the GUI package."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[2] / "misen_app"
NON_GUI = ["io", "core", "model", "pipelines", "phantoms"]
FORBIDDEN = ("PySide6", "PyQt5", "PyQt6", "qtpy", "pyvistaqt", "misen_app.gui", "shiboken6")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("subpackage", NON_GUI)
def test_no_qt_in_non_gui_layers(subpackage):
    offenders = []
    for path in sorted((PKG / subpackage).rglob("*.py")):
        for name in _imports(path):
            if name.startswith(FORBIDDEN):
                offenders.append(f"{path.relative_to(PKG)} imports {name}")
    assert not offenders, "\n".join(offenders)


def test_layer_check_sees_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from PySide6 import QtWidgets\nimport misen_app.gui.main_window\n")
    found = _imports(bad)
    assert any(n.startswith(FORBIDDEN) for n in found)
