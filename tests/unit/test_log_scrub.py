"""Log lines and crash reports carry no user paths or patient names (misen_app.logs)."""

from __future__ import annotations

import logging
import sys

import pytest

from misen_app import logs


@pytest.fixture(autouse=True)
def _fresh():
    logs.clear_sensitive()
    yield
    logs.clear_sensitive()


def test_absolute_paths_become_stable_hashes_code_paths_stay():
    a = logs.scrub("Could not load /data/patients/DOE_JOHN/ct/IM1.dcm: no pixel data.")
    b = logs.scrub("reading /data/patients/DOE_JOHN/ct/IM1.dcm")
    assert "DOE" not in a and a.startswith("Could not load <path#") and a.endswith(".dcm>: no pixel data.")
    assert a.split("<path#")[1][:8] == b.split("<path#")[1][:8]  # same file, same tag
    assert "DOE" not in logs.scrub(r"C:\Users\dr\DOE_JOHN\plan.json saved")
    assert "DOE" not in logs.scrub("~/DOE_JOHN/ct failed")
    code = logs.__file__
    assert code in logs.scrub(f'File "{code}", line 3')  # tracebacks keep the app's own files
    assert logs.scrub("ratio 1/2 and/or 3 mm/s") == "ratio 1/2 and/or 3 mm/s"


def test_registered_names_and_paths_are_redacted_anywhere():
    logs.register_sensitive("DOE^JOHN", "MRN12345", "scans/Jane Smith CT")
    out = logs.scrub("Loading Jane Smith CT for john doe (mrn12345), DOE^JOHN, file scans/Jane Smith CT/x")
    for leak in ("Jane", "Smith", "JOHN", "john", "12345"):
        assert leak not in out, out
    assert "<redacted#" in out
    logs.register_sensitive("CT", None, "")  # too short to redact
    assert "CT" in logs.scrub("CT loaded")


def test_filter_scrubs_message_args_and_traceback(tmp_path):
    rec_log = logging.getLogger("misen-test-scrub")
    handler = logging.FileHandler(tmp_path / "l.log")
    handler.addFilter(logs.ScrubFilter())
    rec_log.addHandler(handler)
    rec_log.propagate = False
    try:
        try:
            raise FileNotFoundError("/srv/ROE_RICHARD/ct missing")
        except FileNotFoundError:
            rec_log.exception("load of %s failed", "/srv/ROE_RICHARD/ct")
    finally:
        handler.close()
        rec_log.removeHandler(handler)
    text = (tmp_path / "l.log").read_text()
    assert "load of <path#" in text and "FileNotFoundError" in text and "ROE" not in text


def test_crash_report_is_scrubbed(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    logs.register_sensitive("ROE^RICHARD")
    try:
        raise ValueError("series of ROE^RICHARD at /srv/ROE_RICHARD/ct is bad")
    except ValueError:
        path = logs.write_crash_report(*sys.exc_info())
    assert path is not None and path.parent == tmp_path / "crash"
    text = path.read_text()
    assert "ValueError" in text and "test_crash_report_is_scrubbed" in text and "ROE" not in text.upper()


def test_a_quoted_path_with_spaces_is_redacted_whole():
    """Before: an OSError's "'/data/SMITH JANE 1950/CT head/IM1.dcm'" became "'<path#..> JANE 1950/CT
    head/IM1.dcm'": the path was cut at the first space and the rest of the patient's name persisted."""
    from misen_app.logs import scrub

    text = scrub("FileNotFoundError: [Errno 2] No such file or directory: '/data/SMITH JANE 1950/CT head/IM1.dcm'"
                 ' and "C:\\Users\\DOE JOHN\\scan.nii"')
    assert "JANE" not in text and "1950" not in text and "head" not in text and "JOHN" not in text, text
    assert text.count("<path#") == 2 and ".dcm>'" in text and '.nii>"' in text
    # with registered strings (the folders opened before) inside the path: still whole
    logs.register_sensitive("data", "scans")
    text = scrub("No such file or directory: '/data/scans/SMITH JANE 1950/CT head/IM1.dcm'")
    assert "JANE" not in text and "1950" not in text and text.count("<path#") == 1, text
    # unquoted text keeps its words (only the path is replaced)
    assert scrub("could not load /data/x.dcm: bad header").endswith(": bad header")


@pytest.mark.parametrize("path", [
    "/home/u/Studies/DOE JOHN 1961/CT/IM0001.dcm",
    "/home/u/Studies/DOE JOHN 1961/CT head 2 mm/IM0001.dcm",
    r"C:\Users\dr\Studies\DOE JOHN 1961\CT\IM0001.dcm",
    r"\\pacs\share\DOE JOHN 1961\CT\IM0001.dcm",
])
def test_an_unquoted_path_with_spaces_is_redacted_whole(path):
    """Before: "Could not load /home/u/Studies/DOE JOHN 1961/CT/IM0001.dcm: ..." became "Could not load
    <path#..> JOHN 1961/CT/IM0001.dcm: ...": the path ended at the first space, the name persisted."""
    for line in (f"Could not load {path}: no pixel data.", f"job 'open' failed: Could not read {path}",
                 f"reading {path} took 3 s", f"{path}, line 3"):
        out = logs.scrub(line)
        for leak in ("JOHN", "1961", "IM0001", "head", "Studies"):
            assert leak not in out, (line, out)
        assert out.count("<path#") == 1 and ".dcm>" in out, out
    # the words after a file keep their place, and the tag is the one the path has everywhere
    assert logs.scrub(f"reading {path} took 3 s").endswith(".dcm> took 3 s")
    assert logs.scrub(f"Could not load {path}: no pixel data.").endswith(".dcm>: no pixel data.")
    tags = {logs.scrub(f"x {path}: y").split("<path#")[1][:8], logs.scrub(f"'{path}'").split("<path#")[1][:8]}
    assert len(tags) == 1


def test_an_unquoted_folder_with_spaces_hides_the_rest_of_its_clause():
    """A folder's name with spaces has no end mark: its clause is hidden up to the next ': ' (or comma,
    bracket, line end); two paths in one clause stay two tags; text that is no path is untouched."""
    out = logs.scrub("Could not load /home/u/Studies/DOE JOHN 1961: not a DICOM folder\nnext line")
    assert "JOHN" not in out and "1961" not in out and out.endswith(">: not a DICOM folder\nnext line"), out
    out = logs.scrub("no series in /data/ROE JANE.")
    assert "JANE" not in out and out.endswith(">."), out
    out = logs.scrub("copied /a/DOE JOHN/x.dcm to /b/ROE JANE/y.dcm, done")
    assert out.count("<path#") == 2 and "JOHN" not in out and "JANE" not in out and out.endswith(", done")
    assert " to <path#" in out
    assert logs.scrub("ratio 1/2 and/or 3 mm/s at 2 mm") == "ratio 1/2 and/or 3 mm/s at 2 mm"


def test_registered_strings_do_not_break_path_tags():
    """A user folder named like a word of the tags ("path") is redacted in the text, not in the tags."""
    logs.register_sensitive("/home/u/path")
    out = logs.scrub("Could not load /home/u/path/DOE JOHN/x.dcm: path refused")
    assert out.startswith("Could not load <path#") and out.count("<path#") == 1 and "JOHN" not in out, out
    assert out.endswith(" refused") and ": <redacted#" in out, out


@pytest.mark.parametrize("text, leak", [
    ("scanning /data/Patients/jane.smith", "smith"),
    ("read /data/ct.SMITH: bad", "SMITH"),
    ("opened /home/u/Studies/J.SMITH JANE", "JANE"),
])
def test_a_dotted_folder_or_file_name_keeps_no_part_of_itself_in_the_tag(text, leak):
    """Review: any dotted last part was kept as the tag's "file type", so a folder 'jane.smith' logged as
    '<path#....smith>'; only known file types are kept now."""
    logs.register_sensitive("/data/Patients/jane.smith", "SMITH^JANE")
    out = logs.scrub(text)
    assert leak.lower() not in out.lower(), out
    assert logs.scrub("saved /home/u/plans/p1.json").endswith(".json>")  # a real file type still shows
