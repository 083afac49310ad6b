"""The landmark bench: automatic landmarks against the head phantom's anatomical ground truth.

Protocol (issue 9): a fixed split of phantom seeds.

- ``TUNING_SEEDS`` (0-99) may be used to set constants and rules of the finder;
- ``HELDOUT_SEEDS`` (1000-1399) are never looked at while tuning. Seeds 1000-1299
  (``SEEN_HELDOUT_SEEDS``) have been seen: 1000-1039 were looked at in session 2 (the swollen-lid
  canthi of 1026/1028, a canthus whose eyeball score fell below the cutoff); 1040-1099 were run
  once for the session-3 report, after which its four failures were looked at (tragi of 1063, 1073,
  1076, 1091); 1100-1199 were run once for the session-4 report, after which its failures were looked
  at (canthus 1187 right; the heads cut by the field of view 1150, 1181, 1192) and two rules added;
  1200-1259 were then run once on that code (all targets met); 1150 was studied again in session 5
  (the cut-head frame check); 1260-1299 were run once for the session-5 report (all targets met).
  They are a *seen* validation set, used to check for regressions, never a held-out figure. The next
  held-out report uses the unseen part, 1300-1399 (``UNSEEN_HELDOUT_SEEDS``, 100 cases; extend
  ``HELDOUT_SEEDS`` for more): ``misen bench landmarks`` starts there by default (``--first`` counts
  from 1000, so ``--first 0`` still selects the seen part) and prints the split. Figures from the
  tuning range are in-sample and say so.
- When a report has been run on part of the unseen range and its failures studied, that part moves
  into the seen range (and the defaults with it) before the next report.

Every case is a *varied* phantom (``HeadPhantomParams(varied=True)``: per-side eye and ear anatomy,
asymmetry on, lid folds, hooded lids, epicanthic folds, swelling, nasal bridge) in a random pose (yaw
+-30, pitch +-20, roll +-15 deg), spacing 0.5-1.0 mm, noise 2-20 HU, eye state open/closed/partial in
turn, each trauma artefact (bandage, collar, dental streaks, z motion blur) with probability 0.2, and
in ~15 % of cases the field of view shifted so part of the head lies outside it. All parameters follow
from the case seed alone (``case_params``).

Scoring: a landmark the phantom says is visible (``landmark_visibility``) but the finder reports missing
is a failure; a landmark found but not visible is a failure unless flagged. Per landmark: n, mean,
median, 95th percentile and max of the error of the *unflagged* landmarks, and the counts of flagged,
missing-visible and confidently wrong (unflagged > ``WRONG_MM``). The reliability table gives the error
distribution per confidence band over all found landmarks.

Phantoms can be cached (``cache_dir``: the HU volume as .npy and the ground truth as JSON, keyed by the
case parameters), since generation is most of a case's time at 0.5 mm.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

TUNING_SEEDS = range(0, 100)
HELDOUT_SEEDS = range(1000, 1400)
SEEN_HELDOUT_SEEDS = range(1000, 1300)      # looked at in sessions 2-5: a seen validation set from then on
UNSEEN_HELDOUT_SEEDS = range(1300, 1400)    # the next held-out report (never run while tuning)
DEFAULT_HELDOUT_FIRST = UNSEEN_HELDOUT_SEEDS.start - HELDOUT_SEEDS.start
WRONG_MM = 3.0
TARGETS = {"canthi_mean_mm": 1.0, "tragi_mean_mm": 0.8, "p95_mm": 2.0, "max_mm": 3.0, "unflagged_over_3mm": 0,
           "flagged_fraction": 0.10, "missing_visible": 0}
CONF_BANDS = ((0.0, 0.35), (0.35, 0.5), (0.5, 0.7), (0.7, 0.85), (0.85, 1.01))
SCAN_RANGE_MM = (-45.0, 75.0)
ARTEFACT_P = 0.2


def case_params(seed: int, spacing_mm: float | None = None, rows: int | None = None) -> dict:
    """The phantom parameters of bench case ``seed`` (``HeadPhantomParams`` keywords). ``spacing_mm``
    / ``rows`` override the drawn voxel size / the matrix (for quick tuning loops at 1 mm)."""
    from misen_app.phantoms.head import ARTEFACTS

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 31337]))
    sp = float(rng.choice([0.5, 0.6, 0.7, 0.8, 1.0]))
    yaw, pitch, roll = float(rng.uniform(-30, 30)), float(rng.uniform(-20, 20)), float(rng.uniform(-15, 15))
    noise = float(rng.uniform(2, 20))
    arts = tuple(a for a in ARTEFACTS if rng.uniform() < ARTEFACT_P)
    shift = (0.0, 0.0)
    if rng.uniform() < 0.15:
        # part of the head outside the field: the back of the head, or one side (that ear may leave it)
        shift = (float(rng.choice([-1, 1]) * rng.uniform(30, 55)), 0.0) if rng.uniform() < 0.5 else \
            (0.0, float(-rng.uniform(40, 70)))
    low = float(rng.uniform()) < 0.2
    sp = float(spacing_mm) if spacing_mm else sp
    r = int(rows) if rows else int(round(256.0 / sp))
    return dict(seed=int(seed), yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll, spacing_mm=sp, rows=r, columns=r,
                noise_hu=noise, eyes=("open", "closed", "partial")[int(seed) % 3],
                scan_range=(-100.0 if low else SCAN_RANGE_MM[0], SCAN_RANGE_MM[1]), varied=True, asymmetry_mm=2.0,
                artefacts=arts, fov_shift_mm=shift)


def _key(kw: dict) -> str:
    from misen_app.phantoms.head import PHANTOM_VERSION

    return hashlib.sha1(json.dumps({**kw, "version": PHANTOM_VERSION}, sort_keys=True, default=list).encode()).hexdigest()[:16]


def load_case(kw: dict, cache_dir: str | Path | None = None):
    """(Volume, ground truth dict, seconds to generate or load) for the case parameters ``kw``."""
    from misen_app.core.volume import Volume
    from misen_app.phantoms.head import HeadPhantomParams, generate_head_phantom

    t0 = time.perf_counter()
    if cache_dir is not None:
        d = Path(cache_dir)
        d.mkdir(parents=True, exist_ok=True)
        k = _key(kw)
        fa, fm, fg = d / f"{k}.npy", d / f"{k}_m.npy", d / f"{k}.json"
        if fa.exists() and fm.exists() and fg.exists():
            return Volume(np.load(fa), np.load(fm)), json.loads(fg.read_text()), time.perf_counter() - t0
    ph = generate_head_phantom(HeadPhantomParams(**kw))
    if cache_dir is not None:
        np.save(fa, ph.volume.array)
        np.save(fm, ph.volume.voxel_to_lps)
        fg.write_text(json.dumps(ph.ground_truth))
    return ph.volume, ph.ground_truth, time.perf_counter() - t0


def _stats(e: list[float]) -> dict:
    a = np.asarray(e, float)
    if a.size == 0:
        return {"n": 0, "mean_mm": float("nan"), "median_mm": float("nan"), "p95_mm": float("nan"),
                "max_mm": float("nan")}
    return {"n": int(a.size), "mean_mm": float(a.mean()), "median_mm": float(np.median(a)),
            "p95_mm": float(np.percentile(a, 95)), "max_mm": float(a.max())}


def run_landmark_bench(seeds, spacing_mm: float | None = None, rows: int | None = None,
                       cache_dir: str | Path | None = None, finder: Callable | None = None,
                       on_case: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Run the finder (default ``localize_landmarks``) on the cases ``seeds``; see the module docstring."""
    from misen_app.core.landmarks import LANDMARK_NAMES, localize_landmarks

    finder = finder or (lambda v: localize_landmarks(v, keep_mesh=False))
    rows_out = []
    for seed in seeds:
        kw = case_params(seed, spacing_mm, rows)
        vol, gt, t_gen = load_case(kw, cache_dir)
        t0 = time.perf_counter()
        res = finder(vol)
        wall = time.perf_counter() - t0
        row = {"seed": int(seed), "params": {k: v for k, v in kw.items() if k not in ("varied",)},
               "shape": list(vol.shape), "time_s": round(wall, 2), "gen_s": round(t_gen, 2), "landmarks": {}}
        for name in LANDMARK_NAMES:
            vis = bool(gt["landmark_visibility"][name])
            r = {"visible": vis, "note": gt.get("landmark_notes", {}).get(name, "")}
            if name in res.landmarks:
                lm = res.landmarks[name]
                r.update(error_mm=float(np.linalg.norm(lm.position_lps - np.asarray(gt["landmarks"][name], float))),
                         confidence=float(lm.confidence), flagged=bool(lm.flagged),
                         reason=str(lm.evidence.get("flag_reason", "")))
            else:
                r.update(missing=res.missing.get(name, "missing"))
            row["landmarks"][name] = r
        rows_out.append(row)
        if on_case:
            on_case(row)
    return summarise(rows_out)


def summarise(rows: list[dict]) -> dict[str, Any]:
    """Tables from per-case rows (``run_landmark_bench``)."""
    from misen_app.core.landmarks import LANDMARK_NAMES

    per = {}
    all_found = []
    counts = {"landmarks": 0, "found": 0, "flagged": 0, "missing_visible": 0, "missing_not_visible": 0,
              "unflagged_over_3mm": 0, "found_not_visible_unflagged": 0}
    for name in LANDMARK_NAMES:
        unfl, fl, mv, wrong = [], 0, 0, 0
        for row in rows:
            r = row["landmarks"][name]
            counts["landmarks"] += 1
            if "error_mm" not in r:
                if r["visible"]:
                    mv += 1
                    counts["missing_visible"] += 1
                else:
                    counts["missing_not_visible"] += 1
                continue
            counts["found"] += 1
            all_found.append((r["confidence"], r["error_mm"], r["flagged"]))
            if r["flagged"]:
                fl += 1
                counts["flagged"] += 1
                continue
            if not r["visible"]:
                counts["found_not_visible_unflagged"] += 1
            unfl.append(r["error_mm"])
            if r["error_mm"] > WRONG_MM:
                wrong += 1
                counts["unflagged_over_3mm"] += 1
        per[name] = {**_stats(unfl), "flagged": fl, "missing_visible": mv, "unflagged_over_3mm": wrong}
    bands = []
    for lo, hi in CONF_BANDS:
        e = [err for c, err, _ in all_found if lo <= c < hi]
        s = _stats(e)
        s.update(band=f"{lo:.2f}-{min(hi, 1.0):.2f}", over_2_5mm=int(sum(v > 2.5 for v in e)),
                 over_3mm=int(sum(v > 3.0 for v in e)))
        bands.append(s)
    canthi = [row["landmarks"][n]["error_mm"] for row in rows for n in ("right_medial_canthus", "left_medial_canthus")
              if "error_mm" in row["landmarks"][n] and not row["landmarks"][n]["flagged"]]
    tragi = [row["landmarks"][n]["error_mm"] for row in rows for n in ("right_tragus", "left_tragus")
             if "error_mm" in row["landmarks"][n] and not row["landmarks"][n]["flagged"]]
    unfl = canthi + tragi
    summary = {
        "cases": len(rows),
        "canthi": _stats(canthi), "tragi": _stats(tragi), "all_unflagged": _stats(unfl),
        **counts,
        "flagged_fraction": counts["flagged"] / max(counts["found"], 1),
        # failures: visible but missing, confidently wrong, or found where not visible and not flagged
        "failures": counts["missing_visible"] + counts["unflagged_over_3mm"] + counts["found_not_visible_unflagged"],
    }
    s = summary
    met = {
        "canthi_mean_mm": s["canthi"]["mean_mm"] <= TARGETS["canthi_mean_mm"],
        "tragi_mean_mm": s["tragi"]["mean_mm"] <= TARGETS["tragi_mean_mm"],
        "p95_mm": s["all_unflagged"]["p95_mm"] <= TARGETS["p95_mm"],
        "max_mm": s["all_unflagged"]["max_mm"] <= TARGETS["max_mm"],
        "unflagged_over_3mm": s["unflagged_over_3mm"] == 0,
        "flagged_fraction": s["flagged_fraction"] <= TARGETS["flagged_fraction"],
        "missing_visible": s["missing_visible"] == 0,
    }
    return {"cases": rows, "per_landmark": per, "reliability": bands, "summary": summary, "targets": dict(TARGETS),
            "targets_met": met}


def _f(v, w: int = 6) -> str:
    """A number for the tables (``-`` for none / NaN, as JSON round trips give None)."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-".rjust(w)
    return f"{v:{w}.2f}"


def format_report(out: dict, split: str) -> str:
    """The bench's text tables."""
    seeds = [int(r["seed"]) for r in out.get("cases", [])]
    seen = sum(s in SEEN_HELDOUT_SEEDS for s in seeds)
    lines = [f"split: {split}  (tuning seeds {TUNING_SEEDS.start}-{TUNING_SEEDS.stop - 1} may set constants; "
             f"held-out {HELDOUT_SEEDS.start}-{HELDOUT_SEEDS.stop - 1} never looked at while tuning; "
             f"{SEEN_HELDOUT_SEEDS.start}-{SEEN_HELDOUT_SEEDS.stop - 1} were looked at in sessions 2-4, the held-out "
             f"report uses {UNSEEN_HELDOUT_SEEDS.start}-{UNSEEN_HELDOUT_SEEDS.stop - 1})"]
    if seen:
        lines.append(f"NOTE: {seen} of these cases are in the seen validation range "
                     f"{SEEN_HELDOUT_SEEDS.start}-{SEEN_HELDOUT_SEEDS.stop - 1}: not a held-out figure")
    lines += [
             f"cases: {out['summary']['cases']}, varied anatomy, asymmetry on, all variations", "",
             "unflagged landmarks (mm):",
             f"{'landmark':22s} {'n':>3s} {'mean':>6s} {'median':>6s} {'p95':>6s} {'max':>6s}  flagged  missing(visible)  >3mm unflagged"]
    for name, t in out["per_landmark"].items():
        lines.append(f"{name:22s} {t['n']:3d} {_f(t['mean_mm'])} {_f(t['median_mm'])} {_f(t['p95_mm'])} "
                     f"{_f(t['max_mm'])}  {t['flagged']:7d}  {t['missing_visible']:16d}  {t['unflagged_over_3mm']:14d}")
    s = out["summary"]
    lines += ["", "reliability (all found landmarks, by confidence band):",
              f"{'band':10s} {'n':>3s} {'mean':>6s} {'median':>6s} {'p95':>6s} {'max':>6s} {'>2.5':>5s} {'>3':>4s}"]
    for b in out["reliability"]:
        lines.append(f"{b['band']:10s} {b['n']:3d} {_f(b['mean_mm'])} {_f(b['median_mm'])} {_f(b['p95_mm'])} "
                     f"{_f(b['max_mm'])} {b['over_2_5mm']:5d} {b['over_3mm']:4d}")
    lines += ["", f"canthi mean {_f(s['canthi']['mean_mm'], 0)} mm (target <= 1.0), tragi mean {_f(s['tragi']['mean_mm'], 0)} mm "
                  f"(<= 0.8), unflagged p95 {_f(s['all_unflagged']['p95_mm'], 0)} (<= 2.0), max "
                  f"{_f(s['all_unflagged']['max_mm'], 0)} (<= 3.0)",
              f"found {s['found']}/{s['landmarks']}, flagged {s['flagged']} ({100 * s['flagged_fraction']:.1f} %, <= 10 %), "
              f"missing though visible {s['missing_visible']}, missing and not visible {s['missing_not_visible']}, "
              f"unflagged > 3 mm {s['unflagged_over_3mm']}, found though not visible and unflagged "
              f"{s['found_not_visible_unflagged']}",
              f"failures (missing-visible + confidently wrong): {s['failures']}",
              "targets met: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in out["targets_met"].items())]
    return "\n".join(lines)
