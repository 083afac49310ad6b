"""``Volume.sample`` reads 8/16-bit integer CTs (the cached demo head is int16) without copying them to
float32 first: the values must be those of the float32 copy, for every interpolation order."""

from __future__ import annotations

import numpy as np
import pytest

from misen_app.core.volume import Volume


@pytest.mark.parametrize("dtype", [np.int16, np.uint8, np.uint16, np.int8])
def test_integer_volume_samples_like_its_float32_copy(dtype):
    rng = np.random.default_rng(0)
    info = np.iinfo(dtype)
    a = rng.integers(info.min, info.max, (30, 40, 50), endpoint=True).astype(dtype)
    geo = dict(spacing_ijk=(0.7, 0.8, 1.1), origin_lps=(3.0, -2.0, 1.0))
    v, w = Volume.from_spacing(a, **geo), Volume.from_spacing(a.astype(np.float32), **geo)
    p = rng.uniform(-5.0, 45.0, (800, 3))
    for order in (0, 1, 3):
        x, y = v.sample(p, order=order, outside=-1000.0), w.sample(p, order=order, outside=-1000.0)
        assert x.dtype == np.float64 and np.array_equal(x, y), order
    assert (v.sample(p) == -1000.0).sum() == 0 and np.isnan(v.sample(p)).any()  # outside -> NaN by default
