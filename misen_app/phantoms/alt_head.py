"""An independent head CT phantom ("someone else's heads") for measuring the landmark finder.

Written without reading ``misen_app.phantoms.head``/``anatomy``/``truth``/``sdf``/``skull``/``raster`` or
``misen_app.core.landmarks`` so that it does not share their assumptions. Built differently:

- the head is a composition of approximate signed-distance primitives in a *head frame* (x = the head's left,
  y = posterior, z = superior; origin between the ear-canal openings): a superellipsoid cranium, a face mass,
  jaw, chin and neck (smooth unions), orbital sockets carved into it, eyeballs with eyelids whose palpebral
  fissure is an almond between an upper and a lower lid curve (open, partly open or closed), a caruncle in the
  medial corner, an explicit nose (dorsum, tip, alae, nostrils), lips, and pinnae built in their own ear frame
  (plate, helix tube, antihelix ridge, concha bowl, lobule, antitragus, a pointed tragus flap in front of an ear
  canal carved into the head);
- anthropometry drawn per seed from published adult ranges (head length 172-208 mm, breadth 138-167 mm,
  intercanthal width 26-38 mm, palpebral fissure 25-33 mm, ear length 52-72 mm, protrusion 10-40 deg, ...),
  sex/age/fullness-like factors, and per-side asymmetry;
- CT: HU for air, fat, skin/muscle, brain, bone, vitreous, lens; a foam or gel headrest touching the back of
  the head and its carbon shell, foam pads near the ears sometimes; a random pose (yaw/pitch/roll within
  +-15 deg); in-plane 0.4-0.6 mm, slices 0.5-1.25 mm; the field of view or the scan range sometimes cutting the
  back or top of the head; partial volume from the distance to each surface (the fraction of the voxel's box
  beyond the local tangent plane, ``0.5 - d / w`` with ``w`` the box's extent along the surface normal, which is
  what supersampling converges to for surfaces flat at the voxel scale); a CT-kernel blur and correlated noise.

Ground truth (thesis ch. 4): medial canthus = the inner corner of the eye where the upper and lower lid margins
meet (the medial vertex of the fissure, on the skin surface: the first skin crossing of a ray from the front);
tragus = the most lateral point of the tragus (its flap's point of maximal distance from the midsagittal plane of
the head). Both are in LPS mm of the written series.

Written by hand: no library builds anatomical implicit heads; scipy does the blur, pydicom writes the files.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

LANDMARKS = ("right_medial_canthus", "left_medial_canthus", "right_tragus", "left_tragus")
BIG = 60.0


# ----------------------------------------------------------------------------------------------------------
# primitives (approximate signed distances, mm; negative inside)

def _smin(a, b, k):
    """Polynomial smooth minimum (union) with blend radius k."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a, b, k):
    return -_smin(-a, -b, k)


def _ellipsoid(p, c, r, rot=None):
    """Approximate signed distance to an ellipsoid (centre c, semi-axes r, optional rotation: columns = axes)."""
    q = p - np.asarray(c, dtype=p.dtype)
    if rot is not None:
        q = q @ np.asarray(rot, dtype=p.dtype)
    r = [float(v) for v in r]
    a0, a1, a2 = q[:, 0] / r[0], q[:, 1] / r[1], q[:, 2] / r[2]
    k0 = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0 /= r[0]
    a1 /= r[1]
    a2 /= r[2]
    k1 = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-6)


def _inbox(p, lo, hi):
    return ((p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0]) & (p[:, 1] >= lo[1]) & (p[:, 1] <= hi[1])
            & (p[:, 2] >= lo[2]) & (p[:, 2] <= hi[2]))


def _norm(v):
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])


def _superellipsoid(p, c, r, n_h):
    """Cranium: horizontal cross-sections are superellipses of exponent n_h; the vertical profile is elliptic.
    Distance approximated as (k - 1) * r_min scaled by the local radius."""
    q = (p - np.asarray(c, dtype=p.dtype)) / np.asarray(r, dtype=p.dtype)
    rho = (np.abs(q[:, 0]) ** n_h + np.abs(q[:, 1]) ** n_h) ** (1.0 / n_h)
    k = np.sqrt(rho * rho + q[:, 2] ** 2)
    rr = float(np.mean(r))
    return (k - 1.0) * rr


def _capsule(p, a, b, r):
    a = np.asarray(a, dtype=p.dtype)
    b = np.asarray(b, dtype=p.dtype)
    ab = b - a
    t = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return _norm(p - (a + t[:, None] * ab)) - r


def _rot(yaw, pitch, roll):
    """Rotation head -> scanner: yaw about z (+ turns the nose to the patient's left), pitch about x (+ nose down),
    roll about y (+ vertex to the left); degrees."""
    y, p, r = (math.radians(v) for v in (yaw, pitch, roll))
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    ry = np.array([[math.cos(r), 0, math.sin(r)], [0, 1, 0], [-math.sin(r), 0, math.cos(r)]])
    return rz @ rx @ ry


# ----------------------------------------------------------------------------------------------------------
# anatomy

@dataclass
class AltHeadParams:
    seed: int
    anatomy: dict[str, Any] = field(default_factory=dict)
    scan: dict[str, Any] = field(default_factory=dict)


def draw_params(seed: int, **overrides) -> AltHeadParams:
    """Anthropometry and scan settings of one head (deterministic in ``seed``); ``overrides`` replace scan keys
    (``spacing_mm``, ``slice_mm``, ``yaw``, ``pitch``, ``roll``, ``eyes``, ``noise_hu``, ``rows``, ...)."""
    rng = np.random.default_rng(np.random.SeedSequence([0xA17, int(seed)]))
    u = rng.uniform
    male = bool(rng.random() < 0.5)
    full = float(np.clip(rng.normal(0.0, 1.0), -1.8, 2.2))  # BMI-like face fullness (z-score)
    age = float(u(18, 85))
    L = float(np.clip(rng.normal(195 if male else 183, 6.5), 172, 208))
    B = float(np.clip(rng.normal(154 if male else 146, 5.5), 138, 167))
    icw = float(np.clip(rng.normal(32.5 if male else 31.0, 2.8), 26, 38))
    pfl = float(np.clip(rng.normal(29.5 if male else 28.5, 1.8), 25, 33))
    ear_len = float(np.clip(rng.normal(64 if male else 59, 4.0) + (age - 45) * 0.08, 52, 72))
    a: dict[str, Any] = dict(
        male=male, fullness=full, age=age, head_length=L, head_breadth=B,
        vertex_height=float(u(118, 138)), cranium_zc=float(u(18, 32)), cranium_yc=float(u(0.0, 0.05) * L),
        cranium_n=float(u(2.15, 2.7)), icw=icw, pfl=pfl,
        eye_z=float(u(14, 24)), globe_r=float(u(11.4, 12.6)), cornea_behind_glabella=float(u(12, 20)),
        lid_t=float(u(1.6, 2.8)), fissure_h=float(u(8.5, 12.0)), canthal_tilt=float(u(-1.5, 4.5)),
        medial_z=float(u(-2.5, 1.0)), canthus_depth=float(u(1.0, 5.0)), caruncle=float(u(1.6, 2.6)),
        face_width=float(u(118, 142) + 4 * full), face_front=float(u(1, 7)) - 1.2 * full,
        face_z=float(u(-42, -30)), jaw_width=float(u(92, 116) + 4 * full), chin_drop=float(u(26, 36)),
        nose_len=float(u(42, 56)), nose_prot=float(u(17, 27)), nose_w=float(u(30, 40)),
        nasion_depth=float(u(4, 10)), neck_r=float(u(50, 64) + 3 * full),
        scalp_t=float(u(4.0, 7.5)), bone_t=float(u(5.0, 8.5)), fat_t=float(np.clip(2.5 + 1.5 * full, 0.6, 7.0)),
        pit_depth=float(u(0.0, 4.0)) - 1.0 * full,
        ear_len=ear_len, ear_w=float(np.clip(ear_len * u(0.52, 0.62), 28, 40)),
        ear_protrusion=float(u(10, 40)), ear_incl=float(u(5, 25)), ear_y=float(u(-3, 3)), ear_z=float(u(-3, 3)),
        tragus_prot=float(u(3.0, 6.5)), tragus_h=float(u(4.5, 7.0)), tragus_ap=float(u(4.5, 7.0)),
        tragus_t=float(u(2.2, 3.4)), tragus_ant=float(u(3.5, 6.0)), canal_r=float(u(3.2, 4.5)),
        eyes=str(rng.choice(["open", "open", "open", "partial", "closed"])),
    )
    # per-side asymmetry (mm / deg): each side's offsets from the mean
    sides = {}
    for s in ("left", "right"):
        sides[s] = dict(
            d_icw=float(rng.normal(0, 0.8)), d_eye_z=float(rng.normal(0, 1.0)), d_eye_y=float(rng.normal(0, 1.0)),
            d_ear_y=float(rng.normal(0, 2.0)), d_ear_z=float(rng.normal(0, 2.0)),
            d_ear_prot=float(rng.normal(0, 4.0)), d_tragus_prot=float(rng.normal(0, 0.7)),
            d_tilt=float(rng.normal(0, 1.0)), d_open=float(rng.normal(0, 0.12)))
    a["sides"] = sides
    sp = float(u(0.4, 0.6))
    sl = float(rng.choice([0.5, 0.625, 0.75, 1.0, 1.25]))
    scan: dict[str, Any] = dict(
        spacing_mm=sp, slice_mm=sl, rows=512, columns=512,
        yaw=float(u(-15, 15)), pitch=float(u(-15, 15)), roll=float(u(-15, 15)),
        noise_hu=float(u(4, 18)), blur_px=float(u(0.5, 0.9)),
        headrest=str(rng.choice(["foam", "foam", "gel"])), headrest_hu=None, headrest_sink=float(u(1.0, 4.0)),
        headrest_radius=float(u(110, 220)), ear_pads=bool(rng.random() < 0.35), pad_gap=float(u(0.0, 3.0)),
        cut_top=float(u(5, 30)) if rng.random() < 0.25 else 0.0, cut_back=bool(rng.random() < 0.2),
        bottom_z=float(u(-118, -55)), fov_shift=(float(u(-8, 8)), float(u(-8, 8))),
        hu_soft=float(u(35, 50)), hu_fat=float(u(-115, -75)), hu_bone=float(u(1000, 1600)),
        hu_vitreous=float(u(2, 16)), hu_lens=float(u(75, 120)), hu_brain=float(u(28, 40)),
    )
    scan["headrest_hu"] = float(u(-880, -600)) if scan["headrest"] == "foam" else float(u(-120, 10))
    scan["pad_hu"] = float(u(-880, -650))
    for k, v in overrides.items():
        if v is None:
            continue
        if k in scan:
            scan[k] = v
        elif k in a:
            a[k] = v
        else:
            raise KeyError(f"unknown alt-head parameter {k!r}")
    return AltHeadParams(seed=int(seed), anatomy=a, scan=scan)


class AltHeadModel:
    """The implicit head in its own frame. ``skin(p)`` is the signed distance to the outer skin (air boundary,
    ear canals and nostrils included); ``materials(p)`` the inner fields."""

    def __init__(self, params: AltHeadParams):
        self.p = params
        a = params.anatomy
        self.a = a
        L, B = a["head_length"], a["head_breadth"]
        self.cr_c = np.array([0.0, a["cranium_yc"], a["cranium_zc"]])
        self.cr_r = np.array([B / 2, L / 2, a["vertex_height"] - a["cranium_zc"]])
        # glabella: front of the cranium at eye level + 12
        ge = self._front_y_of_cranium(a["eye_z"] + 12.0)
        self.y_glabella = ge
        self.eyes = {}
        for s, sign in (("left", 1.0), ("right", -1.0)):
            d = a["sides"][s]
            xm = (a["icw"] / 2 + d["d_icw"]) * sign
            xl = xm + a["pfl"] * sign
            xe = (abs(xm) + a["pfl"] / 2 + 1.0) * sign
            ya = ge + a["cornea_behind_glabella"] + d["d_eye_y"]
            ze = a["eye_z"] + d["d_eye_z"]
            R = a["globe_r"]
            zm = ze + a["medial_z"]
            zl = zm + a["canthal_tilt"] + d["d_tilt"]
            open_f = {"open": 1.0, "partial": 0.35, "closed": 0.0}[a["eyes"]]
            open_f = float(np.clip(open_f + (d["d_open"] if open_f > 0 else 0.0), 0.0, 1.1))
            self.eyes[s] = dict(sign=sign, xm=xm, xl=xl, c=np.array([xe, ya + R, ze]), R=R, ya=ya, zm=zm, zl=zl,
                                hu=a["fissure_h"] * 0.72 * open_f, hd=a["fissure_h"] * 0.28 * open_f, open=open_f)
        ya = float(np.mean([e["ya"] for e in self.eyes.values()]))
        yfront = ya - a["face_front"]
        self.face_c = np.array([0.0, yfront + 52.0, a["face_z"]])
        self.face_r = np.array([a["face_width"] / 2, 52.0, 58.0])
        self.jaw_c = np.array([0.0, yfront + 48.0, a["face_z"] - 30.0])
        self.jaw_r = np.array([a["jaw_width"] / 2, 46.0, 36.0])
        mouth_z = (a["eye_z"] + 6.0 - a["nose_len"] * 0.92) - 22.0
        self.chin_c = np.array([0.0, yfront + 13.0, mouth_z - a["chin_drop"]])
        self.neck_c = np.array([0.0, 20.0])
        # nose
        zn = a["eye_z"] + 6.0
        self.nasion = np.array([0.0, ya - a["nasion_depth"], zn])
        tip_z = zn - a["nose_len"] * 0.92
        self.tip = np.array([0.0, yfront - a["nose_prot"], tip_z])
        self.ears: dict[str, dict] = {}
        for s, sign in (("left", 1.0), ("right", -1.0)):
            self.ears[s] = self._ear_frame(s, sign)

    # --- helpers --------------------------------------------------------------------------------------------
    def _front_y_of_cranium(self, z):
        ys = np.linspace(-140, 0, 1401)
        pts = np.stack([np.zeros_like(ys), ys, np.full_like(ys, z)], axis=1)
        d = _superellipsoid(pts, self.cr_c, self.cr_r, self.a["cranium_n"])
        return float(ys[np.argmax(d < 0)])

    def _ear_frame(self, s, sign):
        a = self.a
        d = a["sides"][s]
        y0, z0 = a["ear_y"] + d["d_ear_y"], a["ear_z"] + d["d_ear_z"]
        xs = np.linspace(0, 110, 2201) * sign
        pts = np.stack([xs, np.full_like(xs, y0), np.full_like(xs, z0)], axis=1)
        f = self.base(pts)
        i = int(np.argmax(f > 0))
        O = pts[i].copy()
        h = 0.5
        g = np.array([(self.base(O[None] + h * e[None]) - self.base(O[None] - h * e[None]))[0] / (2 * h)
                      for e in np.eye(3)])
        n = g / np.linalg.norm(g)
        up = np.array([0.0, 0.0, 1.0])
        up = up - n * (up @ n)
        up /= np.linalg.norm(up)
        post = np.cross(up, n) * sign  # +y-ish
        if post[1] < 0:
            post = -post
        b = math.radians(a["ear_incl"])
        up_t = math.cos(b) * up + math.sin(b) * post
        post_t = -math.sin(b) * up + math.cos(b) * post
        prot = math.radians(float(np.clip(a["ear_protrusion"] + d["d_ear_prot"], 5, 48)))
        tp = a["tragus_prot"] + d["d_tragus_prot"]
        # tragus flap: an ellipsoid in front of the canal, leaning back over it, thin laterally
        tc = O - post * a["tragus_ant"] + n * (tp - a["tragus_t"] * 0.9) + up * 0.5
        lean = math.radians(25.0)
        ax_n = math.cos(lean) * n + math.sin(lean) * post
        ax_p = -math.sin(lean) * n + math.cos(lean) * post
        trot = np.stack([ax_n, up, ax_p], axis=1)
        tr = np.array([a["tragus_t"], a["tragus_h"], a["tragus_ap"]])
        # most lateral point of the ellipsoid along the head's lateral axis (sign * x)
        e = np.array([sign, 0.0, 0.0])
        m = trot @ np.diag(tr)
        v = m.T @ e
        tip = tc + m @ (v / np.linalg.norm(v))
        return dict(O=O, n=n, up=up_t, post=post_t, prot=prot, tc=tc, trot=trot, tr=tr, tip=tip, sign=sign)

    # --- fields ---------------------------------------------------------------------------------------------
    def base(self, p):
        """Head without ears, orbits, lids, nose: cranium, face, jaw, chin, neck."""
        a = self.a
        f = _superellipsoid(p, self.cr_c, self.cr_r, a["cranium_n"])
        f = _smin(f, _ellipsoid(p, self.face_c, self.face_r), 12.0)
        f = _smin(f, _ellipsoid(p, self.jaw_c, self.jaw_r), 10.0)
        f = _smin(f, _ellipsoid(p, self.chin_c, [21.0, 13.0, 14.0]), 14.0)
        rn = a["neck_r"]
        neck = np.sqrt((p[:, 0] / (rn * 1.05)) ** 2 + ((p[:, 1] - self.neck_c[1]) / rn) ** 2) * rn - rn
        neck = np.where(p[:, 2] > -20, np.maximum(neck, p[:, 2] + 20), neck)
        f = _smin(f, neck, 14.0)
        # cheeks (fullness)
        fl = a["fullness"]
        for sign in (1.0, -1.0):
            e = self.eyes["left" if sign > 0 else "right"]
            cc = np.array([sign * (abs(e["c"][0]) + 6), e["ya"] + 16 - 1.5 * fl, e["c"][2] - 26])
            f = _smin(f, _ellipsoid(p, cc, [20 + 1.5 * fl, 16 + fl, 18]), 8.0)
        return f

    def _almond(self, e, p):
        """Signed 2-D distance-like value to the fissure (negative inside) in the frontal plane, plus t."""
        sign = e["sign"]
        t = (p[:, 0] - e["xm"]) / (e["xl"] - e["xm"])
        zc = e["zm"] + (e["zl"] - e["zm"]) * t
        tt = np.clip(t, 0.0, 1.0)
        shape = np.sin(np.pi * tt ** 0.85) if True else tt
        zu = zc + e["hu"] * shape
        zd = zc - e["hd"] * np.sin(np.pi * tt ** 1.1)
        inside_t = (t > 0) & (t < 1)
        dz = np.maximum(p[:, 2] - zu, zd - p[:, 2])
        dt = np.maximum(-t, t - 1) * abs(e["xl"] - e["xm"])
        del sign
        return np.where(inside_t, dz, np.maximum(dz, dt)), t, zc

    def _eye_region(self, p, f):
        a = self.a
        for s, e in self.eyes.items():
            c, R = e["c"], e["R"]
            lo = np.array([min(e["xm"], e["xl"]) - 12, c[1] - 45, c[2] - 28])
            hi = np.array([max(e["xm"], e["xl"]) + 12, c[1] + 20, c[2] + 28])
            m = _inbox(p, lo, hi)
            if not m.any():
                continue
            q = p[m]
            g = f[m]
            sign = e["sign"]
            # orbital socket opening forward
            # socket: an ellipsoid, and in front of it the orbital aperture as a forward tunnel
            pcx = 0.5 * (e["xm"] + e["xl"]) + sign * 1.0
            sx = abs(e["xl"] - e["xm"]) / 2 + 4.0
            pit_c = np.array([pcx, c[1] - 12.0 + a["pit_depth"], c[2] + 0.5])
            pit = _ellipsoid(q, pit_c, [sx, 22.0, 14.5])
            rho = np.sqrt(((q[:, 0] - pcx) / sx) ** 2 + ((q[:, 2] - pit_c[2]) / 14.5) ** 2)
            tun = np.maximum((rho - 1.0) * 14.5, q[:, 1] - pit_c[1])
            g = _smax(g, -np.minimum(pit, tun), 8.0)
            Rl = R + a["lid_t"]
            dist = _norm(q - c)
            lid = dist - Rl
            # lids extend medially to the canthus: an ellipsoidal web from globe to the nasal wall
            web = _ellipsoid(q, [e["xm"] + sign * 3.0, c[1] - 4.0 + a["canthus_depth"], e["zm"]], [7.0, 9.0, 7.5])
            lid = _smin(lid, web, 3.0)
            g = _smin(g, lid, 4.0)
            # fissure carve: inside the almond, in front of the globe's centre, outside the globe
            alm, t, zc = self._almond(e, q)
            # (no deeper than the lid thickness + 1 mm below the lid/web surface: a shallow lacrimal lake)
            carve = np.maximum.reduce([alm, R - dist, -(lid + a["lid_t"] + 1.0), q[:, 1] - c[1]])
            if e["open"] > 0.02:
                g = np.maximum(g, -carve)
                # globe visible in the fissure
                g = np.minimum(g, np.where(q[:, 1] < c[1], dist - R, BIG))
                # caruncle in the medial corner
                car = _ellipsoid(q, [e["xm"] + sign * (a["caruncle"] + 1.6), c[1] - R * 0.55, e["zm"]],
                                 [a["caruncle"], 2.2, a["caruncle"] * 1.1])
                g = np.minimum(g, car)
            else:
                # closed: a thin groove along the closure line
                groove = np.maximum(np.abs(q[:, 2] - (zc - 0.5)) - 0.35,
                                    np.maximum(np.maximum(-t, t - 1) * 30.0, (Rl - 1.2) - dist))
                groove = np.maximum(groove, q[:, 1] - c[1])
                g = np.maximum(g, -groove)
            f[m] = g
        return f

    def _nose(self, p, f):
        a = self.a
        N, T = self.nasion, self.tip
        lo = np.array([-a["nose_w"] / 2 - 12, T[1] - 10, T[2] - 16])
        hi = np.array([a["nose_w"] / 2 + 12, N[1] + 30, N[2] + 12])
        m = _inbox(p, lo, hi)
        if not m.any():
            return f
        q = p[m]
        # dorsum: a ridge narrowing toward the root, as capsules of increasing radius
        dors = _capsule(q, N + np.array([0, 6.0, 0]), T + np.array([0, 5.0, 2.0]), 5.0)
        wall = _ellipsoid(q, N * 0.3 + T * 0.7 + np.array([0, 12.0, 0.0]), [a["nose_w"] * 0.3, 15.0, a["nose_len"] * 0.42])
        nose = _smin(dors, wall, 6.0)
        nose = _smin(nose, _ellipsoid(q, T + np.array([0, 5.0, 1.0]), [8.0, 6.5, 6.5]), 4.0)
        for sign in (1.0, -1.0):
            nose = _smin(nose, _ellipsoid(q, T + np.array([sign * a["nose_w"] * 0.33, 13.0, 1.0]), [7.0, 8.0, 6.0]),
                         4.0)
        g = _smin(f[m], nose, 5.0)
        for sign in (1.0, -1.0):
            nost = _ellipsoid(q, T + np.array([sign * 6.0, 10.0, -5.5]), [3.5, 6.0, 3.0])
            g = np.maximum(g, -nost)
        f[m] = g
        return f

    def _mouth(self, p, f):
        yfront = self.face_c[1] - 52.0
        zl = self.tip[2] - 22.0
        lo = np.array([-35, yfront - 20, zl - 20])
        hi = np.array([35, yfront + 25, zl + 14])
        m = _inbox(p, lo, hi)
        if not m.any():
            return f
        q = p[m]
        up = _ellipsoid(q, [0, yfront + 5.0, zl + 5.0], [25.0, 9.0, 6.0])
        lw = _ellipsoid(q, [0, yfront + 6.0, zl - 5.0], [23.0, 9.0, 6.0])
        g = _smin(f[m], _smin(up, lw, 1.5), 4.0)
        slit = np.maximum(np.abs(q[:, 2] - zl) - 0.6, np.maximum(np.abs(q[:, 0]) - 22.0, q[:, 1] - (yfront + 3)))
        g = np.maximum(g, -slit)
        f[m] = g
        return f

    def _ear_coords(self, e, q):
        v = q - e["O"]
        return v @ e["post"], v @ e["up"], v @ e["n"]

    def _ears(self, p, f):
        a = self.a
        for s, e in self.ears.items():
            O = e["O"]
            r = a["ear_len"] * 0.5 + 14
            cen = O + e["up"] * (a["ear_len"] / 2 - 23.0) + e["post"] * a["ear_w"] * 0.4 + e["n"] * 8.0
            m = _inbox(p, cen - r, cen + r)
            if not m.any():
                continue
            q = p[m]
            g = f[m]
            pp, qq, nn = self._ear_coords(e, q)
            H, W = a["ear_len"] / 2, a["ear_w"] / 2
            pc, qc = W - 3.0, H - 23.0  # outline centre (posterior, up) of the canal
            n_mid = 1.5 + np.maximum(pp, 0.0) * math.tan(e["prot"])
            # outline: 2-D ellipse distance (approx.)
            ell = np.sqrt(((pp - pc) / W) ** 2 + ((qq - qc) / H) ** 2)
            d2 = (ell - 1.0) * min(W, H)
            plate = np.maximum(np.abs(nn - n_mid) - 1.6, d2)
            # helix: a tube along the inset outline, not in the antero-inferior part
            phi = np.arctan2(qq - qc, (pp - pc) * H / W)
            rh = 3.2
            keep = ~((phi < -0.35 * np.pi) & (phi > -0.95 * np.pi))  # no helix behind/below the lobule & concha
            keep &= ~((phi > 0.85 * np.pi) | (phi < -0.95 * np.pi))
            helix = np.sqrt((d2 + rh) ** 2 + (nn - n_mid - 0.8) ** 2) - rh
            helix = np.where(keep, helix, BIG)
            # antihelix ridge inside
            ell2 = np.sqrt(((pp - pc - 1.0) / (W * 0.62)) ** 2 + ((qq - qc - 3.0) / (H * 0.58)) ** 2)
            d3 = (ell2 - 1.0) * min(W, H) * 0.6
            ah = np.sqrt(d3 ** 2 + (nn - n_mid - 1.8) ** 2) - 2.3
            ah = np.where((phi > -0.45 * np.pi) & (phi < 0.6 * np.pi), ah, BIG)
            lob = _ellipsoid(np.stack([pp, qq, nn], 1), [pc - 2.0, qc - H + 9.0, n_mid.mean() * 0 + 3.5 +
                                                        (pc - 2.0) * math.tan(e["prot"]) * 0.8], [9.0, 9.5, 3.5])
            pinna = _smin(_smin(plate, helix, 1.5), ah, 1.0)
            pinna = _smin(pinna, lob, 2.0)
            g = _smin(g, pinna, 1.2)
            # concha bowl then the canal (air)
            conch = _ellipsoid(np.stack([pp, qq, nn], 1), [7.0, 4.0, 2.5], [9.0, 11.0, 6.5])
            g = _smax(g, -conch, 1.5)
            ax = -e["n"] * 0.94 + e["post"] * -0.2 + e["up"] * 0.1
            ax /= np.linalg.norm(ax)
            canal = _capsule(q, O + e["n"] * 3.0, O + ax * 24.0, a["canal_r"])
            g = np.maximum(g, -canal)
            # antitragus: a bump postero-inferior of the concha
            at = _ellipsoid(np.stack([pp, qq, nn], 1), [9.0, -8.0, 3.0], [4.0, 3.5, 2.8])
            g = _smin(g, at, 1.0)
            # tragus (hard union: its lateral face is exactly the ellipsoid), fused to the cheek by a stalk
            tr = _ellipsoid(q, e["tc"], e["tr"], e["trot"])
            stalk = _ellipsoid(q, e["tc"] - e["n"] * 2.5 - e["post"] * 1.5, e["tr"] * np.array([1.0, 0.85, 0.8]),
                               e["trot"])
            g = np.minimum(g, _smin(tr, stalk, 1.0))
            f[m] = g
        return f

    def skin(self, p):
        f = self.base(p)
        f = self._eye_region(p, f)
        f = self._nose(p, f)
        f = self._mouth(p, f)
        f = self._ears(p, f)
        return f

    def materials(self, p, fskin):
        """Inner fields (negative inside) at p: bone, brain, fat boundary, globes, lenses, orbit fat, sinus."""
        a = self.a
        fc = _superellipsoid(p, self.cr_c, self.cr_r, a["cranium_n"])
        # skull base: the anterior cranial fossa (orbital roofs) above the eyes, the middle/posterior fossae lower
        ey = float(np.mean([e["c"][1] for e in self.eyes.values()]))
        ez = float(np.mean([e["c"][2] for e in self.eyes.values()]))
        zb = np.where(p[:, 1] < ey + 14.0, ez + 14.0, -18.0 - 0.15 * p[:, 1])
        above = p[:, 2] - zb  # >0 above the skull base
        bo = np.maximum(fc + a["scalp_t"], -above)
        bi = np.maximum(fc + a["scalp_t"] + a["bone_t"], -(above - a["bone_t"]))
        # facial bone: inset of the face/jaw masses
        ff = _smin(_ellipsoid(p, self.face_c, self.face_r), _ellipsoid(p, self.jaw_c, self.jaw_r), 8.0)
        fb_o = ff + 9.0 + 2.0 * max(a["fullness"], -1.0)
        fb_i = fb_o + 5.0
        bone_out = np.minimum(bo, fb_o)
        bone_in_face = np.maximum(fb_i, above)
        # orbits: carve bone, fill with fat
        orb = np.full(p.shape[0], BIG, dtype=p.dtype)
        globe = np.full(p.shape[0], BIG, dtype=p.dtype)
        lens = np.full(p.shape[0], BIG, dtype=p.dtype)
        for e in self.eyes.values():
            c = e["c"]
            orb = np.minimum(orb, _ellipsoid(p, c + np.array([0, 6.0, 0]), [17.0, 24.0, 16.0]))
            globe = np.minimum(globe, _norm(p - c) - e["R"])
            lens = np.minimum(lens, _ellipsoid(p, [c[0], e["ya"] + 5.5, c[2]], [4.5, 2.0, 4.5]))
        sinus = _ellipsoid(p, [0, self.face_c[1] - 14, self.eyes["left"]["c"][2] - 32], [30.0, 18.0, 14.0])
        return dict(bone_out=bone_out, brain=bi, face_inner=bone_in_face, orbit=orb, globe=globe, lens=lens,
                    sinus=sinus, fat=fskin + 1.6, fat_in=fskin + 1.6 + a["fat_t"], skull=fc)


# ----------------------------------------------------------------------------------------------------------
# CT synthesis

@dataclass
class AltHeadCase:
    params: AltHeadParams
    array: np.ndarray  # HU float32 (slices, rows, columns)
    voxel_to_lps: np.ndarray
    ground_truth: dict[str, Any]


def _pv(d, w):
    return np.clip(0.5 - d / w, 0.0, 1.0)


def _separable_linear(a, pos):
    """Trilinear resampling of ``a[x, y, z]`` at the grid ``pos = (px, py, pz)`` (1-D fractional indices per
    axis, edge-extended); returns ``[z, y, x]`` (the volume's slice, row, column order)."""
    out = a
    for axis in (2, 1, 0):
        pp = np.clip(np.asarray(pos[axis], dtype=np.float64), 0.0, a.shape[axis] - 1.0)
        i0 = np.minimum(np.floor(pp).astype(np.int64), a.shape[axis] - 2)
        w = (pp - i0).astype(np.float32)
        shp = [1, 1, 1]
        shp[axis] = -1
        a0 = np.take(out, i0, axis=axis)
        a1 = np.take(out, i0 + 1, axis=axis)
        out = a0 + (a1 - a0) * w.reshape(shp)
    return np.ascontiguousarray(out.transpose(2, 1, 0))


def _inner_hu(model, Pb, fskin, sc, w):
    """HU inside the skin (no air boundary) at head-frame points Pb with skin distances fskin."""
    mat = model.materials(Pb, fskin)
    v = np.full(Pb.shape[0], sc["hu_soft"], dtype=np.float32)
    fat = _pv(mat["fat"], w) * (1 - _pv(mat["fat_in"], w))
    fat *= (mat["globe"] > 3.0) & (mat["orbit"] > 4.0)
    v = v + fat * (sc["hu_fat"] - v)
    v = v + _pv(mat["orbit"], w) * (1 - _pv(mat["globe"], w)) * _pv(fskin + 3.0, w) * (sc["hu_fat"] * 0.8 - v)
    bone = _pv(mat["bone_out"], w) * (1 - _pv(np.minimum(mat["brain"], mat["face_inner"]), w))
    bone *= _pv(fskin + 2.0, w) * (1 - _pv(mat["orbit"] - 1.0, w))
    v = v + bone * (sc["hu_bone"] - v)
    v = v + _pv(mat["brain"], w) * (sc["hu_brain"] - v)
    v = v + _pv(mat["sinus"], w) * _pv(fskin + 8.0, w) * (-1000.0 - v)
    v = v + _pv(mat["globe"], w) * (sc["hu_vitreous"] - v)
    v = v + _pv(mat["lens"], w) * (sc["hu_lens"] - v)
    return v


def generate_alt_head(seed: int, **overrides) -> AltHeadCase:
    """One head CT with ground truth (see the module docstring).

    Evaluation is hierarchical (speed): the head on a 4 mm grid (extent, headrest contact), skin and inner
    materials on a 1.5 mm grid inside the head's box (inner HU interpolated from it), and the skin exactly at
    every voxel within 4 mm of the surface (the band that decides the partial volume)."""
    from scipy import ndimage as ndi

    params = draw_params(seed, **overrides)
    model = AltHeadModel(params)
    sc = params.scan
    rot = _rot(sc["yaw"], sc["pitch"], sc["roll"])  # head -> scanner (LPS): x = R p, p = x @ R
    rt = rot.astype(np.float32)
    g = np.arange(-150, 150.1, 4.0)
    X, Y, Z = np.meshgrid(g, g, np.arange(-170, 170.1, 4.0), indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1).astype(np.float32)
    inside = model.skin(P @ rt) < 0
    pts = P[inside]
    lo, hi = pts.min(0), pts.max(0)
    sp, sl = float(sc["spacing_mm"]), float(sc["slice_mm"])
    nr, nc = int(sc["rows"]), int(sc["columns"])
    fov = sp * nc
    cx = 0.5 * (lo[0] + hi[0]) + sc["fov_shift"][0]
    y_front = lo[1] - 6.0
    if sc["cut_back"]:
        y0 = y_front - 4.0
    else:
        y0 = min(y_front, 0.5 * (lo[1] + hi[1]) - fov / 2 + sc["fov_shift"][1])
    x0 = cx - fov / 2
    z_top = hi[2] + 4.0 - sc["cut_top"]
    z_bot = sc["bottom_z"]
    ns = int(math.ceil((z_top - z_bot) / sl)) + 1
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2] = sp, sp, sl
    m[:3, 3] = [x0 + sp / 2, y0 + sp / 2, z_bot]
    back = pts[np.abs(pts[:, 0] - cx) < 40]
    y_touch = float(back[:, 1].max()) - sc["headrest_sink"] + 2.0
    ear_pts = {s: model.ears[s]["O"] @ rot.T for s in ("left", "right")}
    x_left = float(pts[:, 0].max()) + sc["pad_gap"]
    x_right = float(pts[:, 0].min()) - sc["pad_gap"]

    # 1.5 mm grid: skin distance and inner HU
    cs = 1.5
    clo = np.maximum(lo - 8.0, [m[0, 3], m[1, 3], z_bot] - np.array([3.0, 3.0, 3.0]))
    chi = np.minimum(hi + 8.0, [m[0, 3] + nc * sp, m[1, 3] + nr * sp, z_bot + ns * sl] + np.array([3.0, 3.0, 3.0]))
    cg = [np.arange(clo[i], chi[i] + cs, cs, dtype=np.float32) for i in range(3)]
    CX, CY, CZ = np.meshgrid(*cg, indexing="ij")
    CP = np.stack([CX.ravel(), CY.ravel(), CZ.ravel()], 1) @ rt
    del CX, CY, CZ
    fc = model.skin(CP).astype(np.float32)
    huc = np.full(fc.shape, sc["hu_soft"], dtype=np.float32)
    ins = fc < 1.5
    huc[ins] = _inner_hu(model, CP[ins], fc[ins], sc, cs)
    cshape = tuple(len(v) for v in cg)
    fc = fc.reshape(cshape)
    huc = huc.reshape(cshape)
    del CP

    arr = np.empty((ns, nr, nc), dtype=np.float32)
    jj, ii = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
    xs = (m[0, 3] + ii * sp).astype(np.float32)
    ys = (m[1, 3] + jj * sp).astype(np.float32)
    chunk = max(3, int(3_000_000 // (nr * nc)))
    xs1 = xs[0].astype(np.float64)
    ys1 = ys[:, 0].astype(np.float64)
    for k0 in range(0, ns, chunk):
        k1 = min(ns, k0 + chunk)
        zk = (m[2, 3] + np.arange(k0 - 1, k1 + 1) * sl).astype(np.float32)
        nz = len(zk)
        shape = (nz, nr, nc)
        Xs = np.broadcast_to(xs, shape)
        Ys = np.broadcast_to(ys, shape)
        Zs = np.broadcast_to(zk[:, None, None], shape)
        pos = ((xs1 - clo[0]) / cs, (ys1 - clo[1]) / cs, (zk - clo[2]) / cs)
        F = _separable_linear(fc, pos)
        inner = _separable_linear(huc, (pos[0], pos[1], pos[2][1:-1]))
        band = np.abs(F) < 4.0
        if band.any():
            Pb = np.stack([Xs[band], Ys[band], Zs[band]], 1) @ rt
            F[band] = model.skin(Pb)
            del Pb
        gz, gy, gx = np.gradient(F, sl, sp, sp)
        gn = np.sqrt(gx * gx + gy * gy + gz * gz) + 1e-6
        wv = (np.abs(gx) * sp + np.abs(gy) * sp + np.abs(gz) * sl) / gn
        occ = _pv(F / gn, np.maximum(wv, 0.3))[1:-1]
        del gx, gy, gz, gn, wv
        Xs, Ys, Zs = Xs[1:-1], Ys[1:-1], Zs[1:-1]
        trough = y_touch + (Xs - cx) ** 2 / (2 * sc["headrest_radius"])
        cush = _pv(np.maximum(trough - Ys, Ys - (trough + 40.0)), sp)
        shell = _pv(np.abs(Ys - (trough + 42.0)) - 1.5, sp)
        bg = -1000.0 + cush * (sc["headrest_hu"] + 1000.0)
        bg = bg + shell * (300.0 - bg)
        if sc["ear_pads"]:
            for s, xb in (("left", x_left), ("right", x_right)):
                ez = ear_pts[s]
                box = np.maximum.reduce([(xb - Xs) if s == "left" else (Xs - xb),
                                         (Xs - xb - 30) if s == "left" else (xb - 30 - Xs),
                                         np.abs(Ys - ez[1]) - 35.0, np.abs(Zs - ez[2]) - 30.0])
                bg = bg + _pv(box, sp) * (sc["pad_hu"] - bg)
        arr[k0:k1] = bg + occ * (inner - bg)
        del F, occ, inner, bg
    # CT kernel blur and correlated noise
    bpx = float(sc["blur_px"])
    ndi.gaussian_filter(arr, sigma=(bpx * sp / sl, bpx, bpx), output=arr)
    rng = np.random.default_rng(np.random.SeedSequence([0xB0B, int(seed)]))
    for k in range(ns):
        nse = rng.standard_normal((nr, nc)).astype(np.float32)
        nse = ndi.gaussian_filter(nse, 0.8)
        arr[k] += nse * (sc["noise_hu"] / 0.33)
    np.clip(arr, -1024, 3000, out=arr)

    # ground truth (head frame -> LPS)
    truth_head = {}
    for s in ("left", "right"):
        truth_head[f"{s}_medial_canthus"] = canthus_truth(model, s)
        truth_head[f"{s}_tragus"] = model.ears[s]["tip"].copy()
    inv = np.linalg.inv(m)
    lm, vis = {}, {}
    for name, ph in truth_head.items():
        x = rot @ ph
        lm[name] = [float(v) for v in x]
        ijk = (inv @ np.r_[x, 1.0])[:3]
        vis[name] = bool(np.all(ijk >= 2) and ijk[0] <= nc - 3 and ijk[1] <= nr - 3 and ijk[2] <= ns - 3)
    head_to_lps = np.eye(4)
    head_to_lps[:3, :3] = rot
    gt = dict(generator="misen_app.phantoms.alt_head", seed=int(seed), frame="LPS mm", landmarks=lm,
              landmark_visibility=vis, landmarks_head_frame={k: [float(v) for v in p] for k, p in truth_head.items()},
              head_to_lps=head_to_lps.tolist(), voxel_to_lps=m.tolist(), shape=[ns, nr, nc],
              definitions={"medial_canthus": "inner corner of the eye where the upper and lower lid margins meet "
                                             "(medial vertex of the palpebral fissure, on the skin)",
                           "tragus": "the most lateral point of the tragus (max distance from the midsagittal "
                                     "plane of the head)"},
              anatomy={k: v for k, v in params.anatomy.items() if k != "sides"}, sides=params.anatomy["sides"],
              scan=params.scan)
    return AltHeadCase(params=params, array=arr, voxel_to_lps=m, ground_truth=gt)


def canthus_truth(model: AltHeadModel, side: str) -> np.ndarray:
    """The fissure's medial vertex (xm, zm) on the skin: the first skin crossing of a ray from the front (-y)."""
    e = model.eyes[side]
    ys = np.arange(e["c"][1] - 60.0, e["c"][1] + 5.0, 0.05)
    # 0.25 mm medial of the vertex: on the tissue where the lids have joined (the vertex itself is the edge
    # of the fissure, where the surface is not defined)
    x = e["xm"] - e["sign"] * 0.25
    pts = np.stack([np.full_like(ys, x), ys, np.full_like(ys, e["zm"])], 1)
    f = model.skin(pts)
    i = int(np.argmax(f < 0))
    if f[i] >= 0:
        raise RuntimeError("canthus ray did not hit the skin")
    # linear interpolation between i-1 and i
    t = f[i - 1] / (f[i - 1] - f[i])
    y = ys[i - 1] + t * (ys[i] - ys[i - 1])
    return np.array([x, y, e["zm"]])


# ----------------------------------------------------------------------------------------------------------
# writing

def write_alt_head(case: AltHeadCase, outdir) -> dict[str, Any]:
    """``outdir/dicom/CT_0000.dcm ...`` (pydicom, CT Image Storage, int16 + rescale) and ``outdir/ground_truth.json``."""
    import datetime as _dt

    import pydicom
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    outdir = Path(outdir)
    ddir = outdir / "dicom"
    ddir.mkdir(parents=True, exist_ok=True)
    m = case.voxel_to_lps
    ns, nr, nc = case.array.shape
    sp = float(m[0, 0])
    sl = float(m[2, 2])
    study, series, frame = generate_uid(), generate_uid(), generate_uid()
    date = _dt.date.today().strftime("%Y%m%d")
    for k in range(ns):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        sop = generate_uid()
        meta.MediaStorageSOPInstanceUID = sop
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(ddir / f"CT_{k:04d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = sop
        ds.Modality = "CT"
        ds.PatientName = f"ALT^HEAD{case.params.seed}"
        ds.PatientID = f"ALT{case.params.seed:05d}"
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study, series, frame
        ds.StudyDate = ds.SeriesDate = date
        ds.SeriesNumber, ds.InstanceNumber = 3, k + 1
        ds.SeriesDescription = "alt head phantom"
        ds.PatientPosition = "HFS"
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [float(m[0, 3]), float(m[1, 3]), float(m[2, 3] + k * sl)]
        ds.SliceLocation = float(m[2, 3] + k * sl)
        ds.PixelSpacing = [sp, sp]
        ds.SliceThickness = sl
        ds.Rows, ds.Columns = nr, nc
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleIntercept, ds.RescaleSlope, ds.RescaleType = -1024, 1, "HU"
        ds.KVP = 120
        ds.ConvolutionKernel = "STANDARD"
        ds.PixelData = np.round(case.array[k] + 1024).astype("<i2").tobytes()
        ds.save_as(str(ddir / f"CT_{k:04d}.dcm"), enforce_file_format=True) if _new_pydicom(pydicom) else \
            ds.save_as(str(ddir / f"CT_{k:04d}.dcm"), write_like_original=False)
    gt_path = outdir / "ground_truth.json"
    gt_path.write_text(json.dumps(case.ground_truth, indent=1))
    return {"dicom": str(ddir), "ground_truth": str(gt_path), "n_slices": ns}


def _new_pydicom(pydicom) -> bool:
    try:
        return int(pydicom.__version__.split(".")[0]) >= 3
    except (ValueError, AttributeError):
        return False
