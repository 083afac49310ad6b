"""The thesis phantom-skull experiment (Sections 3.6.7-3.6.8, Table 2, Figures 22-25).

Three parts, each a plain dict (the ``misen demo skull --json`` document):

- ``published``: CT and CMM marker coordinates of Table 2, registered CT -> CMM on markers 1, 3, 4, 7
  (bony analogues of the right tragus, right/left medial canthus, left tragus); the other 12 markers are
  targets. Thesis: FRE mean 0.18 mm (0.10-0.26), TRE mean 0.28 mm (sd 0.11, 0.09-0.46).
- ``detected``: the markers detected in the phantom skull CT (``misen_app.phantoms.demo.load_skull_case``),
  paired with the CMM set without knowing the order, then the same registration.
- ``fle_experiment``: the four landmarks' CT positions displaced by ``fle_mm`` in random directions
  (thesis: 5 mm, one trial: FRE mean 3.4 mm, TRE mean 3.4 mm, 2.8-3.8), repeated over many seeded
  trials, against the first-order analytic prediction (Fitzpatrick, West & Maurer 1998).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from misen_app.core.registration.analysis import analyse, load_skull_table
from misen_app.core.registration.errors import fre_from_fle, tre_fitzpatrick_1998
from misen_app.core.registration.markers import detect_markers, pair_markers
from misen_app.core.registration.montecarlo import FleModel, simulate

FIDUCIALS = ("1", "3", "4", "7")
THESIS = {
    "published": {"fre_mean": 0.18, "fre_range": [0.10, 0.26], "tre_mean": 0.28, "tre_sd": 0.11,
                  "tre_range": [0.09, 0.46]},
    "fle_experiment": {"fle_mm": 5.0, "fre_mean": 3.4, "fre_range": [3.0, 4.0], "tre_mean": 3.4,
                       "tre_range": [2.8, 3.8], "trials": 1},
}


def _summary(an) -> dict[str, Any]:
    p = an.payload()
    fre = p["fre"]["per_fiducial"]
    tre = p["tre"]["per_target"]
    return {
        "fiducials": list(an.result.ids),
        "targets": list(an.target_ids),
        "fre_mean": p["fre"]["mean"], "fre_rms": p["fre"]["rms"],
        "fre_min": min(fre.values()), "fre_max": max(fre.values()),
        "tre_mean": p["tre"]["mean"], "tre_sd": p["tre"]["sd"], "tre_min": p["tre"]["min"],
        "tre_max": p["tre"]["max"],
        "fre": fre, "tre": tre, "predicted_tre": p["predicted_tre"]["per_target"],
        "fle_estimate": p["fle_estimate"], "leave_one_out": p["leave_one_out"],
        "matrix": p["matrix"], "warnings": p["warnings"],
    }


def published(fiducials=FIDUCIALS) -> dict[str, Any]:
    """Part (a): Table 2 coordinates, CT (moving) -> CMM (fixed)."""
    _roles, ct, cmm = load_skull_table()
    out = _summary(analyse(ct, cmm, list(fiducials)))
    out["thesis"] = THESIS["published"]
    return out


def detected(volume=None, extras: dict | None = None, fiducials=FIDUCIALS, threshold_hu: float | None = None,
             diameter_mm: float | None = None, progress=None, cancel=None,
             loader: Callable | None = None) -> dict[str, Any]:
    """Part (b): detect markers in the phantom skull CT, pair them with the CMM set, register.

    ``volume``/``extras`` default to ``misen_app.phantoms.demo.load_skull_case()`` (or ``loader``).
    Marker size/threshold come from the phantom's ground truth when it states them. Where the phantom
    records true marker positions, the localisation error of each detected centroid is reported too.
    """
    from misen_app.pipelines.progress import report, sub_progress

    if volume is None:
        if loader is None:
            from misen_app.phantoms.demo import load_skull_case as loader  # noqa: N813
        volume, extras = loader(progress=sub_progress(progress, 0.0, 0.6), cancel=cancel)
    extras = extras or {}
    gt = extras.get("ground_truth") or {}
    params = gt.get("parameters", {}) if isinstance(gt, dict) else {}
    if diameter_mm is None:
        for key in ("marker_diameter_mm", "marker_diameter"):
            if key in params:
                diameter_mm = float(params[key])
    if threshold_hu is None:
        threshold_hu = 2000.0
        hu = params.get("marker_hu") if isinstance(params, dict) else None
        if hu is not None:
            threshold_hu = min(2000.0, 0.6 * float(hu))
    report(progress, 0.6, "detecting markers")
    det = detect_markers(volume, threshold_hu=threshold_hu, diameter_mm=diameter_mm,
                         progress=sub_progress(progress, 0.6, 0.9), cancel=cancel)
    _roles, _ct, cmm = load_skull_table()
    pairing = pair_markers(det.points_lps, cmm)
    ct_detected = {k: pairing.detected_points[k] for k in cmm}
    out = _summary(analyse(ct_detected, cmm, list(fiducials)))
    out["n_detected"] = len(det)
    out["threshold_hu"] = threshold_hu
    out["ct_detected"] = {k: v.tolist() for k, v in ct_detected.items()}
    out["pairing_residual"] = pairing.residual_mm
    out["pairing_rms"] = pairing.rms_mm
    out["warnings"] = list(out["warnings"]) + list(det.warnings) + list(pairing.warnings)
    truth = None
    if extras.get("markers_ct") is not None and extras.get("marker_ids") is not None:
        truth = {str(k): v for k, v in zip(extras["marker_ids"], extras["markers_ct"])}
    elif isinstance(gt, dict):
        truth = gt.get("markers") or gt.get("markers_lps")
    if isinstance(truth, dict):
        err = {}
        for k, v in truth.items():
            kk = str(k)
            if kk in ct_detected:
                err[kk] = float(np.linalg.norm(ct_detected[kk] - np.asarray(v, dtype=float)))
        if err:
            out["localisation_error"] = err
            out["localisation_error_mean"] = float(np.mean(list(err.values())))
    report(progress, 1.0, "registered")
    return out


def fle_experiment(fle_mm: float = 5.0, trials: int = 1000, seed: int = 0, fiducials=FIDUCIALS,
                   ct: dict | None = None) -> dict[str, Any]:
    """Part (c): displace the fiducials' CT positions by ``fle_mm`` in random directions (thesis
    Section 3.6.7), register to the CMM positions, repeat ``trials`` times with ``seed``.
    ``ct`` defaults to the Table 2 CT coordinates (pass the detected ones to use those)."""
    if trials < 1:
        raise ValueError("trials must be at least 1")
    if not fle_mm >= 0:
        raise ValueError("fle must be non-negative")
    _roles, ct_pub, cmm = load_skull_table()
    ct = ct_pub if ct is None else ct
    fid = [str(f) for f in fiducials]
    targets = [k for k in cmm if k not in fid and k in ct]
    rng = np.random.default_rng(seed)
    xf = np.array([ct[k] for k in fid])
    yf = np.array([cmm[k] for k in fid])
    xt = np.array([ct[k] for k in targets])
    yt = np.array([cmm[k] for k in targets])
    mc = simulate(xf, FleModel("fixed_magnitude", float(fle_mm)), trials, rng, targets_moving=xt,
                  fiducials_fixed=yf, targets_fixed=yt)
    gauss = simulate(xf, FleModel("gaussian", float(fle_mm)), trials, rng, targets_moving=xt,
                     fiducials_fixed=yf, targets_fixed=yt)
    analytic_tre = tre_fitzpatrick_1998(xf, float(fle_mm), xt)
    tre_rms = mc.tre_rms_per_target()
    fre_per_trial_mean = mc.fre_mm.mean(axis=1)
    tre_per_trial_mean = mc.tre_mm.mean(axis=1)
    hist_tre, edges_tre = np.histogram(mc.tre_mm.ravel(), bins=30)
    hist_fre, edges_fre = np.histogram(mc.fre_mm.ravel(), bins=30)
    return {
        "fle_mm": float(fle_mm), "trials": int(trials), "seed": int(seed), "fle_model": "fixed_magnitude",
        "fiducials": fid, "targets": targets,
        "fre_mean": float(mc.fre_mm.mean()), "tre_mean": float(mc.tre_mm.mean()),
        "fre_rms": float(np.sqrt(np.mean(mc.fre_mm ** 2))), "tre_rms": float(np.sqrt(np.mean(mc.tre_mm ** 2))),
        "fre": {k: float(v) for k, v in zip(fid, mc.fre_mm.mean(axis=0))},
        "tre": {k: float(v) for k, v in zip(targets, mc.tre_mm.mean(axis=0))},
        "fre_rms_per_fiducial": {k: float(v) for k, v in zip(fid, mc.fre_rms_per_fiducial())},
        "tre_rms_per_target": {k: float(v) for k, v in zip(targets, tre_rms)},
        "analytic": {
            "fre_rms": fre_from_fle(float(fle_mm), len(fid)),
            "tre_rms_per_target": {k: float(v) for k, v in zip(targets, analytic_tre)},
            "tre_rms": float(np.sqrt(np.mean(analytic_tre ** 2))),
            "tre_rms_ratio_mc_over_analytic": {k: float(a / b) for k, a, b in zip(targets, tre_rms, analytic_tre)},
        },
        "gaussian_fle": {"fre_rms": float(np.sqrt(np.mean(gauss.fre_mm ** 2))),
                         "tre_rms_per_target": {k: float(v) for k, v in zip(targets, gauss.tre_rms_per_target())},
                         "tre_mean": float(gauss.tre_mm.mean())},
        "distributions": {
            "fre_trial_mean": mc.percentiles(fre_per_trial_mean),
            "tre_trial_mean": mc.percentiles(tre_per_trial_mean),
            "tre_all": mc.percentiles(mc.tre_mm.ravel()),
            "fre_all": mc.percentiles(mc.fre_mm.ravel()),
            "tre_histogram": {"counts": hist_tre.tolist(), "edges": edges_tre.tolist()},
            "fre_histogram": {"counts": hist_fre.tolist(), "edges": edges_fre.tolist()},
        },
        "first_trial": {"fre": {k: float(v) for k, v in zip(fid, mc.fre_mm[0])},
                        "tre": {k: float(v) for k, v in zip(targets, mc.tre_mm[0])},
                        "fre_mean": float(mc.fre_mm[0].mean()), "tre_mean": float(mc.tre_mm[0].mean()),
                        "tre_min": float(mc.tre_mm[0].min()), "tre_max": float(mc.tre_mm[0].max())},
        "thesis": THESIS["fle_experiment"],
    }


def run_skull_demo(fle_mm: float = 5.0, trials: int = 1000, seed: int = 0, progress=None, cancel=None,
                   loader: Callable | None = None, volume=None, extras=None) -> dict[str, Any]:
    """All three parts. A failure of the detected route (no phantom, pairing error) becomes
    ``{"error": message}`` in ``"detected"``; the other parts still run."""
    from misen_app.pipelines.progress import check_cancel, report, sub_progress

    report(progress, 0.0, "published coordinates")
    out: dict[str, Any] = {"published": published()}
    check_cancel(cancel)
    try:
        out["detected"] = detected(volume=volume, extras=extras, loader=loader,
                                   progress=sub_progress(progress, 0.05, 0.85), cancel=cancel)
    except Exception as exc:  # noqa: BLE001 - reported, the other parts still run
        from misen_app.pipelines.progress import Cancelled

        if isinstance(exc, Cancelled):
            raise
        out["detected"] = {"error": f"{type(exc).__name__}: {exc}", "fre_mean": None, "tre_mean": None,
                           "fre": {}, "tre": {}}
    check_cancel(cancel)
    report(progress, 0.9, "FLE experiment")
    out["fle_experiment"] = fle_experiment(fle_mm, trials, seed)
    report(progress, 1.0, "done")
    return out
