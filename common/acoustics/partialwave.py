"""Partial-wave (spherical-harmonic) radiation force on a fluid or elastic sphere of any ka.

Valid for any size parameter ka (the project's particles have ka = 2-3.4 at 2.3 MHz), in the
regime of :mod:`common.acoustics.scattering` (inviscid host, linear acoustics, sphere outside
every source, free field) and of the project's propagator (far field of each element,
:mod:`common.acoustics.field`). It reduces to Gor'kov's −∇U as ka → 0 (tested to 1 %).

**Convention.** The project's complex pressure p is e^{+iωt} with p ∝ e^{−ikR}/R (ARCHITECTURE
§2). Everything here works with its complex conjugate p̄ (the e^{−iωt} amplitude of the same
physical field, outgoing waves h_n^(1)), so that the literature's scattering coefficients s_n
(:mod:`common.acoustics.scattering`) apply unchanged. A test fails if this conjugation is left
out (a travelling wave would then pull the sphere towards its source).

**Incident field about the sphere's centre r0** (regular expansion, |r − r0| < distance to the
nearest element):

    p̄_inc(r0 + ρ) = Σ_{n ≤ L} Σ_{|m| ≤ n} a_nm j_n(kρ) Y_nm(ρ̂),

Y_nm orthonormal with the Condon-Shortley phase (scipy's ``sph_harm_y``). Each element i is
the project's point source with directivity, p̄_i = conj(q_i) D(n_i) e^{ikR}/R with
q_i = A_i e^{iφ_i}; e^{ikR}/R = ik h_0^(1)(kR), and the addition theorem (e.g. Gumerov &
Duraiswami 2004, Eq. 2.1.28; s = c_i − r0)

    h_0^(1)(k|ρ − s|) = 4π Σ_nm j_n(kρ) Y_nm(ρ̂) h_n^(1)(ks) conj(Y_nm(ŝ)),   ρ < s,

give, for a directivity frozen at the direction n_i0 from element i to the centre,
a_nm = Σ_i conj(q_i) D(n_i0) · 4π i k h_n^(1)(k s_i) conj(Y_nm(ŝ_i)). Frozen, the pattern is off
by up to |∂D/∂n| ρ/R ≈ 1.5 % across the sphere (measured on the field, and 2-18 % on a
small-ka force against Gor'kov), so the directivity is carried to first order:
D(n) ≈ D(n_i0) + g_i·ρ with g_i = ∇D at r0 (⊥ n_i0), and g·ρ G = R g·(n − n_i0) G with
n G = −∂_c G/(ik − 1/R) (G = e^{ikR}/R, c the source position), i.e. a source dipole, an exact
Helmholtz solution. Its coefficients are those of weighted monopole sums b^(a) differentiated
with respect to the source position, −k Σ_a G_a b^(a) (:func:`gradient_operators`). The
expansion then reproduces the propagator's conj(p) to ~2e-4 at 0.35 mm from the centre, and
the small-ka force equals Gor'kov's from the propagator's analytic ∇p, ∇∇p to ≤ 3e-4 (tested
to 1e-3 and 1 %); the remaining error is second order in the directivity's change.

**Force** (Sapozhnikov & Bailey 2013, JASA 133, 661; Silva 2011, JASA 130, 3541; in the
spherical-harmonic form also used by the levitate package), with S_n = 1 + 2 s_n,
ψ_n = i (S_n conj(S_{n+1}) − 1), κ0 = 1/(ρ0 c0²), C = κ0 / (8 k²):

    F_z = C Re Σ_nm −2 sqrt((n+m+1)(n−m+1) / ((2n+1)(2n+3))) ψ_n a_nm conj(a_{n+1,m}),
    F_x + i F_y = C Σ_nm [ sqrt((n+m+1)(n+m+2) / ((2n+1)(2n+3))) ψ_n a_nm conj(a_{n+1,m+1})
                           − conj(…ψ_n) conj(a_{n,−m}) a_{n+1,−m−1} ],

n = 0 … L − 1. For a plane wave it gives Hasegawa & Yosioka's (1969) force function exactly
(tested), and it equals the momentum-flux integral of the total field over a sphere around the
particle (tested).

**Orders.** L = ceil(ka) + 5 by default (:func:`default_order`; PS 400-520 µm: L = 7-8,
PDMS 500-700 µm: L = 8-9). In an array field the force at L differs from L + 6 by 9e-8 (PS
520 µm, L = 8) and 4e-10 (PDMS 700 µm, L = 9) of |F|; at L = ceil(ka) + 1 by 1e-1 and 4e-2;
the error falls ~30× per order (tested).

**Gradient.** The Jacobian ∂F_a/∂x_b (and the stiffness K_a = −∂F_a/∂x_a) is analytic: F is
sesquilinear in a, and ∂a/∂r0 are the coefficients of ∇p̄, obtained from a to one order higher
by the regular wave functions' gradient recurrences (:func:`gradient_operators`). The same
operators translate the expansion (Taylor series of the translation, :func:`translate_
coefficients`), which :class:`PartialWaveCache` uses to give the simulator the force near an
anchor point without summing over the 2500 elements again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import sparse

from common.acoustics.directivity import directivity_and_derivatives
from common.acoustics.field import check_points, source_vector
from common.acoustics.forcebase import ForceModelBase
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import Material, Particle
from common.acoustics.scattering import SphereElastic, scattering_coefficients
from common.rig import MediumConfig

REANCHOR_M = 50e-6  # cache ball radius: k·50 µm = 0.49 rad
TAYLOR_TERMS = 6  # (0.49)^7/7! ≈ 1.4e-6: translation error of the coefficients at the rim
_CHUNK_PAIRS = 1 << 13  # (points × elements) per chunk of the beam-coefficient sums


def n_coefficients(order: int) -> int:
    """Number of (n, m) pairs with n ≤ ``order``: (L + 1)²."""
    return (order + 1) ** 2


def index(n: int, m: int) -> int:
    """Flat index of (n, m) in a coefficient vector: n² + n + m."""
    return n * n + n + m


def default_order(ka: float) -> int:
    """Truncation order L = ceil(ka) + 5 (module docstring; convergence tested)."""
    return math.ceil(ka) + 5


def legendre_normalised(order: int, cos_t: np.ndarray, sin_t: np.ndarray) -> np.ndarray:
    """P̄_nm(cos θ) for 0 ≤ m ≤ n ≤ L, shape (L + 1, L + 1, *cos_t.shape), zero for m > n.

    Normalised so that Y_nm(θ, φ) = P̄_nm(cos θ) e^{imφ} is orthonormal on the sphere, with the
    Condon-Shortley phase (scipy's convention). Standard stable recurrences:
    P̄_00 = 1/sqrt(4π), P̄_mm = −sqrt((2m+1)/(2m)) sin θ P̄_{m−1,m−1},
    P̄_{m+1,m} = sqrt(2m+3) cos θ P̄_mm,
    P̄_nm = sqrt((4n²−1)/(n²−m²)) [cos θ P̄_{n−1,m} − sqrt(((n−1)²−m²)/(4(n−1)²−1)) P̄_{n−2,m}].
    """
    out = np.zeros((order + 1, order + 1, *np.shape(cos_t)))
    out[0, 0] = 1.0 / math.sqrt(4.0 * math.pi)
    for m in range(1, order + 1):
        out[m, m] = -math.sqrt((2 * m + 1) / (2.0 * m)) * sin_t * out[m - 1, m - 1]
    for m in range(order):
        out[m + 1, m] = math.sqrt(2 * m + 3) * cos_t * out[m, m]
        for n in range(m + 2, order + 1):
            a = math.sqrt((4.0 * n * n - 1.0) / (n * n - m * m))
            b = math.sqrt(((n - 1.0) ** 2 - m * m) / (4.0 * (n - 1.0) ** 2 - 1.0))
            out[n, m] = a * (cos_t * out[n - 1, m] - b * out[n - 2, m])
    return out


def sph_harm(order: int, directions: np.ndarray) -> np.ndarray:
    """Y_nm(r̂) (M, (L + 1)²) for unit or non-unit vectors ``directions`` (M, 3), flat index
    n² + n + m; Y_{n,−m} = (−1)^m conj(Y_nm)."""
    d = np.atleast_2d(np.asarray(directions, dtype=float))
    r = np.linalg.norm(d, axis=1)
    rho = np.hypot(d[:, 0], d[:, 1])
    cos_t, sin_t = d[:, 2] / r, rho / r
    e_iphi = np.where(rho > 0, (d[:, 0] + 1j * d[:, 1]) / np.where(rho > 0, rho, 1.0), 1.0)
    p = legendre_normalised(order, cos_t, sin_t)
    out = np.empty((d.shape[0], n_coefficients(order)), dtype=complex)
    for n in range(order + 1):
        for m in range(n + 1):
            y = p[n, m] * e_iphi**m
            out[:, index(n, m)] = y
            out[:, index(n, -m)] = (-1) ** m * np.conj(y)
    return out


def hankel1(order: int, x: np.ndarray) -> np.ndarray:
    """h_n^(1)(x) = j_n + i y_n, n = 0..L, shape (L + 1, *x.shape), real x ≫ L not required:
    upward recurrence h_{n+1} = (2n+1)/x h_n − h_{n−1} from h_{−1} = e^{ix}/x,
    h_0 = −i e^{ix}/x (stable upwards: y_n dominates)."""
    x = np.asarray(x, dtype=float)
    e = np.exp(1j * x) / x
    out = np.empty((order + 1, *x.shape), dtype=complex)
    out[0] = -1j * e
    prev = e
    inv_x = 1.0 / x
    for n in range(order):
        nxt = (2 * n + 1) * inv_x * out[n] - prev
        prev = out[n]
        out[n + 1] = nxt
    return out


def _array_coefficients_chunk(
    geom: ArrayGeometry, weights: np.ndarray, pts: np.ndarray, order: int
) -> np.ndarray:
    """a_nm (m, (L+1)²) for a chunk of sphere centres (module docstring), directivity to
    first order: (4, m, (L+2)²) sums [monopole, u_x, u_y, u_z] are formed at order L + 1 and
    combined as a = A_0 − k Σ_a G_a A_a."""
    k = geom.wavenumber_rad_m
    big = order + 1
    c = geom.centres_m
    sx = c[None, :, 0] - pts[:, 0:1]  # s = c_i − r0, (m, N)
    sy = c[None, :, 1] - pts[:, 1:2]
    sz = c[None, :, 2] - pts[:, 2:3]
    rho2 = sx * sx + sy * sy
    d = np.sqrt(rho2 + sz * sz)
    inv_d = 1.0 / d
    rho = np.sqrt(rho2)
    cos_t, sin_t = sz * inv_d, rho * inv_d
    # n = (r0 − c)/R = −ŝ: direction from the element to the sphere's centre
    nx, ny, nz = -sx * inv_d, -sy * inv_d, -sz * inv_d
    beta = 0.5 * k * geom.element_size_m
    dv, dx, dy, _, _, _ = directivity_and_derivatives(geom.element_shape, beta, nx, ny)
    # g = ∇_r D at r0 = (D_x (e_x − n_x n) + D_y (e_y − n_y n))/R;  u = −R g / (ik − 1/R)
    sn = dx * nx + dy * ny
    fac = -1.0 / (1j * k - inv_d)  # −R/(ik − 1/R) · (1/R): g carries the 1/R
    gx, gy, gz = (dx - sn * nx) * fac, (dy - sn * ny) * fac, -sn * nz * fac
    w = (4.0 * math.pi * 1j * k) * weights[None, :]  # (m, N)
    wts = np.stack([w * dv, w * gx, w * gy, w * gz])  # (4, m, N)
    safe = np.where(rho > 0, rho, 1.0)
    e_miphi = np.where(rho > 0, (sx - 1j * sy) / safe, 1.0)  # e^{−iφ}
    h = hankel1(big, k * d)  # (L+2, m, N)
    p = legendre_normalised(big, cos_t, sin_t)
    acc = np.empty((4, pts.shape[0], n_coefficients(big)), dtype=complex)
    em = np.ones_like(e_miphi)
    pos_idx, neg_idx = _index_tables(big)
    for m in range(big + 1):
        # a_{n,m} = Σ w h_n P̄_nm e^{−imφ};  a_{n,−m} = (−1)^m Σ w h_n P̄_nm e^{+imφ}
        hp = h[m:] * p[m:, m]  # (L+2−m, m, N)
        if m == 0:
            acc[:, :, pos_idx[0]] = np.einsum("nme,wme->wmn", hp, wts)
            em = e_miphi
            continue
        both = np.concatenate([wts * em, (-1) ** m * (wts * np.conj(em))])
        res = np.einsum("nme,wme->wmn", hp, both)
        acc[:, :, pos_idx[m]] = res[:4]
        acc[:, :, neg_idx[m]] = res[4:]
        em = em * e_miphi
    ops = gradient_operators(big)
    out = acc[0, :, : n_coefficients(order)].copy()
    for a in range(3):
        out -= k * (ops[a] @ acc[1 + a].T).T
    return out


@lru_cache(maxsize=32)
def _index_tables(order: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Flat indices of (n, m) and (n, −m), n = m..L, per m."""
    pos = [np.array([index(n, m) for n in range(m, order + 1)]) for m in range(order + 1)]
    neg = [np.array([index(n, -m) for n in range(m, order + 1)]) for m in range(order + 1)]
    return pos, neg


def array_coefficients(
    geom: ArrayGeometry,
    phases: np.ndarray,
    centres_m: np.ndarray,
    order: int,
    amplitude: float | np.ndarray | None = None,
) -> np.ndarray:
    """Beam coefficients a_nm (M, (L + 1)²), Pa, of conj(p) about each of ``centres_m`` (M, 3)
    for the array driven with ``phases`` (module docstring; same q_i as the propagator)."""
    q = source_vector(geom, phases, amplitude)
    pts = check_points(centres_m)
    out = np.empty((pts.shape[0], n_coefficients(order)), dtype=complex)
    step = max(1, _CHUNK_PAIRS // geom.n_elements)
    for s in range(0, pts.shape[0], step):
        sl = slice(s, min(s + step, pts.shape[0]))
        out[sl] = _array_coefficients_chunk(geom, np.conj(q), pts[sl], order)
    return out


def plane_wave_coefficients(
    order: int, k: float, direction: np.ndarray, centre_m: np.ndarray, p0: complex = 1.0
) -> np.ndarray:
    """a_nm ((L + 1)²,) of conj(p) for the project-convention travelling wave
    p = p0 e^{−ik ê·r} (e^{+iωt}: it propagates along ê), about ``centre_m``:
    conj(p) = conj(p0) e^{ik ê·r} = conj(p0) e^{ik ê·r0} Σ 4π i^n j_n(kρ) Y_nm(ρ̂) conj(Y_nm(ê))."""
    e = np.asarray(direction, dtype=float)
    e = e / np.linalg.norm(e)
    y = sph_harm(order, e[None, :])[0]
    n = np.concatenate([[n] * (2 * n + 1) for n in range(order + 1)])
    phase = np.exp(1j * k * float(e @ np.asarray(centre_m, dtype=float)))
    return np.conj(p0) * phase * 4.0 * math.pi * (1j**n) * np.conj(y)


@dataclass(frozen=True)
class _Ladder:
    """Index arrays and order weights of the force sums for truncation order L."""

    nm: np.ndarray  # idx(n, m)
    n1m: np.ndarray  # idx(n+1, m)
    n1m1: np.ndarray  # idx(n+1, m+1)
    nmm: np.ndarray  # idx(n, −m)
    n1mm1: np.ndarray  # idx(n+1, −m−1)
    n: np.ndarray  # n of each term
    wz: np.ndarray  # −2 sqrt((n+m+1)(n−m+1)/((2n+1)(2n+3)))
    wxy: np.ndarray  # sqrt((n+m+1)(n+m+2)/((2n+1)(2n+3)))


@lru_cache(maxsize=32)
def _ladder(order: int) -> _Ladder:
    rows = [(n, m) for n in range(order) for m in range(-n, n + 1)]
    n = np.array([r[0] for r in rows])
    m = np.array([r[1] for r in rows])
    den = (2 * n + 1) * (2 * n + 3)
    return _Ladder(
        nm=n * n + n + m,
        n1m=(n + 1) ** 2 + (n + 1) + m,
        n1m1=(n + 1) ** 2 + (n + 1) + m + 1,
        nmm=n * n + n - m,
        n1mm1=(n + 1) ** 2 + (n + 1) - m - 1,
        n=n,
        wz=-2.0 * np.sqrt((n + m + 1) * (n - m + 1) / den),
        wxy=np.sqrt((n + m + 1) * (n + m + 2) / den),
    )


def _force_bilinear(
    u: np.ndarray, v: np.ndarray, pz: np.ndarray, pxy: np.ndarray, lad: _Ladder
) -> tuple[np.ndarray, np.ndarray]:
    """(B_z, B_xy) (M,) complex, linear in ``u`` and antilinear in ``v``, such that
    F_z = Re B_z(a, a) and F_x + i F_y = B_xy(a, a) (module docstring)."""
    bz = np.einsum("t,mt,mt->m", pz, u[:, lad.nm], np.conj(v[:, lad.n1m]))
    bxy = np.einsum("t,mt,mt->m", pxy, u[:, lad.nm], np.conj(v[:, lad.n1m1])) - np.einsum(
        "t,mt,mt->m", np.conj(pxy), np.conj(v[:, lad.nmm]), u[:, lad.n1mm1]
    )
    return bz, bxy


def _force_weights(
    s: np.ndarray, order: int, k: float, medium: MediumConfig
) -> tuple[np.ndarray, np.ndarray, _Ladder]:
    lad = _ladder(order)
    big_s = 1.0 + 2.0 * s[: order + 1]
    psi = 1j * (big_s[:-1] * np.conj(big_s[1:]) - 1.0)  # (L,)
    c = 1.0 / (medium.density_kg_m3 * medium.sound_speed_m_s**2) / (8.0 * k * k)
    return c * lad.wz * psi[lad.n], c * lad.wxy * psi[lad.n], lad


def _order_of(a: np.ndarray) -> int:
    order = round(math.sqrt(a.shape[-1])) - 1
    if n_coefficients(order) != a.shape[-1]:
        raise ValueError(f"coefficient vector of length {a.shape[-1]}: not (L + 1)²")
    return order


def force_from_coefficients(
    a: np.ndarray, s: np.ndarray, k: float, medium: MediumConfig
) -> np.ndarray:
    """Radiation force (M, 3) N from beam coefficients ``a`` (M, (L+1)²) Pa of conj(p) and
    scattering coefficients ``s`` (≥ L+1,) (e^{−iωt}); module docstring for the formula."""
    a = np.atleast_2d(a)
    order = _order_of(a)
    if s.shape[0] < order + 1:
        raise ValueError(f"force_from_coefficients: order {order} needs {order + 1} s_n")
    pz, pxy, lad = _force_weights(s, order, k, medium)
    bz, bxy = _force_bilinear(a, a, pz, pxy, lad)
    return np.stack([bxy.real, bxy.imag, bz.real], axis=1)


def jacobian_from_coefficients(
    a: np.ndarray, grad_a: np.ndarray, s: np.ndarray, k: float, medium: MediumConfig
) -> np.ndarray:
    """∂F_i/∂x_j (M, 3, 3) N/m from ``a`` (M, (L+1)²) and its gradient ``grad_a``
    (3, M, (L+1)²) (:func:`gradient_coefficients`): F is sesquilinear in a, so
    ∂_j F = B(∂_j a, a) + B(a, ∂_j a)."""
    a = np.atleast_2d(a)
    order = _order_of(a)
    pz, pxy, lad = _force_weights(s, order, k, medium)
    out = np.empty((a.shape[0], 3, 3))
    for j in range(3):
        bz1, bxy1 = _force_bilinear(grad_a[j], a, pz, pxy, lad)
        bz2, bxy2 = _force_bilinear(a, grad_a[j], pz, pxy, lad)
        bxy = bxy1 + bxy2
        out[:, 0, j], out[:, 1, j], out[:, 2, j] = bxy.real, bxy.imag, (bz1 + bz2).real
    return out


def _alpha(n: int, m: int) -> float:
    if n < 0 or n < abs(m):
        return 0.0
    return math.sqrt((n + 1 + m) * (n + 1 - m) / ((2 * n + 1) * (2 * n + 3)))


def _beta(n: int, m: int) -> float:
    if n < 0 or abs(m) > n:
        return 0.0
    v = math.sqrt((n - m - 1) * (n - m) / ((2 * n - 1) * (2 * n + 1)))
    return v if m >= 0 else -v


@lru_cache(maxsize=16)
def gradient_operators(order: int) -> tuple[sparse.csr_matrix, ...]:
    """(G_x, G_y, G_z), sparse ((L)², (L+1)²) each, such that for p̄ = Σ a_nm j_n(kρ) Y_nm
    (n ≤ L) the coefficients of ∂_x p̄, ∂_y p̄, ∂_z p̄ up to order L − 1 are k G_x a, k G_y a,
    k G_z a. These are also ∂a/∂r0: moving the expansion centre by δ changes a by δ·∇ (tested
    against finite differences).

    From the recurrences for the regular wave functions R_n^m = j_n(kr) Y_n^m (Gumerov &
    Duraiswami 2004, §2.2.3, in their Y_n^m, which is (−1)^m times the Condon-Shortley one for
    m < 0): with α_n^m = sqrt((n+1+m)(n+1−m)/((2n+1)(2n+3))) and β_n^m = ±sqrt((n−m−1)(n−m)/
    ((2n−1)(2n+1))) (sign of m, 0 for |m| > n),
    ∂_z R_n^m/k = α_{n−1}^m R_{n−1}^m − α_n^m R_{n+1}^m,
    (∂_x + i∂_y) R_n^m/k = β_{n+1}^{−m−1} R_{n+1}^{m+1} − β_n^m R_{n−1}^{m+1},
    (∂_x − i∂_y) R_n^m/k = β_{n+1}^{m−1} R_{n+1}^{m−1} − β_n^{−m} R_{n−1}^{m−1};
    the x and y operators come out with the opposite overall sign in this module's (CS)
    convention, which the finite-difference test pins.
    """
    rows: list[list[tuple[int, int, complex]]] = [[], [], []]

    def sgn(m: int) -> int:
        return -1 if (m < 0 and m % 2) else 1

    for n in range(order):
        for m in range(-n, n + 1):
            r = index(n, m)
            sr = sgn(m)
            terms_z = [(n + 1, m, _alpha(n, m)), (n - 1, m, -_alpha(n - 1, m))]
            terms_p = [(n - 1, m - 1, _beta(n, -m)), (n + 1, m - 1, -_beta(n + 1, m - 1))]
            terms_m = [(n - 1, m + 1, _beta(n, m)), (n + 1, m + 1, -_beta(n + 1, -m - 1))]
            for nn, mm, w in terms_z:
                if 0 <= nn <= order and abs(mm) <= nn and w:
                    rows[2].append((r, index(nn, mm), sr * sgn(mm) * w))
            for nn, mm, w in terms_p:
                if 0 <= nn <= order and abs(mm) <= nn and w:
                    c = -sr * sgn(mm) * w
                    rows[0].append((r, index(nn, mm), 0.5 * c))
                    rows[1].append((r, index(nn, mm), -0.5j * c))
            for nn, mm, w in terms_m:
                if 0 <= nn <= order and abs(mm) <= nn and w:
                    c = -sr * sgn(mm) * w
                    rows[0].append((r, index(nn, mm), 0.5 * c))
                    rows[1].append((r, index(nn, mm), 0.5j * c))
    shape = (n_coefficients(order - 1), n_coefficients(order))
    out = []
    for entries in rows:
        i = np.array([e[0] for e in entries], dtype=int)
        j = np.array([e[1] for e in entries], dtype=int)
        v = np.array([e[2] for e in entries], dtype=complex)
        out.append(sparse.csr_matrix((v, (i, j)), shape=shape))
    return tuple(out)


def gradient_coefficients(a: np.ndarray, k: float) -> np.ndarray:
    """Coefficients (3, M, L²) of ∇p̄ up to order L − 1 from ``a`` (M, (L+1)²)
    (:func:`gradient_operators`)."""
    a = np.atleast_2d(a)
    ops = gradient_operators(_order_of(a))
    return np.stack([k * (op @ a.T).T for op in ops])


def translate_coefficients(a: np.ndarray, delta_m: np.ndarray, k: float, terms: int) -> np.ndarray:
    """Coefficients about r0 + δ from those about r0 (``a`` ((L+1)²,)), by the Taylor series
    a(r0 + δ) = Σ_t (δ·∇)^t a / t!, t = 0..``terms``; the result has order L − terms.
    Truncation error ~ (k|δ|)^{T+1}/(T+1)! of |a|."""
    order = _order_of(a)
    if not 0 <= terms < order:
        raise ValueError(f"translate_coefficients: terms = {terms!r} must lie in [0, {order})")
    d = np.asarray(delta_m, dtype=float)
    out_n = n_coefficients(order - terms)
    acc = a[:out_n].astype(complex)
    v = a.astype(complex)
    for t in range(1, terms + 1):
        ops = gradient_operators(order - t + 1)
        v = (k / t) * (d[0] * (ops[0] @ v) + d[1] * (ops[1] @ v) + d[2] * (ops[2] @ v))
        acc = acc + v[:out_n]
    return acc


def sphere_of(material: Material) -> SphereElastic:
    """The scattering model's view of a project material (c_T = 0: a fluid sphere)."""
    return SphereElastic(
        material.density_kg_m3, material.longitudinal_speed_m_s, material.c_shear_m_s
    )


class PartialWaveForce(ForceModelBase):
    """The partial-wave force model for one particle in one medium (any ka; module docstring).

    Implements :class:`common.acoustics.forcemodel.ForceModel`. The scattering coefficients are
    computed once (they depend on ka only); ``order`` defaults to :func:`default_order`.
    """

    name = "partial-wave"

    def __init__(
        self,
        particle: Particle,
        medium: MediumConfig,
        frequency_hz: float,
        order: int | None = None,
        sphere: SphereElastic | None = None,
    ) -> None:
        self.particle = particle
        self.medium = medium
        self.frequency_hz = float(frequency_hz)
        self.k = 2.0 * math.pi * self.frequency_hz / medium.sound_speed_m_s
        self.ka = self.k * particle.radius_m
        self.order = default_order(self.ka) if order is None else int(order)
        if not 1 <= self.order <= 60:
            raise ValueError(f"PartialWaveForce: order = {self.order!r}: must lie in [1, 60]")
        self.sphere = sphere_of(particle.material) if sphere is None else sphere
        self.s = scattering_coefficients(
            self.order, self.ka, self.sphere, medium.density_kg_m3, medium.sound_speed_m_s
        )

    def _check_geom(self, geom: ArrayGeometry) -> None:
        if not math.isclose(geom.wavenumber_rad_m, self.k, rel_tol=1e-12):
            raise ValueError(
                f"PartialWaveForce: geometry k = {geom.wavenumber_rad_m!r} rad/m differs from "
                f"the model's {self.k!r} (built for {self.frequency_hz} Hz, c0 = "
                f"{self.medium.sound_speed_m_s} m/s)"
            )

    def coefficients(
        self,
        geom: ArrayGeometry,
        phases: np.ndarray,
        points: np.ndarray,
        amplitude: float | np.ndarray | None = None,
    ) -> np.ndarray:
        """Beam coefficients a_nm (M, (L+1)²) about ``points`` (module docstring)."""
        self._check_geom(geom)
        return array_coefficients(geom, phases, points, self.order, amplitude)

    def force(
        self,
        geom: ArrayGeometry,
        phases: np.ndarray,
        points: np.ndarray,
        amplitude: float | np.ndarray | None = None,
    ) -> np.ndarray:
        """Radiation force (M, 3) N on the sphere centred at each of ``points`` (M, 3) m."""
        a = self.coefficients(geom, phases, points, amplitude)
        return force_from_coefficients(a, self.s, self.k, self.medium)

    def forces_and_jacobians(
        self,
        geom: ArrayGeometry,
        phases: np.ndarray,
        points: np.ndarray,
        amplitude: float | np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Forces (M, 3) N and Jacobians ∂F_a/∂x_b (M, 3, 3) N/m at ``points`` (M, 3)."""
        self._check_geom(geom)
        big = array_coefficients(geom, phases, points, self.order + 1, amplitude)
        grad = gradient_coefficients(big, self.k)
        a = big[:, : n_coefficients(self.order)]
        f = force_from_coefficients(a, self.s, self.k, self.medium)
        return f, jacobian_from_coefficients(a, grad, self.s, self.k, self.medium)

    def cache(
        self,
        geom: ArrayGeometry,
        phases: np.ndarray,
        amplitude: float | np.ndarray | None = None,
        radius_m: float = REANCHOR_M,
        terms: int = TAYLOR_TERMS,
    ) -> PartialWaveCache:
        """A per-hologram force cache (:class:`PartialWaveCache`) for the simulator."""
        return PartialWaveCache(self, geom, phases, amplitude, radius_m, terms)



class PartialWaveCache:
    """The partial-wave force for one hologram, fast near an anchor point.

    At an anchor r0 the beam coefficients are computed once to order L + T + 1 (one
    :func:`array_coefficients` call); the coefficients about any r0 + δ with |δ| ≤ ``radius_m``
    follow from the exact Taylor series of the translation to degree T = ``terms``,
    a(r0 + δ) = Σ_{|α| ≤ T} k^{|α|} δ^α / α! G^α a (G^α = G_x^i G_y^j G_z^l, the gradient
    operators of :func:`gradient_operators`, which commute), error ~ (k|δ|)^{T+1}/(T+1)!
    (≈ 1e-6 at 50 µm). The 84 (T = 6) vectors G^α a are formed at the anchor, so a step costs
    one small matrix-vector product plus the force sum. Leaving the ball moves the anchor. The
    directivity stays frozen at the anchor's direction within the ball (a change of
    ≤ |∂D/∂n| δ/R ≈ 0.3 % of an edge element's amplitude at 50 µm, 40 mm).

    Measured against :meth:`PartialWaveForce.force` (PS 520 µm in the vortex, PDMS 700 µm in
    the focus, the rig's array, anchors within 0.3 mm of the trap), the largest force error
    relative to the force's scale at |δ| = 50, 100, 150, 200 µm is ≈ 5e-5, 2e-4, 3e-3, 3e-2
    at T = 6 (the Taylor remainder takes over beyond 100 µm) and 1e-4 at 150 µm with T = 8;
    an anchor costs ≈ 13 ms (T = 6; 16 ms at T = 8) and a step ≈ 0.09 ms on an idle core.
    A caller may widen the ball per call (``radius_m``) and place a new anchor ahead of the
    point (``ahead_m``), so that a moving particle crosses the ball's diameter, not its
    radius, per anchor (the simulator does both for a particle in transit).
    """

    def __init__(
        self,
        model: PartialWaveForce,
        geom: ArrayGeometry,
        phases: np.ndarray,
        amplitude: float | np.ndarray | None = None,
        radius_m: float = REANCHOR_M,
        terms: int = TAYLOR_TERMS,
    ) -> None:
        model._check_geom(geom)
        if not (math.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"PartialWaveCache: radius_m = {radius_m!r}: must be > 0")
        if not (isinstance(terms, int) and 0 <= terms <= 20):
            raise ValueError(f"PartialWaveCache: terms = {terms!r}: must be an integer in [0, 20]")
        self.model = model
        self.geom = geom
        self.phases = np.asarray(phases, dtype=float).copy()
        self.amplitude = amplitude
        self.radius_m = float(radius_m)
        self.terms = terms
        self._origin: np.ndarray | None = None
        self._a: np.ndarray | None = None
        self._powers = np.zeros((1, 3), dtype=int)
        self._weights = np.ones(1)
        self._table = np.zeros((1, 1), dtype=complex)
        self._pz, self._pxy, self._lad = _force_weights(model.s, model.order, model.k, model.medium)
        self.anchors = 0  # how many anchors were computed (a performance counter)

    def anchor_at(self, x_m: np.ndarray) -> None:
        """Compute a new anchor at ``x_m`` (3,) m (done automatically on leaving the ball)."""
        x = np.asarray(x_m, dtype=float).reshape(3)
        top = self.model.order + 1 + self.terms
        a = array_coefficients(self.geom, self.phases, x[None, :], top, self.amplitude)[0]
        out_n = n_coefficients(self.model.order + 1)
        # G^α a for |α| ≤ T, built degree by degree: (i, j, l) from (i−1, j, l), (0, j−1, l)
        # or (0, 0, l−1); each product lowers the valid order by one.
        vecs: dict[tuple[int, int, int], np.ndarray] = {(0, 0, 0): a}
        for deg in range(1, self.terms + 1):
            ops = gradient_operators(top - deg + 1)
            for i in range(deg, -1, -1):
                for j in range(deg - i, -1, -1):
                    lz = deg - i - j
                    if i:
                        vecs[(i, j, lz)] = ops[0] @ vecs[(i - 1, j, lz)]
                    elif j:
                        vecs[(i, j, lz)] = ops[1] @ vecs[(i, j - 1, lz)]
                    else:
                        vecs[(i, j, lz)] = ops[2] @ vecs[(i, j, lz - 1)]
        keys = sorted(vecs)
        self._powers = np.array(keys, dtype=int)  # (P, 3) multi-indices α
        fact = np.array([math.factorial(i) * math.factorial(j) * math.factorial(lz)
                         for i, j, lz in keys], dtype=float)
        self._weights = self.model.k ** self._powers.sum(axis=1) / fact  # k^|α| / α!
        self._table = np.stack([vecs[key][:out_n] for key in keys])  # (P, (L+2)²)
        self._a = a
        self._origin = x.copy()
        self.anchors += 1

    def coefficients(
        self, x_m: np.ndarray, radius_m: float | None = None, ahead_m: np.ndarray | None = None
    ) -> np.ndarray:
        """Beam coefficients ((L + 2)²,) about ``x_m`` (3,), order L + 1.

        ``radius_m`` (m) replaces the cache's ball radius for this call (the accuracy per
        radius is in the class docstring); a new anchor, when ``x_m`` is outside the ball, goes
        to ``x_m + ahead_m`` (m, (3,), shorter than the radius) instead of ``x_m`` itself."""
        x = np.asarray(x_m, dtype=float).reshape(3)
        radius = self.radius_m if radius_m is None else float(radius_m)
        if self._origin is None or np.linalg.norm(x - self._origin) > radius:
            if ahead_m is None:
                self.anchor_at(x)
            else:
                ahead = np.asarray(ahead_m, dtype=float).reshape(3)
                if not float(np.linalg.norm(ahead)) < radius:
                    raise ValueError(
                        f"PartialWaveCache: ahead_m = {ahead.tolist()!r}: must be shorter than "
                        f"the ball's radius {radius!r} m"
                    )
                self.anchor_at(x + ahead)
        assert self._origin is not None
        d = x - self._origin
        mono = self._weights * np.prod(d[None, :] ** self._powers, axis=1)
        return np.einsum("p,pn->n", mono, self._table)  # not BLAS (shared cores, see field.py)

    def force_n(
        self, x_m: np.ndarray, radius_m: float | None = None, ahead_m: np.ndarray | None = None
    ) -> tuple[np.ndarray, float]:
        """(force (3,) N, |p| Pa at the centre) on the sphere centred at ``x_m``
        (``radius_m``, ``ahead_m``: as :meth:`coefficients`)."""
        a = self.coefficients(x_m, radius_m, ahead_m)[None, : n_coefficients(self.model.order)]
        bz, bxy = _force_bilinear(a, a, self._pz, self._pxy, self._lad)
        f = np.array([bxy[0].real, bxy[0].imag, bz[0].real])
        return f, float(abs(a[0, 0]) / math.sqrt(4.0 * math.pi))

    def force_and_jacobian(self, x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Force (3,) N and ∂F_a/∂x_b (3, 3) N/m at ``x_m``."""
        big = self.coefficients(x_m)[None]
        m = self.model
        grad = gradient_coefficients(big, m.k)
        a = big[:, : n_coefficients(m.order)]
        f = force_from_coefficients(a, m.s, m.k, m.medium)[0]
        return f, jacobian_from_coefficients(a, grad, m.s, m.k, m.medium)[0]
