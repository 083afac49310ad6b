"""Two canal-axis hypotheses giving tragi far apart (``tragus._pick_hypotheses``): when exactly one shows a
tragus (a convex-peak cluster on the flap, a defined apex) and the other does not, the evidence decides and
the pick is not flagged (``resolved``); when both or neither show one, it stays flagged. The two picks are
given (``_pick_tragus`` replaced): the decision rule is what is tested."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.landmarks import tragus as T
from misen_app.core.landmarks.tragus import EarCanal, TragusPick

CANAL = EarCanal("left", True, np.array([70.0, 0.0, 0.0]), np.array([50.0, 0.0, 0.0]), 20.0, 600.0, 0, "ear canal found",
                 axis_lps=np.array([0.94, 0.34, 0.0]), axis_source="canal", opening_alt_lps=np.array([70.0, -8.0, 0.0]))


def _pick(pos, n_flap, weak="", rule="flap_cluster"):
    return TragusPick(True, np.asarray(pos, float), 0, max(n_flap, 1), 0.03, 8.0, "r", weak, rule, n_flap)


def _decide(monkeypatch, on_canal: TragusPick, on_line: TragusPick) -> TragusPick:
    monkeypatch.setattr(T, "_pick_tragus", lambda pts, g, cl, canal, *a, **k:
                        on_canal if canal.axis_source == "canal" else on_line)
    monkeypatch.setattr(T, "_same_bump", lambda *a, **k: None)     # two separate bumps
    return T._pick_hypotheses(np.zeros((10, 3)), np.zeros(10), [], CANAL, lambda p: p, np.array([1.0, 0.0, 0.0]))


def test_the_hypothesis_with_the_evidence_is_kept_unflagged(monkeypatch):
    # tuning seed 30 at 1 mm: the canal's pick on a cluster of 118 flap vertices, the line's on bare skin
    right, wrong = [78.0, -6.0, 0.0], [74.0, 10.0, 0.0]
    p = _decide(monkeypatch, _pick(right, 118), _pick(wrong, 0, "no convex-peak cluster near the ear canal", "flap_skin"))
    assert not p.weak and "apart" in p.resolved and "canal's axis" in p.resolved
    np.testing.assert_allclose(p.position_lps, right)
    # seed 33: the canal's pick with an ill-defined apex on 27 vertices, the line's on 112
    p = _decide(monkeypatch, _pick(wrong, 27, "apex ill-defined"), _pick(right, 112))
    assert not p.weak and "inter-canal line" in p.resolved
    np.testing.assert_allclose(p.position_lps, right)


@pytest.mark.parametrize("a, b", [
    ((118, ""), (90, "")),                      # both show a tragus: which is right is not known
    ((20, "apex ill-defined"), (0, "no cluster")),   # neither does
    ((30, ""), (25, "apex ill-defined")),       # the strong one has barely more evidence
])
def test_unresolved_disagreement_stays_flagged(monkeypatch, a, b):
    p = _decide(monkeypatch, _pick([78.0, -6.0, 0.0], a[0], a[1]), _pick([74.0, 10.0, 0.0], b[0], b[1]))
    assert "apart" in p.weak and not p.resolved
