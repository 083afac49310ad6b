"""Hurried users, session 8: what survives a restart, the cameras, plan round trips and the robot hand-off;
each test failed on the code before its fix."""

from __future__ import annotations

import numpy as np
import pytest

from .helpers import close_panels, landmark_result, open_with_panels


def _same_ct_reloaded(vol):
    """The same CT as a new object (as a reopened folder gives it): same voxels, geometry and metadata."""
    from misen_app.core.volume import Volume

    return Volume(vol.array.copy(), vol.voxel_to_lps.copy(), metadata=dict(vol.metadata or {}))


def _other(vol, description="other CT"):
    from misen_app.core.volume import Volume

    return Volume(vol.array[:, :, ::-1].copy(), vol.voxel_to_lps.copy(), metadata={"description": description})


def test_reviewed_landmarks_survive_quitting_and_come_back_only_on_their_ct(shared_window, head, qapp, qtbot):
    """Before: landmarks validated and corrected lived only in memory. Quit said nothing about them, and the
    next session opened the same CT with no landmarks: every check and drag had to be redone (and a hurried
    user re-validating the finder's output kept its uncorrected tragus)."""
    from misen_app.gui.main_window import MainWindow
    from misen_app.gui.panels import landmarks_panel

    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp = panels[0]
    moved = np.asarray(lm["left_tragus"], float) + [0.0, 3.0, 0.0]
    try:
        lmp.set_result(landmark_result(lm))
        w.case.landmarks.move("left_tragus", moved, who="dr_a", how="drag")
        w.case.landmarks.validate("right_tragus", who="dr_a")
        w.case.landmarks.validate("left_medial_canthus", who="dr_a")
    finally:
        close_panels(w, qapp, panels)

    # the next session (a new window, the CT read again from disk)
    w2 = MainWindow(load_panels=False)
    w2._quiet = True
    qtbot.addWidget(w2)
    p2 = landmarks_panel.create_panel(w2)
    try:
        w2.load_volume(_other(vol), {})
        qapp.processEvents()
        assert w2.case.landmarks is None          # never on another CT
        w2.load_volume(_same_ct_reloaded(vol), {})
        qtbot.waitUntil(lambda: w2.case.landmarks is not None, timeout=5000)
        got = w2.case.landmarks
        e = got.get("left_tragus")
        assert e.status == "corrected" and e.who == "dr_a" and e.moved_by == "drag"
        assert np.allclose(e.position_lps, moved)
        assert np.allclose(e.auto_position_lps, lm["left_tragus"])    # where the finder had it
        assert sorted(got.validated()) == ["left_medial_canthus", "right_tragus"]
        assert got.get("right_medial_canthus").status == "auto"
        assert any("restored from your last session (2 validated, 1 corrected" in m for _l, m in w2.notifications)
        # review: no skin surface is kept, so a 3D drag would leave the point in mid-air: slices only
        from misen_app.gui.panels.landmarks_panel import LAYER_POINTS

        layer = w2.case.layers[LAYER_POINTS]
        assert layer.draggable and not layer.drag_in_3d and layer.drag_surface is None
        # a second search would throw the review away: asked first (the quiet window answers no)
        assert p2.find_landmarks() is None and w2.case.landmarks is got
        assert any("not run, the reviewed landmarks are kept" in m for _l, m in w2.notifications)
    finally:
        p2.detach()
        p2.deleteLater()
        w2.close()


def test_the_landmark_store_refuses_a_file_of_another_series_and_a_broken_file(tmp_path, head):
    from misen_app.model import landmark_store
    from misen_app.model.identity import VolumeIdentity, identity_of
    from misen_app.model.landmarks import LandmarkSet

    vol, lm, _ = head
    ident = identity_of(vol)
    s = LandmarkSet.from_result(landmark_result(lm), volume_identity=ident)
    s.validate_all(who="dr_a")
    path = landmark_store.save(s)
    back = landmark_store.load(ident)
    assert back is not None and sorted(back.validated()) == sorted(lm)
    assert back.to_dict() == s.to_dict()
    # same voxels, another series UID: not handed over
    other = VolumeIdentity("1.2.3.4", ident.sha256, None, ident.shape, "")
    stored_uid = VolumeIdentity("1.2.3.5", ident.sha256, None, ident.shape, "")
    s.volume_identity = stored_uid
    landmark_store.save(s)
    assert landmark_store.load(other) is None
    # review: the copy's set was written over the original's (one file per voxel hash)
    kept = landmark_store.load(ident)
    assert kept is not None and kept.to_dict() == back.to_dict()
    path.write_text("{not json")
    assert landmark_store.load(ident) is None       # said in the log, never half-read
    # review: ... and kept aside, so the next save does not write over it (a newer version's file, say)
    aside = list(path.parent.glob(path.name + ".unreadable-*"))
    assert len(aside) == 1 and aside[0].read_text() == "{not json" and not path.exists()


def test_a_landmark_not_triangulated_again_keeps_no_patient_point_of_the_earlier_measurement(
        shared_window, head, qapp):
    """Before: re-registering with the cameras after the patient moved, with one landmark hidden (a drape,
    a hand), the Registration panel kept that landmark's patient point from before the movement and
    registered it beside the three new ones: the plan and the robot got a registration mixing two patient
    poses (the camera panel's own registration, on three points, said nothing of it)."""
    from misen_app.core.photogrammetry.rig_demo import patient_pose
    from misen_app.gui.panels.camera_panel import CameraPanel
    from misen_app.phantoms.camera_rig import SimulatedRig

    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp, reg, _plan = panels
    cams = CameraPanel(w)
    try:
        lmp.set_result(landmark_result(lm))
        w.case.landmarks.validate_all()
        cams.rig = SimulatedRig.arc(5, size=(480, 270), seed=0, mesh_mm=1.5)
        cams.rig.set_pose(patient_pose(0))
        cams.use_true_calibration()
        cams.auto_pick()
        assert cams.register() is not None
        assert sorted(reg.session.fiducial_ids()) == sorted(lm)
        before = np.asarray(reg.session.pairs["left_tragus"].fixed, float).copy()
        cams.simulate_shift(3.0)
        cams.clear_picks()
        seen = ["right_tragus", "right_medial_canthus", "left_medial_canthus"]
        cams.session.set_picks(cams.rig.picks(0.3, np.random.default_rng(1), names=seen))
        assert cams.register() is not None
        assert reg.session.pairs["left_tragus"].fixed is None, before
        assert sorted(reg.session.fiducial_ids()) == sorted(seen)
        assert any("L tragus dropped" in m for _l, m in w.notifications), w.notifications[-3:]
        # the patient points in use are this triangulation's, all of them
        tri = cams.session.triangulation.positions()
        for k in seen:
            assert np.allclose(reg.session.pairs[k].fixed, tri[k])
    finally:
        cams.detach()
        cams.deleteLater()
        close_panels(w, qapp, panels)


def test_back_on_a_ct_its_patient_points_return_in_the_panel_order_of_the_real_window(shared_window, head, qapp,
                                                                                    qtbot):
    """Before: in the main window the Landmarks panel restores its set first; the Registration panel then
    filled a fresh session with those landmarks' CT points and took that for 'points entered since': the
    patient points measured (or typed) for this CT never came back, and the registration was gone."""
    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp, reg, _plan = panels
    try:
        lmp.set_result(landmark_result(lm))
        w.case.landmarks.validate_all()
        typed = {k: np.asarray(v, float) + [100.0, 5.0, -3.0] for k, v in lm.items()}   # patient points
        reg.session.set_fixed_points(typed)
        fre = reg.session.fre_rms_mm
        assert fre is not None and fre < 1e-6
        w.load_volume(_other(vol), {})
        qapp.processEvents()
        assert not any(p.fixed is not None for p in reg.session.pairs.values())
        w.load_volume(vol, {})
        qtbot.waitUntil(lambda: w.case.landmarks is not None and reg.session.fre_rms_mm is not None, timeout=5000)
        assert all(np.allclose(reg.session.pairs[k].fixed, typed[k]) for k in lm)
        assert w.case.registration is reg.session
        assert any("Registration of this CT restored" in m for _l, m in w.notifications)
    finally:
        close_panels(w, qapp, panels)


def test_a_landmark_corrected_after_kocher_makes_its_trajectory_stale_in_the_panel_and_the_file(
        shared_window, head, qapp, monkeypatch, tmp_path):
    """Before: Kocher planned, then the user corrected a tragus (dragged 4 mm, validated): the panel said
    nothing, and the saved plan listed the corrected, validated tragus beside a trajectory computed from
    where it was before (``"warnings": []``)."""
    import json

    from misen_app.core.planning import presets
    from misen_app.pipelines import planning_jobs

    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp, _reg, plan = panels
    try:
        lmp.set_result(landmark_result(lm))
        w.case.landmarks.validate_all()
        monkeypatch.setenv("MISEN_IN_PROCESS", "1")
        monkeypatch.setattr(planning_jobs, "kocher_job", lambda volume, landmarks, side, diameter_mm, progress=None,
                            cancel=None: presets.propose_kocher(volume, landmarks, side=side, diameter_mm=diameter_mm))
        assert plan.run_kocher("right") is not None and w.wait_for_jobs(120)
        assert plan.plan is not None and len(plan.plan.trajectories) == 1
        assert not plan.stale_preset_warnings()
        # the same positions validated again: not stale
        w.case.landmarks.unvalidate("right_tragus")
        w.case.landmarks.validate("right_tragus")
        assert not plan.stale_preset_warnings()
        w.case.landmarks.move("left_tragus", np.asarray(lm["left_tragus"]) + [0.0, 4.0, 0.0], who="dr_b")
        w.case.landmarks.validate("left_tragus", who="dr_b")
        qapp.processEvents()
        (warn,) = plan.stale_preset_warnings()
        assert "Kocher right" in warn and "L tragus moved 4.0 mm" in warn and "plan it again" in warn
        assert plan.plan_warnings.isVisibleTo(plan) and "L tragus moved 4.0 mm" in plan.plan_warnings.text()
        # review: a 1 mm nudge of the entry (an edited copy of the trajectory) dropped the warning
        t = plan.plan.trajectories[0]
        plan.set_point("entry", np.asarray(t.entry_lps) + [0.0, 0.0, 1.0])
        assert plan.plan.trajectories[0] is not t and len(plan.stale_preset_warnings()) == 1
        plan.rename_trajectory(t.name, "Kocher R (renamed)")   # review: a rename lost it the same way
        (warn,) = plan.stale_preset_warnings()
        assert warn.startswith("Kocher R (renamed)")
        plan.rename_trajectory("Kocher R (renamed)", t.name)
        doc = json.loads(plan.save_plan_to(tmp_path / "p.json").read_text())
        assert any("L tragus moved 4.0 mm" in x for x in doc["warnings"])
        # and the robot is told with the plan (its PlanInfo carries the plan's warnings)
        from misen_app.core.planning import igtl

        sent = []
        monkeypatch.setattr(igtl, "send_plan", lambda p, *a, **kw: sent.append(p) or igtl.SendReport(
            "127.0.0.1", 18944, ("STRING:PlanInfo",), 1, kw.get("frame", "ct"), "LPS", tuple(igtl.plan_cautions(p))))
        plan.plan.warnings = [x for x in plan.plan.warnings if "moved 4.0 mm" not in x]   # as before a save
        plan.frame.setCurrentText("ct")
        assert plan.send_to_robot() is not None and w.wait_for_jobs(30) and sent
        assert any("L tragus moved 4.0 mm" in c for c in igtl.plan_cautions(sent[0]))
        assert any("WITH WARNINGS" in m and "moved 4.0 mm" in m for _l, m in w.notifications)
        # planned again from the corrected landmarks: the new trajectory is not stale
        plan.delete_trajectory(plan.plan.names()[0])
        assert plan.run_kocher("right") is not None and w.wait_for_jobs(120)
        assert not plan.stale_preset_warnings()
        doc = json.loads(plan.save_plan_to(tmp_path / "p.json").read_text())
        assert not any("moved 4.0 mm" in x for x in doc["warnings"])   # the stale one went with its trajectory
    finally:
        close_panels(w, qapp, panels)


def test_the_tre_overlay_uses_the_measurement_s_own_fle_as_the_registration_panel_does(registration_window):
    """Before: after a camera registration (each point's FLE from its triangulation covariance, ~0.3 mm) the
    overlay drew the TRE of the FLE guessed from the FRE of 4 residuals (and in 'Per landmark' mode the
    slider's 5 mm), while the Registration panel's TRE used the measured values: two panels, two answers."""
    from misen_app.gui.panels import registration_panel, tre_overlay_panel

    w = registration_window
    reg = registration_panel.create_panel(w)
    ov = tre_overlay_panel.create_panel(w)
    w._test_panels = [reg, ov]
    fid = {"a": [-30.0, -30.0, 0.0], "b": [30.0, -30.0, 5.0], "c": [25.0, 30.0, -5.0], "d": [-30.0, 25.0, 10.0]}
    measured = {"a": 0.25, "b": 0.3, "c": 0.6, "d": 0.35}
    reg.session.set_moving_points(fid)
    reg.session.simulate_patient_measurement(2.0, seed=1)
    ov.show_box.setChecked(True)
    assert ov.rb_estimate.isChecked()           # no measured FLE: the estimate, as before
    with reg.session.batch():
        for k, v in measured.items():
            reg.session.set_fle(k, v)
    probe = np.array([12.0, -8.0, 6.0])
    expect = reg.session.tre_model(per_landmark_fle=True).tre_rms_mm(probe, 1.0)
    assert ov.rb_per.isChecked()
    assert ov.tre_at(probe) == pytest.approx(expect, rel=1e-3)   # the table shows 2 decimals
    layer = w.case.layers["Predicted TRE"]
    assert "per-landmark FLE (measured)" in layer.legend[0][1]
    # another registration without per-point FLE: back to the estimate (not the old camera values)
    with reg.session.batch():
        for k in measured:
            reg.session.set_fle(k, None)
    assert ov.rb_estimate.isChecked() and ov.fle_mm() == pytest.approx(reg.session.fle_estimate_mm)


def test_a_data_folder_that_cannot_be_written_is_said_once_and_the_edits_go_on(shared_window, head, qapp,
                                                                              monkeypatch):
    from misen_app.model import landmark_store

    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp = panels[0]

    def refuse(_set):
        raise PermissionError(13, "Permission denied", "/data/landmarks/x.json")

    monkeypatch.setattr(landmark_store, "save", refuse)
    try:
        lmp.set_result(landmark_result(lm))
        for k in lm:
            w.case.landmarks.validate(k)
        assert len(w.case.landmarks.validated()) == 4
        said = [m for lvl, m in w.notifications if "could not be kept for the next session" in m]
        assert len(said) == 1 and "Permission denied" in said[0]
    finally:
        close_panels(w, qapp, panels)


def test_a_simulation_after_a_camera_registration_does_not_keep_the_cameras_fle():
    """Before: 'Simulate measurement' after a camera registration replaced the patient points but kept each
    pair's FLE from the triangulation (0.3 mm): the TRE of a 2 mm simulation was predicted from 0.3 mm."""
    from misen_app.core.registration.session import RegistrationSession

    s = RegistrationSession()
    fid = {"a": [-30.0, -30.0, 0.0], "b": [30.0, -30.0, 5.0], "c": [25.0, 30.0, -5.0], "d": [-30.0, 25.0, 10.0]}
    s.set_moving_points(fid)
    with s.batch():   # what the Cameras panel pushes: the points, then their FLE
        s.set_fixed_points({k: np.asarray(v) + 100.0 for k, v in fid.items()}, replace_all=True)
        for k in fid:
            s.set_fle(k, 0.3)
    assert all(s.pairs[k].fle_mm == 0.3 for k in fid)
    s.set_fixed("a", s.pairs["a"].fixed)            # the same point again (a re-render): kept
    assert s.pairs["a"].fle_mm == 0.3
    s.simulate_patient_measurement(2.0, seed=1)
    assert all(s.pairs[k].fle_mm is None for k in fid)


def test_a_search_finishing_after_the_landmarks_were_reviewed_meanwhile_does_not_replace_them(
        shared_window, head, qapp):
    """Review: the 'replace the reviewed landmarks?' question was asked only when the search started; the
    table stays editable while it runs, and a validation made meanwhile was thrown away unasked."""
    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp = panels[0]
    try:
        lmp.set_result(landmark_result(lm))
        before = lmp._set.to_dict()                       # the search starts on the unreviewed set
        w.case.landmarks.validate("right_tragus")         # ... and the user validates while it runs
        moved = {k: np.asarray(v, float) + 2.0 for k, v in lm.items()}
        lmp._on_search_done(landmark_result(moved), w.case.volume_identity, before)   # a quiet window: no
        assert w.case.landmarks.get("right_tragus").status == "validated"
        assert np.allclose(w.case.landmarks.get("left_tragus").position_lps, lm["left_tragus"])
        assert "kept" in w.notifications[-1][1]
        # nothing changed meanwhile: the result is installed (the user agreed when it started)
        before = lmp._set.to_dict()
        lmp._on_search_done(landmark_result(moved), w.case.volume_identity, before)
        assert np.allclose(w.case.landmarks.get("left_tragus").position_lps, moved["left_tragus"])
    finally:
        close_panels(w, qapp, panels)


def test_landmark_edits_in_a_row_are_kept_with_one_write_and_a_pending_one_is_written_on_detach(
        shared_window, head, qapp, qtbot, monkeypatch):
    """Review: every edit wrote the store (an atomic write: two fsyncs) on the GUI thread; Validate all,
    a drag and undo/redo in a row wrote it several times."""
    from misen_app.model import landmark_store

    vol, lm, _ = head
    w = shared_window
    panels = open_with_panels(w, qapp, vol, lm)
    lmp = panels[0]
    writes = []
    real = landmark_store.save
    monkeypatch.setattr(landmark_store, "save", lambda s: writes.append(s.to_dict()) or real(s))
    try:
        lmp.set_result(landmark_result(lm))
        assert len(writes) == 1                      # a new result is kept at once
        for k in lm:
            w.case.landmarks.validate(k)
        assert len(writes) == 1                      # ... the edits a moment later, together
        qtbot.waitUntil(lambda: len(writes) == 2, timeout=5000)
        assert all(e["status"] == "validated" for e in writes[-1]["landmarks"].values())
        w.case.landmarks.unvalidate("left_tragus")   # pending when the panel goes: written, not lost
    finally:
        close_panels(w, qapp, panels)
    assert len(writes) == 3 and writes[-1]["landmarks"]["left_tragus"]["status"] != "validated"
    back = landmark_store.load(w.case.volume_identity)
    assert back is not None and back.get("left_tragus").status != "validated"
