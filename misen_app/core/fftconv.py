"""FFT convolution on ``scipy.fft`` alone: ``scipy.signal.fftconvolve``'s algorithm, step for step.

Why not ``scipy.signal.fftconvolve`` itself: importing ``scipy.signal`` pulls in ``scipy.stats`` and
``scipy.interpolate`` (about 1.9 s CPU in a fresh process on the 2-core test machine), which the
landmark finder paid on every cold ``misen landmarks`` run for one call (``landmarks.globe``). This
module repeats the library's steps (real FFTs padded to ``next_fast_len`` of the full output size, the
product, the inverse, the centred slice for ``mode="same"``), so results are bit-identical to
``scipy.signal.fftconvolve`` for real inputs (``tests/unit/test_fftconv.py`` checks that).

``binary_closing_fft``: a binary closing by a large point-symmetric structuring element (the ear-canal
search closes the head mask with a ball of 9^3 voxels) as two FFT convolutions with a threshold on the
neighbour counts, ~7x less CPU than ``scipy.ndimage.binary_closing`` (0.12 vs 0.81 s on the 2-mm mask of
a 512x512x300 CT) and the same voxels: the counts are integers computed in float64 (error ~1e-10) and
thresholded half a count away; out-of-array voxels count as background, as in scipy's default.
"""

from __future__ import annotations

import numpy as np


def fftconvolve(in1, in2, mode: str = "full") -> np.ndarray:
    """N-dimensional convolution of two real arrays by FFT; ``mode`` "full" | "same" | "valid" as in
    ``scipy.signal.fftconvolve`` (all axes)."""
    from scipy import fft as sp_fft

    in1, in2 = np.asarray(in1), np.asarray(in2)
    if in1.ndim != in2.ndim:
        raise ValueError("in1 and in2 should have the same dimensionality")
    if np.iscomplexobj(in1) or np.iscomplexobj(in2):
        raise TypeError("real inputs only")
    if mode not in ("full", "same", "valid"):
        raise ValueError("mode must be 'full', 'same' or 'valid'")
    if in1.size == 0 or in2.size == 0:
        return np.asarray([])
    s1, s2 = in1.shape, in2.shape
    axes = [a for a in range(in1.ndim) if s1[a] != 1 and s2[a] != 1]
    if mode == "valid" and not all(s1[a] >= s2[a] for a in axes):
        if all(s2[a] >= s1[a] for a in axes):
            in1, in2, s1, s2 = in2, in1, s2, s1      # convolution commutes (as scipy swaps them)
        else:
            raise ValueError("for 'valid' mode, one must be at least as large as the other in every dimension")
    shape = [max(s1[i], s2[i]) if i not in axes else s1[i] + s2[i] - 1 for i in range(in1.ndim)]
    if not axes:
        ret = in1 * in2
    else:
        if np.issubdtype(in1.dtype, np.integer) or in1.dtype == bool:
            in1 = in1.astype(np.float64)
        if np.issubdtype(in2.dtype, np.integer) or in2.dtype == bool:
            in2 = in2.astype(np.float64)
        fshape = [sp_fft.next_fast_len(shape[a], True) for a in axes]
        sp1 = sp_fft.rfftn(in1, fshape, axes=axes)
        sp2 = sp_fft.rfftn(in2, fshape, axes=axes)
        ret = sp_fft.irfftn(sp1 * sp2, fshape, axes=axes)
        ret = ret[tuple(slice(sz) for sz in shape)]
    if mode == "full":
        return ret.copy()
    if mode == "same":
        return _centered(ret, s1).copy()
    valid = [ret.shape[a] if a not in axes else s1[a] - s2[a] + 1 for a in range(ret.ndim)]
    return _centered(ret, valid).copy()


def _centered(arr: np.ndarray, newshape) -> np.ndarray:
    newshape = np.asarray(newshape)
    start = (np.array(arr.shape) - newshape) // 2
    return arr[tuple(slice(int(a), int(a + n)) for a, n in zip(start, newshape))]


def binary_closing_fft(mask: np.ndarray, structure: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.binary_closing(mask, structure)`` (``border_value`` 0) for a point-symmetric
    ``structure`` with odd sides, by FFT convolution (see the module docstring)."""
    from scipy import fft as sp_fft

    st = np.asarray(structure, bool)
    if st.ndim != np.ndim(mask) or any(n % 2 == 0 for n in st.shape) or not np.array_equal(st, np.flip(st)):
        raise ValueError("structure must be point-symmetric with odd sides and the mask's dimensionality")
    shape = [sp_fft.next_fast_len(s + k - 1, True) for s, k in zip(mask.shape, st.shape)]
    ker = sp_fft.rfftn(st.astype(np.float64), shape)
    half = [k // 2 for k in st.shape]
    crop = tuple(slice(h, h + s) for h, s in zip(half, mask.shape))

    def counts(x: np.ndarray) -> np.ndarray:
        return sp_fft.irfftn(sp_fft.rfftn(x.astype(np.float64), shape) * ker, shape)[crop]

    dilated = counts(np.asarray(mask, bool)) > 0.5
    return counts(dilated) > float(st.sum()) - 0.5
