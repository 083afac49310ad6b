"""``misen bench cameras``: the camera grid's per-pane frame rate with overlays on vs off (no Qt).

N simulated 1280x720 cameras (:mod:`misen_app.io.cameras.simulated`; the head rendered once, then noise
per frame, 30 fps each) run on their own threads; one compositing worker per pane does what the camera
grid's worker does for every new frame (:func:`misen_app.core.photogrammetry.overlay.compose_pane`:
scale to the pane, draw the overlays, convert to RGB). Measured: composed frames per second per pane,
first with a full overlay (picks with labels, epipolar curves, reprojections, planned entry, alarm
border, status), then without overlays, in the same run. The target is >= 15 fps per pane with overlays.
"""

from __future__ import annotations

import threading
import time

import numpy as np


def _overlay_for(cam, rig):
    from misen_app.core.photogrammetry.overlay import PaneOverlay, epipolar_overlays

    lm = rig.landmarks_world()
    picks_all = {k: {c.id: tuple(c.project(v)[0]) for c in rig.cameras} for k, v in lm.items()}
    mine = {k: v[cam.id] for k, v in picks_all.items()}
    others = {k: {cid: uv for cid, uv in v.items() if cid != cam.id} for k, v in picks_all.items()}
    epi = epipolar_overlays(rig.cameras, {"probe": others["left_tragus"]}, cam.id)
    rep = {k: (uv[0] + 2.0, uv[1] - 1.0) for k, uv in mine.items()}
    return PaneOverlay(picks=mine, epipolar=epi, reprojections=rep, entry=mine["left_medial_canthus"],
                       alarm=True, status=f"{cam.id} running 30 fps")


def run_camera_bench(n_cameras: int = 5, size=(1280, 720), seconds: float = 4.0, pane_size=(640, 360),
                     fps: float = 30.0) -> dict:
    from misen_app.core.photogrammetry.overlay import compose_pane
    from misen_app.io.cameras.simulated import rig_sources
    from misen_app.phantoms.camera_rig import SimulatedRig

    rig = SimulatedRig.arc(n_cameras, size=tuple(size), seed=0)
    sources = rig_sources(rig, fps=fps)
    overlays = {c.id: _overlay_for(c, rig) for c in rig.cameras}
    for s in sources:
        s.start()
    # wait for the first frames (the one-off head renders)
    t0 = time.monotonic()
    while any(s.read_latest() is None for s in sources) and time.monotonic() - t0 < 300:
        time.sleep(0.05)
    result = {}
    for mode in ("overlays_on", "overlays_off"):
        counts = {s.camera_id: 0 for s in sources}
        stop = threading.Event()

        def worker(src, mode=mode, counts=counts, stop=stop):
            last = -1
            ov = overlays[src.camera_id] if mode == "overlays_on" else None
            while not stop.is_set():
                f = src.wait_frame(last, 0.5)
                if f is None:
                    continue
                last = f.index
                compose_pane(f.image, pane_size, ov)
                counts[src.camera_id] += 1

        threads = [threading.Thread(target=worker, args=(s,), daemon=True) for s in sources]
        start = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(seconds)
        stop.set()
        for t in threads:
            t.join(2.0)
        el = time.monotonic() - start
        fps_pane = {k: v / el for k, v in counts.items()}
        result[mode] = {"fps_per_pane": fps_pane, "fps_per_pane_min": min(fps_pane.values()),
                        "fps_per_pane_mean": float(np.mean(list(fps_pane.values())))}
    for s in sources:
        s.stop()
    on, off = result["overlays_on"]["fps_per_pane_min"], result["overlays_off"]["fps_per_pane_min"]
    return {"cameras": n_cameras, "image_size": list(size), "pane_size": list(pane_size), "source_fps": fps,
            "seconds_per_mode": seconds, **result, "ratio_on_off": on / off if off else None,
            "target_fps": 15.0, "target_met": on >= 15.0,
            "note": "frames composed per second per pane (grab -> scale -> overlays -> RGB) on worker threads; "
                    "the sources deliver at most source_fps"}
