"""Check the desktop build's screenshot (packaging/smoke_test_app.sh): the app said it loaded the demo
case without errors, the picture is the window (not tiny, not one colour), the slice views show a
head (many pixels of soft-tissue/bone grey) and the 3D view its skin surface (skin-coloured pixels). Exit 0 if it passes, 1 with the reason if not."""

import json
import sys

import numpy as np
from PIL import Image


def main(shot: str, summary: str) -> int:
    info = json.load(open(summary))
    problems = []
    if not info.get("loaded"):
        problems.append(f"the demo case did not load: {info}")
    if info.get("errors"):
        problems.append(f"errors shown: {info['errors']}")
    img = np.asarray(Image.open(shot).convert("RGB"), dtype=np.float32)
    h, w, _ = img.shape
    if w < 800 or h < 500:
        problems.append(f"screenshot is only {w}x{h}")
    grey = img.mean(axis=2)
    if grey.std() < 10:
        problems.append(f"screenshot looks blank (grey SD {grey.std():.1f})")
    # CT in the brain window: a head has large uncoloured (R=G=B) areas of mid to light grey, with the
    # noise of a CT (many grey levels), not the few flat greys of a widget
    neutral = (np.ptp(img, axis=2) < 6) & (grey > 70) & (grey < 250)
    frac = float(neutral.mean())
    levels = len(np.unique(grey[neutral].astype(int)))
    if frac < 0.03 or levels < 60:
        problems.append(f"no head in the slice views ({frac:.1%} of the window in CT grey, {levels} grey levels)")
    # the 3D view: the demo head's skin isosurface is drawn in a warm skin colour
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    skin = float(((r > 150) & (r - b > 40) & (r >= g) & (g > b)).mean())
    if skin < 0.01:
        problems.append(f"no skin surface in the 3D view ({skin:.2%} of the window in skin colour)")
    print(f"check: {w}x{h}, grey SD {grey.std():.1f}, {frac:.1%} CT grey in {levels} levels, {skin:.1%} skin; "
          f"panels: {info.get('panel_errors') or 'all loaded'}")
    for p in problems:
        print(f"check: FAIL {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
