"""A landmark entry saved before ``moved_by`` was recorded is read honestly: "never moved" only when that
is certain (the finder's own, or validated where the finder put it), otherwise *not known* -- and a failed
search moved in an unknown way stays marked as a dragged one does (before: every old entry read as
"never moved", so a failed search corrected by an unrecorded drag lost its mark)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.model.landmarks import LandmarkEditError, LandmarkEntry, LandmarkSet


def _old(status, pos, auto=(1.0, 2.0, 3.0)):
    """An entry as written before moved_by existed (no key)."""
    return {"name": "left_tragus", "position": None if pos is None else list(pos), "status": status,
            "confidence": 0.4, "who": "dr_a", "when": "2026-01-01T00:00:00+00:00",
            "evidence": {"flagged": True, "gross_violation": "far from the others"}, "reason": "",
            "auto_position": None if auto is None else list(auto)}


def test_old_entries_say_moved_only_when_known():
    assert LandmarkEntry.from_dict(_old("auto", (1.0, 2.0, 3.0))).moved_by == ""
    assert LandmarkEntry.from_dict(_old("missing", None, None)).moved_by == ""
    assert LandmarkEntry.from_dict(_old("validated", (1.0, 2.0, 3.0))).moved_by == ""   # at the finder's spot
    for status, pos in (("corrected", (4.0, 2.0, 3.0)), ("validated", (4.0, 2.0, 3.0))):
        e = LandmarkEntry.from_dict(_old(status, pos))
        assert e.moved_by is None and e.maybe_dragged, status
        assert np.allclose(e.auto_position_lps, (1.0, 2.0, 3.0)) and e.who == "dr_a"
    assert not LandmarkEntry.from_dict(_old("auto", (1.0, 2.0, 3.0))).maybe_dragged


def test_new_entries_round_trip_and_unknown_stays_unknown():
    s = LandmarkSet([LandmarkEntry("right_tragus", np.array([1.0, 2.0, 3.0]), "auto", 0.9,
                                   auto_position_lps=np.array([1.0, 2.0, 3.0]))])
    s.move("right_tragus", [2.0, 2.0, 3.0], who="dr_b", how="cursor")
    e = s.get("right_tragus")
    back = LandmarkEntry.from_dict(e.to_dict())
    assert back.moved_by == "cursor" and not back.maybe_dragged and np.allclose(back.position_lps, e.position_lps)
    unknown = LandmarkEntry.from_dict(_old("corrected", (4.0, 2.0, 3.0)))
    assert LandmarkEntry.from_dict(unknown.to_dict()).moved_by is None      # written as null, read as null
    with pytest.raises(LandmarkEditError, match="unknown status"):
        LandmarkEntry.from_dict({**_old("auto", (1, 2, 3)), "status": "guessed"})
    with pytest.raises(LandmarkEditError, match="corrected without a position"):
        LandmarkEntry.from_dict(_old("corrected", None))


def test_a_kept_set_saved_before_moved_by_is_read_with_moves_not_known(tmp_path, monkeypatch):
    """The landmark store (reviewed sets kept per CT) reads a file of the earlier format: its corrected
    failed search is 'moved, how not known' (so it stays marked), not 'never moved'."""
    from misen_app.model import landmark_store
    from misen_app.model.identity import VolumeIdentity

    monkeypatch.setenv("MISEN_DATA_DIR", str(tmp_path))
    ident = VolumeIdentity("1.2.3", "ab" * 32, None, (4, 5, 6), "CT")
    s = LandmarkSet([LandmarkEntry("left_tragus", np.array([4.0, 2.0, 3.0]), "corrected", 0.4,
                                   auto_position_lps=np.array([1.0, 2.0, 3.0]), moved_by="drag")])
    s.volume_identity = ident
    path = landmark_store.save(s)
    import json

    doc = json.loads(path.read_text())
    del doc["landmarks"]["left_tragus"]["moved_by"]          # as written before moved_by existed
    path.write_text(json.dumps(doc))
    e = landmark_store.load(ident).get("left_tragus")
    assert e.status == "corrected" and e.moved_by is None and e.maybe_dragged
