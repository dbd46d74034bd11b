"""Fast sine and cosine for the propagator's phases and directivity arguments.

numpy evaluates float64 sin/cos/exp in scalar libm code (~10-30 ns per value here) but
float32 ones in SIMD code (< 1 ns). The propagator needs sin/cos of k r (up to ~10³ rad) and of
the directivity argument (|u| < 10). We reduce the argument to [−π, π] in float64 (exact to
~1e-13 rad for these magnitudes) and then evaluate in float32: the absolute error of each
value is ≤ 2e-7, i.e. a relative pressure error of ~1e-7, far below anything physical
(8-bit phase quantisation alone is 1e-2 rad) and far below the model's own error (Gor'kov at
ka = 2-3.4). Results are returned as float64 arrays.
"""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


def reduce_angle(x: np.ndarray) -> np.ndarray:
    """x − 2π·round(x/2π): the same angle in [−π, π] (rad), float64."""
    return x - _TWO_PI * np.rint(x * _INV_TWO_PI)


def sin_cos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin x, cos x) as float64 arrays, absolute error ≤ 2e-7 (see module doc)."""
    f = reduce_angle(np.asarray(x, dtype=float)).astype(np.float32)
    return np.sin(f).astype(float), np.cos(f).astype(float)


def expi_neg(x: np.ndarray) -> np.ndarray:
    """exp(−i x) as complex128, from :func:`sin_cos`."""
    s, c = sin_cos(x)
    out = np.empty(s.shape, dtype=complex)
    out.real = c
    out.imag = -s
    return out


def wrap_phase(x: np.ndarray) -> np.ndarray:
    """x modulo 2π in [0, 2π), rad (x − 2π⌊x/2π⌋: 6× faster than np.mod for float64)."""
    r = x - _TWO_PI * np.floor(x * _INV_TWO_PI)
    r[r >= _TWO_PI] -= _TWO_PI  # x just below a multiple of 2π can round up to exactly 2π
    return r


def atan2_fast(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """arctan2(y, x) in float32 SIMD code, returned as float64 (absolute error ≤ 5e-7 rad)."""
    return np.arctan2(y.astype(np.float32), x.astype(np.float32)).astype(float)
