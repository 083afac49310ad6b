"""``core.fftconv``: scipy.signal.fftconvolve and ndimage.binary_closing results without their costs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from misen_app.core.fftconv import binary_closing_fft, fftconvolve


@pytest.mark.parametrize("mode", ["full", "same", "valid"])
@pytest.mark.parametrize("shapes", [((23, 19, 17), (7, 7, 7)), ((20, 21, 22), (5, 3, 7)), ((31,), (6,)),
                                    ((9, 8), (9, 8)), ((5, 6), (7, 8))])
def test_fftconvolve_is_scipy_signal_bit_for_bit(mode, shapes):
    signal = pytest.importorskip("scipy.signal")
    rng = np.random.default_rng(sum(shapes[0]) + len(mode))
    a = (rng.uniform(size=shapes[0]) > 0.5).astype(np.float32)      # as the globe search: float32 indicator
    b = rng.uniform(size=shapes[1])                                 # float64 kernel
    ref = signal.fftconvolve(a, b, mode=mode)
    got = fftconvolve(a, b, mode=mode)
    assert got.dtype == ref.dtype and got.shape == ref.shape
    np.testing.assert_array_equal(got, ref)


def test_fftconvolve_known_answer_and_errors():
    np.testing.assert_allclose(fftconvolve([1.0, 2.0, 3.0], [0.0, 1.0, 0.5]), [0.0, 1.0, 2.5, 4.0, 1.5], atol=1e-12)
    with pytest.raises(ValueError):
        fftconvolve(np.ones((3, 3)), np.ones(3))
    with pytest.raises(ValueError):
        fftconvolve(np.ones(3), np.ones(3), mode="nearest")


def _ball(r):
    z, y, x = np.ogrid[-r:r + 1, -r:r + 1, -r:r + 1]
    return (x * x + y * y + z * z) <= r * r


@pytest.mark.parametrize("r", [1, 2, 4])
def test_binary_closing_fft_is_ndimage_closing(r):
    rng = np.random.default_rng(r)
    m = ndimage.gaussian_filter(rng.uniform(size=(30, 34, 28)), 2.0) > 0.5
    m[0, 5:9, 5:9] = True                        # touching the border: outside counts as background
    st = _ball(r)
    np.testing.assert_array_equal(binary_closing_fft(m, st), ndimage.binary_closing(m, structure=st))


def test_binary_closing_fft_2d_and_a_known_gap():
    m = np.zeros((12, 20), bool)
    m[3:9, 2:8] = True
    m[3:9, 9:16] = True                          # one-column gap at column 8
    st = np.ones((3, 3), bool)
    out = binary_closing_fft(m, st)
    assert out[5, 8] and not out[0, 8]
    np.testing.assert_array_equal(out, ndimage.binary_closing(m, structure=st))
    with pytest.raises(ValueError):
        binary_closing_fft(m, np.ones((2, 3), bool))     # even side
    with pytest.raises(ValueError):
        binary_closing_fft(m, np.array([[1, 1, 0]], bool))  # not point-symmetric
