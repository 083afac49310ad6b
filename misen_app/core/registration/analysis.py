"""One call from two point sets to the full error analysis a clinician reads (and ``misen register`` prints).

:func:`analyse` pairs ``moving`` (image/CT, LPS mm) and ``fixed`` (patient space) points by id, registers
on the fiducials (weighted SVD, thesis Eq. 3.8-3.14), treats every other common id as a target, and
reports FRE per fiducial, the FLE estimate (Fitzpatrick 1998 Eq. 10), measured TRE at the targets, the
first-order predicted TRE at them (Danilchenko & Fitzpatrick 2011 with the estimated FLE; equal to the
1998 formula for equal weights) and leave-one-out residuals.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from misen_app.core.registration.errors import tre_model
from misen_app.core.registration.loo import LeaveOneOutResult, leave_one_out
from misen_app.core.registration.rigid import RegistrationError, RegistrationResult, register_by_id


@dataclass(frozen=True)
class RegistrationAnalysis:
    """Registration plus error analysis. Dicts are keyed by point id, values mm."""

    result: RegistrationResult
    target_ids: tuple[str, ...]
    tre_mm: dict[str, float]
    predicted_tre_mm: dict[str, float]
    loo: LeaveOneOutResult
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def fle_estimate_mm(self) -> float:
        return self.result.fle_estimate_mm

    def tre_stats(self) -> dict[str, float]:
        v = np.array(list(self.tre_mm.values()), dtype=float)
        if v.size == 0:
            return {"mean": float("nan"), "sd": float("nan"), "min": float("nan"), "max": float("nan"),
                    "rms": float("nan")}
        return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0,
                "min": float(v.min()), "max": float(v.max()), "rms": float(np.sqrt(np.mean(v ** 2)))}

    def payload(self) -> dict:
        """The ``misen register --json`` document."""
        r = self.result
        stats = self.tre_stats()
        return {
            "matrix": r.matrix.tolist(),
            "rotation": r.rotation.tolist(),
            "translation": r.translation.tolist(),
            "fiducials": list(r.ids),
            # Fiducial positions in both frames, so the document alone carries a usable registration
            # (``misen plan check --registration`` predicts TRE from ``fiducials_ct`` and the FLE).
            "fiducials_ct": r.moving_points.tolist(),
            "fiducials_patient": r.fixed_points.tolist(),
            "weights": {i: float(w) for i, w in zip(r.ids, r.weights)},
            "fre": {"per_fiducial": r.fre_by_id(), "rms": r.fre_rms_mm, "mean": r.fre_mean_mm,
                    "weighted": r.fre_weighted_mm},
            "fle_estimate": r.fle_estimate_mm,
            "tre": {"per_target": dict(self.tre_mm), **stats},
            "predicted_tre": {"per_target": dict(self.predicted_tre_mm),
                              "fle_mm": r.fle_estimate_mm},
            "leave_one_out": self.loo.by_id(),
            "leave_one_out_outliers": list(self.loo.outliers),
            "warnings": list(self.warnings),
        }


def analyse(moving: Mapping[str, Sequence[float]], fixed: Mapping[str, Sequence[float]],
            fiducials: Sequence[str] | None = None, weights: Mapping[str, float] | None = None,
            fle_mm: float | None = None) -> RegistrationAnalysis:
    """Register and analyse. ``fiducials`` default: every id present in both sets (then no targets).
    ``fle_mm`` overrides the FRE-based FLE estimate for the predicted TRE."""
    mov = {str(k): np.asarray(v, dtype=float) for k, v in moving.items()}
    fix = {str(k): np.asarray(v, dtype=float) for k, v in fixed.items()}
    common = [k for k in mov if k in fix]
    if fiducials is None:
        fid = common
    else:
        fid = [str(f) for f in fiducials]
    result = register_by_id(mov, fix, fid, weights)
    targets = tuple(k for k in common if k not in set(result.ids))
    tre = {}
    for k in targets:
        tre[k] = float(np.linalg.norm(result.apply(mov[k]) - fix[k]))
    warnings = list(result.warnings)
    fle = result.fle_estimate_mm if fle_mm is None else float(fle_mm)
    pred: dict[str, float] = {}
    if targets and np.isfinite(fle):
        try:
            model = tre_model(result.moving_points, 1.0, weights=result.weights)
            vals = model.tre_rms_mm(np.array([mov[k] for k in targets]), fle)
            pred = {k: float(v) for k, v in zip(targets, np.atleast_1d(vals))}
        except RegistrationError as exc:
            warnings.append(f"TRE prediction unavailable: {exc}")
    loo = leave_one_out(result.moving_points, result.fixed_points, result.weights, result.ids)
    warnings.extend(loo.warnings)
    return RegistrationAnalysis(result=result, target_ids=targets, tre_mm=tre, predicted_tre_mm=pred,
                                loo=loo, warnings=tuple(warnings))


def read_points_csv(path) -> dict[str, np.ndarray]:
    """Read a point CSV (``id,x,y,z`` mm; header by names, separator detected, every number checked):
    see :mod:`misen_app.io.points_csv`. Raises ValueError naming the file and line."""
    from misen_app.io.points_csv import read_points_csv as _read

    return _read(path)


def write_points_csv(path, points: Mapping[str, Sequence[float]], comment: str | None = None) -> None:
    """Write ``id,x,y,z`` rows with a header (and an optional ``#`` comment line)."""
    from pathlib import Path

    lines = []
    if comment:
        lines.extend(f"# {c}" for c in comment.splitlines())
    lines.append("id,x,y,z")
    for k, v in points.items():
        x, y, z = (float(c) for c in v)
        lines.append(f"{k},{x:.4f},{y:.4f},{z:.4f}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def load_skull_table(path=None) -> tuple[dict[str, str], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The phantom skull markers (thesis Table 2): (roles, ct, cmm) dicts keyed by marker id.
    Default file: ``resources/phantom_skull_markers.csv`` (``misen_app.paths.resources_dir()``)."""
    import csv
    from pathlib import Path

    from misen_app.paths import resources_dir

    p = Path(path) if path is not None else resources_dir() / "phantom_skull_markers.csv"
    rows = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
    roles, ct, cmm = {}, {}, {}
    for row in csv.DictReader(rows):
        k = row["id"].strip()
        roles[k] = row["role"].strip()
        ct[k] = np.array([float(row["ct_x"]), float(row["ct_y"]), float(row["ct_z"])])
        cmm[k] = np.array([float(row["cmm_x"]), float(row["cmm_y"]), float(row["cmm_z"])])
    return roles, ct, cmm
