"""Point CSV files (issue 15 item 9): parsed by header names with a detected separator, every number
validated; ambiguous files refused with the file and line named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from misen_app.io.points_csv import PointFileError, read_points_csv


def _write(tmp_path, text, name="p.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_semicolons_with_decimal_commas(tmp_path):
    # Was read as x=71, y=186, z=179 (semicolons turned into commas).
    p = _write(tmp_path, "id;x;y;z\n1;71,186;179,116;33,125\n2;-10,5;0;4\n3;1;2;3\n")
    pts = read_points_csv(p)
    np.testing.assert_allclose(pts["1"], [71.186, 179.116, 33.125])
    np.testing.assert_allclose(pts["2"], [-10.5, 0, 4])


def test_ambiguous_line_refused(tmp_path):
    p = _write(tmp_path, "71,186;179,116;33,125\n")
    with pytest.raises(PointFileError, match="p.csv"):
        read_points_csv(p)


def test_columns_by_header_name(tmp_path):
    p = _write(tmp_path, "id,z,y,x\nA,3,2,1\nB,30,20,10\n")  # the header was ignored before
    pts = read_points_csv(p)
    np.testing.assert_allclose(pts["A"], [1, 2, 3])
    np.testing.assert_allclose(pts["B"], [10, 20, 30])
    p = _write(tmp_path, "X (mm)\tY (mm)\tZ (mm)\tlabel\n1\t2\t3\tnasion\n", "t.csv")
    assert list(read_points_csv(p)) == ["nasion"]


def test_non_numeric_first_row_is_an_error_not_a_header(tmp_path):
    p = _write(tmp_path, "1,abc,2,3\n2,4,5,6\n3,7,8,9\n")  # dropped silently as a header before
    with pytest.raises(PointFileError, match=r"p\.csv"):
        read_points_csv(p)


@pytest.mark.parametrize("text,match", [("id,x,y,z\n1,0,0,nan\n", "not finite"),
                                        ("id,x,y,z\n1,0,0,inf\n", "not finite"),
                                        ("id,x,y,z\n1,0,0,0\n1,1,1,1\n", "duplicate id"),
                                        ("id,x,y,z\n1,0,0,0\n2,0,0\n", "cannot read"),
                                        ("id,x,y,z\n", "no points"),
                                        ("id,x,y,z\n,1,2,3\n", "empty id")])
def test_every_number_and_id_validated(tmp_path, text, match):
    with pytest.raises(PointFileError, match=match):
        read_points_csv(_write(tmp_path, text))


def test_plain_files_still_read(tmp_path):
    p = _write(tmp_path, "# CMM measured\n\n1,0.5,-2,3  # first\n2, 4, 5, 6\n3,7,8,9,extra\n")
    pts = read_points_csv(p)
    assert list(pts) == ["1", "2", "3"]
    np.testing.assert_allclose(pts["1"], [0.5, -2, 3])


def test_not_a_regular_file(tmp_path):
    with pytest.raises(PointFileError, match="not a regular file"):
        read_points_csv(tmp_path)


def test_cli_fle_negative_refused(tmp_path, capsys):
    from misen_app.cli import main

    p = _write(tmp_path, "id,x,y,z\n1,0,0,0\n2,10,0,0\n3,0,10,0\n4,0,0,10\n")
    for argv in (["tre", "--fiducials", str(p), "--fle", "-1", "--points=1,2,3"],
                 ["register", "--moving", str(p), "--fixed", str(p), "--fle", "-1"],
                 ["tre", "--fiducials", str(p), "--fle", "nan", "--points=1,2,3"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert "non-negative" in capsys.readouterr().err
    assert main(["tre", "--fiducials", str(p), "--fle", "1", "--points=1,2,3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tre"][0] > 0


def test_cli_tre_on_semicolon_file_reads_right_points(tmp_path, capsys):
    from misen_app.cli import main

    comma = _write(tmp_path, "id,x,y,z\n1,71.186,179.116,33.125\n2,10,0,0\n3,0,10,0\n4,0,0,10\n", "a.csv")
    semi = _write(tmp_path, "id;x;y;z\n1;71,186;179,116;33,125\n2;10;0;0\n3;0;10;0\n4;0;0;10\n", "b.csv")
    out = []
    for p in (comma, semi):
        assert main(["tre", "--fiducials", str(p), "--fle", "1", "--points=0,0,0", "--json"]) == 0
        out.append(json.loads(capsys.readouterr().out)["tre"][0])
    assert out[0] == pytest.approx(out[1])


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="0123456789.,;\t -+eE\nabxyzidXYZ#(m)nanif", max_size=200))
def test_fuzzed_point_files_read_or_refused(tmp_path_factory, text):
    """Any text is either read as finite points or refused with a PointFileError naming the file."""
    p = tmp_path_factory.mktemp("csv") / "fuzz.csv"
    p.write_text(text, encoding="utf-8")
    try:
        pts = read_points_csv(p)
    except PointFileError as exc:
        assert "fuzz.csv" in str(exc)
        return
    assert pts and all(v.shape == (3,) and np.all(np.isfinite(v)) for v in pts.values())
