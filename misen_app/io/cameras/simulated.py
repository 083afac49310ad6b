"""Simulated rig cameras as :class:`CameraSource` objects (no Qt).

Each :class:`SimulatedCameraSource` shows one camera of a :class:`misen_app.phantoms.camera_rig.SimulatedRig`:
the head is rendered (VTK, off-screen) when the patient pose changes, and every frame is that image
plus fresh sensor noise (a bank of pre-drawn noise fields, cycled with random offsets, so a 1280x720
stream costs a copy and an add, not a render). The rig's ``pose_version`` tells a camera to re-render,
so moving the patient (:meth:`SimulatedRig.set_pose`) moves it in every pane.
"""

from __future__ import annotations

import numpy as np

from misen_app.io.cameras.base import CameraSource


class SimulatedCameraSource(CameraSource):
    def __init__(self, rig, camera_id: str, *, fps: float | None = 30.0, noise_bank: int = 4,
                 seed: int = 0, render: bool = True) -> None:
        super().__init__(camera_id, fps=fps)
        self.rig = rig
        self.model = rig.camera(camera_id)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, int(camera_id.strip("cam") or 0)
                                                                   if camera_id.strip("cam").isdigit() else 0]))
        self._bank_n = noise_bank
        self._bank: list[np.ndarray] = []
        self._base: np.ndarray | None = None
        self._version = -1
        self.render_enabled = render
        self.renders = 0
        self._last_k = -1

    @property
    def resolution(self) -> tuple[int, int]:
        return self.model.image_size

    def _open(self) -> None:
        w, h = self.model.image_size
        sd = self.rig.noise_grey
        self._bank = [np.clip(self._rng.normal(0, sd, (h, w, 3)), -127, 127).astype(np.int16)
                      for _ in range(self._bank_n)]

    def _grab(self) -> np.ndarray | None:
        if self._base is None or self._version != self.rig.pose_version:
            self._version = self.rig.pose_version
            if self.render_enabled:
                self._base = self.rig.render_head(self.camera_id, noise=False)
            else:
                w, h = self.model.image_size
                yy, xx = np.mgrid[0:h, 0:w]
                self._base = np.dstack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)),
                                        np.full_like(xx, 128)]).astype(np.uint8)
            self.renders += 1
        # a different noise field from the last frame's (picking any of 4 repeated a frame one time in 4)
        n = len(self._bank)
        k = int(self._rng.integers(n - 1)) if n > 1 else 0
        if n > 1 and k >= self._last_k >= 0:
            k += 1
        self._last_k = k
        noise = self._bank[k]
        out = self._base.astype(np.int16)
        out += noise
        np.clip(out, 0, 255, out=out)
        return out.astype(np.uint8)


def rig_sources(rig, fps: float | None = 30.0, render: bool = True) -> list[SimulatedCameraSource]:
    return [SimulatedCameraSource(rig, c.id, fps=fps, render=render) for c in rig.cameras]
