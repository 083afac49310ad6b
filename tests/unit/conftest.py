"""Shared unit-test fixtures."""

from __future__ import annotations

import csv
import json
import os
import time

import pytest


@pytest.fixture(scope="module")
def eyed_head_phantom():
    """A small varied head phantom with eyeballs (the analytic synthetic head has none, so no globe search
    would run): 1 mm voxels, 200 x 200, open eyes, a modest pose, asymmetry on."""
    head = pytest.importorskip("misen_app.phantoms.head")
    p = head.HeadPhantomParams(seed=21, spacing_mm=1.0, rows=200, columns=200, noise_hu=10.0, eyes="open",
                               yaw_deg=12.0, pitch_deg=-8.0, roll_deg=5.0, scan_range=(-20.0, 55.0), varied=True,
                               asymmetry_mm=2.0, vessels=False)
    return head.generate_head_phantom(p)


def _write_mha(vol, path):
    """A volume as a MetaImage file (SimpleITK), its geometry with it: the CT a CLI test opens."""
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(vol.array)
    img.SetSpacing(tuple(float(s) for s in vol.spacing))
    img.SetOrigin(tuple(float(v) for v in vol.origin_lps))
    img.SetDirection(tuple(float(v) for v in vol.direction.ravel()))
    sitk.WriteImage(img, str(path))
    return path


@pytest.fixture(scope="session")
def write_mha():
    """``write_mha(volume, path) -> path``: the volume as a MetaImage file for the CLI to open."""
    return _write_mha


@pytest.fixture
def misen_json(capsys):
    """``misen_json(*argv) -> (exit code, the JSON printed)`` of ``misen ARGV --json``."""
    from misen_app.cli import main

    def run(*argv):
        rc = main([*map(str, argv), "--json"])
        return rc, json.loads(capsys.readouterr().out)

    return run


@pytest.fixture
def touch_now():
    """``touch_now(path)``: the file's modification time set just after now. ``os.utime(path)`` takes the
    kernel's coarse clock, a few ms behind ``time.time()``: a file "taken" right after a gate's 'finish'
    could seem older than it on a fast machine (a test that failed now and then)."""
    def touch(path):
        t = time.time() + 0.05
        os.utime(path, (t, t))

    return touch


@pytest.fixture(scope="session")
def incisions_seed7(tmp_path_factory):
    """Two generated incisions of seed 7 (``write_dataset("incision", d, 2, seed=7)``): ``(folder, rows)``,
    the first complete, the second not, each with its before image and the two directional-light images."""
    from misen_app.phantoms.surgical_images import write_dataset

    d = tmp_path_factory.mktemp("incisions7")
    rows = list(csv.DictReader(open(write_dataset("incision", d, 2, seed=7), encoding="utf-8")))
    assert [r["complete"] for r in rows] == ["1", "0"] and rows[0]["lit_top"] and rows[0]["lit_bottom"]
    return d, rows
