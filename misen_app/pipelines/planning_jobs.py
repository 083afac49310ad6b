"""The planning panel's heavy steps as module-level functions for :func:`misen_app.pipelines.isolated.run_isolated`
(a child process: ``scipy.ndimage`` holds the GIL, so in a worker thread they would freeze the GUI).

Each takes what it needs (the volume and parameters) and returns small, picklable results; the distance
index of a critical-structure mask (:class:`misen_app.core.planning.safety.NearestCritical`) comes back with
its mask so the GUI hands it to its ``CriticalStructures`` (``use_nearest``) instead of building it on the
GUI thread.
"""

from __future__ import annotations


def _spacing_kji(volume):
    sp = volume.spacing
    return (float(sp[2]), float(sp[1]), float(sp[0]))


def critical_from_labels_job(volume, labels, label_names, progress=None, cancel=None):
    """(mask, name, description, distance index) of the vessel-like labels."""
    from misen_app.core.planning.safety import NearestCritical, critical_from_labels
    from misen_app.pipelines.progress import report

    report(progress, 0.05, "critical structures from the labels")
    crit = critical_from_labels(volume, labels, label_names)
    report(progress, 0.2, "distance index")
    near = NearestCritical(crit.mask, _spacing_kji(volume))
    report(progress, 1.0, "done")
    return crit.mask, crit.name, crit.description, near


def critical_from_threshold_job(volume, low_hu, progress=None, cancel=None):
    """(mask, name, description, distance index) of the intracranial voxels >= ``low_hu``."""
    from misen_app.core.planning.safety import NearestCritical, threshold_mask
    from misen_app.pipelines.progress import report

    report(progress, 0.05, "threshold inside the skull")
    mask = threshold_mask(volume, low_hu)
    report(progress, 0.4, "distance index")
    near = NearestCritical(mask, _spacing_kji(volume))
    report(progress, 1.0, "done")
    return mask, f"voxels >= {low_hu:.0f} HU", f"intracranial voxels >= {low_hu:.0f} HU", near


def kocher_job(volume, landmarks, side, diameter_mm, progress=None, cancel=None):
    from misen_app.core.planning.presets import propose_kocher

    return propose_kocher(volume, landmarks, side=side, diameter_mm=diameter_mm, progress=progress, cancel=cancel)


def haematoma_job(volume, seed_lps, critical_mask, landmarks, margin_mm, diameter_mm, progress=None, cancel=None):
    from misen_app.core.planning.presets import propose_haematoma
    from misen_app.core.planning.safety import CriticalStructures

    crit = CriticalStructures(volume, critical_mask) if critical_mask is not None else None
    return propose_haematoma(volume, seed_lps, critical=crit, landmarks=landmarks, margin_mm=margin_mm,
                             diameter_mm=diameter_mm, progress=progress, cancel=cancel)


def landmarks_job(volume, progress=None, cancel=None):
    from misen_app.core.landmarks import localize_landmarks

    return localize_landmarks(volume, progress=progress, cancel=cancel)
