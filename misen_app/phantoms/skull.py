"""CT of the anthropomorphic phantom skull of thesis Chapter 3.6.7 (Table 2), with its 16 markers.

The skull (bone shell with orbits, nasal aperture, external acoustic openings and foramen magnum; no
soft tissue; air elsewhere) is built in a *skull frame* derived from the registration markers: origin
midway between markers 1 and 7 (the tragus analogues), x toward marker 7 (patient left), y posterior
(away from the canthus analogues 3 and 4), z superior. The vault is an ellipsoid fitted to the markers
that lie on the outer surface; a smooth local correction (Gaussian bumps, solved exactly) then makes
the bone surface pass at one marker radius under every surface marker, so each marker touches the
bone. Markers inside the cranial cavity are held by thin plastic posts standing on the skull base.
Marker centres are exactly the CT coordinates of Table 2; the CT's patient (LPS) coordinates are those
of the table.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from misen_app import paths
from misen_app.core.volume import Volume
from misen_app.phantoms import sdf as S
from misen_app.phantoms.raster import Layer, rasterize
from misen_app.phantoms.sdf import F32
from misen_app.pipelines.progress import CancelToken, ProgressFn, check_cancel, report, sub_progress

SKULL_VERSION = "skull-2"
LABEL_NAMES = {0: "air", 1: "bone_cortical", 2: "bone_cancellous", 3: "marker", 4: "post"}
HU = {"cortical": 1400.0, "cancellous": 900.0, "marker": 3500.0, "post": 120.0, "air": -1000.0}
REGISTRATION_IDS = (1, 3, 4, 7)


@dataclass
class SkullPhantomParams:
    spacing_mm: float = 0.5
    marker_diameter_mm: float = 2.0
    noise_hu: float = 8.0
    seed: int = 0
    margin_mm: float = 12.0
    markers: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SkullPhantom:
    volume: Volume
    labels: np.ndarray
    label_names: dict[int, str]
    marker_ids: list[int]
    marker_roles: list[str]
    markers_ct: np.ndarray
    markers_cmm: np.ndarray
    ground_truth: dict[str, Any]
    params: SkullPhantomParams = field(default_factory=SkullPhantomParams)
    model: SkullModel | None = None


def read_marker_table(path: Path | None = None):
    """(ids, roles, ct (N,3), cmm (N,3)) from ``resources/phantom_skull_markers.csv``."""
    path = Path(path) if path else paths.resources_dir() / "phantom_skull_markers.csv"
    with open(path, encoding="utf-8") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.lstrip().startswith("#")))
    ids = [int(r["id"]) for r in rows]
    roles = [r["role"] for r in rows]
    ct = np.array([[float(r["ct_x"]), float(r["ct_y"]), float(r["ct_z"])] for r in rows])
    cmm = np.array([[float(r["cmm_x"]), float(r["cmm_y"]), float(r["cmm_z"])] for r in rows])
    return ids, roles, ct, cmm


class SkullModel:
    """Distance fields of the skull in the skull frame (see module docstring)."""

    def __init__(self, ids, ct, marker_radius: float):
        ct = np.asarray(ct, dtype=float)
        idx = {i: n for n, i in enumerate(ids)}
        m1, m3, m4, m7 = (ct[idx[i]] for i in REGISTRATION_IDS)
        origin = 0.5 * (m1 + m7)
        ex = (m7 - m1) / np.linalg.norm(m7 - m1)
        ant = 0.5 * (m3 + m4) - origin
        ey = -(ant - (ant @ ex) * ex)
        ey /= np.linalg.norm(ey)
        ez = np.cross(ex, ey)
        self.skull_to_lps = np.eye(4)
        self.skull_to_lps[:3, :3] = np.stack([ex, ey, ez], axis=1)
        self.skull_to_lps[:3, 3] = origin
        self.lps_to_skull = np.linalg.inv(self.skull_to_lps)
        self.m = ct @ self.lps_to_skull[:3, :3].T + self.lps_to_skull[:3, 3]   # markers, skull frame
        self.ids = list(ids)
        self.r_m = float(marker_radius)
        m = {i: self.m[idx[i]] for i in ids}
        self.mk = m
        self.half_bitragal = 0.5 * float(np.linalg.norm(m7 - m1))
        self.canthus_y = 0.5 * (m[3][1] + m[4][1])
        self.canthus_z = 0.5 * (m[3][2] + m[4][2])
        self.mid_x = 0.5 * (m[3][0] + m[4][0])
        self.ic = abs(m[4][0] - m[3][0])
        self.thick = 6.0
        self._fit_vault()
        self._fit_bumps()

    # vault ellipsoid through the outer-surface markers (6, 11, 14, 15, 16: temporal, vertex, parietal,
    # occipital, frontal), bounded to adult skull dimensions
    VAULT_IDS = (1, 6, 7, 11, 14, 15, 16)

    def _fit_vault(self):
        from scipy.optimize import least_squares

        P = np.array([self.mk[i] for i in self.VAULT_IDS if i in self.mk], dtype=np.float64)
        prior = np.array([0.0, 0.0, 20.0, 70.0, 92.0, 80.0])

        def res(q):
            f = S.ellipsoid(P[:, 0], P[:, 1], P[:, 2], q[:3], q[3:]).astype(float)
            return np.concatenate([f - self.r_m, 0.05 * (q - prior)])

        q = least_squares(res, prior, diff_step=1e-4,
                          bounds=([-10, -25, 5, 62, 84, 68], [10, 15, 40, 80, 96, 90])).x
        self.vault_c, self.vault_r = tuple(float(v) for v in q[:3]), tuple(float(v) for v in q[3:])
        M = self.m.astype(np.float64)
        f = S.ellipsoid(M[:, 0], M[:, 1], M[:, 2], self.vault_c, self.vault_r).astype(float)
        # markers well inside the vault shell are internal (held by posts on the cranial floor)
        self.internal = [i for i, fi in zip(self.ids, f)
                         if fi < -(self.thick + 1.0) and i not in (1, 2, 3, 4, 5, 7)]

    def _raw(self, x, y, z):
        return self._shell_outer(x, y, z)

    def _shell_outer(self, x, y, z):
        """Outer bone surface before the marker corrections."""
        f = S.ellipsoid(x, y, z, self.vault_c, self.vault_r)
        zb = self.z_base(y)
        f = S.smax(f, (zb - F32(14)) - z, 3.0)
        face = self._face(x, y, z)
        f = S.smin(f, face, 6.0)
        ax = np.abs(x - F32(self.mid_x * 0.0))
        # mastoid / temporal block with the external acoustic opening at the tragus analogues
        temp = S.ellipsoid(ax, y, z, (self.half_bitragal - 17.0, 8.0, -6.0), (12.0, 16.0, 11.0))
        f = S.smin(f, temp, 5.0)
        return f

    def _face(self, x, y, z):
        cy, cz, mx = self.canthus_y, self.canthus_z, self.mid_x
        dx = x - F32(mx)
        # frontal-maxillary block under the orbits and nose
        block = S.ellipsoid(dx, y, z, (0.0, cy + 30.0, cz - 26.0), (30.0, 23.0, 24.0))
        f = block
        # zygomatic bones and lateral orbital rims, placed under the lateral-rim markers 2 and 5
        for mid, sx in ((2, -1.0), (5, 1.0)):
            mp = self.mk.get(mid, np.array([sx * (self.ic / 2 + 40.0), cy + 14.0, cz + 2.0]))
            zc = np.array([mp[0] - sx * 6.0, mp[1] + 8.0, mp[2] - 6.0])
            zyg = S.ellipsoid(x, y, z, zc, (8.0, 12.0, 10.0))
            rim = S.capsule(x, y, z, zc, (zc[0] - sx * 4.0, zc[1] + 4.0, zc[2] + 26.0), 5.0, 7.0)
            arch = S.capsule(x, y, z, zc + [0.0, 6.0, -4.0], (sx * (self.half_bitragal - 8.0), -8.0, -4.0), 3.5)
            f = S.smin(S.smin(S.smin(f, zyg, 8.0), rim, 5.0), arch, 3.0)
        return f

    def _cavities(self, x, y, z):
        cy, cz, mx = self.canthus_y, self.canthus_z, self.mid_x
        dx = x - F32(mx)
        adx = np.abs(dx)
        orbit = S.ellipsoid(adx, y, z, (self.ic / 2 + 17.0, cy + 10.0, cz + 1.0), (16.0, 24.0, 17.0))
        aperture = S.ellipsoid(dx, y, z, (0.0, cy + 2.0, cz - 27.0), (10.0, 16.0, 15.0))
        return np.minimum(orbit, aperture)

    def z_base(self, y):
        return F32(self.canthus_z + 14.0) - F32(30) * S.smoothstep(-60, -35, y) - F32(18) * S.smoothstep(-5, 15, y)

    def _fit_bumps(self):
        """Amplitudes of Gaussian bumps so the outer surface lies one marker radius under each
        surface marker (a linear system in the amplitudes)."""
        self.bump_ids = [i for i in self.ids if i not in self.internal]
        C = np.array([self.mk[i] for i in self.bump_ids])
        self.bump_c = C
        self.sigma = 16.0
        # the surface near markers 1 and 7 carries the acoustic opening: keep bumps there
        f0 = self._cut(*(C[:, a].astype(np.float32) for a in range(3)), bumps=False).astype(float)
        d2 = np.sum((C[:, None, :] - C[None, :, :]) ** 2, axis=-1)
        G = np.exp(-d2 / (2 * self.sigma ** 2))
        target = np.full(len(C), self.r_m)
        self.bump_a = np.linalg.solve(G, target - f0)

    def _bumps(self, x, y, z):
        from scipy.spatial import cKDTree

        tree = getattr(self, "_bump_tree", None)
        if tree is None:
            tree = self._bump_tree = cKDTree(self.bump_c)
        pts = np.stack([x, y, z], axis=1).astype(np.float64)
        out = np.zeros(len(x), dtype=np.float32)
        k = min(3, len(self.bump_c))
        d, idx = tree.query(pts, k=k, distance_upper_bound=4.0 * self.sigma)
        d, idx = np.atleast_2d(d.T).T, np.atleast_2d(idx.T).T
        amps = np.concatenate([self.bump_a, [0.0]])
        for j in range(k):
            ok = np.isfinite(d[:, j])
            out[ok] += (amps[idx[ok, j]] * np.exp(-d[ok, j] ** 2 / (2 * self.sigma ** 2))).astype(np.float32)
        return out

    def _cut(self, x, y, z, bumps=True):
        f = self._shell_outer(x, y, z)
        f = S.smax(f, -self._cavities(x, y, z), 2.0)
        # external acoustic openings (just posterior of the tragus markers), running medially
        ax = np.abs(x)
        h = self.half_bitragal
        canal = S.capsule(ax, y, z, (h + 10.0, 9.0, -1.0), (h - 22.0, 7.0, 0.0), 4.0, 3.0)
        f = S.smax(f, -canal, 1.0)
        # foramen magnum
        fm = S.capsule(x, y, z, (self.mid_x, 25.0, -70.0), (self.mid_x, 25.0, 0.0), 16.0)
        f = S.smax(f, -fm, 2.0)
        return f + self._bumps(x, y, z) if bumps else f

    def outer(self, x, y, z):
        return self._cut(x, y, z)

    def inner(self, x, y, z):
        """Cranial cavity: the vault ellipsoid offset inward, above the cranial floor."""
        r = tuple(ri - self.thick for ri in self.vault_r)
        f = S.ellipsoid(x, y, z, self.vault_c, r)
        return S.smax(f, self.z_base(y) - z, 4.0)

    def diploe(self, x, y, z):
        return self.outer(x, y, z) + F32(1.6)

    def markers(self, x, y, z):
        from scipy.spatial import cKDTree

        tree = getattr(self, "_marker_tree", None)
        if tree is None:
            tree = self._marker_tree = cKDTree(self.m)
        d, _ = tree.query(np.stack([x, y, z], axis=1).astype(np.float64), k=1)
        return (d - self.r_m).astype(np.float32)

    def posts(self, x, y, z):
        d = np.full_like(x, 1e3)
        for i in self.internal:
            c = self.mk[i]
            zb = float(self.z_base(np.array([c[1]], dtype=np.float32))[0])
            d = np.minimum(d, S.capsule(x, y, z, c, (c[0], c[1], zb - 2.0), 1.0))
        return d


def generate_skull_phantom(params: SkullPhantomParams | None = None, progress: ProgressFn | None = None,
                           cancel: CancelToken | None = None) -> SkullPhantom:
    """Rasterise the phantom skull CT in the table's CT coordinates (axis-aligned LPS grid)."""
    params = params or SkullPhantomParams()
    t0 = time.perf_counter()
    ids, roles, ct, cmm = read_marker_table()
    model = SkullModel(ids, ct, 0.5 * params.marker_diameter_mm)
    # grid: cover the skull (vault ellipsoid + face) and all markers, in LPS = table coordinates
    th, ph = np.meshgrid(np.linspace(0, np.pi, 30), np.linspace(0, 2 * np.pi, 60), indexing="ij")
    unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    pts = unit * np.array(model.vault_r) + np.array(model.vault_c)
    pts = pts[pts[:, 2] > -40]
    pts = np.concatenate([pts, [[0, model.canthus_y - 20, model.canthus_z - 70]]])
    pts_lps = pts @ model.skull_to_lps[:3, :3].T + model.skull_to_lps[:3, 3]
    lo = np.minimum(pts_lps.min(0), ct.min(0)) - params.margin_mm
    hi = np.maximum(pts_lps.max(0), ct.max(0)) + params.margin_mm
    sp = float(params.spacing_mm)
    dims = np.ceil((hi - lo) / sp).astype(int) + 1
    v2l = np.eye(4)
    v2l[0, 0] = v2l[1, 1] = v2l[2, 2] = sp
    v2l[:3, 3] = lo
    v2s = model.lps_to_skull @ v2l
    fields = {"outer": model.outer, "inner": model.inner, "markers": model.markers, "posts": model.posts}
    layers = [Layer("outer_table", 1, HU["cortical"], "outer"),
              Layer("diploe", 2, HU["cancellous"], "outer", 1.6),
              Layer("inner_table", 1, HU["cortical"], "inner", -1.6),
              Layer("cavity", 0, HU["air"], "inner"),
              Layer("posts", 4, HU["post"], "posts")]
    if params.markers:
        layers.append(Layer("markers", 3, HU["marker"], "markers"))
    check_cancel(cancel)
    hu, labels, _ = rasterize(fields, layers, v2s, (int(dims[2]), int(dims[1]), int(dims[0])),
                              block=int(np.clip(round(2.0 / sp), 4, 16)), lipschitz=2.5, ramp=1.25,
                              progress=sub_progress(progress, 0.0, 0.9), cancel=cancel)
    if params.noise_hu > 0:
        rng = np.random.default_rng(params.seed)
        for k0 in range(0, hu.shape[0], 32):
            sl = hu[k0:k0 + 32]
            sl += rng.standard_normal(sl.shape, dtype=np.float32) * np.float32(params.noise_hu)
    vol = Volume(hu, v2l, metadata={"modality": "CT", "description": "MISEN phantom skull (thesis Table 2)",
                                    "phantom": "skull", "phantom_version": SKULL_VERSION})
    land = {name: [float(v) for v in ct[ids.index(i)]] for i, name in
            zip(REGISTRATION_IDS, ("right_tragus", "right_medial_canthus", "left_medial_canthus", "left_tragus"))}
    gt = {"phantom": "skull", "phantom_version": SKULL_VERSION, "frame": "LPS mm (= thesis Table 2 CT)",
          "landmarks": land, "registration_marker_ids": list(REGISTRATION_IDS),
          "markers": [{"id": i, "role": r, "ct": [float(v) for v in c], "cmm": [float(v) for v in m],
                       "internal": i in model.internal} for i, r, c, m in zip(ids, roles, ct, cmm)],
          "marker_diameter_mm": params.marker_diameter_mm,
          "parameters": {**params.to_dict(), "marker_hu": HU["marker"]},
          "skull_to_lps": model.skull_to_lps.tolist(), "label_names": {str(k): v for k, v in LABEL_NAMES.items()},
          "thesis_results": {"fre_mean_mm": 0.18, "tre_mean_mm": 0.28},
          "seconds": time.perf_counter() - t0}
    report(progress, 1.0, "phantom skull ready")
    return SkullPhantom(volume=vol, labels=labels, label_names=dict(LABEL_NAMES), marker_ids=ids,
                        marker_roles=roles, markers_ct=ct, markers_cmm=cmm, ground_truth=gt, params=params,
                        model=model)


def write_skull_phantom(sk: SkullPhantom, outdir, progress: ProgressFn | None = None,
                        cancel: CancelToken | None = None) -> dict[str, Path]:
    """Write ``outdir/dicom/``, ``outdir/markers_cmm.csv``, ``outdir/markers_ct_truth.csv`` and
    ``outdir/ground_truth.json``."""
    from misen_app.io.dicom_writer import write_ct_series

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    files = write_ct_series(sk.volume, outdir / "dicom", patient_name="PHANTOM^SKULL", patient_id="MISEN-SKULL",
                            series_description="MISEN phantom skull (thesis Table 2)",
                            progress=sub_progress(progress, 0.0, 0.95), cancel=cancel)
    cmm_path = outdir / "markers_cmm.csv"
    ct_path = outdir / "markers_ct_truth.csv"
    for path, arr in ((cmm_path, sk.markers_cmm), (ct_path, sk.markers_ct)):
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["id", "x", "y", "z"])
            for i, p in zip(sk.marker_ids, arr):
                w.writerow([i, f"{p[0]:.3f}", f"{p[1]:.3f}", f"{p[2]:.3f}"])
    gt_path = outdir / "ground_truth.json"
    gt_path.write_text(json.dumps(sk.ground_truth, indent=2))
    report(progress, 1.0, "phantom skull written")
    return {"dicom": outdir / "dicom", "dicom_files": len(files), "markers_cmm": cmm_path,
            "markers_ct_truth": ct_path, "ground_truth": gt_path}
