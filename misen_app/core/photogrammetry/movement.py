"""Patient-movement monitoring from re-triangulated landmarks (no Qt).

After registration, every new triangulation of the landmarks is compared with their registered
positions. A landmark is *displaced* when its shift exceeds both the threshold (default 2 mm) and its
own noise level (``n_sigma`` x the RMS of its 3D covariance, so a weakly triangulated landmark cannot
fire on noise); the alarm goes on when some landmark stays displaced for longer than the debounce time
(default 0.5 s; samples are timestamped, so simulated time works) and off again only when every
landmark is back under the threshold for the same time (hysteresis). Alarm changes are reported to
listeners (pane border, status bar, sound hook).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np


@dataclass
class MovementState:
    time_s: float
    alarm: bool
    shifts_mm: dict[str, float]
    displaced: list[str]
    max_shift_mm: float
    since_s: float | None = None       # when the current excess started

    def to_dict(self) -> dict:
        return {"time_s": self.time_s, "alarm": self.alarm, "shifts_mm": dict(self.shifts_mm),
                "displaced": list(self.displaced), "max_shift_mm": self.max_shift_mm}


@dataclass
class MovementMonitor:
    reference: Mapping[str, np.ndarray]            # registered landmark positions (rig frame)
    threshold_mm: float = 2.0
    debounce_s: float = 0.5
    n_sigma: float = 3.0
    session: dict = field(default_factory=dict)
    listeners: list[Callable[[MovementState], None]] = field(default_factory=list)
    alarm: bool = False
    alarm_time_s: float | None = None
    _excess_since: float | None = None
    _clear_since: float | None = None
    history: list[MovementState] = field(default_factory=list)
    keep_history: int = 2000

    def update(self, time_s: float, positions: Mapping[str, np.ndarray | None],
               covariances: Mapping[str, np.ndarray] | None = None, session: dict | None = None) -> MovementState:
        """Feed one re-triangulation (missing landmarks are skipped)."""
        if session is not None and self.session and session.get("calibration_sha256") != self.session.get(
                "calibration_sha256"):
            raise ValueError("movement monitoring: the triangulation comes from another camera session")
        shifts, displaced = {}, []
        for name, ref in self.reference.items():
            p = positions.get(name)
            if p is None:
                continue
            d = float(np.linalg.norm(np.asarray(p, float) - np.asarray(ref, float)))
            shifts[name] = d
            noise = 0.0
            if covariances is not None and covariances.get(name) is not None:
                noise = self.n_sigma * float(np.sqrt(np.trace(np.asarray(covariances[name], float))))
            if d > max(self.threshold_mm, noise):
                displaced.append(name)
        if displaced:
            self._clear_since = None
            if self._excess_since is None:
                self._excess_since = time_s
        else:
            self._excess_since = None
            if self._clear_since is None:
                self._clear_since = time_s
        changed = False
        if not self.alarm and self._excess_since is not None and time_s - self._excess_since >= self.debounce_s:
            self.alarm, self.alarm_time_s, changed = True, time_s, True
        elif self.alarm and self._clear_since is not None and time_s - self._clear_since >= self.debounce_s:
            self.alarm, changed = False, True
        st = MovementState(time_s, self.alarm, shifts, displaced, max(shifts.values(), default=0.0),
                           self._excess_since)
        self.history.append(st)
        if len(self.history) > self.keep_history:
            del self.history[: len(self.history) - self.keep_history]
        if changed:
            for fn in list(self.listeners):
                fn(st)
        return st

    def rebase(self, reference: Mapping[str, np.ndarray]) -> None:
        """After a re-registration: new reference positions, alarm cleared."""
        self.reference = dict(reference)
        self.alarm, self.alarm_time_s, self._excess_since, self._clear_since = False, None, None, None
