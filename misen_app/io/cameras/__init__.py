"""Camera sources (no Qt): one interface for real devices, video files, image folders and the
simulated rig. See :mod:`misen_app.io.cameras.base` for the contract shared by the photogrammetry
(issue 10) and visual-inspection (issue 11) code."""

from misen_app.io.cameras.base import CameraSource, CameraState, Frame, ImageFolderSource

__all__ = ["CameraSource", "CameraState", "Frame", "ImageFolderSource"]
