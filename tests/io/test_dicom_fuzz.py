"""Fuzzing the DICOM loader (issue 14 "Bad input", issue 15): mutated valid files are loaded or rejected
with the file named; never a traceback, a hang or an HU value that differs from pydicom's. The long run
(>= 10,000 files) is ``misen bench fuzz-dicom``; here a few thousand, seeded, plus hypothesis-chosen ones."""

from __future__ import annotations

import numpy as np
import pydicom
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from misen_app.pipelines import dicom_fuzz as fz


def test_fuzz_run_has_no_failures(tmp_path):
    res = fz.run_fuzz(n=2000, seed=20261217, workdir=tmp_path)
    d = res.to_dict()
    assert d["files_tried"] == 2000
    assert d["crashes"] == 0, d["crash_examples"]
    assert d["unnamed_rejections"] == 0, d["unnamed_examples"]
    assert d["mismatches_with_pydicom"] == 0, d["mismatch_examples"]
    # Every class ran and most mutants are rejected (the run is not vacuous).
    assert set(d["by_class"]) == set(fz.MUTATIONS)
    assert d["rejected"] > d["files_tried"] / 2 and d["loaded"] > 50
    assert d["slowest_file_s"] < 5.0  # a hang guard, not a benchmark


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    out = []
    for p in fz.write_seeds(tmp_path_factory.mktemp("seeds")):
        implicit = str(pydicom.dcmread(p, stop_before_pixels=True).file_meta.TransferSyntaxUID) == "1.2.840.10008.1.2"
        out.append((p.name, p.read_bytes(), implicit))
    return out


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 10_000), cls=st.sampled_from(sorted(fz.MUTATIONS)), rseed=st.integers(0, 2**32 - 1))
def test_each_mutation_class_loaded_or_named(seeds, tmp_path_factory, which, cls, rseed):
    name, data, implicit = seeds[which % len(seeds)]
    mutant, applied = fz.mutate(data, implicit, np.random.default_rng(rseed), classes=[cls])
    path = tmp_path_factory.mktemp("m") / f"mutant_{name}"
    path.write_bytes(mutant)
    outcome, detail = fz.check_one(path)
    assert outcome in ("loaded", "rejected"), (applied, detail)


def test_seeds_load_and_match_pydicom(tmp_path):
    for p in fz.write_seeds(tmp_path):
        outcome, detail = fz.check_one(p)
        assert outcome == "loaded", (p.name, detail)


def test_check_one_detects_a_wrong_reader(tmp_path, monkeypatch):
    """The comparison with pydicom can fail: a reader that drops the intercept is caught."""
    from misen_app.io import loader

    p = fz.write_seeds(tmp_path)[0]
    orig = loader._rescale_into

    def wrong(raw, s, out):
        orig(raw, s, out)
        out -= np.asarray(s.intercept, dtype=out.dtype)

    monkeypatch.setattr(loader, "_rescale_into", wrong)
    monkeypatch.setattr(loader, "_read_raw_into", lambda s, out: False)  # force the decode path
    outcome, detail = fz.check_one(p)
    assert outcome == "mismatch" and "against pydicom" in detail
