"""The numbers of a trajectory on its CT: geometry, angles, depths, clearance, motor strip and patient
space, as one JSON-ready dict (``misen plan check`` and the planning panel show the same thing)."""

from __future__ import annotations

import numpy as np


def evaluate_trajectory(traj, volume, *, planes, critical=None, registration=None, suture=None,
                        margin_mm: float = 3.0) -> dict:
    """The per-trajectory report of ``plan check`` (also used by the GUI)."""
    from misen_app.core.planning.patient_space import trajectory_in_patient_space
    from misen_app.core.planning.safety import clearance_profile, motor_strip_check
    from misen_app.core.planning.trajectory import depths_along, trajectory_angles

    warnings: list[str] = []
    depth = depths_along(volume, traj)
    warnings += list(depth.warnings)
    out = {"name": traj.name, "entry": traj.entry_lps, "target": traj.target_lps, "length_mm": traj.length_mm,
           "direction": traj.direction, "angles_deg": trajectory_angles(traj, planes),
           "angle_reference": planes.source, "diameter_mm": traj.diameter_mm, "kind": traj.kind,
           "depth_from_skin_mm": depth.depth_from_skin_mm,
           "depth_from_outer_table_mm": depth.depth_from_outer_table_mm,
           "skull_thickness_mm": depth.skull_thickness_mm,
           "skin_crossing": depth.skin_lps, "outer_table_crossing": depth.outer_table_lps,
           "min_distance_to_critical_mm": None, "min_distance_at_mm": None, "critical_structures": None,
           "predicted_tre_at_target_mm": None}
    if critical is not None:
        prof = clearance_profile(traj, critical, margin_mm=margin_mm)
        out.update(min_distance_to_critical_mm=prof.min_clearance_mm, min_distance_at_mm=prof.min_at_s_mm,
                   critical_structures=critical.name, safety_margin_mm=margin_mm)
        warnings += list(prof.warnings)
    if suture is not None and len(suture):
        ms = motor_strip_check(traj.entry_lps, suture, np.cross(planes.midsagittal_normal, planes.axial_normal)
                               if planes.source == "landmarks" else (0.0, -1.0, 0.0))
        out["entry_anterior_to_coronal_suture_mm"] = ms.anterior_mm
        warnings += list(ms.warnings)
    if registration is not None:
        ps = trajectory_in_patient_space(traj, registration)
        out.update(entry_patient=ps.entry_patient, target_patient=ps.target_patient,
                   direction_patient=ps.direction_patient,
                   predicted_tre_at_target_mm=None if not np.isfinite(ps.predicted_tre_at_target_mm)
                   else ps.predicted_tre_at_target_mm,
                   max_predicted_tre_along_path_mm=None if not np.isfinite(ps.max_tre_along_path_mm)
                   else ps.max_tre_along_path_mm)
        if not registration.can_predict_tre:
            warnings.append("registration has no fiducial positions/FLE: TRE not predicted")
    out["warnings"] = warnings
    return out


def reference_planes_for(volume, landmarks: dict | None):
    from misen_app.core.planning.presets import PresetError, head_frame_from_landmarks
    from misen_app.core.planning.trajectory import ReferencePlanes

    if landmarks:
        try:
            return head_frame_from_landmarks(landmarks).planes
        except PresetError:
            pass
    return ReferencePlanes.from_volume(volume)


