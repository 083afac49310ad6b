"""Every result carries the identity of the volume it was computed on, and the case refuses to attach it to
another volume (issue 13, finding 1): landmarks, registration, trajectory (plan), overlay (layer)."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.planning.plan_file import Plan
from misen_app.core.planning.trajectory import Trajectory
from misen_app.core.volume import Volume
from misen_app.model.case import CaseModel, FieldLayer, LinesLayer
from misen_app.model.identity import VolumeMismatchError, identity_of
from misen_app.model.landmarks import LandmarkEntry, LandmarkSet


def _vol(value: float, uid: str) -> Volume:
    a = np.zeros((8, 9, 10), np.float32)
    a[4, 4, 4] = value
    return Volume.from_spacing(a, metadata={"series_instance_uid": uid, "description": f"vol {uid}"})


@pytest.fixture
def two():
    a, b = _vol(1.0, "1.2.3.1"), _vol(2.0, "1.2.3.2")
    case = CaseModel()
    case.set_volume(b)
    return a, b, case


def test_identity_is_series_uid_plus_voxel_hash():
    a, a2, b = _vol(1.0, "1.2.3.1"), _vol(1.0, "1.2.3.1"), _vol(1.0, "9.9")
    assert identity_of(a).matches(identity_of(a2))       # same voxels, same series
    assert not identity_of(a).matches(identity_of(b))    # same voxels, other series
    changed = _vol(1.0, "1.2.3.1")
    changed.array = changed.array + 1                    # new array object: hash recomputed
    assert not identity_of(a).matches(identity_of(changed))
    assert identity_of(a).sha256 == a.content_sha256()


def test_landmarks_of_another_volume_are_refused(two):
    a, b, case = two
    lm = LandmarkSet([LandmarkEntry("right_tragus", np.array([1.0, 2, 3]), "auto")])
    lm.volume_identity = identity_of(a)
    with pytest.raises(VolumeMismatchError, match="landmark set was computed on 'vol 1.2.3.1'"):
        case.landmarks = lm
    assert case.landmarks is None
    lm.volume_identity = identity_of(b)
    case.landmarks = lm
    assert case.landmarks is lm
    fresh = LandmarkSet([])  # no identity: stamped with the open volume's
    case.landmarks = fresh
    assert fresh.volume_identity.matches(identity_of(b))


def test_registration_of_another_volume_is_refused(two):
    from misen_app.core.registration.session import RegistrationSession

    a, b, case = two
    s = RegistrationSession()
    s.volume_identity = identity_of(a)
    with pytest.raises(VolumeMismatchError, match="registration"):
        case.registration = s
    s.volume_identity = identity_of(b)
    case.registration = s
    assert case.registration is s


def test_plan_and_trajectory_of_another_volume_are_refused(two):
    a, b, case = two
    plan = Plan.for_volume(a)
    plan.add(Trajectory("Kocher right", [-30.0, -40, 80], [-3.0, -8, 6]))
    with pytest.raises(VolumeMismatchError, match="plan"):
        case.plan = plan
    assert case.plan is None
    case.plan = Plan.for_volume(b)
    # the trajectory layer of volume a
    with pytest.raises(VolumeMismatchError):
        case.set_layer(LinesLayer("Plan trajectories", segments=[("t", np.zeros(3), np.ones(3))],
                                  volume_identity=identity_of(a)))


def test_overlay_of_another_volume_is_refused_and_dropped_on_volume_change(two):
    a, b, case = two
    with pytest.raises(VolumeMismatchError, match="Predicted TRE"):
        case.set_layer(FieldLayer("Predicted TRE", func=lambda p: np.zeros(len(p)), volume_identity=identity_of(a)))
    assert "Predicted TRE" not in case.layers
    case.set_layer(FieldLayer("Predicted TRE", func=lambda p: np.zeros(len(p)), volume_identity=identity_of(b)))
    case.set_layer(FieldLayer("probe", func=lambda p: np.zeros(len(p))))  # geometry-free: kept
    removed = []
    case.layer_removed.connect(removed.append)
    case.set_volume(a)
    assert removed == ["Predicted TRE"] and "probe" in case.layers


def test_volume_hash_is_computed_once_for_identity_plan_and_audit(monkeypatch):
    """Before: Plan.for_volume (and the audit log) re-hashed the whole volume each time -- on the GUI
    thread when a plan was created there."""
    import pickle

    from misen_app.core.planning.plan_file import Plan
    from misen_app.core.volume import Volume
    from misen_app.model.case import CaseModel
    from misen_app.model.identity import identity_of

    calls = []
    real = Volume.content_sha256
    monkeypatch.setattr(Volume, "content_sha256", lambda self: calls.append(1) or real(self))
    vol = Volume.from_spacing(np.arange(24 * 20 * 16, dtype=np.float32).reshape(16, 20, 24), (1.0, 1.0, 2.0),
                              (0.0, 0.0, 0.0), metadata={"series_instance_uid": "1.2.3"})
    assert not vol.identity_sha256_cached()
    ident = identity_of(vol)  # what the loading job does, off the GUI thread
    assert vol.identity_sha256_cached() and len(calls) == 1
    plan = Plan.for_volume(vol)
    case = CaseModel()
    case.set_volume(vol, {})
    assert case.volume_identity.sha256 == plan.volume["sha256"] == ident.sha256 == real(vol)
    calls.clear()
    Plan.for_volume(vol)
    from misen_app.model import audit

    audit.CaseAuditor(case).volume_sha256()
    assert calls == []  # nothing re-hashed
    copy = pickle.loads(pickle.dumps(vol))  # an isolated worker's copy keeps the cache
    assert copy.identity_sha256_cached() and copy.identity_sha256() == ident.sha256 and calls == []
    vol.array = vol.array + 1.0  # a new array: a new hash
    assert not vol.identity_sha256_cached() and vol.identity_sha256() != ident.sha256 and len(calls) == 1
