"""Study browser against the study index: entries whose files are gone are greyed out, listed last, not
opened, and can be removed from the index; the series picker only appears after a scan; Help stays the
last menu whatever the panels add."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PySide6 import QtCore

from misen_app.core.volume import Volume

pytestmark = pytest.mark.gui


@pytest.fixture
def index_with_gone_study(tmp_path, monkeypatch):
    from misen_app.io.dicom_writer import write_ct_series
    from misen_app.io.study_index import StudyIndex

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    vol = Volume.from_spacing(np.zeros((3, 16, 16), np.int16), spacing_ijk=(1.0, 1.0, 2.0), origin_lps=(0, 0, 0))
    index = StudyIndex()
    for name in ("kept", "gone"):
        write_ct_series(vol, tmp_path / name, series_description=f"{name} series", patient_name=f"TEST^{name.upper()}")
        index.add_path(tmp_path / name)
    shutil.rmtree(tmp_path / "gone")
    return index


def test_study_list_marks_entries_whose_files_are_gone(qtbot, index_with_gone_study):
    from misen_app.gui.study_browser import ROLE_AVAILABLE, StudyBrowser

    browser = StudyBrowser()
    qtbot.addWidget(browser)
    browser.show()
    browser.refresh()
    items = [browser.studies.item(i) for i in range(browser.studies.count())]
    assert [("kept" in it.text(), bool(it.data(ROLE_AVAILABLE))) for it in items] == [(True, True), (False, False)]
    gone = items[1]
    assert "files not found" in gone.text() and gone.font().italic()
    assert gone.foreground().color().lightness() < 160         # greyed out on the dark palette
    assert browser.missing_label.isVisible() and "1 series" in browser.missing_label.text()
    assert not browser.series.isVisible()                      # no scan yet: no empty picker
    opened = []
    browser.open_requested.connect(lambda p, s: opened.append(p))
    browser._study_activated(gone)
    assert opened == []
    browser._study_activated(items[0])
    assert len(opened) == 1 and opened[0].endswith("kept")
    # "Remove" drops the gone entry from the index (the files of the other one stay listed)
    assert browser.remove_missing() == 1
    assert len(index_with_gone_study.list_series()) == 1
    assert browser.studies.count() == 1 and not browser.missing_label.isVisible()


def test_help_menu_stays_last(qtbot, shared_window):
    w = shared_window
    w.add_menu_action("Extra area", "Do something", lambda: None)
    titles = [a.text().replace("&", "") for a in w.menuBar().actions()]
    assert titles[-1] == "Help" and "Extra area" in titles


def test_study_entry_opens_the_complete_copy_and_names_the_damaged_one(qtbot, tmp_path, monkeypatch):
    """A copy of a series (written with the app's DICOM writer) with 3 slices deleted and one truncated is
    scanned after the complete one: the single entry opens the complete folder and says where the damaged
    copy is and what is wrong with it."""
    from misen_app.gui.study_browser import ROLE_PATH, StudyBrowser
    from misen_app.io.dicom_writer import write_ct_series
    from misen_app.io.study_index import StudyIndex

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    vol = Volume.from_spacing(np.zeros((12, 16, 16), np.int16), spacing_ijk=(1.0, 1.0, 2.0), origin_lps=(0, 0, 0))
    paths = write_ct_series(vol, tmp_path / "cd")
    shutil.copytree(tmp_path / "cd", tmp_path / "usb")
    for p in paths[9:]:
        (tmp_path / "usb" / p.name).unlink()
    cut = tmp_path / "usb" / paths[4].name
    cut.write_bytes(cut.read_bytes()[:-64])
    index = StudyIndex()
    index.add_path(tmp_path / "cd")
    index.add_path(tmp_path / "usb")
    browser = StudyBrowser()
    qtbot.addWidget(browser)
    browser.refresh()
    (item,) = [browser.studies.item(i) for i in range(browser.studies.count())]
    assert item.data(ROLE_PATH) == str(tmp_path / "cd") and "12 slices" in item.text()
    assert "⚠ other copy in usb: 8 of 12 slices, 1 unreadable file(s), about 1 slice(s) missing" in item.text()
    assert str(tmp_path / "usb") in item.toolTip() and paths[4].name in item.toolTip()
    assert "truncated" in item.toolTip()
    # the problems are the index's structured ones: the tooltip names the damaged file with its folder
    # (before: the browser cut sentences up, and the sentence had only the file's name)
    assert f"1 unreadable file(s) (truncated" in item.toolTip() and f": {cut}" in item.toolTip()


def test_opening_a_damaged_copy_directly_offers_the_complete_one_and_own_damage_shows(shared_window, tmp_path,
                                                                                       monkeypatch):
    """Before: File > Open folder on a damaged copy of a series indexed complete elsewhere opened it without
    a word (the index kept the entry on the complete copy, silently); and slices lost in the entry's own
    folder updated the entry silently. Now the first says so and offers the complete copy; the second is a
    warning and the entry in the study list says what is now wrong."""
    from misen_app.gui.study_browser import ROLE_PATH
    from misen_app.io.dicom_writer import write_ct_series
    from misen_app.io.study_index import StudyIndex

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path / "data"))
    vol = Volume.from_spacing(np.zeros((12, 16, 16), np.int16), spacing_ijk=(1.0, 1.0, 2.0), origin_lps=(0, 0, 0))
    paths = write_ct_series(vol, tmp_path / "cd", series_description="copy test")
    shutil.copytree(tmp_path / "cd", tmp_path / "usb")
    for p in paths[9:]:
        (tmp_path / "usb" / p.name).unlink()
    StudyIndex().add_path(tmp_path / "cd")
    w = shared_window
    w.notifications.clear()
    w.better_copy_box = None
    job = w.load_path(tmp_path / "usb")
    assert w.wait_for_jobs(60) and job.status == "done", w.notifications
    box = w.better_copy_box
    assert box is not None and str(tmp_path / "cd") in box.text() and "9 of 12 slices" in box.text()
    assert any(str(tmp_path / "cd") in m for _lvl, m in w.notifications)
    box.open_better.click()                       # "Open the complete copy"
    assert w.better_copy_box is None              # its offer is used up: closed (before: left live, stale)
    assert w.wait_for_jobs(60), w.notifications
    assert w.case.volume.metadata["source_path"] == str(tmp_path / "cd") and w.case.volume.shape[0] == 12
    # the entry's own folder loses its last two slices (no gap: nothing else would tell) and is opened
    w.notifications.clear()
    w.better_copy_box = None
    for p in paths[10:]:
        p.unlink()
    job = w.load_path(tmp_path / "cd")
    assert w.wait_for_jobs(60) and job.status == "done", w.notifications
    assert w.better_copy_box is None   # the usb copy is worse still: nothing better to offer
    warned = [m for lvl, m in w.notifications if lvl == "warning" and "changed since" in m]
    assert warned and "10 of 12 slices" in warned[0], w.notifications
    items = [w.study_browser.studies.item(i) for i in range(w.study_browser.studies.count())]
    (entry,) = [it for it in items if it.data(ROLE_PATH) == str(tmp_path / "cd")]
    assert "⚠ 10 of 12 slices" in entry.text()
    # two more lost: the usb copy (9 slices) is now the more complete one: offered
    for p in paths[8:10]:
        p.unlink()
    job = w.load_path(tmp_path / "cd")
    assert w.wait_for_jobs(60) and job.status == "done", w.notifications
    box = w.better_copy_box
    assert box is not None and str(tmp_path / "usb") in box.text() and "8 of 12 slices" in box.text()
