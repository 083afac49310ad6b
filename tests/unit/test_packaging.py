"""The desktop build's pieces that can be checked without building (the build itself is
``bash packaging/build_app.sh``, minutes, not part of the suite): the entry point's argument rule, the
desktop entry and icons, the screenshot check (a blank picture fails, a window with a CT and a skin
surface passes), the version from the package metadata."""

from __future__ import annotations

import configparser
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
DESKTOP = REPO / "packaging" / "desktop"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, DESKTOP / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_entry_point_opens_the_gui_unless_a_command_is_given():
    entry = _load("misen_entry")
    assert entry._argv([]) == ["gui"]
    assert entry._argv(["--screenshot", "s.png"]) == ["gui", "--screenshot", "s.png"]
    assert entry._argv(["/data/ct_folder"]) == ["gui", "/data/ct_folder"]
    assert entry._argv(["landmarks", "ct", "--json"]) == ["landmarks", "ct", "--json"]
    assert entry._argv(["--version"]) == ["--version"]


def test_desktop_entry_and_icons():
    cp = configparser.ConfigParser(interpolation=None)
    cp.optionxform = str
    cp.read(DESKTOP / "misen-planner.desktop")
    e = cp["Desktop Entry"]
    assert e["Type"] == "Application" and e["Name"] == "MISEN Planner"
    assert e["Exec"].split()[0] == "misen-planner" and e["Icon"] == "misen-planner"
    assert e["X-MISEN-Version"] == "@VERSION@"       # filled in from the package metadata by build_app.sh
    assert (REPO / "resources" / "icons" / "misen-planner.svg").read_text().lstrip().startswith("<?xml")
    from PIL import Image

    assert Image.open(REPO / "resources" / "icons" / "misen-planner.png").size == (256, 256)


def test_version_is_the_package_metadata():
    from importlib.metadata import version

    import misen_app

    assert misen_app.__version__ == version("misen-planner")


def _window(ct: bool, skin: bool) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = np.full((1000, 1600, 3), 37, np.uint8)                  # the dark window
    if ct:
        yy, xx = np.mgrid[0:400, 0:400]
        head = (yy - 200) ** 2 / 180 ** 2 + (xx - 200) ** 2 / 150 ** 2 < 1
        g = np.clip(120 + rng.normal(0, 25, (400, 400)), 0, 255).astype(np.uint8)
        view = np.where(head, g, 0)
        img[50:450, 250:650] = view[..., None]
    if skin:
        img[100:400, 800:1100] = (230, 190, 150)
    return img


@pytest.mark.parametrize("ct,skin,ok", [(True, True, True), (False, False, False), (True, False, False)])
def test_screenshot_check(tmp_path, ct, skin, ok):
    from PIL import Image

    check = _load("check_screenshot")
    shot, summary = tmp_path / "s.png", tmp_path / "s.json"
    Image.fromarray(_window(ct, skin)).save(shot)
    summary.write_text(json.dumps({"loaded": True, "errors": []}))
    assert (check.main(str(shot), str(summary)) == 0) is ok
    summary.write_text(json.dumps({"loaded": False, "errors": ["x.dcm: not a DICOM file"]}))
    assert check.main(str(shot), str(summary)) == 1
