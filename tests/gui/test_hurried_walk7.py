"""Hurried users, session 7: results that finish after another CT opened, and out-of-order clicks."""

from __future__ import annotations

import threading

import numpy as np


def _other_volume(vol, description="other CT"):
    from misen_app.core.volume import Volume

    return Volume(vol.array[:, :, ::-1].copy(), vol.voxel_to_lps.copy(), metadata={"description": description})


def test_markers_detected_on_a_ct_closed_meanwhile_never_become_points_of_the_open_one(
        registration_window, sphere_volume, qapp, monkeypatch):
    """Before: 'Detect markers' was not bound to its CT; opening another CT while it ran put the first CT's
    marker positions into the new CT's registration as its CT points."""
    from misen_app.core.registration import markers
    from misen_app.gui.panels import registration_panel

    w = registration_window
    p = registration_panel.create_panel(w)
    w._test_panels = [p]
    real = markers.detect_markers

    go = threading.Event()   # the job finishes only once the other CT is open (no sleep to race)

    def slow(volume, *a, **kw):
        go.wait(10)
        return markers.DetectedMarkers(points_lps=np.array([[12.0, -8.0, 6.0], [0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]),
                                       volume_mm3=np.ones(3), sphericity=np.ones(3), peak_hu=np.full(3, 3000.0))

    monkeypatch.setattr(markers, "detect_markers", slow)
    job = p.detect_markers()
    w.load_volume(_other_volume(sphere_volume), {})
    go.set()
    assert w.wait_for_jobs(30)
    assert job.status == "stale"
    assert not p.session.pairs and not w.case.registration.pairs
    assert any("discarded" in m for _lvl, m in w.notifications)
    # on the CT it was started on, it still fills the points
    monkeypatch.setattr(markers, "detect_markers", lambda volume, *a, **kw: slow(volume))
    w.load_volume(sphere_volume, {})
    qapp.processEvents()
    p.detect_markers()
    assert w.wait_for_jobs(30)
    assert len(p.session.pairs) == 3
    monkeypatch.setattr(markers, "detect_markers", real)


def test_a_simulated_registration_is_not_sent_to_the_robot_in_the_patient_frame_unasked(walk, monkeypatch, tmp_path):
    """Before: 'Send to robot' in the patient frame after 'Simulate measurement' sent patient positions of no
    real patient with 'sent ...' and nothing else; the PlanInfo said neither 'simulated' nor the plan's
    warnings."""
    from misen_app.core.planning import igtl

    w, (_lmp, reg, plan) = walk
    assert reg.simulate_measurement()
    plan.add_trajectory("T", entry=[-60.0, 0, 40], target=[-10.0, 0, 10])
    plan.frame.setCurrentText("patient")
    sent = []
    def fake_send(p, *a, **kw):   # what the real one reports (before: None, so the result path broke)
        sent.append((p, kw))
        return igtl.SendReport("127.0.0.1", 18944, ("STRING:PlanInfo",), 2, kw.get("frame", "ct"), "LPS",
                               tuple(igtl.plan_cautions(p)))

    monkeypatch.setattr(igtl, "send_plan", fake_send)
    assert plan.send_to_robot() is None and not sent  # the quiet window answers "no"
    assert any("Not sent" in m and "SIMULATED" in m for _l, m in w.notifications)
    # insisting sends, and the plan carries the simulated registration (the PlanInfo says so)
    monkeypatch.setattr(plan, "confirm_send_simulated", lambda: True)
    job = plan.send_to_robot()
    assert job is not None and w.wait_for_jobs(30)
    assert sent and igtl.registration_simulated(sent[0][0])
    assert any("WITH WARNINGS" in m and "SIMULATED" in m for _l, m in w.notifications), w.notifications
    assert not any("failed while showing" in m for _l, m in w.notifications), w.notifications
    # the plan now records the registration it was sent with: unsaved until saved (before: not marked)
    plan.save_plan_to(tmp_path / "sent.json")
    assert plan.plan not in plan.unsaved_plans()
    reg.sim_seed.setValue(reg.sim_seed.value() + 1)   # another simulated measurement: a new registration
    assert reg.simulate_measurement()
    assert plan.send_to_robot() is not None and w.wait_for_jobs(30)
    assert plan.plan in plan.unsaved_plans()
    info = next(m for m in igtl.build_messages(sent[0][0], frame="patient") if m.device_name == "PlanInfo")
    import json

    doc = json.loads(info.string)
    assert doc["registration"]["simulated"] is True and any("SIMULATED" in x for x in doc["warnings"])
    # the CT frame is sent without asking (the receiver maps it with the transform it gets, marked)
    sent.clear()
    monkeypatch.setattr(plan, "confirm_send_simulated", lambda: False)
    plan.frame.setCurrentText("ct")
    assert plan.send_to_robot() is not None and w.wait_for_jobs(30) and sent


def test_a_landmark_corrected_while_kocher_runs_does_not_get_the_old_trajectory(walk, head, monkeypatch):
    """Before: Kocher planned from the landmarks as they were when it started; a tragus dragged to its right
    place meanwhile was saved in the plan beside a trajectory computed from the wrong place."""
    from misen_app.core.planning import presets
    from misen_app.pipelines import planning_jobs

    w, (_lmp, _reg, plan) = walk
    lm = head[1]

    go = threading.Event()   # the preset finishes only after the tragus was moved (no sleep to race)

    def slow_kocher(volume, landmarks, side, diameter_mm, progress=None, cancel=None):
        go.wait(30)
        return presets.propose_kocher(volume, landmarks, side=side, diameter_mm=diameter_mm)

    monkeypatch.setenv("MISEN_IN_PROCESS", "1")
    monkeypatch.setattr(planning_jobs, "kocher_job", slow_kocher)
    job = plan.run_kocher("right")
    assert job is not None
    w.case.landmarks.move("left_tragus", np.asarray(lm["left_tragus"]) + [0.0, 4.0, 0.0], who="dr_b")
    go.set()
    assert w.wait_for_jobs(120)
    assert plan.plan is None or not plan.plan.trajectories
    assert "L tragus moved 4.0 mm" in plan.preset_note.text() and "Run it again" in plan.preset_note.text()
    # unchanged landmarks: the trajectory is added
    w.case.landmarks.validate("left_tragus", who="dr_b")
    plan.run_kocher("right")
    assert w.wait_for_jobs(120)
    assert plan.plan is not None and len(plan.plan.trajectories) == 1


def test_the_panel_dock_gets_its_width_back_when_the_window_grows_again(qapp):
    """Before: shrink the window (un-maximise) and grow it again: the growth all went to the views and the
    panel dock stayed ~220 px for good (the landmark table cut at 'Status', a horizontal scroll bar)."""
    from misen_app.gui.main_window import MainWindow

    w = MainWindow()
    w._quiet = True
    try:
        w.resize(1600, 1000)
        w.show()
        for _ in range(20):
            qapp.processEvents()
        first = w._panel_dock.width()
        assert first >= 350
        w.resize(800, 560)
        for _ in range(20):
            qapp.processEvents()
        w.resize(1600, 1000)
        for _ in range(20):
            qapp.processEvents()
        assert w._panel_dock.width() >= first - 8
        assert w.centralWidget().width() >= 0.4 * w.width()
    finally:
        w.close()


def test_a_ct_point_typed_over_a_validated_landmark_is_recorded_as_typed(walk, head, qapp):
    """Before: typing other CT coordinates into a landmark row kept its source 'landmarks', so the saved plan
    said the registration used the validated landmark, and it was the typed point."""
    from misen_app.gui.panels.planning_panel import registration_info
    from misen_app.gui.panels.registration_panel import C_CT

    _w, (_lmp, reg, _plan) = walk
    lm = head[1]
    assert reg.session.pairs["left_tragus"].source == "landmarks"
    row = list(reg.session.pairs).index("left_tragus")
    x, y, z = lm["left_tragus"]
    reg.table.item(row, C_CT).setText(f"{x:.2f}, {y + 6:.2f}, {z:.2f}")
    qapp.processEvents()
    assert np.allclose(reg.session.pairs["left_tragus"].moving, [x, y + 6, z], atol=0.01)
    assert reg.session.pairs["left_tragus"].source == "typed"
    assert registration_info(reg.session)["ct_point_sources"]["left_tragus"] == "typed"
    # the landmark's own position written back unchanged keeps what it was (a re-render, not an edit)
    row = list(reg.session.pairs).index("right_tragus")
    before = np.asarray(reg.session.pairs["right_tragus"].moving, float).copy()
    shown = reg.table.item(row, C_CT).text()
    # (the same text is no change to Qt, so no signal: within the cell's rounding instead, 0.05 mm)
    reg.table.item(row, C_CT).setText(f"{before[0] + 0.05:.2f}, {before[1]:.2f}, {before[2]:.2f}")
    qapp.processEvents()
    assert reg.session.pairs["right_tragus"].source == "landmarks"
    assert np.array_equal(reg.session.pairs["right_tragus"].moving, before)
    assert reg.table.item(row, C_CT).text() == shown   # the cell shows the point in use again


