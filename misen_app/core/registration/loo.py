"""Leave-one-out analysis of a fiducial registration: each fiducial's residual when it is left out.

For fiducial i, register on the other N-1 and measure |T_-i(x_i) - y_i| — a genuine target error at a
fiducial location (the FRE at i is biased low because i pulled the fit towards itself). Compared with
the first-order predicted TRE at x_i (Fitzpatrick, West & Maurer 1998, with the FLE estimated from
the remaining fiducials' FRE), a residual several times the prediction flags a likely outlier
(a mislocalised or moved fiducial). Needs N >= 4.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from misen_app.core.registration.errors import tre_model
from misen_app.core.registration.rigid import RegistrationError, register_points

OUTLIER_FACTOR = 3.0


@dataclass(frozen=True)
class LeaveOneOutResult:
    """``residual_mm[i]``: error at fiducial i when registering without it (NaN if not computable);
    ``predicted_mm[i]``: its first-order predicted RMS TRE; ``outliers``: ids flagged."""

    ids: tuple[str, ...]
    residual_mm: np.ndarray
    predicted_mm: np.ndarray
    outliers: tuple[str, ...]
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def by_id(self) -> dict[str, float]:
        return {i: float(v) for i, v in zip(self.ids, self.residual_mm)}


def leave_one_out(moving, fixed, weights=None, ids=None,
                  outlier_factor: float = OUTLIER_FACTOR) -> LeaveOneOutResult:
    """Leave-one-out residuals for fiducials ``moving``/``fixed`` (N, 3) with optional omega weights."""
    x = np.asarray(moving, dtype=float)
    y = np.asarray(fixed, dtype=float)
    n = len(x)
    ids_t = tuple(str(i) for i in ids) if ids is not None else tuple(str(i + 1) for i in range(n))
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    resid = np.full(n, np.nan)
    pred = np.full(n, np.nan)
    warnings: list[str] = []
    if n < 4:
        return LeaveOneOutResult(ids_t, resid, pred, (), ("leave-one-out needs at least 4 fiducials",))
    for i in range(n):
        keep = np.arange(n) != i
        if np.count_nonzero(w[keep] > 0) < 3:
            continue
        try:
            res = register_points(x[keep], y[keep], w[keep])
        except RegistrationError as exc:
            warnings.append(f"leaving out {ids_t[i]}: {exc}")
            continue
        resid[i] = float(np.linalg.norm(res.apply(x[i]) - y[i]))
        m = int(np.count_nonzero(w[keep] > 0))
        if m >= 3 and np.isfinite(res.fle_estimate_mm):
            act = keep & (w > 0)
            try:
                model = tre_model(x[act], 1.0)
                pred[i] = float(model.tre_rms_mm(x[i], res.fle_estimate_mm))
            except RegistrationError:
                pass
    outliers = []
    # Flag against the prediction where there is one, else against the median of the others.
    for i in range(n):
        if not np.isfinite(resid[i]):
            continue
        others = np.delete(resid, i)
        others = others[np.isfinite(others)]
        ref = pred[i] if np.isfinite(pred[i]) else (np.median(others) if len(others) else np.nan)
        if np.isfinite(ref) and ref > 0 and resid[i] > outlier_factor * ref and resid[i] > 1.0:
            outliers.append(ids_t[i])
    for o in outliers:
        warnings.append(f"fiducial {o} may be an outlier: its leave-one-out error is more than "
                        f"{outlier_factor:g}x the predicted TRE")
    return LeaveOneOutResult(ids_t, resid, pred, tuple(outliers), tuple(warnings))
