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
from common.acoustics.geometry import ArrayGeometry

_CHUNK_PAIRS = 1 << 15  # (points × elements) per chunk: keeps the work arrays near cache size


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
    return amp * np.exp(1j * ph)


def _chunks(n_points: int, n_elements: int) -> list[slice]:
    step = max(1, _CHUNK_PAIRS // max(1, n_elements))
    return [slice(s, min(s + step, n_points)) for s in range(0, n_points, step)]


def _terms0(geom: ArrayGeometry, pts: np.ndarray) -> np.ndarray:
    """T[m, i] = D(n) e^{−ik r}/r for the points ``pts`` (m, 3)."""
    d = pts[:, None, :] - geom.centres_m[None, :, :]
    r = np.sqrt(np.einsum("mnc,mnc->mn", d, d))
    inv_r = 1.0 / r
    beta = 0.5 * geom.wavenumber_rad_m * geom.element_size_m
    dirv = directivity(geom.element_shape, beta, d[..., 0] * inv_r, d[..., 1] * inv_r)
    return (dirv * inv_r) * np.exp(-1j * geom.wavenumber_rad_m * r)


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
        out[sl] = _terms0(geom, pts[sl]) @ q
    return out


def _derivs_chunk(
    geom: ArrayGeometry, pts: np.ndarray, q: np.ndarray, order: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """p, ∇p and (order 2) ∇∇p summed over elements for one chunk of points."""
    k = geom.wavenumber_rad_m
    d = pts[:, None, :] - geom.centres_m[None, :, :]  # (m, N, 3)
    r = np.sqrt(np.einsum("mnc,mnc->mn", d, d))
    inv_r = 1.0 / r
    n = d * inv_r[..., None]
    beta = 0.5 * k * geom.element_size_m
    D, Dx, Dy, Dxx, Dxy, Dyy = directivity_and_derivatives(
        geom.element_shape, beta, n[..., 0], n[..., 1]
    )
    w = (inv_r * np.exp(-1j * k * r)) * q[None, :]  # G q, (m, N)
    g1 = -1j * k - inv_r  # G'/G
    eye = np.eye(3)
    # ∇n_a = (δ_ac − n_a n_c)/r for the in-plane components a = x, y.
    gnx = (eye[0][None, None, :] - n[..., 0:1] * n) * inv_r[..., None]
    gny = (eye[1][None, None, :] - n[..., 1:2] * n) * inv_r[..., None]
    grad_dir = Dx[..., None] * gnx + Dy[..., None] * gny  # ∇D, (m, N, 3)
    p = np.einsum("mn,mn->m", D, w)
    # ∇(D G) = G (D g1 n + ∇D)
    grad = np.einsum("mn,mnc->mc", w * D * g1, n) + np.einsum("mn,mnc->mc", w, grad_dir)
    if order < 2:
        return p, grad, None
    nn = n[..., :, None] * n[..., None, :]
    inv_r2 = inv_r * inv_r

    # ∇∇n_a = −(δ_ac n_d + δ_ad n_c + δ_cd n_a − 3 n_a n_c n_d)/r²
    def hess_n(a: int) -> np.ndarray:
        na = n[..., a][..., None, None]
        ea = eye[a]
        t = ea[None, None, :, None] * n[..., None, :] + n[..., :, None] * ea[None, None, None, :]
        t = t + na * eye[None, None] - 3.0 * na * nn
        return -t * inv_r2[..., None, None]

    hess_dir = (
        Dxx[..., None, None] * (gnx[..., :, None] * gnx[..., None, :])
        + Dxy[..., None, None]
        * (gnx[..., :, None] * gny[..., None, :] + gny[..., :, None] * gnx[..., None, :])
        + Dyy[..., None, None] * (gny[..., :, None] * gny[..., None, :])
        + Dx[..., None, None] * hess_n(0)
        + Dy[..., None, None] * hess_n(1)
    )
    # ∇∇(D G) = G [D ((g1² + 1/r²) n n + g1 (I − n n)/r) + g1 (n ∇D + ∇D n) + ∇∇D]
    wd = w * D
    cross = np.einsum("mn,mnij->mij", w * g1, n[..., :, None] * grad_dir[..., None, :])
    hess = (
        np.einsum("mn,mnij->mij", wd * (g1 * g1 + inv_r2) - wd * g1 * inv_r, nn)
        + np.einsum("mn,ij->mij", wd * g1 * inv_r, eye)
        + cross
        + np.swapaxes(cross, 1, 2)
    )
    hess = hess + np.einsum("mn,mnij->mij", w, hess_dir)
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
