"""Close-range photogrammetry (thesis 3.6.4, 4.2.1, Figure 26), no Qt.

- :mod:`.camera_model`          calibrated camera (OpenCV conventions), session identity, epipolar curves
- :mod:`.calibration_file`      the calibration JSON contract (validated), OpenCV YAML import
- :mod:`.boards`                ChArUco / chessboard detection (current layout; ``legacy=True`` for old boards)
- :mod:`.calibrate`             intrinsics, outlier views, coverage; rig extrinsics chained + bundle adjustment
- :mod:`.triangulation`         N-view DLT + nonlinear refinement, 3D covariance per point
- :mod:`.patient_registration`  CT -> patient registration with anisotropic FLE, expected TRE, AR reprojection
- :mod:`.movement`              debounced movement alarm
- :mod:`.overlay`               pane overlays (OpenCV drawing) for the camera grid
- :mod:`.rig_demo`              ``misen demo rig``: the simulated rig end to end against ground truth
"""
