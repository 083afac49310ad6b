"""The result of one inspection, bound to the camera frame (or file) it came from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

ACTIONS = ("incision", "retraction", "burrhole")


@dataclass
class Verdict:
    """``complete`` is the decision; ``confidence`` in [0, 1] is how far the evidence is from the decision
    boundary (0 = at the boundary). ``warnings`` name weak evidence. ``source`` identifies the image:
    ``{"camera_id", "frame_index", "timestamp_s"}`` for a live frame or ``{"file": path}``."""

    action: str
    complete: bool
    score: float
    confidence: float
    source: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"unknown action {self.action!r}")

    @property
    def camera_id(self) -> str | None:
        return self.source.get("camera_id")

    def to_dict(self) -> dict[str, Any]:
        return {"action": self.action, "complete": bool(self.complete), "score": float(self.score),
                "confidence": float(self.confidence), "source": dict(self.source), "details": self.details,
                "warnings": list(self.warnings)}


def frame_source(frame: Any) -> dict:
    """The identity of a :class:`misen_app.io.cameras.Frame` (or a dict with the same keys)."""
    if isinstance(frame, dict):
        return dict(frame)
    return {"camera_id": str(frame.camera_id), "frame_index": int(frame.index),
            "timestamp_s": float(frame.timestamp_s)}
