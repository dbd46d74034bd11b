"""Phase quantisation to N-bit integer levels (what the FPGA boards take) and back.

Level ℓ of a ``bits``-bit phase stands for φ = 2π ℓ / 2^bits. Rounding to the nearest level
(modulo 2π) bounds the wrapped phase error by π / 2^bits (±0.7° at 8 bits).
"""

from __future__ import annotations

import math

import numpy as np


def _check_bits(bits: int) -> int:
    if isinstance(bits, bool) or not isinstance(bits, int | np.integer) or not 1 <= bits <= 16:
        raise ValueError(f"bits = {bits!r}: must be an integer in [1, 16]")
    return int(bits)


def quantise(phases: np.ndarray, bits: int = 8) -> np.ndarray:
    """Phases (rad, any range) -> levels (uint16) in [0, 2^bits), nearest level modulo 2π."""
    b = _check_bits(bits)
    ph = np.asarray(phases, dtype=float)
    if not np.all(np.isfinite(ph)):
        raise ValueError("phases: contains NaN or infinite values")
    n_levels = 1 << b
    lv = np.rint(np.mod(ph, 2.0 * math.pi) * (n_levels / (2.0 * math.pi))).astype(np.int64)
    return np.mod(lv, n_levels).astype(np.uint16)


def dequantise(levels: np.ndarray, bits: int = 8) -> np.ndarray:
    """Levels in [0, 2^bits) -> phases 2π ℓ / 2^bits (rad, float64 in [0, 2π))."""
    b = _check_bits(bits)
    lv = np.asarray(levels)
    if lv.dtype.kind not in "ui":
        raise ValueError(f"levels: dtype {lv.dtype}: expected integers")
    n_levels = 1 << b
    if lv.size and (lv.min() < 0 or lv.max() >= n_levels):
        raise ValueError(
            f"levels: range [{lv.min()}, {lv.max()}]: must lie in [0, {n_levels - 1}] for {b} bits"
        )
    return lv.astype(float) * (2.0 * math.pi / n_levels)
