"""Kocher proposal, vessel flagging and haematoma preset on the head phantom (engineer 3's generator),
against the phantom's own ground truth (1 mm voxels, 256 x 256).

Seed 6 at yaw -12 deg is the regression case of the flat-forehead phantom (head-3), whose nasion was
ill-conditioned: the Kocher entry was 20 mm off there. The head-4 phantom has a soft-tissue nasion
(a 1.5 mm groove under a glabella 3.5-5.5 mm in front of it); measured entry errors are now 0.2-1.4 mm over
seeds 0-6 and the targets 1.9-2.8 mm. The target (foramen of Monro) does not depend on the nasion."""

from __future__ import annotations

import numpy as np
import pytest

head = pytest.importorskip("misen_app.phantoms.head")

from misen_app.core.planning import presets  # noqa: E402
from misen_app.core.planning.safety import CriticalStructures, clearance_profile, critical_from_labels, threshold_mask  # noqa: E402
from misen_app.core.planning.trajectory import Trajectory  # noqa: E402

# (pose, side): one side per pose keeps the run short; ``misen plan kocher`` measures both (see the report)
POSES = {"seed0_reference_left": (dict(seed=0), "left"),
         "seed3_yaw5_pitch-5_roll4_right": (dict(seed=3, yaw_deg=5.0, pitch_deg=-5.0, roll_deg=4.0), "right"),
         "seed6_yaw-12_left": (dict(seed=6, yaw_deg=-12.0), "left")}
HAEMATOMA = ((-35.0, 10.0, 45.0), 12.0)


def _phantom(spacing=1.0, **kw):
    n = int(round(256 / spacing))
    return head.generate_head_phantom(head.HeadPhantomParams(spacing_mm=spacing, rows=n, columns=n, **kw))


@pytest.fixture(scope="module", params=list(POSES))
def posed(request):
    kw, side = POSES[request.param]
    return _phantom(**kw), side


@pytest.fixture(scope="module")
def phantom_haematoma():
    """1.5 mm voxels (3.4x fewer than 1 mm) with a haematoma and the contrast-filled vessels."""
    return _phantom(spacing=1.5, seed=4, haematoma=HAEMATOMA, vessels=True)


def _landmarks(ph):
    return {k: np.asarray(v, float) for k, v in ph.ground_truth["landmarks"].items()}


def test_kocher_entry_and_target_against_phantom_truth(posed):
    phantom, side = posed
    pts = phantom.ground_truth["points"]
    lm = _landmarks(phantom)
    frame = presets.head_frame_from_landmarks(lm)
    prop = presets.propose_kocher(phantom.volume, lm, side=side)
    entry_err = np.linalg.norm(prop.entry_lps - pts[f"kocher_point_{side}"])
    target_err = np.linalg.norm(prop.target_lps - pts[f"foramen_of_monro_{side}"])
    assert entry_err < 5.0, f"{side} entry {entry_err:.1f} mm from the phantom's Kocher point"
    assert target_err < 3.0, f"{side} target {target_err:.1f} mm from the phantom's foramen of Monro"
    # entry on the skin, ~30 mm lateral of the mid-sagittal plane, on the chosen side
    lat = frame.planes.signed_lateral_mm(prop.entry_lps)[0]
    assert (lat > 0) == (side == "left") and 24.0 < abs(lat) < 31.0
    assert abs(phantom.volume.sample(prop.entry_lps[None])[0] - (-400.0)) < 450.0


def test_trajectory_through_phantom_vessel_is_flagged(phantom_haematoma):
    phantom = phantom_haematoma
    vol, labels = phantom.volume, phantom.labels
    crit = critical_from_labels(vol, labels, phantom.label_names)
    assert "vessel" in crit.name and crit.voxel_count > 100
    # a vessel voxel deep in the brain, approached straight from above
    kk, jj, ii = np.nonzero(labels == [k for k, v in phantom.label_names.items() if v == "vessel"][0])
    pts = vol.voxel_to_lps_points(np.stack([ii, jj, kk], 1))
    c = vol.center_lps()
    deep = pts[np.argmin(np.linalg.norm(pts - c, axis=1))]
    t = Trajectory("through vessel", deep + [0.0, 0.0, 70.0], deep)
    prof = clearance_profile(t, crit)
    assert prof.min_clearance_mm < 0 and "passes through" in prof.warnings[0]
    # the contrast threshold finds the same vessel (260 HU) without the labels
    thr = CriticalStructures(vol, threshold_mask(vol, 150.0), name="contrast")
    assert clearance_profile(t, thr).min_clearance_mm < 0


def test_haematoma_preset_on_phantom(phantom_haematoma):
    ph = phantom_haematoma
    truth = np.asarray(ph.ground_truth["points"]["haematoma_centroid"], float)
    crit = critical_from_labels(ph.volume, ph.labels, ph.label_names)
    prop = presets.propose_haematoma(ph.volume, truth, critical=crit, landmarks=_landmarks(ph))
    assert np.linalg.norm(prop.centroid_lps - truth) < 2.0
    assert prop.volume_ml == pytest.approx(4 / 3 * np.pi * 12 ** 3 / 1000, rel=0.25)
    assert prop.min_clearance_mm >= 3.0
    assert prop.trajectory.length_mm < 60.0
