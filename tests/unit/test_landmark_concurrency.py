"""The eyeball search in its own thread (``pipeline.EYEBALLS_CONCURRENT``) gives the landmarks of the
serial run, and cancelling mid-run still stops the finder (and its thread)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from misen_app.pipelines.progress import CancelToken, Cancelled



@pytest.fixture(scope="module")
def phantom(eyed_head_phantom):
    return eyed_head_phantom


def _run(volume, concurrent: bool, monkeypatch, **kw):
    import misen_app.core.landmarks.pipeline as PL

    monkeypatch.setattr(PL, "EYEBALLS_CONCURRENT", concurrent)
    return PL.localize_landmarks(volume, keep_mesh=False, **kw)


def test_concurrent_eyeball_search_gives_the_serial_landmarks(phantom, monkeypatch):
    serial = _run(phantom.volume, False, monkeypatch)
    threaded = _run(phantom.volume, True, monkeypatch)
    assert set(threaded.landmarks) == set(serial.landmarks) and threaded.missing == serial.missing
    # the eyeballs were found and used (the thread did real work)
    assert any(lm.evidence.get("rule") == "fissure_end" for lm in threaded.landmarks.values())
    for name, lm in serial.landmarks.items():
        other = threaded.landmarks[name]
        np.testing.assert_array_equal(other.position_lps, lm.position_lps)
        assert other.confidence == lm.confidence and other.flagged == lm.flagged
        assert other.evidence.get("flag_reason", "") == lm.evidence.get("flag_reason", "")
    for res in (serial, threaded):
        assert res.timings_s["eyeballs"] > 0 and res.cpu_s["eyeballs"] > 0
        assert res.cpu_s["total"] > 0 and set(res.cpu_s) >= {"surface", "curvature", "canthus", "tragus"}
        # the truth is near (the threaded path is not only equal but right)
        for name in ("right_medial_canthus", "left_medial_canthus"):
            truth = np.asarray(phantom.ground_truth["landmarks"][name])
            assert np.linalg.norm(res.landmarks[name].position_lps - truth) < 3.0


def test_cancel_while_the_eyeball_thread_runs(phantom, monkeypatch):
    tok = CancelToken()
    seen = []

    def progress(f, msg):
        seen.append(msg)
        if msg == "extracting the skin surface":      # the eyeball thread has just been started
            tok.cancel()

    t0 = time.perf_counter()
    with pytest.raises(Cancelled):
        _run(phantom.volume, True, monkeypatch, progress=progress, cancel=tok)
    assert "extracting the skin surface" in seen and "medial canthi" not in seen
    # the thread checks the token too and ends on its own, soon
    deadline = time.perf_counter() + 30.0
    while any(t.name == "misen-landmarks-eyeballs" for t in threading.enumerate()) and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert not any(t.name == "misen-landmarks-eyeballs" for t in threading.enumerate())
    assert time.perf_counter() - t0 < 60.0


def test_background_reraises_in_the_caller():
    from misen_app.core.landmarks.pipeline import _Background

    def boom():
        raise ValueError("no eyeballs here")

    for concurrent in (True, False):
        with pytest.raises(ValueError, match="no eyeballs"):
            _Background(boom, concurrent=concurrent).result()
    assert _Background(lambda a, b: a + b, 2, 3).result() == 5
