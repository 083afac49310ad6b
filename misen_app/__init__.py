"""MISEN Planner: CT planning and image-to-patient registration for robot-assisted emergency neurosurgery.

Layering (checked by ``tests/unit/test_layering.py``): ``io``, ``core``, ``model``, ``pipelines`` and
``phantoms`` never import Qt or ``misen_app.gui``. Coordinates inside are DICOM patient coordinates
(LPS, millimetres); a volume is an array plus a 4x4 voxel-to-LPS matrix (:class:`misen_app.core.volume.Volume`).
"""

from importlib import metadata as _metadata

try:  # the version is the package metadata's (pyproject.toml), also in the desktop build
    __version__ = _metadata.version("misen-planner")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.0.0+unknown"
