"""One helper tells the user which chosen file could not be written or read (gui.errors.file_op); before,
six places each wrote their own try/except OSError -> file_error_message."""

from __future__ import annotations

from pathlib import Path

import pytest


def test_file_op_says_which_file_and_why_and_lets_other_errors_through(tmp_path):
    from misen_app.gui.errors import file_op

    told = []
    notify = lambda msg, level: told.append((level, msg))  # noqa: E731
    target = tmp_path / "no such folder" / "shot.png"
    assert file_op(notify, target, lambda: target.write_bytes(b"x")) == (False, None)
    assert told == [("error", f"Could not write {target}: No such file or directory")]
    assert file_op(notify, target, lambda: 7, "read") == (True, 7) and len(told) == 1
    assert file_op(notify, "f.png", lambda: (_ for _ in ()).throw(ValueError("unknown format")),
                   errors=(OSError, ValueError)) == (False, None)
    assert told[-1] == ("error", "Could not write f.png: unknown format")
    with pytest.raises(KeyError):   # not a file error: a bug, left to the crash report
        file_op(notify, "f.png", lambda: {}["k"])


def test_no_panel_writes_its_own_copy_of_the_file_error_handling():
    gui = Path(__file__).resolve().parents[2] / "misen_app" / "gui"
    copies = [p.name for p in gui.rglob("*.py") if p.name != "errors.py" and "file_error_message(" in p.read_text()]
    assert copies == []
