"""The result of one inspection, bound to the camera frame (or file) it came from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

ACTIONS = ("incision", "retraction", "burrhole")
OUTCOMES = ("complete", "incomplete", "uncertain", "not_found")


@dataclass
class Verdict:
    """``complete`` is the decision; ``confidence`` in [0, 1] is how far the evidence is from the decision
    boundary (0 = at the boundary). ``warnings`` name weak evidence. ``source`` identifies the image:
    ``{"camera_id", "frame_index", "timestamp_s"}`` (and the pane's ``"session"``) for a live frame or
    ``{"file": path}``. ``outcome`` is complete | incomplete | uncertain (weak evidence; never complete) |
    not_found (nothing to judge in the image: no retractor, no circle); derived from ``details``."""

    action: str
    complete: bool
    score: float
    confidence: float
    source: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    outcome: str = ""

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"unknown action {self.action!r}")
        if not self.outcome:
            self.outcome = outcome_of({"complete": self.complete, "details": self.details})
        if self.outcome not in OUTCOMES:
            raise ValueError(f"unknown outcome {self.outcome!r}")
        if self.complete and self.outcome != "complete":
            raise ValueError(f"a {self.outcome} verdict cannot be complete")

    @property
    def camera_id(self) -> str | None:
        return self.source.get("camera_id")

    def to_dict(self) -> dict[str, Any]:
        return {"action": self.action, "complete": bool(self.complete), "score": float(self.score),
                "confidence": float(self.confidence), "source": dict(self.source), "details": self.details,
                "warnings": list(self.warnings), "outcome": self.outcome}


def frame_source(frame: Any, now: tuple[float, float] | None = None) -> dict:
    """The identity of a :class:`misen_app.io.cameras.Frame` (or a dict with the same keys), with the
    SHA-256 of its pixels (:func:`image_sha256`: what an override's audit record names, hashed when the
    verdict is made, not later) and ``taken_at``, when it was grabbed as wall-clock time (seconds since the
    epoch, what the state machine compares with the robot's 'done'): the sources stamp frames with
    ``time.monotonic()`` (:class:`~misen_app.io.cameras.base.CameraSource`), converted here with the two
    clocks read together (``now`` = (time.time(), time.monotonic()), for tests)."""
    import time

    if isinstance(frame, dict):
        return dict(frame)
    wall, mono = now if now is not None else (time.time(), time.monotonic())
    src = {"camera_id": str(frame.camera_id), "frame_index": int(frame.index),
           "timestamp_s": float(frame.timestamp_s),
           "taken_at": wall - max(0.0, mono - float(frame.timestamp_s)), "taken_at_from": "camera"}
    if getattr(frame, "image", None) is not None:
        src["image_sha256"] = image_sha256(frame.image)
    return src


def image_sha256(image: Any) -> str:
    """SHA-256 of an image's pixels (shape and dtype included, so a reshaped buffer differs)."""
    import hashlib

    import numpy as np

    a = np.ascontiguousarray(image)
    h = hashlib.sha256(f"{a.shape}{a.dtype.str}".encode())
    h.update(a.data)
    return h.hexdigest()


def outcome_of(d: dict) -> str:
    """complete | incomplete | uncertain | not_found of a verdict dict (a :class:`Verdict`'s, or the JSON of
    ``misen inspect``): the inspectors' own ``outcome``/``status``/``uncertain`` (uncertain never complete)."""
    if d.get("outcome") in OUTCOMES:
        return "incomplete" if d["outcome"] == "complete" and not d.get("complete") else d["outcome"]
    det = d.get("details") if isinstance(d.get("details"), dict) else d
    o = det.get("outcome") or det.get("status")
    if o == "uncertain" or det.get("uncertain"):
        return "uncertain"
    return "complete" if d.get("complete") else "incomplete"
