"""Far-field directivity of one array element and its derivatives (exact closed forms).

The directivity is written as a function of the two in-plane direction cosines
``nx = (x − x_i)/r`` and ``ny = (y − y_i)/r`` from element i to the field point:

- square piston of side a (rectangular aperture, Fraunhofer):
  ``D = sinc(β nx) · sinc(β ny)``, ``sinc(u) = sin(u)/u``, ``β = k a / 2``;
- circular piston of diameter a:
  ``D = 2 J1(u)/u`` with ``u = β sinθ = β sqrt(nx² + ny²)``, ``β = k a / 2``.

Both are the exact formulas (no truncated series). Only where the closed forms lose digits
to cancellation (|u| < 0.5 for the sinc, |u| < 1e-3 for the Bessel form) their Taylor series
are used, carried far enough to be exact in double precision there. sin and cos come from
:mod:`common.acoustics.fastmath` (absolute error ≤ 2e-7).

:func:`directivity_and_derivatives` returns D and its first and second partial derivatives
with respect to (nx, ny); the field module chains them through n(r) to get the analytic
gradient and Hessian of the pressure.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import special

from common.acoustics.fastmath import sin_cos

_SMALL = 1e-3  # |u| below which the Bessel closed forms are replaced by their series
_SERIES_SINC = 0.5  # |u| below which sin(u)/u and its derivatives use their Taylor series

# Taylor coefficients of sin(u)/u = Σ (−1)^j u^{2j} / (2j + 1)!, j = 0..7: truncation error
# < 0.5^16/17! ≈ 4e-20 for |u| < 0.5, i.e. exact in double precision there.
_SINC_COEF = np.array([(-1.0) ** j / math.factorial(2 * j + 1) for j in range(8)])


def _sinc_series(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin(u)/u and its first two derivatives from the Taylor series (|u| < 0.5)."""
    u2 = u * u
    s = np.zeros_like(u)
    d1 = np.zeros_like(u)
    d2 = np.zeros_like(u)
    for j in range(len(_SINC_COEF) - 1, -1, -1):
        c = _SINC_COEF[j]
        s = s * u2 + c
        if j >= 1:
            d1 = d1 * u2 + 2 * j * c
            d2 = d2 * u2 + 2 * j * (2 * j - 1) * c
    return s, d1 * u, d2


def _sinc_all(u: np.ndarray, order: int) -> tuple[np.ndarray, ...]:
    """S(u) = sin(u)/u and, for order 2, S'(u) = (u cos u − sin u)/u² and
    S''(u) = ((2 − u²) sin u − 2u cos u)/u³ (closed forms; series for |u| < 0.5)."""
    small = np.abs(u) < _SERIES_SINC
    any_small = bool(np.any(small))
    us = np.where(small, 1.0, u) if any_small else u
    sn, cs = sin_cos(us)
    inv = 1.0 / us
    s = sn * inv
    if order == 0:
        if any_small:
            s[small] = _sinc_series(u[small])[0]
        return (s,)
    d1 = (cs - s) * inv
    d2 = ((2.0 - us * us) * sn - 2.0 * us * cs) * inv * inv * inv
    if any_small:
        ss, s1, s2 = _sinc_series(u[small])
        s[small], d1[small], d2[small] = ss, s1, s2
    return s, d1, d2


def _jinc_w(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F(w) = 2 J1(u)/u with u = sqrt(w), and dF/dw, d²F/dw².

    dF/dw = −J2(u)/u², d²F/dw² = J3(u)/(2u³) (from d/du[J_n(u)/u^n] = −J_{n+1}(u)/u^n).
    Series near 0: F = 1 − w/8 + w²/192, F' = −1/8 + w/96, F'' = 1/96.
    """
    u = np.sqrt(w)
    small = u < _SMALL
    us = np.where(small, 1.0, u)
    f = np.where(small, 1.0 - w / 8.0 + w * w / 192.0, 2.0 * special.j1(us) / us)
    f1 = np.where(small, -1.0 / 8.0 + w / 96.0, -special.jv(2, us) / us**2)
    f2 = np.where(small, 1.0 / 96.0 - w / 1536.0, special.jv(3, us) / (2.0 * us**3))
    return f, f1, f2


def directivity(shape: str, beta: float, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """D(nx, ny) for ``shape`` in {"square", "circle"}; ``beta = k a / 2`` (dimensionless)."""
    if shape == "square":
        return _sinc_all(beta * nx, 0)[0] * _sinc_all(beta * ny, 0)[0]
    if shape == "circle":
        return _jinc_w(beta * beta * (nx * nx + ny * ny))[0]
    raise ValueError(f"element_shape = {shape!r}: must be square or circle")


def directivity_and_derivatives(
    shape: str, beta: float, nx: np.ndarray, ny: np.ndarray
) -> tuple[np.ndarray, ...]:
    """(D, ∂D/∂nx, ∂D/∂ny, ∂²D/∂nx², ∂²D/∂nx∂ny, ∂²D/∂ny²), each shaped like ``nx``."""
    if shape == "square":
        su, du, ddu = _sinc_all(beta * nx, 2)
        sv, dv, ddv = _sinc_all(beta * ny, 2)
        return (
            su * sv,
            beta * du * sv,
            beta * su * dv,
            beta * beta * ddu * sv,
            beta * beta * du * dv,
            beta * beta * su * ddv,
        )
    if shape == "circle":
        b2 = beta * beta
        f, f1, f2 = _jinc_w(b2 * (nx * nx + ny * ny))
        b4 = 4.0 * b2 * b2
        return (
            f,
            2.0 * b2 * nx * f1,
            2.0 * b2 * ny * f1,
            b4 * nx * nx * f2 + 2.0 * b2 * f1,
            b4 * nx * ny * f2,
            b4 * ny * ny * f2 + 2.0 * b2 * f1,
        )
    raise ValueError(f"element_shape = {shape!r}: must be square or circle")
