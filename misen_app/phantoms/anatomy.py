"""The head phantom's anatomy as signed distance fields in *head coordinates*.

Head coordinates (mm): origin midway between the two external ear canal openings, x toward the
head's left, y posterior, z superior (LPS-aligned when the pose is neutral). Left/right structures are
written for the left side and mirrored by evaluating them at ``|x|``, so the phantom is symmetric.

Dimensions follow adult norms (head length ~190 mm, breadth ~150 mm, intercanthal width 28-38 mm,
bitragal width 130-160 mm); :func:`sample_anatomy` draws them from a seeded generator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from misen_app.phantoms import sdf as S
from misen_app.phantoms.sdf import F32


@dataclass(frozen=True)
class Side:
    """Per-side variation of the eye and the ear (mm, degrees; left-side coordinates, x = |x|). The
    defaults reproduce the classic (mirror-symmetric) phantom.

    Eye: ``eye_d`` shifts the globe and lids (+x lateral, +y posterior = deep-set, -y = prominent);
    ``theta_m`` / ``theta_l`` (rad, on the lid sphere) set where the palpebral fissure ends medially and
    laterally (its length); ``open_scale`` scales its height; ``lateral_rise_mm`` is how far the lateral
    commissure sits above the medial one (the fissure's tilt); ``fold_depth_mm`` / ``fold_height_mm``
    cut the upper-lid (supratarsal) crease that far above the upper lid margin; ``hood_mm`` lets the
    skin above that crease hang down over the upper lid margin by that much (a hooded lid);
    ``epicanthus_mm`` covers the medial end of the fissure with a skin web that far along it (an
    epicanthic fold); ``swelling_mm`` thickens the lids (peri-orbital oedema) and narrows the fissure.
    Ear: ``ear_dy``/``ear_dz`` move it, ``ear_length``/``ear_tilt_deg`` (None = the head's) set its size
    and protrusion, ``tragus_scale``/``tragus_d`` its tragus's size/shape and position,
    ``canal_d`` (dy, dz) the inner end of the canal (its direction)."""

    eye_d: tuple = (0.0, 0.0, 0.0)
    theta_m: float = 1.12
    theta_l: float = 1.22
    open_scale: float = 1.0
    lateral_rise_mm: float = 2.0
    fold_depth_mm: float = 0.0
    fold_height_mm: float = 7.0
    hood_mm: float = 0.0
    epicanthus_mm: float = 0.0
    swelling_mm: float = 0.0
    ear_dy: float = 0.0
    ear_dz: float = 0.0
    ear_length: float | None = None
    ear_tilt_deg: float | None = None
    tragus_scale: tuple = (1.0, 1.0, 1.0)
    tragus_d: tuple = (0.0, 0.0, 0.0)
    canal_d: tuple = (0.0, 0.0)


@dataclass(frozen=True)
class Anatomy:
    """Shape parameters of one phantom head (mm, head coordinates)."""

    scale: float = 1.0
    cranium_center: tuple = (0.0, 6.0, 38.0)
    cranium_radii: tuple = (72.0, 95.0, 90.0)
    intercanthal_mm: float = 32.0
    eye_y: float = -62.0
    eye_z: float = 17.0
    eye_radius: float = 12.0
    lid_thickness: float = 1.6
    ear_y: float = 0.0
    ear_z: float = 0.0
    ear_tilt_deg: float = 25.0
    ear_length: float = 60.0
    nose_length: float = 50.0
    nose_projection: float = 22.0
    scalp_mm: float = 6.0
    skull_mm: float = 7.0
    eyes: str = "open"
    nasion_height_mm: float = 12.0
    glabella_mm: float = 4.5
    right_ear_offset: tuple = (0.0, 0.0)   # (dy, dz) mm of the right ear vs the mirrored left one
    nasal_bridge_mm: float = 0.0           # + a higher (more anterior) nasal bridge and dorsum
    canthal_recess: float = 0.0            # 1: the hollow between nasal side wall and medial canthus that
    #                                        leaves the commissure visible from the front (classic: 0, the
    #                                        midface covers it by ~15 mm)
    left: Side = Side()
    right: Side = Side()

    def as_dict(self) -> dict:
        return asdict(self)


def _ear_offset(seed: int, asymmetry_mm: float) -> tuple:
    """Right-ear displacement (dy, dz), 0.5-1 x ``asymmetry_mm`` in a seeded direction (own stream, so
    the other draws do not change)."""
    if asymmetry_mm <= 0:
        return (0.0, 0.0)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7331]))
    ang, mag = rng.uniform(0.0, 2.0 * np.pi), asymmetry_mm * rng.uniform(0.5, 1.0)
    return (float(mag * np.cos(ang)), float(mag * np.sin(ang)))


def sample_anatomy(seed: int, eyes: str = "open", asymmetry_mm: float = 0.0) -> Anatomy:
    """Anatomical variation within adult ranges, drawn from ``numpy.random.default_rng(seed)``.
    ``asymmetry_mm`` > 0 displaces the right ear by up to that much (natural left-right asymmetry)."""
    if seed == 0:
        return Anatomy(eyes=eyes, right_ear_offset=_ear_offset(seed, asymmetry_mm))
    rng = np.random.default_rng(seed)
    s = float(rng.uniform(0.95, 1.05))
    breadth = float(rng.uniform(67.5, 77.5))
    return Anatomy(
        scale=s,
        cranium_center=(0.0, 6.0 + float(rng.uniform(-3, 3)), 38.0 + float(rng.uniform(-3, 3))),
        cranium_radii=(breadth, 95.0 * s, 90.0 * s),
        intercanthal_mm=float(rng.uniform(29.0, 37.0)),
        eye_y=-62.0 * s + float(rng.uniform(-2, 2)),
        eye_z=17.0 + float(rng.uniform(-2.5, 2.5)),
        eye_radius=float(rng.uniform(11.5, 12.5)),
        ear_y=float(rng.uniform(-3, 3)),
        ear_z=float(rng.uniform(-3, 3)),
        ear_tilt_deg=float(rng.uniform(18, 32)),
        ear_length=float(rng.uniform(55, 66)),
        nose_length=float(rng.uniform(45, 55)),
        nose_projection=float(rng.uniform(18, 25)),
        scalp_mm=float(rng.uniform(5.0, 7.0)),
        skull_mm=float(rng.uniform(6.0, 8.0)),
        eyes=eyes,
        # drawn last, so the earlier draws (eyes, ears) are those of older phantom versions
        nasion_height_mm=float(rng.uniform(10.0, 14.0)),
        glabella_mm=float(rng.uniform(3.5, 5.5)),
        right_ear_offset=_ear_offset(seed, asymmetry_mm),
    )


def sample_varied_anatomy(seed: int, eyes: str = "open", asymmetry: bool = True) -> Anatomy:
    """The landmark bench's population: ``sample_anatomy(seed)`` plus, from an own seeded stream, every
    eye and ear parameter of :class:`Side` drawn per side (a per-person value and, with ``asymmetry``,
    an independent per-side part: a few mm of position and shape difference between the two eyes and
    the two ears), a hooded lid in ~20 % of people, an epicanthic fold in ~10 %, peri-orbital swelling
    in ~15 % (one side or both), deep-set to prominent eyes, and the nasal bridge height."""
    from dataclasses import replace

    base = sample_anatomy(seed, eyes)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 90210]))
    u = rng.uniform
    j = (lambda lo, hi: u(lo, hi)) if asymmetry else (lambda lo, hi: 0.0)
    person = dict(depth=u(-3.0, 3.0), open=u(0.75, 1.25), rise=u(-1.0, 4.5), fold=u(0.0, 1.2) * (u() > 0.3),
                  fold_h=u(5.0, 10.0), hood=u(0.6, 2.5) if u() < 0.2 else 0.0,
                  epi=u(1.0, 2.5) if u() < 0.1 else 0.0, swell=u(0.8, 3.0) if u() < 0.15 else 0.0,
                  swell_sides=int(rng.integers(0, 3)), ear_len=base.ear_length, tilt=base.ear_tilt_deg,
                  tm=u(1.04, 1.2), tl=u(1.12, 1.32))
    sides = {}
    for k, name in enumerate(("left", "right")):
        swell = person["swell"] * (1.0 if person["swell_sides"] in (k, 2) else 0.0)
        sides[name] = Side(
            eye_d=(j(-1.2, 1.2), person["depth"] + j(-1.0, 1.0), j(-1.5, 1.5)),
            theta_m=float(np.clip(person["tm"] + j(-0.04, 0.04), 1.0, 1.24)),
            theta_l=float(np.clip(person["tl"] + j(-0.05, 0.05), 1.08, 1.36)),
            open_scale=person["open"] * (1.0 + j(-0.12, 0.12)),
            lateral_rise_mm=person["rise"] + j(-0.8, 0.8),
            fold_depth_mm=person["fold"] * (1.0 + j(-0.3, 0.3)),
            fold_height_mm=person["fold_h"] + j(-1.0, 1.0),
            hood_mm=person["hood"] * (1.0 + j(-0.3, 0.3)),
            epicanthus_mm=person["epi"] * (1.0 + j(-0.3, 0.3)),
            swelling_mm=swell,
            ear_dy=j(-2.0, 2.0), ear_dz=j(-2.0, 2.0),
            ear_length=person["ear_len"] + j(-2.5, 2.5),
            ear_tilt_deg=person["tilt"] + j(-5.0, 5.0),
            tragus_scale=tuple(float(v) for v in u(0.8, 1.2, 3)),
            tragus_d=(j(-0.8, 0.8), j(-1.0, 1.0), j(-1.2, 1.2)),
            canal_d=(u(-4.0, 4.0), u(-4.0, 4.0)),
        )
    return replace(base, nasal_bridge_mm=float(u(-3.0, 4.0)), left=sides["left"], right=sides["right"],
                   canthal_recess=float(u(0.85, 1.15)))


EYE_OPENING = {"open": (6.0, 4.0), "partial": (2.6, 1.8), "closed": (1.6, 1.6)}


class SideGeom:
    """One side's eye and ear geometry (left-side coordinates x = |x|), derived from :class:`Side`."""

    def __init__(self, model: "HeadModel", sd: Side, ear_offset=(0.0, 0.0)):
        a = model.a
        self.sd = sd
        self.R_eye = a.eye_radius
        self.R_lid = a.eye_radius + a.lid_thickness + sd.swelling_mm
        self.theta_m, self.theta_l = float(sd.theta_m), float(sd.theta_l)
        ex0 = a.intercanthal_mm / 2.0 + (a.eye_radius + a.lid_thickness) * np.sin(1.12) * 0.93
        d = np.asarray(sd.eye_d, float)
        self.eye_c = (ex0 + d[0], a.eye_y + d[1], a.eye_z + d[2])
        hu, hl = EYE_OPENING.get(a.eyes, EYE_OPENING["open"])
        k = float(sd.open_scale) * max(0.35, 1.0 - 0.2 * float(sd.swelling_mm))
        if a.eyes == "closed":
            k = 1.0
        self.hu, self.hl = hu * k, hl * k
        # ear
        self.ear_y = a.ear_y + float(ear_offset[0]) + sd.ear_dy
        self.ear_z = a.ear_z + float(ear_offset[1]) + sd.ear_dz
        self.ear_x = model._side_x(self.ear_y, self.ear_z)
        self.ear_length = float(sd.ear_length if sd.ear_length is not None else a.ear_length)
        self.ear_tilt_deg = float(sd.ear_tilt_deg if sd.ear_tilt_deg is not None else a.ear_tilt_deg)
        self.tragus_radii = tuple(float(r) * float(f) for r, f in zip(HeadModel.TRAGUS_RADII, sd.tragus_scale))
        t = np.asarray(sd.tragus_d, float)
        self.tragus_c = np.array([self.ear_x + 1.0 + t[0], self.ear_y - 5.5 + t[1], self.ear_z + 0.5 + t[2]])
        cd = np.asarray(sd.canal_d, float)
        self.canal = ((self.ear_x + 8.0, self.ear_y + 1.0, self.ear_z),
                      (self.ear_x - 24.0, self.ear_y - 3.0 + cd[0], self.ear_z + 1.0 + cd[1]))


class HeadModel:
    """Distance fields of one head. Every field maps float32 arrays (x, y, z) to a float32 array."""

    def __init__(self, a: Anatomy, haematoma=None, vessels: bool = True):
        self.a = a
        self.haematoma = haematoma
        self.vessels_on = vessels
        ic = a.intercanthal_mm
        self.R_eye = a.eye_radius
        self.R_lid = a.eye_radius + a.lid_thickness
        # medial canthus at azimuth theta_m (rad, medial of forward) on the lid sphere
        self.theta_m = 1.12
        self.theta_l = 1.22
        self.eye_x = ic / 2.0 + self.R_lid * np.sin(self.theta_m) * 0.93
        self.eye_c = (self.eye_x, a.eye_y, a.eye_z)
        self.cr_c = a.cranium_center
        self.cr_r = a.cranium_radii
        # soft-tissue nasion and glabella (midline profile), placed on the face without them
        ez = a.eye_z
        self.nasion_z = ez + a.nasion_height_mm
        self.glabella_z = self.nasion_z + 14.0 * a.scale
        self._yn0 = self._front_y(self.nasion_z)
        self._yg0 = self._front_y(self.glabella_z)
        self.ear_x = self._side_x(a.ear_y, a.ear_z)
        # right ear: the left ear's features evaluated at coordinates shifted by this (|x|, y, z) offset
        dy, dz = (float(v) for v in a.right_ear_offset)
        self.right_ear_shift = (0.0, 0.0, 0.0) if dy == dz == 0.0 else (
            self._side_x(a.ear_y + dy, a.ear_z + dz) - self.ear_x, dy, dz)
        # per-side eye and ear geometry (left: x >= 0, right: x < 0, both in |x| coordinates)
        self.geo = {"left": SideGeom(self, a.left), "right": SideGeom(self, a.right, a.right_ear_offset)}
        self.symmetric = a.left == a.right and dy == dz == 0.0

    # ----------------------------------------------------------------- skin
    def _front_y(self, z0) -> float:
        """y of the midline skin of the face without nasion and glabella at height ``z0`` (bisection)."""
        lo, hi = -160.0, -40.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            v = float(self._base_face(*(np.array([t], dtype=np.float32) for t in (0.0, mid, z0)))[0])
            lo, hi = (lo, mid) if v < 0 else (mid, hi)
        return 0.5 * (lo + hi)

    NASION_DEPTH_MM = 1.5   # groove cut into the face at the nasion (the glabella adds the rest)

    def _forehead(self, g, x, y, z):
        """Glabella (a midline brow prominence, smooth union) above the nasion groove (smooth
        subtraction): a soft-tissue nasion ``nasion_height_mm`` above the medial canthi, the glabella
        ``glabella_mm`` in front of it (Farkas, Anthropometry of the Head and Face, 1994: the nasion
        lies near the supratarsal fold, ~1 cm above the endocanthion level)."""
        a = self.a
        gy = self._yg0 - (a.glabella_mm - self.NASION_DEPTH_MM - 0.2)
        g = S.smin(g, S.ellipsoid(x, y, z, (0.0, gy + 9.0, self.glabella_z), (17.0, 9.0, 10.0)), 5.0)
        ny = self._yn0 + self.NASION_DEPTH_MM
        return S.smax(g, -S.ellipsoid(x, y, z, (0.0, ny - 9.0, self.nasion_z), (13.0, 9.0, 6.0)), 3.0)

    def _base(self, x, y, z):
        """Cranium, face (with nasion and glabella), jaw and neck without eyes, nose, mouth and ears."""
        f = self._base_face(x, y, z)
        zn, zg = self.nasion_z, self.glabella_z
        m = (np.abs(x) < F32(40)) & (y < F32(-50)) & (z > F32(zn - 25)) & (z < F32(zg + 30))
        return self._gate(f, m, lambda g, i: self._forehead(g, x[i], y[i], z[i]))

    def _base_face(self, x, y, z):
        """Cranium, face, jaw and neck without nasion/glabella, eyes, nose, mouth and ears."""
        a = self.a
        s = a.scale
        ax = np.abs(x)
        crx = self.cr_r[0]
        f = S.ellipsoid(x, y, z, self.cr_c, self.cr_r)
        # midface and cheeks
        f = S.smin(f, S.ellipsoid(x, y, z, (0, -30 * s, -8), (crx * 0.78, 60 * s, 48 * s)), 14)
        # lower face / mandible body
        f = S.smin(f, S.ellipsoid(x, y, z, (0, -40 * s, -46 * s), (crx * 0.62, 48 * s, 30 * s)), 12)
        # neck
        f = S.smin(f, self._neck(x, y, z), 18)
        ex, ey, ez = self.eye_c

        def local_features(g, i):
            X, AX, Y, Z = x[i], ax[i], y[i], z[i]
            g = S.smin(g, S.ellipsoid(AX, Y, Z, (crx * 0.56, -16 * s, -48 * s), (7, 20, 12)), 14)   # jaw angle
            g = S.smin(g, S.ellipsoid(X, Y, Z, (0, -70 * s, -71 * s), (16, 11, 11)), 12)             # chin
            g = S.smin(g, S.ellipsoid(AX, Y, Z, (ex - 2, ey - 16, ez + 15), (22, 8, 7.5)), 13)       # brow
            return S.smin(g, S.ellipsoid(AX, Y, Z, (ex + 11, ey + 6, ez - 19), (16, 13, 12)), 16)  # cheek

        m = (y < F32(15)) & (z < F32(ez + 35)) & (z > F32(-100))
        return self._gate(f, m, local_features)

    def _neck(self, x, y, z):
        rx, ry = self.cr_r[0] * 0.64, 48.0
        px, py = x / F32(rx), (y - F32(20)) / F32(ry)
        k0 = np.sqrt(px * px + py * py)
        k1 = np.sqrt((px / F32(rx)) ** 2 + (py / F32(ry)) ** 2)
        d2 = k0 * (k0 - 1.0) / np.maximum(k1, F32(1e-6))
        return np.maximum(d2, z + F32(25))

    def _side_x(self, y0, z0) -> float:
        """x of the base skin surface at (y0, z0) on the left side (bisection)."""
        lo, hi = 20.0, 120.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            v = float(self._base(*(np.array([t], dtype=np.float32) for t in (mid, y0, z0)))[0])
            lo, hi = (mid, hi) if v < 0 else (lo, mid)
        return 0.5 * (lo + hi)

    def _eye_angles(self, ax, y, z, geo: SideGeom | None = None):
        """Eye-local spherical coordinates: r, azimuth (+ lateral), elevation (rad)."""
        ex, ey, ez = self.eye_c if geo is None else geo.eye_c
        dx, dy, dz = ax - F32(ex), y - F32(ey), z - F32(ez)
        r = np.sqrt(dx * dx + dy * dy + dz * dz)
        az = np.arctan2(dx, -dy)
        el = np.arctan2(dz, np.sqrt(dx * dx + dy * dy))
        return r, az, el

    def fissure_margins(self, geo: SideGeom, s):
        """Lid margins of the palpebral fissure: (centre, upper, lower) elevation arcs (mm on the lid
        sphere) at the normalised position ``s`` along it (-1 medial commissure, +1 lateral). Both margins
        meet the centre line at ``s`` = +-1: the commissures."""
        s = np.clip(s, -1.0, 1.0)
        base = np.maximum(1.0 - s * s, 0.0)
        centre = F32(0.5 * geo.sd.lateral_rise_mm) * (s + F32(1.0)) + F32(0.8) * base
        upper = centre + F32(geo.hu) * np.power(base, 0.7)
        lower = centre - F32(geo.hl) * np.power(base, 1.0)
        return centre, upper, lower

    def _fissure(self, ax, y, z, geo: SideGeom | None = None):
        """Distance-like field of the palpebral fissure cut (negative inside the opening)."""
        geo = self.geo["left"] if geo is None else geo
        r, az, el = self._eye_angles(ax, y, z, geo)
        R = F32(geo.R_lid)
        u = az * R       # arc length, + lateral
        v = el * R
        um, ul = F32(-geo.theta_m * geo.R_lid), F32(geo.theta_l * geo.R_lid)
        s = np.clip((F32(2.0) * u - (um + ul)) / (ul - um), -1.0, 1.0)
        centre, upper, lower = self.fissure_margins(geo, s)
        d = np.maximum(v - upper, lower - v)
        d = np.maximum(d, (np.abs(F32(2.0) * u - (um + ul)) - (ul - um)) * F32(0.5))
        # closed lids meet in a shallow crease (a CT-resolvable groove), open ones show the globe
        floor = geo.R_lid - 0.7 if self.a.eyes == "closed" else geo.R_eye - 0.4
        radial = np.maximum(F32(floor) - r, r - F32(geo.R_lid + 3.0))
        return np.maximum(d, radial)

    def _lid_extras(self, g, ax, y, z, geo: SideGeom):
        """Upper-lid crease, hooded fold and epicanthic web of one side (``Side``)."""
        sd = geo.sd
        if sd.fold_depth_mm <= 0 and sd.hood_mm <= 0 and sd.epicanthus_mm <= 0:
            return g
        r, az, el = self._eye_angles(ax, y, z, geo)
        R = F32(geo.R_lid)
        u, v = az * R, el * R
        um, ul = F32(-geo.theta_m * geo.R_lid), F32(geo.theta_l * geo.R_lid)
        s_raw = (F32(2.0) * u - (um + ul)) / (ul - um)
        s = np.clip(s_raw, -1.0, 1.0)
        centre, upper, lower = self.fissure_margins(geo, s)
        base = np.maximum(1.0 - s * s, 0.0)
        if sd.fold_depth_mm > 0:
            # supratarsal crease: a groove fold_height above the upper margin, fading at both ends
            vf = upper + F32(sd.fold_height_mm) * np.sqrt(base)
            fade = S.smoothstep(0.0, 0.45, base)
            crease = np.maximum(np.abs(v - vf) - F32(0.7), np.maximum(
                F32(geo.R_lid - sd.fold_depth_mm) + (F32(1.0) - fade) * F32(3.0) - r, r - F32(geo.R_lid + 4.0)))
            crease = np.maximum(crease, np.abs(s_raw) - F32(0.95))
            g = S.smax(g, -crease, 0.5)
        if sd.hood_mm > 0:
            # the skin fold above the crease hangs over the upper lid margin by hood_mm (a flap in front
            # of the lid, a gap of ~0.7 mm behind it), over the central and lateral part of the fissure
            vf = upper + F32(max(sd.fold_height_mm, 4.0)) * np.sqrt(base)
            lo = upper - F32(sd.hood_mm) * S.smoothstep(0.1, 0.6, base * (s + F32(1.2)))
            flap = np.maximum(np.maximum(lo - v, v - vf), np.abs(r - F32(geo.R_lid + 1.6)) - F32(0.7))
            flap = np.maximum(flap, np.abs(s_raw) - F32(0.9))
            g = S.smin(g, flap, 0.6)
        if sd.epicanthus_mm > 0:
            # a skin web in front of the medial end of the fissure, epicanthus_mm along it from the
            # commissure, from above the upper margin to below the lower one
            e = F32(2.0 * sd.epicanthus_mm) / (ul - um)
            web = np.maximum(np.maximum(s_raw - (F32(-1.0) + e), F32(-1.15) - s_raw),
                             np.maximum(np.maximum(v - upper - F32(2.5), lower - F32(2.5) - v),
                                        np.abs(r - F32(geo.R_lid + 1.2)) - F32(0.6)))
            g = S.smin(g, web, 0.8)
        return g

    @staticmethod
    def _gate(f, mask, fn):
        """Apply ``fn(f_sub, idx)`` only where ``mask`` (features that do not reach elsewhere)."""
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            return f
        f = f.copy()
        f[idx] = fn(f[idx], idx)
        return f

    def skin(self, x, y, z):
        """Outer skin surface (the -400 HU isosurface of the CT)."""
        a = self.a
        s = a.scale
        ax = np.abs(x)
        f = self._base(x, y, z)
        for side, geo in self.geo.items():
            ex, ey, ez = geo.eye_c

            def eyes(g, i, geo=geo, ex=ex, ey=ey, ez=ez):
                X, Y, Z = ax[i], y[i], z[i]
                g = S.smax(g, -S.ellipsoid(X, Y, Z, (ex, ey - 9, ez), (15, 11, 11)), 8)
                if a.canthal_recess > 0:
                    k = float(a.canthal_recess)
                    g = S.smax(g, -S.ellipsoid(X, Y, Z, (ex - 9.0, ey - 16.0, ez), (11.0 * k, 14.0 * k, 8.0 * k)), 4.0)
                g = S.smin(g, S.sphere(X, Y, Z, geo.eye_c, geo.R_lid), 6.0)
                g = S.smax(g, -self._fissure(X, Y, Z, geo), 1.6 if a.eyes == "closed" else 0.9)
                g = self._lid_extras(g, X, Y, Z, geo)
                return S.smin(g, S.sphere(X, Y, Z, geo.eye_c, geo.R_eye), 0.8)

            half = (x >= 0) if side == "left" else (x < 0)
            m = half & (np.abs(ax - F32(ex)) < 30) & (np.abs(y - F32(ey - 8)) < 28) & (np.abs(z - F32(ez)) < 28)
            f = self._gate(f, m, eyes)
        nb = self._nose_box()
        m = (ax < nb[0]) & (y < F32(nb[1])) & (z > F32(nb[2])) & (z < F32(nb[3]))
        f = self._gate(f, m, lambda g, i: S.smin(g, self._nose(x[i], y[i], z[i]), 4.0))

        def mouth(g, i):
            X, Y, Z = x[i], y[i], z[i]
            lips = S.smin(S.ellipsoid(X, Y, Z, (0, -81 * s, -43 * s), (20, 6.5, 4.2)),
                          S.ellipsoid(X, Y, Z, (0, -79.5 * s, -51.5 * s), (18, 6.5, 4.5)), 2.0)
            g = S.smin(g, lips, 5.0)
            return S.smax(g, -S.ellipsoid(X, Y, Z, (0, -87 * s, -47.3 * s), (18, 10, 0.7)), 0.8)

        m = (ax < 40) & (y < F32(-60)) & (z > F32(-70)) & (z < F32(-25))
        f = self._gate(f, m, mouth)
        for side, geo in self.geo.items():
            xs = geo.ear_x
            half = (x >= 0) if side == "left" else (x < 0)
            m = half & (ax > xs - 32) & (np.abs(y - F32(geo.ear_y + 12)) < 42) & (np.abs(z - F32(geo.ear_z + 5)) < 46)
            f = self._gate(f, m, lambda g, i, geo=geo: self._ears(g, ax[i], y[i], z[i], geo))
        return f

    def _sided(self, x, fn):
        """``fn(geo)`` evaluated with the left geometry where x >= 0 and the right one where x < 0."""
        if self.symmetric:
            return fn(self.geo["left"])
        return np.where(x >= 0, fn(self.geo["left"]), fn(self.geo["right"])).astype(np.float32, copy=False)

    def ear_coords(self, x, y, z):
        """Coordinates in which both ears are the left ear's features: (|x|, y, z), shifted on the right
        side by ``right_ear_shift`` (an asymmetric head)."""
        ax = np.abs(x)
        if self.right_ear_shift == (0.0, 0.0, 0.0):
            return ax, y, z
        r = x < 0
        dx, dy, dz = (F32(v) for v in self.right_ear_shift)
        return ax - r * dx, y - r * dy, z - r * dz

    def _nose_geom(self):
        a = self.a
        ex, ey, ez = self.eye_c
        top = np.array([0.0, ey - 22.0 - a.nasal_bridge_mm, ez + 7.0])
        tip = np.array([0.0, top[1] - a.nose_projection, top[2] - a.nose_length + 6.0])
        return top, tip

    def _nose_box(self):
        top, tip = self._nose_geom()
        return (30.0, float(top[1] + 40.0), float(tip[2] - 20.0), float(top[2] + 15.0))

    def _nose(self, x, y, z):
        top, tip = self._nose_geom()
        ax = np.abs(x)
        n = S.capsule(x, y, z, top, tip, 3.5, 6.0)
        side = S.ellipsoid(x, y, z, (0, tip[1] + 15, tip[2] + 15), (11, 14, 19))
        n = S.smin(n, side, 6.0)
        n = S.smin(n, S.sphere(x, y, z, tip + np.array([0, 2.0, -1.0]), 6.5), 3.0)
        ala = S.ellipsoid(ax, y, z, (9.5, tip[1] + 12, tip[2] - 3.5), (5.0, 8.0, 4.8))
        n = S.smin(n, ala, 5.0)
        nostril = S.ellipsoid(ax, y, z, (5.5, tip[1] + 8, tip[2] - 9.0), (2.8, 5.5, 3.0))
        n = S.smax(n, -nostril, 1.0)
        return n

    def _ear_frame(self, geo: SideGeom | None = None):
        geo = self.geo["left"] if geo is None else geo
        xs, y0, z0 = geo.ear_x, geo.ear_y, geo.ear_z
        L = geo.ear_length / 60.0
        al = np.radians(geo.ear_tilt_deg)
        e1 = np.array([np.cos(al), -np.sin(al), 0.0])      # plate normal (lateral)
        e2 = np.array([np.sin(al), np.cos(al), 0.0])       # along the ear, posterior
        e3 = np.array([0.0, 0.0, 1.0])
        rot = np.stack([e2, e3, e1], axis=1)               # local (u: posterior, v: up, w: out)
        ru, rv = 15.0 * L, 30.0 * L
        front = np.array([xs - 3.0, y0 + 1.0, z0 + 6.0 * L])  # anterior edge of the auricle (in the scalp)
        c = front + ru * e2 + 3.5 * e1
        return c, rot, ru, rv, L

    def _ears(self, g, ax, y, z, geo: SideGeom | None = None):
        geo = self.geo["left"] if geo is None else geo
        c, rot, ru, rv, L = self._ear_frame(geo)
        u, v, w = S.local(ax, y, z, c, rot)
        plate = S.ellipsoid(u, v, w, (0, 0, 0), (ru, rv, 3.2))
        lob = S.ellipsoid(u, v, w, (-3 * L, -23 * L, -0.5), (9 * L, 8 * L, 3.8))
        plate = S.smin(plate, lob, 3.0)
        g = S.smin(g, plate, 2.5)
        # helix rim and antihelix ridge: tubes along ellipses in the plate
        g = S.smin(g, self._rim(u, v, w, 0.0, 0.0, ru - 2.0, rv - 2.0, 2.2, 2.8, (-1.5, 2.5)), 0.8)
        g = S.smin(g, self._rim(u, v, w, 1.5 * L, 2.0 * L, 8.0 * L, 17.0 * L, 2.2, 2.0, (-1.3, 2.0)), 1.0)
        # concha bowl
        concha = S.ellipsoid(u, v, w, (-6.5 * L, -5 * L, 3.5), (7.5 * L, 9.0 * L, 5.5))
        g = S.smax(g, -concha, 1.5)
        # antitragus and tragus
        g = S.smin(g, S.ellipsoid(u, v, w, (-5 * L, -15 * L, 2.0), (4.0, 3.5, 3.0)), 1.5)
        g = S.smin(g, self._tragus(ax, y, z, geo), 2.2)
        canal = S.capsule(ax, y, z, geo.canal[0], geo.canal[1], 3.3, 2.8)
        return S.smax(g, -canal, 1.0)

    TRAGUS_RADII = (5.0, 4.5, 7.0)

    def tragus_center(self, geo: SideGeom | None = None) -> np.ndarray:
        return (self.geo["left"] if geo is None else geo).tragus_c.copy()

    def _tragus(self, ax, y, z, geo: SideGeom | None = None):
        geo = self.geo["left"] if geo is None else geo
        return S.ellipsoid(ax, y, z, geo.tragus_c, geo.tragus_radii)

    @staticmethod
    def _rim(u, v, w, cu, cv, ru, rv, w0, rad, arc):
        pu, pv = (u - F32(cu)) / F32(ru), (v - F32(cv)) / F32(rv)
        rho = np.sqrt(pu * pu + pv * pv)
        grad = np.sqrt((pu / F32(ru)) ** 2 + (pv / F32(rv)) ** 2) / np.maximum(rho, F32(1e-6))
        d_in = (rho - 1.0) / np.maximum(grad, F32(1e-6))
        phi = np.arctan2(pv, pu)
        taper = S.smoothstep(arc[0] - 0.1, arc[0] + 0.5, phi) * (1.0 - S.smoothstep(arc[1] - 0.5, arc[1] + 0.1, phi))
        return np.sqrt(d_in * d_in + (w - F32(w0)) ** 2) - F32(rad) * taper + F32(1.0) * (1.0 - taper)

    # ----------------------------------------------------------------- bone and brain
    def z_base(self, y):
        """Height of the cranial floor (anterior, middle, posterior fossa) as a function of y."""
        a = self.a
        return (F32(a.eye_z + 12) - F32(30) * S.smoothstep(-45, -25, y) - F32(18) * S.smoothstep(0, 18, y))

    def vault(self, x, y, z):
        """Outer surface of the cranial vault and skull base block."""
        a = self.a
        r = tuple(ri - a.scalp_mm for ri in self.cr_r)
        f = S.ellipsoid(x, y, z, self.cr_c, r)
        f = S.smax(f, (self.z_base(y) - F32(12)) - z, 3.0)
        # foramen magnum
        fm = S.capsule(x, y, z, (0, 22, -60), (0, 22, -5), 15.0)
        f = S.smax(f, -fm, 2.0)
        c, r = self._glabella_bone()
        m = (np.abs(x) < F32(r[0] + 15)) & (np.abs(y - F32(c[1])) < F32(r[1] + 15)) & (np.abs(z - F32(c[2])) < F32(r[2] + 15))
        return self._gate(f, m, lambda g, i: S.smin(g, S.ellipsoid(x[i], y[i], z[i], c, r), 4.0))

    def _glabella_bone(self):
        """Bony glabella (centre, radii): its front ~6 mm behind the skin glabella (soft tissue at the
        glabella ~5-6 mm), merged into the frontal bone."""
        a = self.a
        front = self._yg0 - (a.glabella_mm - self.NASION_DEPTH_MM - 0.2) + 6.0
        return (0.0, front + 6.0, self.glabella_z), (14.0, 6.0, 8.0)

    def intracranial(self, x, y, z):
        a = self.a
        r = tuple(ri - a.scalp_mm - a.skull_mm for ri in self.cr_r)
        f = S.ellipsoid(x, y, z, self.cr_c, r)
        return S.smax(f, self.z_base(y) - z, 4.0)

    def brain(self, x, y, z):
        """Brain surface 2.5 mm inside the inner table, folded into gyri: a smooth pattern of sulci
        ~2-4 mm deep (a sum of products of sines, period ~20-30 mm), scaled to stay a distance bound."""
        f = self.intracranial(x, y, z) + F32(2.5)
        w1, w2, w3 = F32(2 * np.pi / 23.0), F32(2 * np.pi / 29.0), F32(2 * np.pi / 19.0)
        g = (np.sin(w1 * x + F32(0.7)) * np.sin(w2 * y) * np.sin(w3 * z + F32(1.3))
             + F32(0.6) * np.sin(w2 * x + w3 * z) * np.sin(w1 * y + F32(0.4)))
        sulci = F32(1.0) - np.abs(g) / F32(1.6)           # sharp troughs where g crosses zero
        amp = F32(2.2)
        return (f + amp * (sulci - F32(0.2))) / F32(1.0 + 2.2 * 0.35)

    def face_bone(self, x, y, z):
        """Facial skeleton: a bone layer 4-6 mm under the facial skin, with orbits and the nasal aperture."""
        s = self.a.scale
        ax = np.abs(x)
        ex, ey, ez = self.eye_c
        region = S.ellipsoid(x, y, z, (0, -64 * s, -8), (self.cr_r[0] * 0.82, 32 * s, 44 * s))
        f = S.smax(self._base(x, y, z) + F32(5.0), region, 4.0)
        orbit = self._sided(x, lambda g: S.ellipsoid(ax, y, z, (g.eye_c[0], g.eye_c[1] + 6, g.eye_c[2]), (17, 22, 16)))
        f = S.smax(f, -orbit, 2.0)
        aperture = S.ellipsoid(x, y, z, (0, ey - 18, ez - 32), (11, 16, 15))
        f = S.smax(f, -aperture, 2.0)
        # mandible: a U-shaped bar under the lower face
        mand = S.smax(self._base(x, y, z) + F32(6.0),
                      S.ellipsoid(x, y, z, (0, -40 * s, -60 * s), (self.cr_r[0] * 0.72, 48 * s, 16)), 3.0)
        mand = S.smax(mand, -S.ellipsoid(x, y, z, (0, -28 * s, -56 * s), (self.cr_r[0] * 0.55, 44 * s, 30)), 2.0)
        f = S.smin(f, mand, 2.0)
        return f

    def temporal_bone(self, x, y, z):
        ax = np.abs(x)
        return self._sided(x, lambda g: S.ellipsoid(ax, y, z, (g.ear_x - 28, g.ear_y + 4, g.ear_z - 4), (20, 18, 11)))

    def sinuses(self, x, y, z):
        s = self.a.scale
        ax = np.abs(x)
        ex, ey, ez = self.eye_c
        maxi = S.ellipsoid(ax, y, z, (ex - 9, ey + 2, ez - 30), (13, 17, 15))
        nasal = S.ellipsoid(x, y, z, (0, ey + 2, ez - 25), (9, 28, 18))
        ethm = S.ellipsoid(x, y, z, (0, ey + 8, ez + 2), (9, 16, 9))
        f = S.smin(S.smin(maxi, nasal, 3.0), ethm, 2.0)
        return S.smax(f, self._base(x, y, z) + F32(4.5), 1.0)     # never closer than 4.5 mm to the skin

    def frontal_sinus(self, x, y, z):
        """Frontal sinus behind the glabella, kept inside the frontal bone: >= 2 mm inside its outer
        surface and >= 2.5 mm outside the cranial cavity (painted within the diploe)."""
        c, r = self._glabella_bone()
        f = S.ellipsoid(x, y, z, (0.0, c[1] + 4.0, c[2] + 2.0), (11.0, 5.0, 8.0))
        f = S.smax(f, self.vault(x, y, z) + F32(2.0), 1.0)
        return S.smax(f, F32(2.5) - self.intracranial(x, y, z), 1.0)

    def teeth(self, x, y, z):
        """Upper and lower dental arches (parabolic tubes behind the lips)."""
        s = self.a.scale
        ang = np.radians(np.linspace(-80, 80, 9))
        out = None
        for zc in (-43.5 * s, -50.5 * s):
            pts = np.stack([24.0 * s * np.sin(ang), -74.0 * s + 28.0 * s * (1 - np.cos(ang)),
                            np.full_like(ang, zc)], axis=1)
            d = S.polyline_tube(x, y, z, pts, 3.2)
            out = d if out is None else np.minimum(out, d)
        return out

    def spine(self, x, y, z):
        """Upper cervical spine (vertebral bodies and arches) below the foramen magnum."""
        body = S.capsule(x, y, z, (0.0, 6.0, -95.0), (0.0, 6.0, -32.0), 8.5)
        arch = S.capsule(x, y, z, (0.0, 28.0, -95.0), (0.0, 28.0, -30.0), 10.5)
        return S.smin(body, arch, 4.0)

    def spinal_canal(self, x, y, z):
        return S.capsule(x, y, z, (0.0, 22.0, -100.0), (0.0, 22.0, -20.0), 6.5)

    def airway(self, x, y, z):
        """Pharynx: air from the back of the nasal cavity down the neck."""
        return S.polyline_tube(x, y, z, [(0.0, -40.0, -18.0), (0.0, -16.0, -34.0), (0.0, -12.0, -60.0),
                                         (0.0, -16.0, -100.0)], [5.0, 6.5, 6.0, 6.0])

    def orbit_fat(self, x, y, z):
        ax = np.abs(x)
        return self._sided(x, lambda g: S.ellipsoid(ax, y, z, (g.eye_c[0], g.eye_c[1] + 6, g.eye_c[2]), (15.5, 20, 14.5)))

    def eyeball(self, x, y, z):
        ax = np.abs(x)
        return self._sided(x, lambda g: S.sphere(ax, y, z, g.eye_c, g.R_eye))

    def lens(self, x, y, z):
        ax = np.abs(x)
        return self._sided(x, lambda g: S.ellipsoid(ax, y, z, (g.eye_c[0], g.eye_c[1] - g.R_eye + 3.2, g.eye_c[2]),
                                                    (4.5, 2.0, 4.5)))

    # ventricles: lateral ventricles, third ventricle and the two interventricular foramina (Monro)
    def monro(self) -> np.ndarray:
        """Left foramen of Monro (head coordinates)."""
        return np.array([4.0, -14.0 + self.cr_c[1] - 6.0, 41.0 + self.cr_c[2] - 38.0])

    def ventricles(self, x, y, z):
        ax = np.abs(x)
        m = self.monro()
        oy, oz = m[1] + 14.0, m[2] - 41.0
        fh = S.rotated_ellipsoid(ax, y, z, (11, -28 + oy, 50 + oz), (5.5, 15, 8.0), S.rot_x(-20))
        body = S.ellipsoid(ax, y, z, (13, 8 + oy, 56 + oz), (6.0, 26, 6.5))
        atr = S.ellipsoid(ax, y, z, (21, 36 + oy, 44 + oz), (7, 11, 12))
        occ = S.capsule(ax, y, z, (22, 38 + oy, 42 + oz), (16, 58 + oy, 40 + oz), 4.0, 1.5)
        temp = S.polyline_tube(ax, y, z, [(22, 38 + oy, 38 + oz), (28, 25 + oy, 22 + oz), (28, 4 + oy, 14 + oz)],
                               [4.0, 3.2, 2.5])
        lat = S.smin(S.smin(S.smin(fh, body, 4.0), S.smin(atr, occ, 3.0), 4.0), temp, 3.0)
        third = S.ellipsoid(x, y, z, (0, -2 + oy, 31 + oz), (2.4, 17, 9))
        foramen = S.capsule(ax, y, z, (10.5, m[1], m[2] + 4.5), (0.0, m[1] + 1, m[2] - 4.0), 2.3)
        return np.minimum(np.minimum(lat, third), foramen)

    def vessels(self, x, y, z):
        """Contrast-filled vessels: middle cerebral arteries (Sylvian fissures), anterior cerebral
        arteries (midline), superior sagittal sinus."""
        ax = np.abs(x)
        cy, cz = self.cr_c[1], self.cr_c[2]
        mca = S.polyline_tube(ax, y, z, [(3, -16, 22), (16, -14, 24), (32, -10, 28), (46, -4, 34),
                                         (54, 6, 44)], [2.0, 1.8, 1.6, 1.4, 1.1])
        aca = S.polyline_tube(ax, y, z, [(2.0, -16, 22), (2.0, -34, 34), (2.0, -40, 52), (2.0, -30, 74),
                                         (2.0, -10, 86), (2.0, 20, 88)], [1.4, 1.3, 1.2, 1.1, 1.0, 0.9])
        r_in = tuple(ri - self.a.scalp_mm - self.a.skull_mm - 4.0 for ri in self.cr_r)
        angs = np.radians(np.linspace(-20, 200, 12))
        sss_pts = [(0.0, cy - r_in[1] * np.cos(t), cz + r_in[2] * np.sin(t)) for t in angs]
        sss = S.polyline_tube(x, y, z, sss_pts, 3.5)
        return np.minimum(np.minimum(mca, aca), sss)

    def haematoma_field(self, x, y, z):
        c, r = self.haematoma
        return S.smax(S.sphere(x, y, z, c, r), self.brain(x, y, z), 1.0)
