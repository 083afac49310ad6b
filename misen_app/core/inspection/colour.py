"""Colour conversions shared by the inspectors.

CIELAB uses OpenCV's sRGB -> L*a*b* (D65 white, float input: L* 0..100, a*/b* unscaled); it agrees with
``skimage.color.rgb2lab`` (D65) to ~0.01 and is ~10x faster, which matters for the 50 ms per-frame target.
The thesis converted with a D50 white *with* chromatic adaptation (MATLAB's ICC path), under which neutral
greys also have a* ~ b* ~ 0, so its Table 6 colours are comparable with ours; skimage's ``illuminant='D50'``
changes only the reference white and would shift neutral b* to about -19 (algorithms brief, section 5).
"""

from __future__ import annotations

import numpy as np


def to_bgr(image: np.ndarray) -> np.ndarray:
    """Any uint8 grey/BGR/BGRA frame -> BGR uint8."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected a grey or BGR image, got shape {img.shape}")
    return img


def bgr_to_lab(image: np.ndarray) -> np.ndarray:
    """BGR uint8 -> float32 CIELAB (L* 0..100)."""
    import cv2

    return cv2.cvtColor(to_bgr(image).astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)


def bgr_to_grey(image: np.ndarray) -> np.ndarray:
    """BGR uint8 -> float32 grey in [0, 1] (ITU-R BT.601 weights, as MATLAB's rgb2gray)."""
    import cv2

    return cv2.cvtColor(to_bgr(image), cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0


def delta_e76(lab1: np.ndarray, lab2: np.ndarray) -> float:
    """CIE 1976 colour difference (thesis Eq. 6.10)."""
    return float(np.linalg.norm(np.asarray(lab1, float) - np.asarray(lab2, float)))
