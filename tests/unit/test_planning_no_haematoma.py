"""The haematoma preset on a head without a haematoma says "no haematoma found" at once: the seed's
neighbourhood is checked before any whole-volume work (smoothing, bone distance map, labelling), and a
speck of in-range voxels is not planned as a haematoma (issue 13, finding 4: 29 s to say nothing)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from misen_app.core.planning import presets
from misen_app.core.volume import Volume

head = pytest.importorskip("misen_app.phantoms.head")


@pytest.fixture(scope="module")
def no_haematoma_phantom():
    return head.generate_head_phantom(head.HeadPhantomParams(spacing_mm=2.0, rows=128, columns=128, seed=5))


def _record_sizes(monkeypatch):
    sizes = []
    for name in ("distance_transform_edt", "label", "gaussian_filter"):
        real = getattr(ndimage, name)

        def spy(a, *args, _real=real, **kw):
            sizes.append(np.asarray(a).size)
            return _real(a, *args, **kw)

        monkeypatch.setattr(ndimage, name, spy)
    return sizes


def test_no_haematoma_found_without_whole_volume_work(no_haematoma_phantom, monkeypatch):
    ph = no_haematoma_phantom
    assert ph.params.haematoma is None
    pts = ph.ground_truth["points"]
    seeds = [pts[k] for k in pts if k.startswith("ventricle") or k.startswith("foramen")][:2]
    brain = np.asarray(pts[next(k for k in pts if k.startswith("foramen"))], float) + [0.0, 30.0, 25.0]
    seeds.append(brain)  # white/grey matter above and behind the ventricles
    lm = {k: np.asarray(v, float) for k, v in ph.ground_truth["landmarks"].items()}
    sizes = _record_sizes(monkeypatch)
    for seed in seeds:
        with pytest.raises(presets.NoHaematomaError, match="no haematoma found"):
            presets.propose_haematoma(ph.volume, seed, landmarks=lm)
    assert sizes, "the neighbourhood check ran"
    assert max(sizes) < ph.volume.array.size / 50  # before: three passes over the whole volume per seed


def test_a_speck_in_range_is_not_a_haematoma():
    arr = np.zeros((30, 30, 30), np.float32)
    arr[13:16, 13:16, 13:16] = 75.0  # 27 voxels of 1 mm: 0.027 mL
    vol = Volume.from_spacing(arr, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(presets.NoHaematomaError, match=r"no haematoma found at the seed: only \d+ mm3"):
        presets.propose_haematoma(vol, (14.0, 14.0, 14.0), hu_range=(40.0, 90.0))
    arr[5:25, 5:25, 5:25] = 75.0  # 8 mL of it: a haematoma, planned
    prop = presets.propose_haematoma(vol, (14.0, 14.0, 14.0), hu_range=(40.0, 90.0))
    assert 6.0 < prop.volume_ml < 9.0
