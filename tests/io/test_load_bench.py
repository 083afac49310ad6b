"""The load benchmark runs end to end on a tiny series (no timing asserted: it is a benchmark)."""

from __future__ import annotations

import pytest

from misen_app.cli import main


def test_bench_load_tiny(capsys, tmp_path):
    assert main(["bench", "load", "--slices", "3", "--size", "16", "--repeat", "1", "--workdir", str(tmp_path),
                 "--json"]) == 0
    import json

    d = json.loads(capsys.readouterr().out)
    assert d["max_abs_difference_hu"] == 0.0  # both readers give the same HU
    assert d["readers"]["misen"]["shape"] == d["readers"]["simpleitk"]["shape"] == [3, 16, 16]
    assert d["time_ratio_misen_over_simpleitk"] > 0 and d["misen_peak_over_volume"] >= 0
    assert list(tmp_path.iterdir()) == []  # the temporary series is removed


def test_bench_rejects_bad_sizes():
    from misen_app.pipelines.load_bench import run_load_bench

    with pytest.raises(ValueError):
        run_load_bench(n_slices=1)
