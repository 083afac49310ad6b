"""The SQLite study index: what is stored, thumbnails, removal; no pixel data copied."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.io.loader import scan_path
from misen_app.io.study_index import StudyIndex, make_thumbnail_png


def test_index_add_list_remove(tmp_path, dicom_factory):
    f = dicom_factory
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(5) * 2.5),
                   rows=40, cols=30, description="head axial")
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 1, 0), np.arange(3) * 3.0),
                   iop=(1, 0, 0, 0, 0, -1), names=[f"c{k}.dcm" for k in range(3)], description="coronal")
    scan = scan_path(tmp_path / "a")
    db = tmp_path / "idx" / "studies.sqlite"
    index = StudyIndex(db)
    ids = index.add_scan(scan)
    assert len(ids) == 2
    rows = {r["description"]: r for r in index.list_series()}
    axial = rows["head axial"]
    assert axial["patient_name"] == "TEST^PATIENT" and axial["patient_id"] == "ID0001"
    assert axial["modality"] == "CT" and axial["n_slices"] == 5 and axial["study_date"] == "20261213"
    assert (axial["rows"], axial["columns"]) == (40, 30)
    assert axial["pixel_spacing"] == [1.0, 1.0]
    assert axial["slice_spacing_min"] == pytest.approx(2.5) and axial["slice_spacing_max"] == pytest.approx(2.5)
    assert axial["source_path"] == str(tmp_path / "a")
    png = axial["thumbnail_png"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import cv2

    thumb = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert thumb.shape == (40, 30)  # small slices are not upscaled
    # No pixel data copied: the only stored image is the thumbnail.
    import sqlite3

    with sqlite3.connect(db) as con:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        blob_cols = [r[1] for r in con.execute("PRAGMA table_info(series)") if r[2] == "BLOB"]
        copy_blobs = [r[1] for r in con.execute("PRAGMA table_info(series_copies)") if r[2] == "BLOB"]
    assert tables == ["series", "series_copies"] and blob_cols == ["thumbnail_png"] and copy_blobs == []
    # Re-adding the same scan refreshes, not duplicates.
    index.add_scan(scan)
    assert len(index.list_series()) == 2
    assert index.get(ids[0])["stack_id"] == ids[0]
    assert index.remove(axial["study_instance_uid"]) == 1
    assert [r["description"] for r in StudyIndex(db).list_series()] == ["coronal"]


def test_index_default_location_is_data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "d"))
    index = StudyIndex()
    assert index.db_path == tmp_path / "d" / "studies.sqlite" and index.db_path.is_file()


def test_thumbnail_window_and_size():
    hu = np.full((512, 256), -1000.0)
    hu[:, 128:] = 40.0  # level -> mid grey
    png = make_thumbnail_png(hu)
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (128, 64)
    assert img[:, :30].max() == 0 and abs(int(img[:, 40:].mean()) - 127) <= 1
    with pytest.raises(ValueError):
        make_thumbnail_png(np.zeros(5))


def test_patient_name_not_logged(tmp_path, dicom_factory, caplog):
    import logging

    f = dicom_factory
    f.write_series(tmp_path / "s", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(3) * 2.0))
    with caplog.at_level(logging.DEBUG):
        StudyIndex(tmp_path / "x.sqlite").add_scan(scan_path(tmp_path / "s"))
    assert "TEST^PATIENT" not in caplog.text and "ID0001" not in caplog.text


def test_index_path(tmp_path, dicom_factory, monkeypatch):
    from misen_app.io.study_index import index_path

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "d"))
    f = dicom_factory
    f.write_series(tmp_path / "s", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(4) * 2.0))
    ids = index_path(tmp_path / "s")
    assert len(ids) == 1 and [r["stack_id"] for r in StudyIndex().list_series()] == ids


def test_index_copy_files_on_request(tmp_path, dicom_factory):
    import shutil

    f = dicom_factory
    f.write_series(tmp_path / "cd", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(4) * 2.0))
    index = StudyIndex(tmp_path / "data" / "studies.sqlite")
    scan = scan_path(tmp_path / "cd")
    ids = index.add_scan(scan)
    assert index.get(ids[0])["source_path"] == str(tmp_path / "cd")  # referenced, not copied
    assert not (tmp_path / "data" / "dicom").exists()
    index.add_scan(scan, copy_files=True)
    row = index.get(ids[0])
    assert row["source_path"].startswith(str(tmp_path / "data" / "dicom"))
    shutil.rmtree(tmp_path / "cd")  # the medium is gone; the copy loads
    from misen_app.io.loader import load_volume

    assert load_volume(row["source_path"], series_uid=row["stack_id"]).shape == (4, 12, 10)


def test_filing_a_received_series_is_one_step_for_a_reader(tmp_path, dicom_factory, monkeypatch):
    """A browser polling the index never sees a received series both filed and still arriving: the series
    rows and the end of its "receiving" row are one transaction (CI once caught the gap between them)."""
    import misen_app.io.study_index as si

    f = dicom_factory
    f.write_series(tmp_path / "rx", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(3) * 2.5), rows=20, cols=20)
    scan = scan_path(tmp_path / "rx")
    uid = scan.series[0].series_instance_uid
    index = StudyIndex(tmp_path / "s.sqlite")
    index.mark_receiving(uid, scan.series[0].study_instance_uid, 3, tmp_path / "rx")
    assert [r["series_instance_uid"] for r in index.list_receiving()] == [uid]
    seen = []
    real_info = si.log.info

    def reader_after_the_commit(msg, *args):   # add_scan logs right after its transaction
        seen.append((len(index.list_series()), len(index.list_receiving())))
        real_info(msg, *args)

    monkeypatch.setattr(si.log, "info", reader_after_the_commit)
    index.finish_receiving(uid, scan, thumbnails=False)
    assert seen and seen[0] == (1, 0)
    assert len(index.list_series()) == 1 and index.list_receiving() == []


def _damaged_copy(src, dst, delete=(3, 4, 5, 18, 19), truncate=10):
    """Copy of a written series with slices deleted (a gap and the end) and one file cut short."""
    import shutil

    shutil.copytree(src, dst)
    for k in delete:
        (dst / f"im{k:04d}.dcm").unlink()
    p = dst / f"im{truncate:04d}.dcm"
    p.write_bytes(p.read_bytes()[:-100])


def test_a_damaged_copy_never_replaces_the_complete_series(tmp_path, dicom_factory):
    """The same series in another folder with 5 slices deleted and a file truncated: the entry keeps opening
    the complete copy (it used to open the damaged one), lists the damaged copy with what is wrong, and a
    re-scan of that folder once repaired updates what the index says about it."""
    import shutil

    from misen_app.io.loader import load_volume

    f = dicom_factory
    f.write_series(tmp_path / "good", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(20) * 2.0), rows=16, cols=16)
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "good"), thumbnails=False)
    _damaged_copy(tmp_path / "good", tmp_path / "bad")
    # Opening the damaged folder (the GUI files what it opened) leaves the entry on the complete copy.
    assert index.add_scan(scan_path(tmp_path / "bad"), thumbnails=False) == [sid]
    assert index.get(sid)["source_path"] == str(tmp_path / "good") and index.get(sid)["n_slices"] == 20
    report = index.file_scan(scan_path(tmp_path / "bad"), thumbnails=False)
    assert report["stack_ids"] == [sid] and report["took_over"] == []
    (aside,) = report["kept_aside"]
    assert aside["source_path"] == str(tmp_path / "bad") and aside["opens"] == str(tmp_path / "good")
    (row,) = index.list_series()
    assert row["source_path"] == str(tmp_path / "good") and row["n_slices"] == 20 and row["n_unreadable"] == 0
    (copy,) = row["copies"]
    assert copy["source_path"] == str(tmp_path / "bad") and copy["n_slices"] == 14 and copy["n_unreadable"] == 1
    text = " | ".join(copy["problems"])
    assert "14 of 20 slices" in text and "im0010.dcm (truncated pixel data" in text and "missing" in text
    assert load_volume(row["source_path"], series_uid=row["stack_id"]).shape == (20, 16, 16)
    assert len(index.copies(sid)) == 1  # scanned twice, listed once
    # The copy is repaired and scanned again: it is complete now, an equal copy: the entry stays where it
    # was (a tie does not take over), and the repaired folder is listed as a copy with nothing wrong.
    shutil.rmtree(tmp_path / "bad")
    shutil.copytree(tmp_path / "good", tmp_path / "bad")
    report = index.file_scan(scan_path(tmp_path / "bad"), thumbnails=False)
    assert report["took_over"] == [] and [(k["source_path"], k["problems"], k["equal"])
                                          for k in report["kept_aside"]] == [(str(tmp_path / "bad"), [], True)]
    (row,) = index.list_series()
    assert row["source_path"] == str(tmp_path / "good") and row["n_slices"] == 20
    assert [(c["source_path"], c["n_slices"], c["problems"]) for c in row["copies"]] == [
        (str(tmp_path / "bad"), 20, [])]
    assert index.remove(sid) == 1 and index.copies() == []


def test_a_complete_copy_takes_over_from_a_damaged_entry(tmp_path, dicom_factory):
    """Indexed damaged first, then the complete copy: the complete one opens, the damaged one is listed."""
    f = dicom_factory
    f.write_series(tmp_path / "good", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(20) * 2.0), rows=8, cols=8)
    _damaged_copy(tmp_path / "good", tmp_path / "bad")
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "bad"), thumbnails=False)
    assert index.get(sid)["n_slices"] == 14 and len(index.get(sid)["problems"]) == 2
    report = index.file_scan(scan_path(tmp_path / "good"), thumbnails=False)
    assert report["took_over"][0]["previous_source_path"] == str(tmp_path / "bad")
    row = index.get(sid)
    assert row["source_path"] == str(tmp_path / "good") and row["n_slices"] == 20 and row["problems"] == []
    assert [(c["source_path"], c["n_slices"]) for c in row["copies"]] == [(str(tmp_path / "bad"), 14)]


def test_same_folder_rescan_and_a_gone_entry_folder_still_update(tmp_path, dicom_factory):
    """A series updated in its own folder (here: slices removed) updates the entry as before; and when the
    entry's folder is gone, a worse copy is what there is: it becomes the entry, with its problems."""
    import shutil

    f = dicom_factory
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(10) * 2.0), rows=8, cols=8)
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "a"), thumbnails=False)
    _damaged_copy(tmp_path / "a", tmp_path / "b", delete=(8, 9), truncate=5)
    for k in (8, 9):
        (tmp_path / "a" / f"im{k:04d}.dcm").unlink()
    index.add_scan(scan_path(tmp_path / "a"), thumbnails=False)
    assert index.get(sid)["n_slices"] == 8 and index.copies() == []
    shutil.rmtree(tmp_path / "a")
    report = index.file_scan(scan_path(tmp_path / "b"), thumbnails=False)
    assert report["kept_aside"] == [] and report["took_over"] == []
    row = index.get(sid)
    assert row["source_path"] == str(tmp_path / "b") and row["n_slices"] == 7 and row["n_unreadable"] == 1
    assert "im0005.dcm" in row["problems"][0]


def test_a_damaged_resend_over_the_network_leaves_the_entry_and_ends_the_reception(tmp_path, dicom_factory):
    """finish_receiving of an incomplete copy of an indexed series: in one transaction the reception ends and
    the copy is listed aside; the entry still opens the complete folder."""
    f = dicom_factory
    f.write_series(tmp_path / "pacs", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(12) * 2.0), rows=8, cols=8)
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "pacs"), thumbnails=False)
    _damaged_copy(tmp_path / "pacs", tmp_path / "incoming", delete=(10, 11), truncate=6)
    scan = scan_path(tmp_path / "incoming")
    index.mark_receiving(sid, scan.series[0].study_instance_uid, 10, tmp_path / "incoming")
    assert index.finish_receiving(sid, scan, thumbnails=False) == [sid]
    assert index.list_receiving() == []
    row = index.get(sid)
    assert row["source_path"] == str(tmp_path / "pacs") and row["n_slices"] == 12
    assert [(c["source_path"], c["n_slices"], c["n_unreadable"]) for c in row["copies"]] == [
        (str(tmp_path / "incoming"), 9, 1)]


def test_an_index_written_before_copies_were_rated_still_opens_and_rates(tmp_path, dicom_factory):
    """An index made by the previous release (no rating columns): opened, its rows read with nothing wrong
    recorded, and a damaged copy is still kept aside (an unrated entry counts as having no problems)."""
    import sqlite3

    from misen_app.io import study_index as si

    f = dicom_factory
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(10) * 2.0), rows=8, cols=8)
    db = tmp_path / "old.sqlite"
    old_cols = si._COLUMNS[: si._COLUMNS.index("thumbnail_png") + 1]
    with sqlite3.connect(db) as con:
        con.executescript(si._SCHEMA)
    index = StudyIndex(db)
    (sid,) = index.add_scan(scan_path(tmp_path / "a"), thumbnails=False)
    with sqlite3.connect(db) as con:   # back to the old table: only the old columns
        vals = con.execute(f"SELECT {', '.join(old_cols)} FROM series").fetchall()
        con.execute("DROP TABLE series")
        con.executescript(si._SCHEMA)
        con.executemany(f"INSERT INTO series ({', '.join(old_cols)}) VALUES ({', '.join('?' * len(old_cols))})", vals)
    row = StudyIndex(db).get(sid)
    assert row["n_slices"] == 10 and row["problems"] == [] and row["n_unreadable"] is None and row["copies"] == []
    _damaged_copy(tmp_path / "a", tmp_path / "b", delete=(8, 9), truncate=4)
    assert StudyIndex(db).file_scan(scan_path(tmp_path / "b"), thumbnails=False)["kept_aside"][0]["opens"] == \
        str(tmp_path / "a")


def test_two_equally_good_copies_do_not_swap_at_each_rescan(tmp_path, dicom_factory):
    """Before: a tie took over, so two complete copies of one series (two CDs) swapped the entry at every
    re-scan, each scan of either folder moving the entry. Now the entry stays on the copy indexed first."""
    import shutil

    f = dicom_factory
    f.write_series(tmp_path / "cd1", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(10) * 2.0), rows=8, cols=8)
    shutil.copytree(tmp_path / "cd1", tmp_path / "cd2")
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "cd1"), thumbnails=False)
    for folder in ("cd2", "cd1", "cd2", "cd2"):
        report = index.file_scan(scan_path(tmp_path / folder), thumbnails=False)
        assert report["took_over"] == [] and report["got_worse"] == []
        row = index.get(sid)
        assert row["source_path"] == str(tmp_path / "cd1") and row["problems"] == []
        assert [(c["source_path"], c["problems"]) for c in row["copies"]] == [(str(tmp_path / "cd2"), [])]
    # a better copy still takes over: cd1 loses two slices (cd1 is re-scanned: its own folder, updated)
    for k in (8, 9):
        (tmp_path / "cd1" / f"im{k:04d}.dcm").unlink()
    index.file_scan(scan_path(tmp_path / "cd1"), thumbnails=False)
    report = index.file_scan(scan_path(tmp_path / "cd2"), thumbnails=False)
    assert [t["previous_source_path"] for t in report["took_over"]] == [str(tmp_path / "cd1")]
    assert index.get(sid)["source_path"] == str(tmp_path / "cd2")


def test_problems_are_structured_file_and_problem(tmp_path, dicom_factory):
    """Before: a problem was only a sentence ("1 unreadable file(s): im0010.dcm (truncated ...)"), and the
    browser cut it up at ' (' and ': ' to show it short. Now each problem says its file and what is wrong,
    and the sentences (the CLI's JSON) are made from them."""
    from misen_app.io.study_index import problem_text

    f = dicom_factory
    f.write_series(tmp_path / "good", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(20) * 2.0), rows=8, cols=8)
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "good"), thumbnails=False)
    _damaged_copy(tmp_path / "good", tmp_path / "bad")
    (aside,) = index.file_scan(scan_path(tmp_path / "bad"), thumbnails=False)["kept_aside"]
    (copy,) = index.get(sid)["copies"]
    for items, texts in ((aside["problem_items"], aside["problems"]), (copy["problem_items"], copy["problems"])):
        by = {i["problem"]: i for i in items}
        assert set(by) == {"14 of 20 slices", "1 unreadable file(s)", "about 4 slice(s) missing"}, items
        unreadable = by["1 unreadable file(s)"]
        assert unreadable["file"] == str(tmp_path / "bad" / "im0010.dcm")
        assert unreadable["detail"].startswith("truncated pixel data") and unreadable["more"] == 0
        assert by["14 of 20 slices"]["file"] is None and by["14 of 20 slices"]["of_slices"] == 20
        assert texts == [problem_text(i) for i in items]
        assert any(t.startswith("1 unreadable file(s): im0010.dcm (truncated pixel data") for t in texts)


def test_an_index_with_sentence_problems_reads_them_as_items(tmp_path, dicom_factory):
    """An index written before problems were structured (sentences in the column): read, each sentence an
    item with no file."""
    import json
    import sqlite3

    f = dicom_factory
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(6) * 2.0), rows=8, cols=8)
    db = tmp_path / "s.sqlite"
    (sid,) = StudyIndex(db).add_scan(scan_path(tmp_path / "a"), thumbnails=False)
    with sqlite3.connect(db) as con:
        con.execute("UPDATE series SET problems = ?", (json.dumps(["2 unreadable file(s): x.dcm (bad) and 1 more"]),))
    row = StudyIndex(db).get(sid)
    assert row["problems"] == ["2 unreadable file(s): x.dcm (bad) and 1 more"]
    assert row["problem_items"] == [{"problem": "2 unreadable file(s): x.dcm (bad) and 1 more", "file": None,
                                     "detail": "", "more": 0}]


def test_slices_lost_in_the_entrys_own_folder_are_a_problem_of_the_entry(tmp_path, dicom_factory):
    """Before: re-scanning the entry's own folder after slices were lost (deleted from the end: no gap) updated
    the entry to the smaller series without a word. Now the entry says "8 of 10 slices", the report says
    ``got_worse``, and this stays until the folder is whole again."""
    import shutil

    f = dicom_factory
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(10) * 2.0), rows=8, cols=8)
    shutil.copytree(tmp_path / "a", tmp_path / "spare")
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "a"), thumbnails=False)
    for k in (8, 9):
        (tmp_path / "a" / f"im{k:04d}.dcm").unlink()
    report = index.file_scan(scan_path(tmp_path / "a"), thumbnails=False)
    (worse,) = report["got_worse"]
    assert worse["source_path"] == str(tmp_path / "a") and worse["problems"][0].startswith("8 of 10 slices")
    assert worse["better_copy"] is None   # no other copy known yet
    row = index.get(sid)
    assert row["n_slices"] == 8 and row["problem_items"][0]["problem"] == "8 of 10 slices"
    (tmp_path / "a" / "im0007.dcm").unlink()   # scanned again, one more lost: still measured against 10
    report = index.file_scan(scan_path(tmp_path / "a"), thumbnails=False)
    assert report["got_worse"][0]["problem_items"][0]["problem"] == "7 of 10 slices"
    assert index.get(sid)["problems"][0].startswith("7 of 10 slices")
    for k in (7, 8, 9):   # repaired: nothing wrong any more
        shutil.copy2(tmp_path / "spare" / f"im{k:04d}.dcm", tmp_path / "a" / f"im{k:04d}.dcm")
    report = index.file_scan(scan_path(tmp_path / "a"), thumbnails=False)
    assert report["got_worse"] == [] and index.get(sid)["problems"] == [] and index.get(sid)["n_slices"] == 10


def test_an_entry_that_lost_slices_names_the_more_complete_copy(tmp_path, dicom_factory):
    """The entry's own folder loses slices while a complete copy is recorded aside (it was an equal copy):
    ``got_worse`` names that copy (the GUI offers to open it)."""
    import shutil

    f = dicom_factory
    f.write_series(tmp_path / "a", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(10) * 2.0), rows=8, cols=8)
    shutil.copytree(tmp_path / "a", tmp_path / "spare")
    index = StudyIndex(tmp_path / "s.sqlite")
    (sid,) = index.add_scan(scan_path(tmp_path / "a"), thumbnails=False)
    assert index.file_scan(scan_path(tmp_path / "spare"), thumbnails=False)["kept_aside"][0]["equal"]
    (tmp_path / "a" / "im0009.dcm").unlink()
    (worse,) = index.file_scan(scan_path(tmp_path / "a"), thumbnails=False)["got_worse"]
    assert worse["better_copy"] == str(tmp_path / "spare") and worse["problems"][0].startswith("9 of 10 slices")
    assert index.get(sid)["source_path"] == str(tmp_path / "a")


def test_skipped_files_are_counted_from_the_scan_without_reading_their_headers_again(tmp_path, dicom_factory,
                                                                                     monkeypatch):
    """Before: filing a scan re-read the header of every skipped file (pydicom.dcmread) to find its series;
    the scan had read it already. Now the scan's SkippedFile names the series (or says the file was never
    opened), and the counts are the same: the truncated file of this series counts, a truncated file of
    another series in the same folder does not, nor does a named pipe."""
    import os

    import pydicom

    f = dicom_factory
    f.write_series(tmp_path / "s", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(8) * 2.0), rows=8, cols=8)
    f.write_series(tmp_path / "other", f.positions_along((0, 0, 0), (0, 0, 1), np.arange(6) * 2.0), rows=8, cols=8,
                   names=[f"x{k}.dcm" for k in range(6)])
    for k in range(6):   # the other series' files in the same folder, one cut short
        (tmp_path / "other" / f"x{k}.dcm").rename(tmp_path / "s" / f"x{k}.dcm")
    for name in ("im0003.dcm", "x2.dcm"):
        p = tmp_path / "s" / name
        p.write_bytes(p.read_bytes()[:-60])
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "s" / "pipe")
    scan = scan_path(tmp_path / "s")
    by = {os.path.basename(s.path): s for s in scan.skipped_files}
    own = next(i for i in scan.series if i.n_slices == 7)
    assert by["im0003.dcm"].series_uid == own.series_instance_uid and by["x2.dcm"].series_uid not in ("", None)
    assert not hasattr(os, "mkfifo") or by["pipe"].not_a_file
    calls = []
    monkeypatch.setattr(pydicom, "dcmread", lambda *a, **k: calls.append(a) or (_ for _ in ()).throw(OSError("no")))
    index = StudyIndex(tmp_path / "s.sqlite")
    index.add_scan(scan, thumbnails=False)
    assert calls == []
    rows = {r["n_slices"]: r for r in index.list_series()}
    assert rows[7]["n_unreadable"] == 1 and "im0003.dcm" in " ".join(rows[7]["problems"])
    assert rows[5]["n_unreadable"] == 1 and "x2.dcm" in " ".join(rows[5]["problems"])
    assert "x2.dcm" not in " ".join(rows[7]["problems"]) and "pipe" not in " ".join(rows[7]["problems"])


def test_the_copies_table_is_made_with_the_index_and_given_to_an_older_one(tmp_path):
    """The series_copies table was created lazily, with an 'does it exist?' check before each of its five
    uses; now the index has it from the start, and an index of an older release gets it when opened."""
    import sqlite3

    from misen_app.io import study_index as si

    def tables(db):
        with sqlite3.connect(db) as con:
            return {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}

    StudyIndex(tmp_path / "new.sqlite")
    assert "series_copies" in tables(tmp_path / "new.sqlite")
    with sqlite3.connect(tmp_path / "old.sqlite") as con:   # the first release: one table
        con.executescript(si._SCHEMA)
    assert "series_copies" not in tables(tmp_path / "old.sqlite")
    index = StudyIndex(tmp_path / "old.sqlite")
    assert "series_copies" in tables(tmp_path / "old.sqlite")
    assert index.copies() == [] and index.list_series() == [] and index.remove("1.2.3") == 0
    assert not hasattr(si, "_has_copies")
