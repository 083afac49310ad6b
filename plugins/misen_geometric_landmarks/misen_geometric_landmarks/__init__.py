"""Example MISEN Planner plugin: an alternative landmark detector, ``geometric``.

Install it into the app's environment (``.venv/bin/pip install -e plugins/misen_geometric_landmarks``), then
``misen landmarks CT --detector geometric`` or ``misen batch landmarks DB --out R.csv --detector geometric``.
See :mod:`misen_geometric_landmarks.detector` for the method.
"""

__version__ = "0.1.0"


def manifest() -> dict:
    """What this plugin contributes (``misen_app.plugins`` entry point)."""
    return {"landmark_detectors": {"geometric": "misen_geometric_landmarks.detector:detect"}}
