"""Supervisory gating of the burr-hole procedure (thesis 5.5, 5.8), no Qt.

The steps run in a fixed order: incision -> retraction -> drilling -> dura -> instrument insertion. A
step may start only when the previous step has been *confirmed complete by every available sensor*
(thesis 5.8: the Boolean AND of all sensors able to assess the task): the vision verdict and, when the
robot provides them, encoder and force readings (which may be simulated). A step is confirmed when every
sensor registered for it has reported complete; one sensor saying "incomplete" blocks it. A manual
override needs a non-empty reason and a user name and is written to the audit log.

Every vision verdict carries the camera/frame identity it came from; a machine bound to a camera session
(``camera_ids``) refuses verdicts from any other camera.

Audit: :func:`audit` calls ``misen_app.model.audit.record(event, **fields)`` (the app's hash-chained log);
only if that module were missing would it append JSON lines to ``<data dir>/audit/inspection_audit.jsonl``.
"""

from __future__ import annotations

import enum
import json
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from misen_app.model.events import Event

STEPS = ("incision", "retraction", "drilling", "dura", "instrument_insertion")
#: which vision inspection confirms which step
VISION_ACTION = {"incision": "incision", "retraction": "retraction", "drilling": "burrhole"}
#: sensors that can assess each step when present (vision first)
DEFAULT_SENSORS = {
    "incision": ("vision", "encoder"),
    "retraction": ("vision", "encoder", "force"),
    "drilling": ("vision", "force"),
    "dura": ("encoder",),          # no vision inspection of the opened dura yet: encoder or a person
    "instrument_insertion": ("encoder",),
}


class StepState(enum.Enum):
    LOCKED = "locked"          # the previous step is not confirmed
    READY = "ready"            # may start
    RUNNING = "running"
    AWAITING = "awaiting confirmation"  # the robot says done; sensors are being read
    CONFIRMED = "confirmed"
    FAILED = "failed"          # a sensor reported incomplete
    OVERRIDDEN = "overridden"  # confirmed by a person, with a reason, against or without the sensors


class GatingError(RuntimeError):
    """A refused transition (the message says why)."""


def _fallback_audit_path():
    from misen_app.paths import data_dir

    p = data_dir() / "audit"
    p.mkdir(parents=True, exist_ok=True)
    return p / "inspection_audit.jsonl"


def audit(event: str, **fields: Any) -> None:
    """Write one audit record (the shared audit log if present, else our JSON-lines file)."""
    try:
        from misen_app.model import audit as shared  # type: ignore[attr-defined]

        record = getattr(shared, "record", None)
    except ImportError:
        record = None
    if record is not None:
        record(event, **fields)
        return
    line = json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "event": event, **fields}, default=str)
    with open(_fallback_audit_path(), "a", encoding="utf-8") as fh:
        fh.write(line + "\n")


@dataclass
class SensorReport:
    sensor: str
    complete: bool
    detail: str = ""
    source: dict = field(default_factory=dict)   # camera/frame identity for vision
    time_s: float = field(default_factory=time.time)


@dataclass
class Step:
    name: str
    sensors: tuple[str, ...]
    state: StepState = StepState.LOCKED
    reports: dict[str, SensorReport] = field(default_factory=dict)
    override_reason: str | None = None

    def missing(self) -> list[str]:
        return [s for s in self.sensors if s not in self.reports]

    def blocking(self) -> list[str]:
        return [s for s, r in self.reports.items() if not r.complete]


class GatingMachine:
    """The procedure's state machine. ``sensors_present`` names the sensors this rig has (vision is
    always required where the step lists it; encoder/force only when present)."""

    def __init__(self, sensors_present: tuple[str, ...] = ("vision",), camera_ids: tuple[str, ...] | None = None,
                 audit_fn: Callable[..., None] | None = None) -> None:
        self.sensors_present = tuple(sensors_present)
        self.camera_ids = tuple(camera_ids) if camera_ids else None
        self._audit = audit_fn or audit
        self.steps = [Step(n, tuple(s for s in DEFAULT_SENSORS[n] if s in self.sensors_present) or ("manual",))
                      for n in STEPS]
        self.steps[0].state = StepState.READY
        self.changed = Event("gating.changed")
        self.history: list[dict] = []

    # -------------------------------------------------------------------------------- queries
    def step(self, name: str) -> Step:
        for s in self.steps:
            if s.name == name:
                return s
        raise GatingError(f"unknown step {name!r} (steps: {', '.join(STEPS)})")

    @property
    def current(self) -> Step | None:
        """The first step that is not confirmed/overridden (None when all are done)."""
        for s in self.steps:
            if s.state not in (StepState.CONFIRMED, StepState.OVERRIDDEN):
                return s
        return None

    def can_start(self, name: str) -> tuple[bool, str]:
        st = self.step(name)
        i = STEPS.index(name)
        if st.state in (StepState.RUNNING, StepState.AWAITING):
            return False, f"{name} is already {st.state.value}"
        if st.state in (StepState.CONFIRMED, StepState.OVERRIDDEN):
            return False, f"{name} is already done"
        if i > 0:
            prev = self.steps[i - 1]
            if prev.state not in (StepState.CONFIRMED, StepState.OVERRIDDEN):
                why = prev.missing() and f"waiting for {', '.join(prev.missing())}" or (
                    prev.blocking() and f"{', '.join(prev.blocking())} reported incomplete") or prev.state.value
                return False, f"{prev.name} is not confirmed by every sensor ({why})"
        return True, "ok"

    def to_dict(self) -> dict:
        return {"steps": [{"name": s.name, "state": s.state.value, "sensors": list(s.sensors),
                           "reports": {k: {"complete": r.complete, "detail": r.detail, "source": r.source}
                                       for k, r in s.reports.items()},
                           "override_reason": s.override_reason} for s in self.steps],
                "current": self.current.name if self.current else None}

    # -------------------------------------------------------------------------------- transitions
    def _log(self, event: str, **fields: Any) -> None:
        rec = {"event": event, **fields}
        self.history.append(rec)
        self.changed.emit(rec)

    def start(self, name: str) -> None:
        ok, why = self.can_start(name)
        if not ok:
            self._log("start_refused", step=name, reason=why)
            raise GatingError(f"cannot start {name}: {why}")
        st = self.step(name)
        st.state = StepState.RUNNING
        st.reports.clear()
        self._log("started", step=name)

    def finish(self, name: str) -> None:
        """The robot reports the action done: the step now waits for its sensors."""
        st = self.step(name)
        if st.state is not StepState.RUNNING:
            raise GatingError(f"{name} is not running ({st.state.value})")
        st.state = StepState.AWAITING
        self._log("finished", step=name)
        self._evaluate(st)

    def report(self, name: str, sensor: str, complete: bool, detail: str = "", source: dict | None = None) -> None:
        st = self.step(name)
        if st.state not in (StepState.AWAITING, StepState.FAILED, StepState.RUNNING):
            raise GatingError(f"{name} is {st.state.value}: no sensor report expected")
        if sensor not in st.sensors:
            raise GatingError(f"sensor {sensor!r} is not used for {name} (uses {', '.join(st.sensors)})")
        src = dict(source or {})
        if sensor == "vision":
            cam = src.get("camera_id")
            if not src:
                raise GatingError("a vision verdict must name the camera/frame or file it came from")
            if self.camera_ids is not None and cam is not None and cam not in self.camera_ids:
                raise GatingError(f"verdict from camera {cam!r}, but this session uses "
                                  f"{', '.join(self.camera_ids)}: refused")
        st.reports[sensor] = SensorReport(sensor, bool(complete), detail, src)
        self._log("report", step=name, sensor=sensor, complete=bool(complete), source=src)
        if st.state is not StepState.RUNNING:
            self._evaluate(st)

    def report_verdict(self, name: str, verdict: Any) -> None:
        """A :class:`misen_app.core.inspection.Verdict` (or dict with complete/source) as the vision report."""
        d = verdict.to_dict() if hasattr(verdict, "to_dict") else dict(verdict)
        self.report(name, "vision", bool(d["complete"]), d.get("details", {}).get("reason", "")
                    if isinstance(d.get("details"), dict) else "", d.get("source", {}))

    def _evaluate(self, st: Step) -> None:
        if st.blocking():
            st.state = StepState.FAILED
        elif not st.missing() and "manual" not in st.sensors:
            st.state = StepState.CONFIRMED
            self._unlock_next(st)
        else:
            st.state = StepState.AWAITING
        self._log("state", step=st.name, state=st.state.value)

    def _unlock_next(self, st: Step) -> None:
        i = STEPS.index(st.name)
        if i + 1 < len(self.steps) and self.steps[i + 1].state is StepState.LOCKED:
            self.steps[i + 1].state = StepState.READY

    def retry(self, name: str) -> None:
        """After a failed inspection (e.g. incision not deep enough): run the step again."""
        st = self.step(name)
        if st.state is not StepState.FAILED:
            raise GatingError(f"{name} has not failed ({st.state.value})")
        st.state = StepState.RUNNING
        st.reports.clear()
        self._log("retry", step=name)

    def abort(self, name: str, reason: str) -> None:
        """Interrupt a running step (the procedure stops there; nothing later unlocks)."""
        st = self.step(name)
        if st.state not in (StepState.RUNNING, StepState.AWAITING):
            raise GatingError(f"{name} is not running ({st.state.value})")
        st.state = StepState.FAILED
        self._log("aborted", step=name, reason=reason)
        self._audit("inspection.abort", step=name, reason=reason)

    def override(self, name: str, reason: str, user: str) -> None:
        """A person confirms the step without (or against) the sensors. Needs a reason; audited."""
        if not reason or not reason.strip():
            raise GatingError("a manual override needs a reason")
        if not user or not user.strip():
            raise GatingError("a manual override needs the name of the person taking it")
        st = self.step(name)
        if st.state in (StepState.LOCKED,):
            ok, why = self.can_start(name)
            raise GatingError(f"cannot override {name} before it has run: {why}")
        if st.state in (StepState.CONFIRMED, StepState.OVERRIDDEN):
            raise GatingError(f"{name} is already done")
        st.state = StepState.OVERRIDDEN
        st.override_reason = reason.strip()
        reports = {k: {"complete": r.complete, "source": r.source} for k, r in st.reports.items()}
        self._audit("inspection.override", step=name, reason=reason.strip(), user=user.strip(), sensors=reports)
        self._log("overridden", step=name, reason=reason.strip(), user=user.strip())
        self._unlock_next(st)
