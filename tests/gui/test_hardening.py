"""Hardening of the main window (issue 13/14 leftovers and a hurried user's walkthrough)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from misen_app.core.volume import Volume

pytestmark = pytest.mark.gui


def _fresh_volume(value: float = 0.0) -> Volume:
    a = np.full((40, 64, 64), value, np.float32)
    a[10:30, 20:44, 20:44] = 1000.0
    return Volume.from_spacing(a, (1.0, 1.0, 2.0), (-32.0, -32.0, -40.0),
                               metadata={"series_instance_uid": f"1.2.826.0.9.{int(value) + 5}",
                                         "description": "fresh"})


def test_volume_hash_off_the_gui_thread_and_plan_creation_does_not_rehash(window, qtbot, monkeypatch):
    """Before: Plan.for_volume hashed the whole volume on the GUI thread each time a plan was created."""
    from misen_app.core.planning.plan_file import Plan

    threads = []
    real = Volume.content_sha256
    monkeypatch.setattr(Volume, "content_sha256",
                        lambda self: threads.append(threading.current_thread().name) or real(self))
    vol = _fresh_volume(3.0)
    window.load_volume(vol, {})  # a volume handed in directly (the loading jobs hash in their worker)
    qtbot.waitUntil(vol.identity_sha256_cached, timeout=30000)
    assert threads and threading.main_thread().name not in threads, threads
    n = len(threads)
    plan = Plan.for_volume(window.case.volume)  # what the planning panel does on the GUI thread
    assert plan.volume["sha256"] == window.case.volume_identity.sha256 == real(vol)
    assert len(threads) == n  # nothing re-hashed
