"""A scriptable fake device for state-machine tests (no hardware, no Qt).

``FakeDeviceSource(camera_id, fps, stall_after=..., lose_after=..., fail_open=...)`` delivers synthetic
frames (the frame index written into the image) and, after a given number of frames, stops delivering
(stalled: the grab blocks until :meth:`resume`) or raises (lost: unplugged), so the tests can check
that one stalled or lost camera is reported while the others keep running.
"""

from __future__ import annotations

import threading

import numpy as np

from misen_app.io.cameras.base import CameraSource


class FakeDeviceSource(CameraSource):
    def __init__(self, camera_id: str, *, fps: float = 50.0, size: tuple[int, int] = (64, 48),
                 stall_after: int | None = None, lose_after: int | None = None, fail_open: bool = False,
                 stall_timeout_s: float = 0.3) -> None:
        super().__init__(camera_id, fps=fps)
        self.size = size
        self.stall_after, self.lose_after, self.fail_open = stall_after, lose_after, fail_open
        self.stall_timeout_s = stall_timeout_s
        self._n = 0
        self._resume = threading.Event()

    def _open(self) -> None:
        if self.fail_open:
            raise OSError(f"{self.camera_id}: no such device")

    def stall_now(self) -> None:
        self.stall_after = self._n
        self._resume.clear()

    def resume(self) -> None:
        self.stall_after = None
        self._resume.set()

    def unplug(self) -> None:
        self.lose_after = self._n

    def _grab(self) -> np.ndarray | None:
        if self.lose_after is not None and self._n >= self.lose_after:
            raise OSError("device unplugged")
        while self.stall_after is not None and self._n >= self.stall_after and not self._stop.is_set():
            if self._resume.wait(0.02):
                break
            if self.lose_after is not None and self._n >= self.lose_after:
                raise OSError("device unplugged")
        w, h = self.size
        img = np.full((h, w, 3), self._n % 256, np.uint8)
        self._n += 1
        return img
