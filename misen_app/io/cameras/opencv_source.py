"""OpenCV camera sources (no Qt): V4L2 devices and video files, and the source listing.

:class:`DeviceSource` opens ``cv2.VideoCapture(index, cv2.CAP_V4L2)``, asks for the resolution and
frame rate, and tries to lock autofocus (``CAP_PROP_AUTOFOCUS`` = 0, then a fixed ``CAP_PROP_FOCUS``)
and auto-exposure (V4L2: ``CAP_PROP_AUTO_EXPOSURE`` = 1 is "manual"; 0.25 on some backends). Whether
each lock held is read back; when it did not, :attr:`lock_report` and the source's ``message`` say so
("autofocus could not be locked: calibration may drift"), and the camera pane shows it.
:class:`VideoFileSource` plays a file (``cv2.CAP_FFMPEG``) at its own frame rate (or as fast as
possible) and reports FINISHED at the end. A device that stops delivering is STALLED (base class), one
whose ``read()`` fails repeatedly is LOST; the other sources keep running, each on its own thread.
"""

from __future__ import annotations

import glob
import os
from pathlib import Path

import numpy as np

from misen_app.io.cameras.base import IMAGE_SUFFIXES, CameraSource

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v")


class DeviceSource(CameraSource):
    """A V4L2 camera by index (``/dev/videoN``)."""

    def __init__(self, index: int, camera_id: str | None = None, *, width: int | None = None,
                 height: int | None = None, fps: float | None = None, lock_focus: bool = True,
                 lock_exposure: bool = True, focus: float = 0.0, max_failures: int = 30) -> None:
        super().__init__(camera_id or f"video{index}", fps=None)
        self.index = int(index)
        self.req = (width, height, fps)
        self.lock_focus, self.lock_exposure, self.focus = lock_focus, lock_exposure, focus
        self.max_failures = max_failures
        self._cap = None
        self._fails = 0
        self.lock_report: dict[str, bool | None] = {"autofocus_locked": None, "auto_exposure_locked": None}

    def _open(self) -> None:
        import cv2

        cap = cv2.VideoCapture(self.index, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise OSError(f"/dev/video{self.index} cannot be opened (unplugged or busy?)")
        w, h, fps = self.req
        if w and h:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
        if fps:
            cap.set(cv2.CAP_PROP_FPS, fps)
        self._cap = cap
        self.lock_report = lock_controls(cap, self.lock_focus, self.lock_exposure, self.focus)
        self._message = describe_locks(self.lock_report)

    def _grab(self) -> np.ndarray | None:
        ok, img = self._cap.read()
        if not ok or img is None:
            self._fails += 1
            if self._fails >= self.max_failures:
                raise OSError(f"/dev/video{self.index}: {self._fails} failed reads (unplugged?)")
            self._stop.wait(0.05)
            return self._grab() if not self._stop.is_set() else None
        self._fails = 0
        return img

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()


def lock_controls(cap, lock_focus: bool = True, lock_exposure: bool = True, focus: float = 0.0) -> dict:
    """Try to switch autofocus and auto-exposure off; report what held (None: not attempted)."""
    import cv2

    rep: dict[str, bool | None] = {"autofocus_locked": None, "auto_exposure_locked": None}
    if lock_focus:
        ok = bool(cap.set(cv2.CAP_PROP_AUTOFOCUS, 0))
        if ok:
            cap.set(cv2.CAP_PROP_FOCUS, focus)
        rep["autofocus_locked"] = ok and cap.get(cv2.CAP_PROP_AUTOFOCUS) == 0
    if lock_exposure:
        ok = False
        for manual in (1, 0.25):        # V4L2 "manual mode" = 1; some backends use 0.25
            if cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, manual) and abs(cap.get(cv2.CAP_PROP_AUTO_EXPOSURE) - manual) < 1e-6:
                ok = True
                break
        rep["auto_exposure_locked"] = ok
    return rep


def describe_locks(rep: dict) -> str:
    msgs = []
    if rep.get("autofocus_locked") is False:
        msgs.append("autofocus could not be locked: the calibration may drift (fix the focus by hand)")
    if rep.get("auto_exposure_locked") is False:
        msgs.append("auto-exposure could not be locked")
    return "; ".join(msgs)


class VideoFileSource(CameraSource):
    """A video file; ``realtime`` paces frames at the file's rate, ``loop`` restarts at the end."""

    def __init__(self, path: str | Path, camera_id: str | None = None, *, realtime: bool = True,
                 loop: bool = False) -> None:
        self.path = Path(path)
        super().__init__(camera_id or self.path.stem, fps=None)
        self.realtime, self.loop = realtime, loop
        self._cap = None

    def _open(self) -> None:
        import cv2

        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such file")
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            raise OSError(f"{self.path}: not a readable video")
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if self.realtime and fps and fps > 0 else None
        self._cap = cap

    def _grab(self) -> np.ndarray | None:
        import cv2

        ok, img = self._cap.read()
        if not ok:
            if self.loop:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = self._cap.read()
            if not ok:
                return None
        return img

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()


def list_devices(max_devices: int = 8) -> list[dict]:
    """V4L2 devices that open, with their default resolution (probing does not grab for long)."""
    import cv2

    out = []
    nodes = sorted(glob.glob("/dev/video*"))
    indices = sorted({int(n[len("/dev/video"):]) for n in nodes if n[len("/dev/video"):].isdigit()})
    for i in indices[:max_devices]:
        cap = cv2.VideoCapture(i, cv2.CAP_V4L2)
        try:
            if cap.isOpened():
                out.append({"id": f"video{i}", "kind": "device", "index": i, "path": f"/dev/video{i}",
                            "resolution": [int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                                           int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))],
                            "fps": float(cap.get(cv2.CAP_PROP_FPS) or 0.0),
                            "description": f"V4L2 /dev/video{i}"})
        finally:
            cap.release()
    return out


def list_sources(max_devices: int = 8, folders=(), files=()) -> dict:
    """Everything ``misen cameras list`` shows: devices, given files/folders, the simulated rig."""
    import cv2

    vids = []
    for f in files:
        p = Path(f)
        cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG) if p.is_file() else None
        ok = cap is not None and cap.isOpened()
        vids.append({"id": p.stem, "kind": "file", "path": str(p), "readable": ok,
                     "resolution": [int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))] if ok else None,
                     "frames": int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0,
                     "fps": float(cap.get(cv2.CAP_PROP_FPS)) if ok else 0.0,
                     "description": "video file" if ok else "not a readable video"})
        if cap is not None:
            cap.release()
    fold = []
    for d in folders:
        p = Path(d)
        n = len([x for x in p.iterdir() if x.suffix.lower() in IMAGE_SUFFIXES]) if p.is_dir() else 0
        fold.append({"id": p.name, "kind": "folder", "path": str(p), "images": n,
                     "description": f"{n} images" if p.is_dir() else "not a folder"})
    from misen_app.phantoms.camera_rig import DEFAULT_SIZE

    sim = [{"id": f"sim{i}", "kind": "simulated", "resolution": list(DEFAULT_SIZE),
            "description": "simulated rig camera (head phantom, known calibration)"} for i in range(5)]
    return {"devices": list_devices(max_devices) if os.name == "posix" else [], "files": vids, "folders": fold,
            "simulated": sim}
