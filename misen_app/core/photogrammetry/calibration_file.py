"""The calibration file (a contract: acceptance checks outside this repo write and read it).

JSON::

    {"format": "misen-calibration", "version": 1,
     "cameras": [{"id": "cam0", "image_size": [w, h], "K": [[fx,0,cx],[0,fy,cy],[0,0,1]],
                  "dist": [k1,k2,p1,p2,k3], "R": [[...3x3...]], "t": [tx,ty,tz], "rms_px": r}]}

OpenCV conventions (see :mod:`.camera_model`). Extra keys are kept (``pose_covariance``, ``rig``...).
:func:`read_calibration` validates everything and raises :class:`CalibrationFileError` naming the file
and the offending key; OpenCV FileStorage YAML/XML (single-camera ``camera_matrix`` /
``distortion_coefficients`` files, the stereo sample's ``M1 D1 M2 D2 R T``) is imported too.
Saves are atomic (temporary file, then rename).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from misen_app.core.photogrammetry.camera_model import CameraModel, session_identity

FORMAT = "misen-calibration"
VERSION = 1
DIST_LENGTHS = (4, 5, 8, 12, 14)


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used (the message names the file and the problem)."""


def _num_array(value: Any, shape: tuple, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: expected numbers of shape {list(shape)}") from None
    if a.shape != shape:
        raise CalibrationFileError(f"{where}: expected shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise CalibrationFileError(f"{where}: values must be finite")
    return a


def camera_from_dict(d: Any, where: str = "camera") -> CameraModel:
    """Validate one camera entry (the JSON contract) and build a :class:`CameraModel`."""
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{where}: expected an object")
    for key in ("id", "image_size", "K", "dist", "R", "t"):
        if key not in d:
            raise CalibrationFileError(f"{where}: missing key {key!r}")
    cid = d["id"]
    if not isinstance(cid, str) or not cid.strip():
        raise CalibrationFileError(f"{where}.id: expected a non-empty string")
    size = d["image_size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in size)
            or not all(float(v).is_integer() and 0 < v < 100000 for v in size)):
        raise CalibrationFileError(f"{where}.image_size: expected [width, height] as positive integers")
    K = _num_array(d["K"], (3, 3), f"{where}.K")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationFileError(f"{where}.K: focal lengths must be positive")
    if not (abs(K[1, 0]) < 1e-9 and abs(K[2, 0]) < 1e-9 and abs(K[2, 1]) < 1e-9 and abs(K[2, 2] - 1) < 1e-9):
        raise CalibrationFileError(f"{where}.K: expected [[fx,s,cx],[0,fy,cy],[0,0,1]]")
    try:
        dist = np.asarray(d["dist"], dtype=float).ravel()
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}.dist: expected a list of numbers") from None
    if len(dist) not in DIST_LENGTHS or not np.all(np.isfinite(dist)):
        raise CalibrationFileError(f"{where}.dist: expected {DIST_LENGTHS} finite coefficients "
                                   f"(k1,k2,p1,p2[,k3...]), got {len(dist)}")
    R = _num_array(d["R"], (3, 3), f"{where}.R")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise CalibrationFileError(f"{where}.R: not a rotation (orthonormal, det +1)")
    t = _num_array(d["t"], (3,), f"{where}.t")
    rms = d.get("rms_px")
    if rms is not None and (not isinstance(rms, (int, float)) or isinstance(rms, bool)
                            or not math.isfinite(rms) or rms < 0):
        raise CalibrationFileError(f"{where}.rms_px: expected a non-negative number or null")
    cov = d.get("pose_covariance")
    if cov is not None:
        cov = _num_array(cov, (6, 6), f"{where}.pose_covariance")
    extra = {k: v for k, v in d.items()
             if k not in ("id", "image_size", "K", "dist", "R", "t", "rms_px", "pose_covariance")}
    return CameraModel(id=cid, image_size=(int(size[0]), int(size[1])), K=K, dist=dist, R=R, t=t,
                       rms_px=None if rms is None else float(rms), pose_covariance=cov, extra=extra)


def calibration_from_dict(doc: Any) -> tuple[list[CameraModel], dict]:
    """Validate a whole document; returns (cameras, the document's other top-level keys)."""
    if not isinstance(doc, dict):
        raise CalibrationFileError("expected a JSON object")
    if doc.get("format") != FORMAT:
        raise CalibrationFileError(f"format: expected {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != VERSION:
        raise CalibrationFileError(f"version: this app reads version {VERSION}, got {doc.get('version')!r}")
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise CalibrationFileError("cameras: expected a non-empty list")
    out = [camera_from_dict(c, f"cameras[{i}]") for i, c in enumerate(cams)]
    ids = [c.id for c in out]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise CalibrationFileError(f"cameras: duplicate ids {dup}")
    return out, {k: v for k, v in doc.items() if k not in ("format", "version", "cameras")}


def calibration_to_dict(cameras: Sequence[CameraModel], **extra: Any) -> dict:
    doc = {"format": FORMAT, "version": VERSION, "cameras": [c.to_dict() for c in cameras]}
    doc["session"] = session_identity(cameras)
    doc.update(extra)
    return doc


def write_calibration(path, cameras: Sequence[CameraModel], **extra: Any) -> Path:
    """Write the JSON contract atomically."""
    path = Path(path)
    doc = calibration_to_dict(cameras, **extra)
    text = json.dumps(_plain(doc), indent=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def read_calibration(path) -> list[CameraModel]:
    """Read and validate a calibration (JSON contract, or OpenCV FileStorage .yml/.yaml/.xml)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(f"{path}: no such file")
    if path.suffix.lower() in (".yml", ".yaml", ".xml"):
        try:
            return import_opencv_yaml(path)
        except CalibrationFileError as exc:
            raise CalibrationFileError(f"{path}: {exc}") from None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CalibrationFileError(f"{path}: not a text file") from None
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    try:
        cams, _extra = calibration_from_dict(doc)
    except CalibrationFileError as exc:
        raise CalibrationFileError(f"{path}: {exc}") from None
    return cams


def import_opencv_yaml(path) -> list[CameraModel]:
    """OpenCV FileStorage calibration: ``camera_matrix``/``cameraMatrix``/``K`` + ``distortion_coefficients``/
    ``dist_coeffs``/``D`` (+ ``image_width``/``image_height``, optional ``R``/``T`` or ``rvec``/``tvec``),
    or the stereo sample's ``M1 D1 M2 D2`` (+ ``R T``, camera 2 relative to camera 1)."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise CalibrationFileError(f"not an OpenCV FileStorage file ({str(exc).strip()[:120]})") from None
    if not fs.isOpened():
        raise CalibrationFileError("not an OpenCV FileStorage file")

    def mat(*names):
        for n in names:
            node = fs.getNode(n)
            if not node.empty():
                m = node.mat()
                if m is not None:
                    return np.asarray(m, dtype=float)
        return None

    def real(*names):
        for n in names:
            node = fs.getNode(n)
            if not node.empty():
                return float(node.real())
        return None

    w, h = real("image_width", "width"), real("image_height", "height")
    size = mat("image_size", "imageSize")
    if (w is None or h is None) and size is not None and size.size == 2:
        w, h = float(size.ravel()[0]), float(size.ravel()[1])
    rms = real("avg_reprojection_error", "rms", "reprojection_error")
    cams: list[CameraModel] = []
    k1 = mat("camera_matrix", "cameraMatrix", "K", "M1")
    if k1 is None:
        fs.release()
        raise CalibrationFileError("no camera_matrix / cameraMatrix / K / M1 node")
    d1 = mat("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "D1")
    if d1 is None:
        d1 = np.zeros(5)
    if w is None or h is None:
        # OpenCV's stereo sample does not store the size; the principal point is about the centre
        w, h = round(2 * k1[0, 2] + 1), round(2 * k1[1, 2] + 1)
    r1, t1 = np.eye(3), np.zeros(3)
    k2 = mat("M2")
    if k2 is None:
        rv, tv = mat("rvec"), mat("tvec")
        r, t = mat("R"), mat("T", "t")
        if rv is not None:
            r = cv2.Rodrigues(rv.reshape(3, 1))[0]
            t = tv if tv is not None else t
        if r is not None and r.shape == (3, 3):
            r1 = r
        if t is not None and t.size == 3:
            t1 = t.ravel()
    base = {"image_size": [int(w), int(h)], "rms_px": rms, "imported_from": Path(path).name}
    cams.append(camera_from_dict({"id": "cam0", "K": k1.tolist(), "dist": d1.ravel().tolist(),
                                  "R": r1.tolist(), "t": list(t1), **base}, "cam0"))
    if k2 is not None:
        d2 = mat("D2")
        r, t = mat("R"), mat("T")
        if r is None or t is None:
            fs.release()
            raise CalibrationFileError("stereo file (M1/M2) without R and T")
        cams.append(camera_from_dict({"id": "cam1", "K": k2.tolist(),
                                      "dist": (d2 if d2 is not None else np.zeros(5)).ravel().tolist(),
                                      "R": r.tolist(), "t": t.ravel().tolist(), **base}, "cam1"))
    fs.release()
    return cams
