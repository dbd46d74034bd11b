"""Far-field directivity of one array element and its derivatives (exact closed forms).

The directivity is written as a function of the two in-plane direction cosines
``nx = (x − x_i)/r`` and ``ny = (y − y_i)/r`` from element i to the field point:

- square piston of side a (rectangular aperture, Fraunhofer):
  ``D = sinc(β nx) · sinc(β ny)``, ``sinc(u) = sin(u)/u``, ``β = k a / 2``;
- circular piston of diameter a:
  ``D = 2 J1(u)/u`` with ``u = β sinθ = β sqrt(nx² + ny²)``, ``β = k a / 2``.

Both are the exact formulas (no truncated series); the short Taylor series below are used
only within |u| < 1e-3 where the closed forms lose digits to cancellation, and there they
agree with the closed forms to double precision.

:func:`directivity_and_derivatives` returns D and its first and second partial derivatives
with respect to (nx, ny); the field module chains them through n(r) to get the analytic
gradient and Hessian of the pressure.
"""

from __future__ import annotations

import numpy as np
from scipy import special

_SMALL = 1e-3


def _sinc(u: np.ndarray) -> np.ndarray:
    """sin(u)/u (numpy's sinc is sin(πx)/(πx))."""
    return np.sinc(u / np.pi)


def _dsinc(u: np.ndarray) -> np.ndarray:
    """d/du [sin(u)/u] = (u cos u − sin u)/u²; series −u/3 + u³/30 near 0."""
    small = np.abs(u) < _SMALL
    us = np.where(small, 1.0, u)
    exact = (us * np.cos(us) - np.sin(us)) / (us * us)
    return np.where(small, -u / 3.0 + u**3 / 30.0, exact)


def _d2sinc(u: np.ndarray) -> np.ndarray:
    """d²/du² [sin(u)/u] = ((2 − u²) sin u − 2u cos u)/u³; series −1/3 + u²/10 near 0."""
    small = np.abs(u) < _SMALL
    us = np.where(small, 1.0, u)
    exact = ((2.0 - us * us) * np.sin(us) - 2.0 * us * np.cos(us)) / us**3
    return np.where(small, -1.0 / 3.0 + u * u / 10.0, exact)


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
        return _sinc(beta * nx) * _sinc(beta * ny)
    if shape == "circle":
        return _jinc_w(beta * beta * (nx * nx + ny * ny))[0]
    raise ValueError(f"element_shape = {shape!r}: must be square or circle")


def directivity_and_derivatives(
    shape: str, beta: float, nx: np.ndarray, ny: np.ndarray
) -> tuple[np.ndarray, ...]:
    """(D, ∂D/∂nx, ∂D/∂ny, ∂²D/∂nx², ∂²D/∂nx∂ny, ∂²D/∂ny²), each shaped like ``nx``."""
    if shape == "square":
        u, v = beta * nx, beta * ny
        su, sv = _sinc(u), _sinc(v)
        du, dv = _dsinc(u), _dsinc(v)
        return (
            su * sv,
            beta * du * sv,
            beta * su * dv,
            beta * beta * _d2sinc(u) * sv,
            beta * beta * du * dv,
            beta * beta * su * _d2sinc(v),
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
