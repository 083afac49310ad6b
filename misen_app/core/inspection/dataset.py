"""The labelled image-set format: a folder of images with ``labels.csv`` (and optionally ``dataset.json``).

``labels.csv`` columns (one row per sample; extra columns are kept):

- ``image`` (file name, relative to the folder), ``action`` (incision | retraction | burrhole),
  ``complete`` (1/0), ``difficulty`` (0 easy, 1 medium, 2 hard; optional);
- incision: ``before`` (image before the cut), ``start_x,start_y,end_x,end_y`` (pixels), optional
  ``lit_top``/``lit_bottom`` (directional-light images) and ``subtype`` (superficial|marginal|complete);
- retraction: ``planned_diameter_mm``, ``prong_spacing_mm``, optional ``incision_angle_deg``, and for
  evaluation ``true_diameter_mm``;
- burrhole: optional ``center_x,center_y,radius_px`` (ground-truth circle, for evaluation only) and
  ``subtype``; optional ``expected_center_x,expected_center_y,expected_radius_px`` (pixels): the plan's
  prior of the hole -- the robot drilled at the planned entry with the planned drill and the camera is
  calibrated, so this is where the hole should be, up to the robot's and the calibration's error (the
  generator draws it with such an error, never the truth). The inspector uses it to choose the circle
  and answers 'uncertain' when the hole it finds disagrees with it (``misen inspect burrhole
  --expect-center``/``--expect-radius``); empty or absent: no prior.

``dataset.json`` records where the set came from (generator, seed) and the format version.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1


@dataclass
class LabelledImage:
    folder: Path
    row: dict
    index: int

    @property
    def action(self) -> str:
        return self.row.get("action", "")

    @property
    def complete(self) -> bool:
        return str(self.row.get("complete", "0")).strip().lower() in ("1", "true", "yes", "complete")

    @property
    def difficulty(self) -> int:
        try:
            return int(float(self.row.get("difficulty", 0) or 0))
        except ValueError:
            return 0

    def path(self, key: str = "image") -> Path:
        name = self.row.get(key)
        if not name:
            raise ValueError(f"{self.folder / 'labels.csv'} row {self.index + 2}: no {key!r} column value")
        return self.folder / name

    def has(self, key: str) -> bool:
        return bool(self.row.get(key))

    def image(self, key: str = "image") -> np.ndarray:
        return read_image(self.path(key))

    def float(self, key: str, default: float | None = None) -> float:
        v = self.row.get(key)
        if v in (None, ""):
            if default is None:
                raise ValueError(f"{self.folder / 'labels.csv'} row {self.index + 2}: no {key!r} value")
            return default
        try:
            return float(v)
        except ValueError:
            raise ValueError(f"{self.folder / 'labels.csv'} row {self.index + 2}: {key}={v!r} is not a number") from None


@dataclass
class LabelledSet:
    folder: Path
    items: list[LabelledImage]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.items)

    @property
    def actions(self) -> set[str]:
        return {i.action for i in self.items}


def read_image(path: str | Path, with_sha256: bool = False):
    """An image file as BGR uint8; a clear error naming the file otherwise. ``with_sha256``: ``(image,
    sha256)``, the SHA-256 of the very bytes decoded (read once: the file may be rewritten meanwhile)."""
    import hashlib

    import cv2

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such image file")
    data = p.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise ValueError(f"{p}: not a readable image (PNG, JPEG, BMP or TIFF)")
    return (img, hashlib.sha256(data).hexdigest()) if with_sha256 else img


def load_set(folder: str | Path, action: str | None = None) -> LabelledSet:
    f = Path(folder)
    csv_path = f / "labels.csv" if f.is_dir() else f
    if not csv_path.is_file():
        raise FileNotFoundError(f"{f}: no labels.csv (a labelled image set is a folder with labels.csv)")
    folder = csv_path.parent
    with open(csv_path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{csv_path}: no rows")
    for col in ("image", "complete"):
        if col not in rows[0]:
            raise ValueError(f"{csv_path}: missing column {col!r}")
    items = [LabelledImage(folder, r, i) for i, r in enumerate(rows)]
    if action is not None:
        for it in items:
            if it.action and it.action != action:
                raise ValueError(f"{csv_path}: row {it.index + 2} is a {it.action!r} sample, not {action!r}")
    meta = {}
    if (folder / "dataset.json").is_file():
        try:
            meta = json.loads((folder / "dataset.json").read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            meta = {}
    return LabelledSet(folder, items, meta)


def atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (the app's one atomic writer, :mod:`misen_app.io.atomic`)."""
    from misen_app.io.atomic import atomic_write_text as _write

    return _write(Path(path), text)
