"""Camera sources: state machine (running, stalled, lost, finished) with several sources at once."""

from __future__ import annotations

import time

import numpy as np

from misen_app.io.cameras import CameraState
from misen_app.io.cameras.fake import FakeDeviceSource
from misen_app.io.cameras.opencv_source import VideoFileSource, describe_locks, lock_controls


def _wait(pred, timeout=5.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_one_stalled_and_one_lost_camera_while_the_other_keeps_running():
    good = FakeDeviceSource("good", fps=40)
    stall = FakeDeviceSource("stall", fps=40, stall_after=5)
    lost = FakeDeviceSource("lost", fps=40, lose_after=5)
    dead = FakeDeviceSource("dead", fail_open=True)
    srcs = [good, stall, lost, dead]
    for s in srcs:
        s.start()
    try:
        assert _wait(lambda: lost.state is CameraState.LOST)
        assert "unplugged" in lost.message
        assert _wait(lambda: stall.state is CameraState.STALLED)
        assert _wait(lambda: dead.state is CameraState.LOST) and "cannot open" in dead.message
        n0 = good.read_latest().index
        time.sleep(0.3)
        assert good.state is CameraState.RUNNING and good.read_latest().index > n0 + 3
        f = stall.read_latest()
        assert f.index == 4 and int(f.image[0, 0, 0]) == 4
        stall.resume()
        assert _wait(lambda: stall.state is CameraState.RUNNING and stall.read_latest().index > 5)
    finally:
        for s in srcs:
            s.stop()
    assert good.state is CameraState.STOPPED


def test_video_file_source_plays_to_the_end(tmp_path):
    import cv2

    path = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for k in range(7):
        wr.write(np.full((48, 64, 3), 30 * k, np.uint8))
    wr.release()
    src = VideoFileSource(path, realtime=False)
    frames = []
    with src:
        for f in src.frames(timeout_s=3.0):
            frames.append(f)
    assert len(frames) >= 1 and src.state is CameraState.FINISHED
    assert frames[-1].size == (64, 48)
    bad = VideoFileSource(tmp_path / "missing.avi")
    with bad:
        assert _wait(lambda: bad.state is CameraState.LOST)
    assert "no such file" in bad.message


class _FakeCap:
    """A capture whose autofocus cannot be switched off (like many webcams)."""

    def __init__(self):
        self.props = {}

    def set(self, prop, value):
        import cv2

        if prop == cv2.CAP_PROP_AUTOFOCUS:
            return False
        self.props[prop] = value
        return True

    def get(self, prop):
        return self.props.get(prop, 1.0)


def test_lock_report_says_when_autofocus_cannot_be_locked():
    rep = lock_controls(_FakeCap())
    assert rep["autofocus_locked"] is False and rep["auto_exposure_locked"] is True
    assert "autofocus could not be locked" in describe_locks(rep)


def test_simulated_sources_render_once_then_add_noise():
    from misen_app.io.cameras.simulated import rig_sources
    from misen_app.phantoms.camera_rig import SimulatedRig

    rig = SimulatedRig.arc(2, size=(160, 90), seed=0)
    srcs = rig_sources(rig, fps=50, render=False)
    for s in srcs:
        s.start()
    try:
        assert _wait(lambda: all(s.read_latest() is not None and s.read_latest().index > 3 for s in srcs))
        a, b = srcs[0].read_latest(), srcs[0].wait_frame(srcs[0].read_latest().index)
        assert a.image.shape == (90, 160, 3) and not np.array_equal(a.image, b.image)
        assert srcs[0].renders == 1
        rig.set_pose(np.eye(4))
        assert _wait(lambda: srcs[0].renders == 2)
    finally:
        for s in srcs:
            s.stop()
