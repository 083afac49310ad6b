"""The Kocher and haematoma proposals carry the identity of the CT they were planned on and refuse to be
used on another (as landmarks, registrations and layers do), and `misen plan kocher|haematoma --json`
name the CT in their ``volume`` block.

Before: a KocherProposal had no CT identity of its own: only the planning panel's captured identity (and
the plan file) said which CT it was made on, and the CLI's JSON named none."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from misen_app.core.volume import Volume
from misen_app.model.identity import VolumeMismatchError, identity_of

_spec = importlib.util.spec_from_file_location("_synth_head_propid", Path(__file__).with_name("test_planning_presets.py"))
synth = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(synth)


@pytest.fixture(scope="module")
def heads():
    vol, lm, _ = synth.build_head(spacing=2.0, yaw_deg=0.0)
    other = Volume(array=vol.array.copy(), voxel_to_lps=vol.voxel_to_lps.copy())
    other.array[2, 3, 4] += 100                # another scan, as far as a result is concerned
    return vol, other, lm


def test_a_kocher_proposal_is_bound_to_its_ct(heads):
    from misen_app.core.planning.plan_file import Plan
    from misen_app.core.planning.presets import propose_kocher

    vol, other, lm = heads
    prop = propose_kocher(vol, lm, side="right")
    assert prop.volume_identity == identity_of(vol)
    prop.check_volume(vol)
    prop.check_volume(identity_of(vol))
    prop.check_volume(Plan.for_volume(vol).volume)
    for target in (other, identity_of(other), Plan.for_volume(other).volume, None):
        with pytest.raises(VolumeMismatchError, match="the Kocher right trajectory was computed on"):
            prop.check_volume(target)
    # a proposal that names no CT cannot be shown to be this CT's: refused too
    with pytest.raises(VolumeMismatchError, match="an unknown volume"):
        dataclasses.replace(prop, volume_identity=None).check_volume(vol)


def test_a_haematoma_proposal_is_bound_to_its_ct(heads):
    from misen_app.core.planning.presets import propose_haematoma

    vol, other, _ = heads
    a = vol.array.copy()
    k, j, i = np.round(np.linalg.inv(vol.voxel_to_lps) @ [-40.0, 20.0, 25.0, 1.0])[:3][::-1].astype(int)
    a[k - 4:k + 5, j - 4:j + 5, i - 4:i + 5] = 65        # a clot at the seed
    bleed = Volume(array=a, voxel_to_lps=vol.voxel_to_lps.copy())
    prop = propose_haematoma(bleed, [-40.0, 20.0, 25.0])
    assert prop.volume_identity == identity_of(bleed)
    prop.check_volume(bleed)
    with pytest.raises(VolumeMismatchError, match="the Haematoma trajectory"):
        prop.check_volume(vol)


def test_plan_kocher_json_names_its_ct(heads, tmp_path, capsys, write_mha):
    from misen_app.cli import main
    from misen_app.cli.planning_cmds import check_result_volume
    from misen_app.core.planning.plan_file import ForeignResultError, volume_identity
    from misen_app.io.loader import load_volume

    vol, other, lm = heads
    a = write_mha(vol, tmp_path / "a.mha")
    lm_file = tmp_path / "lm.json"
    lm_file.write_text(json.dumps({k: list(map(float, v)) for k, v in lm.items()}))
    assert main(["plan", "kocher", str(a), "--landmarks", str(lm_file), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    loaded = load_volume(a)
    assert out["volume"]["sha256"] == volume_identity(loaded)["sha256"]
    check_result_volume(out, "kocher.json", loaded, "Kocher proposal")
    with pytest.raises(ForeignResultError, match="kocher.json was made on another CT"):
        check_result_volume(out, "kocher.json", load_volume(write_mha(other, tmp_path / "b.mha")), "Kocher proposal")
