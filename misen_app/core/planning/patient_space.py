"""A plan carried into patient space through an image-to-patient registration.

The registration is a 4x4 ``ct_to_patient`` rigid transform (CT LPS mm -> patient/robot mm) with the
CT positions of the fiducials it was computed from and their RMS localisation error (FLE). The predicted
target registration error along the path is Fitzpatrick, West & Maurer 1998, Eq. 46, evaluated by
:func:`misen_app.core.registration.errors.tre_fitzpatrick_1998` (engineer 4's error theory) at the
target and at points along the trajectory.

:func:`registration_from_json` reads either this module's own form
``{"ct_to_patient": 4x4, "fiducials_ct": [[x, y, z], ...], "fle_mm": f}`` or the JSON printed by
``misen register --json`` (``"matrix"`` = 4x4 moving (CT) -> fixed (patient), ``"fle_estimate"`` and the
fiducials as ``"moving_points"``/``"fiducials_moving"``/``"fiducials_ct"``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from misen_app.core.planning.trajectory import Trajectory


class PlanRegistrationError(ValueError):
    """A registration that cannot be used for the plan (bad matrix, missing fiducials)."""


@dataclass(frozen=True)
class PlanRegistration:
    """``ct_to_patient``: 4x4 matrix mapping CT LPS mm to patient (robot) mm. ``fiducials_ct`` (N, 3)
    in CT LPS mm (may be empty: then no TRE prediction), ``fle_mm`` RMS FLE, ``fre_mm`` RMS FRE if known,
    ``source`` where it came from."""

    ct_to_patient: np.ndarray
    fiducials_ct: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fle_mm: float = float("nan")
    fre_mm: float = float("nan")
    source: str = ""

    def __post_init__(self) -> None:
        m = np.asarray(self.ct_to_patient, dtype=float)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1]):
            raise PlanRegistrationError("ct_to_patient must be a finite 4x4 homogeneous matrix")
        r = m[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise PlanRegistrationError("ct_to_patient must be a rigid transform (rotation + translation)")
        f = np.asarray(self.fiducials_ct, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(f)):
            raise PlanRegistrationError("fiducials contain non-finite values")
        object.__setattr__(self, "ct_to_patient", m)
        object.__setattr__(self, "fiducials_ct", f)
        object.__setattr__(self, "fle_mm", float(self.fle_mm) if self.fle_mm is not None else float("nan"))
        object.__setattr__(self, "fre_mm", float(self.fre_mm) if self.fre_mm is not None else float("nan"))

    @property
    def can_predict_tre(self) -> bool:
        return len(self.fiducials_ct) >= 3 and np.isfinite(self.fle_mm) and self.fle_mm >= 0

    def to_patient(self, points_ct) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points_ct, dtype=float))
        return p @ self.ct_to_patient[:3, :3].T + self.ct_to_patient[:3, 3]

    def predicted_tre_mm(self, points_ct) -> np.ndarray:
        """Predicted RMS TRE (mm) at CT points (N, 3); NaN when fiducials/FLE are missing."""
        p = np.atleast_2d(np.asarray(points_ct, dtype=float))
        if not self.can_predict_tre:
            return np.full(len(p), np.nan)
        from misen_app.core.registration.errors import tre_fitzpatrick_1998

        return np.atleast_1d(tre_fitzpatrick_1998(self.fiducials_ct, self.fle_mm, p))

    def to_dict(self) -> dict:
        return {"ct_to_patient": self.ct_to_patient.tolist(), "fiducials_ct": self.fiducials_ct.tolist(),
                "fle_mm": None if not np.isfinite(self.fle_mm) else self.fle_mm,
                "fre_mm": None if not np.isfinite(self.fre_mm) else self.fre_mm, "source": self.source}

    @classmethod
    def from_dict(cls, d: dict, source: str = "") -> "PlanRegistration":
        return registration_from_mapping(d, source=source)


def _first(d: dict, keys):
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    return None


def registration_from_mapping(d: dict, source: str = "") -> PlanRegistration:
    """Parse either form described in the module docstring."""
    if not isinstance(d, dict):
        raise PlanRegistrationError("registration JSON must be an object")
    reg = d.get("registration") if isinstance(d.get("registration"), dict) else d
    m = _first(reg, ("ct_to_patient", "matrix", "moving_to_fixed"))
    if m is None:
        raise PlanRegistrationError("registration JSON has no 'ct_to_patient' or 'matrix' 4x4")
    fid = _first(reg, ("fiducials_ct", "moving_points", "fiducials_moving", "moving"))
    if isinstance(fid, dict):  # {"id": [x, y, z]}
        fid = list(fid.values())
    if fid is None and isinstance(reg.get("fiducials"), list):
        items = reg["fiducials"]
        if items and isinstance(items[0], dict):
            fid = [_first(it, ("ct", "moving", "image", "position_ct")) for it in items]
            fid = None if any(v is None for v in fid) else fid
        elif items and all(isinstance(v, str) for v in items):
            fid = None  # ids only (``misen register --json``): positions come from "fiducials_ct"
        else:
            fid = items
    fle = _first(reg, ("fle_mm", "fle_estimate_mm", "fle_estimate", "fle_rms_mm", "fle"))
    fre = _first(reg, ("fre_mm", "fre_rms_mm"))
    if isinstance(fre, (list, tuple)):
        fre = float(np.sqrt(np.mean(np.square(fre)))) if fre else None
    try:
        return PlanRegistration(np.asarray(m, dtype=float), np.asarray(fid if fid is not None else np.zeros((0, 3)),
                                                                       dtype=float),
                                float(fle) if fle is not None else float("nan"),
                                float(fre) if fre is not None else float("nan"),
                                source=source or str(reg.get("source", "")))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, PlanRegistrationError):
            raise
        raise PlanRegistrationError(f"registration JSON is malformed: {exc}") from None


def registration_from_case(reg) -> PlanRegistration | None:
    """A :class:`PlanRegistration` from whatever ``case.registration`` holds: a PlanRegistration, a
    registration session/result with ``ct_to_patient`` (or ``matrix``), fiducials from
    ``overlay_fiducials()`` or ``moving_points``, and ``fle_estimate_mm``; None when it has no transform."""
    if reg is None or isinstance(reg, PlanRegistration):
        return reg
    m = getattr(reg, "ct_to_patient", None)
    if m is None:
        m = getattr(reg, "matrix", None)
    if m is None:
        return None
    fid = np.zeros((0, 3))
    fn = getattr(reg, "overlay_fiducials", None)
    if callable(fn):
        try:
            fid = np.asarray(fn()[0], float).reshape(-1, 3)
        except Exception:  # noqa: BLE001 - no fiducials: no TRE prediction, the transform still applies
            fid = np.zeros((0, 3))
    elif getattr(reg, "moving_points", None) is not None:
        fid = np.asarray(reg.moving_points, float).reshape(-1, 3)
    fle = getattr(reg, "fle_estimate_mm", None)
    fre = getattr(reg, "fre_rms_mm", None)
    try:
        return PlanRegistration(np.asarray(m, float), fid, float(fle) if fle is not None else float("nan"),
                                float(fre) if fre is not None else float("nan"), source="registration panel")
    except PlanRegistrationError:
        return None


def registration_from_json(path, document=None) -> PlanRegistration:
    """The registration of the JSON file ``path`` (``document``: its JSON, already read, not read again);
    errors name the file."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8")) if document is None else document
    except (OSError, json.JSONDecodeError) as exc:
        raise PlanRegistrationError(f"cannot read registration {p.name}: {exc}") from None
    try:
        return registration_from_mapping(d, source=p.name)
    except PlanRegistrationError as exc:  # name the file: the user may have given the wrong one
        raise PlanRegistrationError(f"registration {p.name}: {exc}") from None


@dataclass(frozen=True)
class PatientSpaceTrajectory:
    """A trajectory in patient space: entry/target/direction (patient mm), predicted RMS TRE at the
    target and along the path (``s_mm`` from the entry, ``tre_mm``), its maximum."""

    entry_patient: np.ndarray
    target_patient: np.ndarray
    direction_patient: np.ndarray
    predicted_tre_at_target_mm: float
    predicted_tre_at_entry_mm: float
    s_mm: np.ndarray
    tre_mm: np.ndarray
    max_tre_along_path_mm: float


def trajectory_in_patient_space(traj: Trajectory, reg: PlanRegistration, step_mm: float = 2.0
                                ) -> PatientSpaceTrajectory:
    e, t = reg.to_patient(np.stack([traj.entry_lps, traj.target_lps]))
    d = reg.ct_to_patient[:3, :3] @ traj.direction
    s, pts = traj.sample_path(step_mm)
    tre = reg.predicted_tre_mm(pts)
    return PatientSpaceTrajectory(e, t, d, float(tre[-1]), float(tre[0]), s, tre,
                                  float(np.nanmax(tre)) if np.isfinite(tre).any() else float("nan"))
