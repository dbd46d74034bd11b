"""The one propagator: complex pressure of the array and its analytic derivatives.

Phase convention (ARCHITECTURE §2): element i is driven with cos(ω t + φ_i) and the
free-field complex pressure amplitude at r is

    p(r) = Σ_i A_i D(n_i) exp(i (φ_i − k r_i)) / r_i,        r_i = |r − c_i|,

with A_i = ``geom.source_pa_m`` (Pa·m) unless an amplitude vector is given, D the element
directivity (:mod:`common.acoustics.directivity`) and c_i the element centres in element order
(``i = iy * nx + ix``). The physical pressure is Re(p e^{iωt}). Under this sign the paper's
Eq. 3, φ_i = (k d_i) mod 2π, focuses on the point at distance d_i.

Every function here evaluates the same per-element term T_i(r) = D(n_i) e^{−ik r_i}/r_i
(and, on request, its gradient and Hessian, by the chain rule through r_i and the direction
cosines n_i = (r − c_i)/r_i) at many points at once, in chunks so the work arrays stay in cache.
Valid in the far field of one element (r_i ≫ a²/λ ≈ 1.6 mm for 1 mm elements); points must lie
in front of the array (z > 0).
"""

from __future__ import annotations

import numpy as np

from common.acoustics.directivity import directivity, directivity_and_derivatives
from common.acoustics.fastmath import expi_neg
from common.acoustics.geometry import ArrayGeometry

_CHUNK_PAIRS = 1 << 14  # (points × elements) per chunk: keeps the work arrays near cache size
# Sums over elements use einsum, not BLAS: a multithreaded BLAS matvec of this size is 5-100×
# slower than a plain loop when the 2 cores are shared with other processes.


def check_points(points: np.ndarray) -> np.ndarray:
    """Validate field points: (M, 3) (or one (3,) point), finite, metres, z > 0."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: shape {np.shape(points)}: expected (M, 3) in metres")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points: contains NaN or infinite coordinates")
    if pts.shape[0] and np.min(pts[:, 2]) <= 0.0:
        raise ValueError(
            f"points: z = {np.min(pts[:, 2])!r} m: field points must lie in front of the "
            "array (z > 0)"
        )
    return pts


def check_phases(geom: ArrayGeometry, phases: np.ndarray) -> np.ndarray:
    """Validate a phase vector: length N in element order, finite, radians."""
    ph = np.asarray(phases, dtype=float)
    if ph.shape != (geom.n_elements,):
        raise ValueError(
            f"phases: shape {ph.shape}: expected ({geom.n_elements},) in element order"
        )
    if not np.all(np.isfinite(ph)):
        raise ValueError("phases: contains NaN or infinite values")
    return ph


def source_vector(
    geom: ArrayGeometry, phases: np.ndarray, amplitude: float | np.ndarray | None = None
) -> np.ndarray:
    """q_i = A_i exp(i φ_i), Pa·m: what the per-element terms are weighted with."""
    ph = check_phases(geom, phases)
    if amplitude is None:
        amp: float | np.ndarray = geom.source_pa_m
    else:
        amp = np.asarray(amplitude, dtype=float)
        if amp.shape not in ((), (geom.n_elements,)):
            raise ValueError(
                f"amplitude: shape {amp.shape}: expected a scalar or ({geom.n_elements},) in Pa·m"
            )
        if not np.all(np.isfinite(amp)) or np.any(amp < 0):
            raise ValueError("amplitude: must be finite and non-negative (Pa·m)")
    return amp * expi_neg(-ph)


def _chunks(n_points: int, n_elements: int) -> list[slice]:
    step = max(1, _CHUNK_PAIRS // max(1, n_elements))
    return [slice(s, min(s + step, n_points)) for s in range(0, n_points, step)]


def _geometry_chunk(
    geom: ArrayGeometry, pts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(r, 1/r, nx, ny, nz), each (m, N), from the chunk's points to every element."""
    c = geom.centres_m
    dx = pts[:, 0:1] - c[None, :, 0]
    dy = pts[:, 1:2] - c[None, :, 1]
    dz = pts[:, 2:3] - c[None, :, 2]
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    inv_r = 1.0 / r
    return r, inv_r, dx * inv_r, dy * inv_r, dz * inv_r


def _terms0(geom: ArrayGeometry, pts: np.ndarray) -> np.ndarray:
    """T[m, i] = D(n) e^{−ik r}/r for the points ``pts`` (m, 3)."""
    r, inv_r, nx, ny, _ = _geometry_chunk(geom, pts)
    beta = 0.5 * geom.wavenumber_rad_m * geom.element_size_m
    dirv = directivity(geom.element_shape, beta, nx, ny)
    return (dirv * inv_r) * expi_neg(geom.wavenumber_rad_m * r)


def transfer_matrix(geom: ArrayGeometry, points: np.ndarray) -> np.ndarray:
    """H (M, N) complex with p = H @ q, q_i = A_i e^{iφ_i}: the propagator as a matrix, 1/m."""
    pts = check_points(points)
    out = np.empty((pts.shape[0], geom.n_elements), dtype=complex)
    for sl in _chunks(pts.shape[0], geom.n_elements):
        out[sl] = _terms0(geom, pts[sl])
    return out


def pressure(
    geom: ArrayGeometry,
    phases: np.ndarray,
    points: np.ndarray,
    amplitude: float | np.ndarray | None = None,
) -> np.ndarray:
    """Complex pressure amplitude p (M,) in Pa at ``points`` (M, 3) m; |p| is the peak pressure."""
    q = source_vector(geom, phases, amplitude)
    pts = check_points(points)
    out = np.empty(pts.shape[0], dtype=complex)
    for sl in _chunks(pts.shape[0], geom.n_elements):
        out[sl] = np.einsum("mn,n->m", _terms0(geom, pts[sl]), q)
    return out


def _derivs_chunk(
    geom: ArrayGeometry, pts: np.ndarray, q: np.ndarray, order: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """p, ∇p and (order 2) ∇∇p summed over elements for one chunk of points.

    With G = e^{−ikr}/r, g1 = G'/G = −ik − 1/r, n = (r − c)/r, D(nx, ny) and its partial
    derivatives Dx, Dy, Dxx, Dxy, Dyy, s = Dx nx + Dy ny, Q = Dxx nx² + 2 Dxy nx ny + Dyy ny²,
    the chain rule through ∇n_a = (e_a − n_a n)/r and
    ∇∇n_a = −(e_a n + n e_a + n_a I − 3 n_a n n)/r² gives, per element,

        ∇(D G)/G  = (D g1 − s/r) n + (Dx e_x + Dy e_y)/r,
        ∇∇(D G)/G = c_nn n n + c_I I + c_x (e_x n + n e_x) + c_y (e_y n + n e_y)
                    + (Dxx e_x e_x + Dxy (e_x e_y + e_y e_x) + Dyy e_y e_y)/r²,
        c_nn = D (g1² + 1/r² − g1/r) − 2 g1 s/r + (Q + 3 s)/r²,   c_I = D g1/r − s/r²,
        c_x = g1 Dx/r − (Dxx nx + Dxy ny + Dx)/r²,   c_y = g1 Dy/r − (Dxy nx + Dyy ny + Dy)/r²,

    so the sums over elements need only scalar and vector contractions (no 3 × 3 per pair).
    """
    k = geom.wavenumber_rad_m
    r, inv_r, nx, ny, nz = _geometry_chunk(geom, pts)
    beta = 0.5 * k * geom.element_size_m
    D, Dx, Dy, Dxx, Dxy, Dyy = directivity_and_derivatives(geom.element_shape, beta, nx, ny)
    w = (inv_r * expi_neg(k * r)) * q[None, :]  # G q, (m, N)
    g1 = -1j * k - inv_r
    s = Dx * nx + Dy * ny
    n3 = (nx, ny, nz)
    p = np.einsum("mn,mn->m", w, D)
    a = w * (D * g1 - s * inv_r)
    wr = w * inv_r
    grad = np.empty((pts.shape[0], 3), dtype=complex)
    for c in range(3):
        grad[:, c] = np.einsum("mn,mn->m", a, n3[c])
    grad[:, 0] += np.einsum("mn,mn->m", wr, Dx)
    grad[:, 1] += np.einsum("mn,mn->m", wr, Dy)
    if order < 2:
        return p, grad, None
    inv_r2 = inv_r * inv_r
    q_term = Dxx * nx * nx + 2.0 * Dxy * nx * ny + Dyy * ny * ny
    c_nn = w * (
        D * (g1 * g1 + inv_r2 - g1 * inv_r) - 2.0 * g1 * s * inv_r + (q_term + 3.0 * s) * inv_r2
    )
    c_i = w * (D * g1 * inv_r - s * inv_r2)
    c_x = w * (g1 * Dx * inv_r - (Dxx * nx + Dxy * ny + Dx) * inv_r2)
    c_y = w * (g1 * Dy * inv_r - (Dxy * nx + Dyy * ny + Dy) * inv_r2)
    wr2 = w * inv_r2
    hess = np.zeros((pts.shape[0], 3, 3), dtype=complex)
    for i in range(3):
        for j in range(i, 3):
            hess[:, i, j] = np.einsum("mn,mn->m", c_nn, n3[i] * n3[j])
    trace_term = np.einsum("mn->m", c_i)
    vx = [np.einsum("mn,mn->m", c_x, n3[j]) for j in range(3)]
    vy = [np.einsum("mn,mn->m", c_y, n3[j]) for j in range(3)]
    for i in range(3):
        hess[:, i, i] += trace_term
    # e_x v_xᵀ + v_x e_xᵀ and e_y v_yᵀ + v_y e_yᵀ, upper triangle only.
    hess[:, 0, 0] += 2.0 * vx[0]
    hess[:, 0, 1] += vx[1] + vy[0]
    hess[:, 0, 2] += vx[2]
    hess[:, 1, 1] += 2.0 * vy[1]
    hess[:, 1, 2] += vy[2]
    hess[:, 0, 0] += np.einsum("mn,mn->m", wr2, Dxx)
    hess[:, 0, 1] += np.einsum("mn,mn->m", wr2, Dxy)
    hess[:, 1, 1] += np.einsum("mn,mn->m", wr2, Dyy)
    for i in range(3):
        for j in range(i):
            hess[:, i, j] = hess[:, j, i]
    return p, grad, hess


def pressure_derivatives(
    geom: ArrayGeometry,
    phases: np.ndarray,
    points: np.ndarray,
    amplitude: float | np.ndarray | None = None,
    order: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Complex pressure p (M,) Pa, its analytic gradient (M, 3) Pa/m and, for ``order=2``
    (default), its Hessian (M, 3, 3) Pa/m² at ``points`` (M, 3) m; ``order=1`` skips the
    Hessian (returns None for it) for callers that only need ∇p (e.g. the Gor'kov potential)."""
    if order not in (1, 2):
        raise ValueError(f"order = {order!r}: must be 1 or 2")
    q = source_vector(geom, phases, amplitude)
    pts = check_points(points)
    m = pts.shape[0]
    p = np.empty(m, dtype=complex)
    grad = np.empty((m, 3), dtype=complex)
    hess = np.empty((m, 3, 3), dtype=complex) if order == 2 else None
    for sl in _chunks(m, geom.n_elements):
        pc, gc, hc = _derivs_chunk(geom, pts[sl], q, order)
        p[sl], grad[sl] = pc, gc
        if hess is not None:
            hess[sl] = hc
    return p, grad, hess
