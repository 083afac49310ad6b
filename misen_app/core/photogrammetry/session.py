"""The camera session edited by the camera panel (no Qt): calibration, picks, triangulation,
CT -> patient registration, movement monitoring and the overlays every pane shows.

Everything here carries identities: the triangulation and the registration remember the camera
session (calibration hash + camera ids) and the CT volume they came from; loading another calibration
clears the picks and results, and :meth:`CameraSession.register` refuses a triangulation made with another
calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from misen_app.core.photogrammetry.camera_model import CameraModel, check_same_session, session_identity
from misen_app.core.photogrammetry.movement import MovementMonitor, MovementState
from misen_app.core.photogrammetry.overlay import PaneOverlay, epipolar_overlays
from misen_app.core.photogrammetry.patient_registration import (CameraRegistration, register_ct_to_patient,
                                                                reproject)
from misen_app.core.photogrammetry.triangulation import TriangulationResult, triangulate

SHORT = {"right_tragus": "R tragus", "left_tragus": "L tragus", "right_medial_canthus": "R canthus",
         "left_medial_canthus": "L canthus"}


@dataclass
class CameraSession:
    cameras: list[CameraModel] = field(default_factory=list)
    sigma_px: float = 0.5
    picks: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)
    triangulation: TriangulationResult | None = None
    registration: CameraRegistration | None = None
    monitor: MovementMonitor | None = None
    entry_ct: np.ndarray | None = None
    landmarks_ct: dict[str, np.ndarray] = field(default_factory=dict)
    last_movement: MovementState | None = None
    calibration_source: str = ""
    #: the picks and pixel sigma the triangulation was made from (a pick moved since makes it stale)
    triangulated_from: tuple | None = field(default=None, repr=False)

    @property
    def identity(self) -> dict:
        return session_identity(self.cameras) if self.cameras else {}

    @property
    def calibrated(self) -> bool:
        return bool(self.cameras)

    def camera(self, cid: str) -> CameraModel | None:
        return next((c for c in self.cameras if c.id == cid), None)

    def set_calibration(self, cameras: Sequence[CameraModel], source: str = "") -> None:
        """A new calibration invalidates every pick and result made with the old one."""
        self.cameras = list(cameras)
        self.calibration_source = source
        self.picks.clear()
        self.triangulation = None
        self.registration = None
        self.monitor = None

    # ------------------------------------------------------------------ picks
    def set_pick(self, name: str, camera_id: str, uv) -> None:
        if self.camera(camera_id) is None and self.cameras:
            raise ValueError(f"camera {camera_id!r} is not in the calibration")
        self.picks.setdefault(name, {})[camera_id] = (float(uv[0]), float(uv[1]))

    def clear_pick(self, name: str, camera_id: str | None = None) -> None:
        if camera_id is None:
            self.picks.pop(name, None)
        else:
            self.picks.get(name, {}).pop(camera_id, None)

    def set_picks(self, picks: Mapping[str, Mapping[str, Sequence[float]]]) -> None:
        for name, views in picks.items():
            for cid, uv in views.items():
                self.set_pick(name, cid, uv)

    # ------------------------------------------------------------------ results
    def triangulate(self) -> TriangulationResult:
        if not self.cameras:
            raise ValueError("no calibration: load or make one first")
        self.triangulation = triangulate(self.cameras, self.picks, sigma_px=self.sigma_px)
        self.triangulated_from = self._picks_key()
        return self.triangulation

    def _picks_key(self) -> tuple:
        return (float(self.sigma_px), tuple(sorted((str(n), tuple(sorted((str(c), tuple(map(float, uv)))
                                                                        for c, uv in views.items())))
                                                   for n, views in self.picks.items())))

    @property
    def triangulation_current(self) -> bool:
        """True when the triangulation is of the picks (and pixel sigma) as they are now."""
        return self.triangulation is not None and self.triangulated_from == self._picks_key()

    def register(self, landmarks_ct: Mapping[str, Sequence[float]], ct_identity: dict,
                 ct_fle_mm: float = 0.0) -> CameraRegistration:
        if self.triangulation is None:
            raise ValueError("triangulate the landmarks first")
        if not self.triangulation_current:  # a corrected pick would otherwise be ignored
            raise ValueError("the picks or the pixel sigma changed since the triangulation: triangulate again")
        check_same_session(self.identity, self.triangulation.session, "the triangulation")
        tri = self.triangulation
        self.landmarks_ct = {k: np.asarray(v, float) for k, v in landmarks_ct.items()}
        self.registration = register_ct_to_patient(landmarks_ct, tri.positions(), tri.covariances(), self.identity,
                                                   ct_identity, ct_fle_mm)
        self.monitor = MovementMonitor({k: tri.points[k].position for k in self.registration.ids},
                                       session=self.identity)
        return self.registration

    def update_movement(self, time_s: float, picks: Mapping[str, Mapping[str, Sequence[float]]]) -> MovementState | None:
        """Re-triangulate ``picks`` (automatic detections) and feed the movement monitor."""
        if self.monitor is None:
            return None
        r = triangulate(self.cameras, picks, sigma_px=self.sigma_px)
        self.last_movement = self.monitor.update(time_s, r.positions(), r.covariances(), r.session)
        return self.last_movement

    @property
    def alarm(self) -> bool:
        return bool(self.monitor is not None and self.monitor.alarm)

    # ------------------------------------------------------------------ overlays
    def overlay_for(self, camera_id: str, selected: str | None = None) -> PaneOverlay:
        """Picks in this camera; epipolar curves (from the other cameras' picks) of the landmark being
        picked when this camera has no pick of it yet; reprojected CT landmarks and planned entry after
        registration; the alarm."""
        picks = {SHORT.get(k, k): v[camera_id] for k, v in self.picks.items() if camera_id in v}
        epi = {}
        if selected and self.cameras and self.camera(camera_id) is not None:
            sel = {selected: self.picks.get(selected, {})}
            epi = epipolar_overlays(self.cameras, sel, camera_id)
        rep, entry = {}, None
        if self.registration is not None and self.camera(camera_id) is not None:
            # the landmarks picked in this camera (it sees them) and the planned entry
            pts = {k: v for k, v in self.landmarks_ct.items() if camera_id in self.picks.get(k, {})}
            if self.entry_ct is not None:
                pts["__entry__"] = self.entry_ct
            r = reproject([self.camera(camera_id)], self.registration, pts)[camera_id]
            entry = r.pop("__entry__", None)
            rep = {SHORT.get(k, k): v for k, v in r.items()}
        status = ""
        if self.last_movement is not None and self.monitor is not None:
            status = f"max shift {self.last_movement.max_shift_mm:.1f} mm" + (" - MOVEMENT" if self.alarm else "")
        return PaneOverlay(picks=picks, epipolar=epi, reprojections=rep,
                           entry=None if entry is None else tuple(entry), alarm=self.alarm, status=status)
