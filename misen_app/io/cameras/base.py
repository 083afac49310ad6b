"""The camera-source contract (no Qt).

Every source (OpenCV/V4L2 device, video file, image folder, simulated VTK rig) is a
:class:`CameraSource`: it has a stable ``camera_id``, a ``resolution`` (width, height) in pixels,
a reported :class:`CameraState`, and yields :class:`Frame` objects. Consumers (camera grid, calibration,
triangulation, visual inspection) only call :meth:`CameraSource.read_latest` (non-blocking, newest
frame or ``None``) or :meth:`CameraSource.frames` (blocking iterator); they never touch threads.

Images are ``numpy.uint8`` arrays, BGR (OpenCV order), shape (h, w, 3); grey sources give (h, w).
Pixel convention as OpenCV: u right, v down, origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import abc
import enum
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np


class CameraState(enum.Enum):
    """What a source reports about itself."""

    STOPPED = "stopped"
    RUNNING = "running"
    STALLED = "stalled"  # no new frame for longer than the source's stall timeout
    LOST = "lost"  # the device or file went away or failed; will not recover by itself
    FINISHED = "finished"  # a finite source (file, folder) delivered its last frame


@dataclass(frozen=True)
class Frame:
    """One image from one camera."""

    camera_id: str
    index: int  # 0-based frame counter of this source
    timestamp_s: float  # time.monotonic() when grabbed, by every source (frame_source turns it into clock time)
    image: np.ndarray = field(repr=False)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[0])


class CameraSource(abc.ABC):
    """Base class. Subclasses implement :meth:`_grab` (return the next image or ``None`` at end);
    the base runs it on its own daemon thread after :meth:`start`, keeps the newest frame, and
    tracks the state (a grab that raises -> LOST; no frame for ``stall_timeout_s`` -> STALLED)."""

    stall_timeout_s: float = 2.0

    def __init__(self, camera_id: str, *, fps: float | None = None) -> None:
        self.camera_id = camera_id
        self.fps = fps
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._count = 0
        self._state = CameraState.STOPPED
        self._message = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_frame_time = 0.0
        self._new = threading.Condition(self._lock)

    # -- subclass API -------------------------------------------------------------------------
    def _open(self) -> None:
        """Open the device/file; raise on failure."""

    @abc.abstractmethod
    def _grab(self) -> np.ndarray | None:
        """Return the next image (blocking is fine), or None when a finite source has ended."""

    def _close(self) -> None:
        """Release the device/file."""

    @property
    def resolution(self) -> tuple[int, int] | None:
        """(width, height) of the frames, once known."""
        f = self._latest
        return f.size if f is not None else None

    # -- public API ---------------------------------------------------------------------------
    @property
    def state(self) -> CameraState:
        with self._lock:
            if self._state is CameraState.RUNNING and self._last_frame_time and (
                time.monotonic() - self._last_frame_time > self.stall_timeout_s
            ):
                return CameraState.STALLED
            return self._state

    @property
    def message(self) -> str:
        """Human-readable detail of the state (why it was lost, what could not be locked, ...)."""
        return self._message

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.camera_id}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        with self._lock:
            if self._state is CameraState.RUNNING:
                self._state = CameraState.STOPPED
            self._new.notify_all()

    def read_latest(self) -> Frame | None:
        """The newest frame (non-blocking), or None if none has arrived yet."""
        with self._lock:
            return self._latest

    def wait_frame(self, after_index: int = -1, timeout_s: float = 1.0) -> Frame | None:
        """Block until a frame newer than ``after_index`` arrives (or timeout / end)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._latest is None or self._latest.index <= after_index:
                left = deadline - time.monotonic()
                if left <= 0 or self._state in (CameraState.LOST, CameraState.FINISHED, CameraState.STOPPED) and (
                    self._thread is None or not self._thread.is_alive()
                ):
                    return None
                self._new.wait(min(left, 0.05))
            return self._latest

    def frames(self, timeout_s: float = 5.0) -> Iterator[Frame]:
        """Every frame in order as it arrives (may skip frames when the consumer is slow)."""
        last = -1
        while True:
            f = self.wait_frame(last, timeout_s)
            if f is None:
                return
            last = f.index
            yield f

    def __enter__(self) -> "CameraSource":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- thread -------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._open()
        except Exception as exc:  # noqa: BLE001 - reported as state, the other cameras keep running
            with self._lock:
                self._state, self._message = CameraState.LOST, f"cannot open: {exc}"
                self._new.notify_all()
            return
        with self._lock:
            self._state = CameraState.RUNNING
            self._last_frame_time = time.monotonic()
        period = 1.0 / self.fps if self.fps else 0.0
        try:
            while not self._stop.is_set():
                t0 = time.monotonic()
                try:
                    img = self._grab()
                except Exception as exc:  # noqa: BLE001
                    with self._lock:
                        self._state, self._message = CameraState.LOST, f"grab failed: {exc}"
                        self._new.notify_all()
                    return
                if img is None:
                    with self._lock:
                        self._state = CameraState.FINISHED
                        self._new.notify_all()
                    return
                now = time.monotonic()
                with self._lock:
                    self._latest = Frame(self.camera_id, self._count, now, img)
                    self._count += 1
                    self._last_frame_time = now
                    self._new.notify_all()
                if period:
                    self._stop.wait(max(0.0, period - (time.monotonic() - t0)))
        finally:
            try:
                self._close()
            except Exception:  # noqa: BLE001
                pass


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class ImageFolderSource(CameraSource):
    """Images of a folder in name order, one frame each (``loop=True`` starts again at the end)."""

    def __init__(self, folder: str | Path, camera_id: str | None = None, *, fps: float | None = 30.0,
                 loop: bool = False) -> None:
        self.folder = Path(folder)
        super().__init__(camera_id or self.folder.name, fps=fps)
        self.loop = loop
        self._files: list[Path] = []
        self._pos = 0

    def _open(self) -> None:
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: not a folder")
        self._files = sorted(p for p in self.folder.iterdir()
                             if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise FileNotFoundError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")

    def _grab(self) -> np.ndarray | None:
        import cv2

        unreadable = 0
        while not self._stop.is_set():
            if self._pos >= len(self._files):
                if not self.loop:
                    return None
                self._pos = 0
            path = self._files[self._pos]
            self._pos += 1
            if unreadable >= len(self._files):   # a whole pass without one image: do not spin for ever
                raise ValueError(f"none of the {len(self._files)} images can be read (e.g. {path.name})")
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is not None:
                if img.dtype != np.uint8:
                    img = cv2.convertScaleAbs(img, alpha=255.0 / max(1, int(img.max())))
                if img.ndim == 3 and img.shape[2] == 4:
                    img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
                return img
            self._message = f"{path.name}: not a readable image (skipped)"
            unreadable += 1
        return None
