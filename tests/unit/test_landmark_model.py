"""LandmarkSet: status transitions, who/when, validated(), undo/redo and the changed event."""

from __future__ import annotations

import getpass
from datetime import datetime

import numpy as np
import pytest

from misen_app.core.landmarks.pipeline import Landmark, LandmarkResult
from misen_app.model.landmarks import LandmarkEditError, LandmarkSet


def _result():
    lm = {n: Landmark(n, np.array(p, float), 0.8, "auto", {"step": "x"})
          for n, p in (("right_tragus", (-70, 0, 0)), ("right_medial_canthus", (-16, -68, 17)),
                       ("left_medial_canthus", (16, -68, 17)))}
    return LandmarkResult(landmarks=lm, missing={"left_tragus": "ear outside the scan range"}, timings_s={})


def test_from_result_and_validation_flow():
    s = LandmarkSet.from_result(_result())
    assert s.names() == ["right_tragus", "right_medial_canthus", "left_medial_canthus", "left_tragus"]
    assert s.get("left_tragus").status == "missing"
    assert "scan range" in s.get("left_tragus").reason
    assert s.validated() == {}
    events = []
    s.changed.connect(lambda names: events.append(names))
    s.validate("right_tragus")
    e = s.get("right_tragus")
    assert e.status == "validated" and e.who == getpass.getuser()
    datetime.fromisoformat(e.when)
    assert set(s.validated()) == {"right_tragus"}
    with pytest.raises(LandmarkEditError):
        s.validate("left_tragus")
    assert sorted(s.validate_all()) == ["left_medial_canthus", "right_medial_canthus"]
    assert set(s.validated()) == {"right_tragus", "right_medial_canthus", "left_medial_canthus"}
    assert events == [["right_tragus"], ["right_medial_canthus", "left_medial_canthus"]]


def test_validate_all_but_some_is_one_edit():
    s = LandmarkSet.from_result(_result())
    assert s.validate_all(except_names=("right_tragus",)) == ["right_medial_canthus", "left_medial_canthus"]
    assert s.get("right_tragus").status == "auto" and s.undo_label == "validate all"
    s.undo()
    assert s.validated() == {}


def test_move_undo_redo():
    s = LandmarkSet.from_result(_result())
    s.move("right_tragus", [-71.0, 1.0, 0.5], who="dr_a")
    e = s.get("right_tragus")
    assert e.status == "corrected" and e.who == "dr_a"
    np.testing.assert_allclose(e.position_lps, [-71, 1, 0.5], atol=1e-12)
    np.testing.assert_allclose(e.auto_position_lps, [-70, 0, 0], atol=1e-12)
    s.validate("right_tragus")
    assert s.undo() and s.get("right_tragus").status == "corrected"
    assert s.undo()
    assert s.get("right_tragus").status == "auto"
    np.testing.assert_allclose(s.get("right_tragus").position_lps, [-70, 0, 0], atol=1e-12)
    assert not s.undo()
    assert s.redo() and s.get("right_tragus").status == "corrected"
    assert s.redo() and s.get("right_tragus").status == "validated"
    assert not s.redo()
    # a new edit clears the redo stack
    s.undo()
    s.move("right_tragus", [-72.0, 0, 0])
    assert not s.can_redo
    # moving a validated landmark makes it "corrected" again: it must be re-validated
    s.validate("right_tragus")
    s.move("right_tragus", [-73.0, 0, 0])
    assert "right_tragus" not in s.validated()
    with pytest.raises(LandmarkEditError):
        s.move("right_tragus", [np.nan, 0, 0])
    with pytest.raises(LandmarkEditError):
        s.get("nasion")


def test_missing_landmark_can_be_placed_by_hand():
    s = LandmarkSet.from_result(_result())
    s.move("left_tragus", [70.0, 0, 0])
    assert s.get("left_tragus").status == "corrected"
    assert s.undo() and s.get("left_tragus").status == "missing"


def test_a_move_records_how_and_the_cursor_says_whether_the_user_chose_it():
    """``moved_by`` (drag / cursor / typed) is what the panel's rule for a failed search reads; the case's
    ``cursor_picked`` is what "Place at cursor" needs (a new volume or a programmatic move clears it)."""
    from misen_app.core.volume import Volume
    from misen_app.model.case import CaseModel

    s = LandmarkSet.from_result(LandmarkResult({"right_tragus": Landmark("right_tragus", np.zeros(3), 0.9, "auto", {})},
                                               {}, {}))
    assert s.get("right_tragus").moved_by == ""
    s.move("right_tragus", [1.0, 0, 0], how="drag")
    assert s.get("right_tragus").moved_by == "drag" and s.get("right_tragus").to_dict()["moved_by"] == "drag"
    s.move("right_tragus", [2.0, 0, 0])
    assert s.get("right_tragus").moved_by == "typed"
    s.undo()
    assert s.get("right_tragus").moved_by == "drag"
    case = CaseModel()
    case.set_volume(Volume.from_spacing(np.zeros((4, 4, 4), np.float32), (1.0, 1.0, 1.0)))
    assert not case.cursor_picked
    case.set_cursor([1.0, 1.0, 1.0], picked=True)
    case.set_cursor([1.0, 1.0, 2.0], picked=None)     # scrolled on from the clicked point
    assert case.cursor_picked
    case.set_cursor([0.0, 0.0, 0.0])                  # the app moved it
    assert not case.cursor_picked
    case.set_cursor([1.0, 1.0, 1.0], picked=True)
    case.set_volume(Volume.from_spacing(np.ones((4, 4, 4), np.float32), (1.0, 1.0, 1.0)))
    assert not case.cursor_picked
