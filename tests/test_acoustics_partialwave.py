"""Partial-wave radiation force (common.acoustics.partialwave, .scattering, .forcemodel):
checked against physics, with the formulas written here.

Notation: e^{−iωt} scattering coefficients s_n = α_n + iβ_n (the scattered partial wave is
s_n h_n^(1)(kr) Y_nm for an incident j_n(kr) Y_nm), S_n = 1 + 2 s_n, x = ka, κ0 = 1/(ρ0c0²).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from common.acoustics import PDMS, PS, ArrayGeometry, Particle, gorkov_force, synthesize
from common.acoustics.forcemodel import FORCE_MODELS, ForceModel, make_force_model
from common.acoustics.gorkov import GorkovForce, Material, stiffness
from common.acoustics.partialwave import (
    PartialWaveForce,
    array_coefficients,
    default_order,
    force_from_coefficients,
    gradient_coefficients,
    hankel1,
    index,
    plane_wave_coefficients,
    sph_harm,
)
from common.acoustics.scattering import SphereElastic, elastic_coefficients, fluid_coefficients
from common.rig import MediumConfig, RigConfig

RIG = RigConfig()
MEDIUM = MediumConfig()  # water 998 kg/m³, 1482 m/s
F_HZ = 2.3e6
GEOM = ArrayGeometry.from_rig(RIG)  # 50 × 50, 1 mm square elements
K = GEOM.wavenumber_rad_m
# Point-like elements (D = sinc(β n)² with β = k·1e-7/2: 1 − D < 1e-7): the expansion is exact.
GEOM_POINT = ArrayGeometry.build(50, 50, 1e-3, 1e-7, "square", F_HZ, 1482.0, 998.0, 40.0)
CENTRE = np.array([0.023, 0.025, 0.0375])
KAPPA0 = 1.0 / (MEDIUM.density_kg_m3 * MEDIUM.sound_speed_m_s**2)


def sphere_of_ka(material: Material, ka: float) -> Particle:
    """The particle of ``material`` whose radius gives size parameter ``ka`` at 2.3 MHz."""
    return Particle(material, 2.0 * ka / K)


def energy_travelling(p0: float = 1.0) -> float:
    """E = p0²/(2ρ0c0²) of p = p0 e^{i(ωt − kz)} (the issue's definition)."""
    return p0 * p0 * KAPPA0 / 2.0


# ---------------------------------------------------------------------------------------
# special functions


def test_spherical_harmonics_and_hankel_match_scipy() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20, 3))
    y = sph_harm(8, d)
    r = np.linalg.norm(d, axis=1)
    theta = np.arccos(d[:, 2] / r)
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    for n in range(9):
        for m in range(-n, n + 1):
            ref = special.sph_harm_y(n, m, theta, phi)
            assert np.max(np.abs(y[:, index(n, m)] - ref)) < 1e-13
    x = np.array([0.3, 2.0, 5.0, 350.0])
    h = hankel1(12, x)
    for n in range(13):
        ref = special.spherical_jn(n, x) + 1j * special.spherical_yn(n, x)
        assert np.all(np.abs(h[n] - ref) <= 1e-12 * np.abs(ref))


# ---------------------------------------------------------------------------------------
# scattering coefficients


def test_scattering_coefficients_small_ka_limits_and_unitarity() -> None:
    """ka → 0: s_0 → −i f1 x³/3 (monopole), s_1 → i f2 x³/6 (dipole) (e.g. Bruus 2012 with
    e^{−iωt}), with O(x²) corrections (≈ 2e-4 at x = 0.005); lossless: |S_n| = |1 + 2 s_n| = 1
    for every order, < 1 with absorbing (complex) wave speeds; and Faran's elastic sphere tends
    to the fluid sphere of c = c_L as c_T → 0."""
    x = 0.005
    for mat in (PS, PDMS):
        f1, f2 = mat.f1(MEDIUM), mat.f2(MEDIUM)
        rho_r = mat.density_kg_m3 / MEDIUM.density_kg_m3
        cl = mat.longitudinal_speed_m_s / MEDIUM.sound_speed_m_s
        if mat.c_shear_m_s > 0:
            s = elastic_coefficients(6, x, rho_r, cl, mat.c_shear_m_s / MEDIUM.sound_speed_m_s)
        else:
            s = fluid_coefficients(6, x, rho_r, cl)
        assert s[0] == pytest.approx(-1j * f1 * x**3 / 3, rel=1e-3)
        assert s[1] == pytest.approx(1j * f2 * x**3 / 6, rel=1e-3)
    for ka in (0.5, 2.0, 3.4):
        se = elastic_coefficients(14, ka, 1050 / 998, 2350 / 1482, 1120 / 1482)
        sf = fluid_coefficients(14, ka, 1030 / 998, 1030 / 1482)
        assert np.allclose(np.abs(1 + 2 * se), 1.0, atol=1e-10)
        assert np.allclose(np.abs(1 + 2 * sf), 1.0, atol=1e-10)
        # absorption (complex speeds c (1 − iη/2), e^{−iωt}): passive, |S_n| < 1
        lossy = elastic_coefficients(14, ka, 1050 / 998, 2350 / 1482 * 0.99 - 0.01j, 0.75 - 0.01j)
        assert np.all(np.abs(1 + 2 * lossy) <= 1.0 + 1e-12)
        assert np.all(np.abs(1 + 2 * lossy[:3]) < 1.0 - 1e-9)
        soft = elastic_coefficients(8, ka, 1030 / 998, 1030 / 1482, 1e-4)
        assert np.max(np.abs(soft - fluid_coefficients(8, ka, 1030 / 998, 1030 / 1482))) < 1e-4


# ---------------------------------------------------------------------------------------
# plane waves: the published force functions from the general formula


def _yp_hasegawa(s: np.ndarray, x: float) -> float:
    """Hasegawa & Yosioka (1969) travelling-wave force function:
    Yp = −(4/x²) Σ_n (n+1) [α_n + α_{n+1} + 2(α_n α_{n+1} + β_n β_{n+1})]."""
    al, be = s.real, s.imag
    n = np.arange(len(s) - 1)
    terms = al[:-1] + al[1:] + 2 * (al[:-1] * al[1:] + be[:-1] * be[1:])
    return float(-4.0 / x**2 * np.sum((n + 1) * terms))


def _ys_published(s: np.ndarray, x: float) -> float:
    """Standing-wave force function of Yosioka & Kawasima (1955) in the partial-wave form
    (Hasegawa 1979): Y_H = (8/x²) Σ_n (−1)^{n+1} (n+1) [β_n (1 + 2α_{n+1}) − β_{n+1} (1 + 2α_n)],
    normalised by one travelling component's energy density; the issue's Ys (E_ac = p0²/(4ρ0c0²)
    for p = p0 cos kz) is Y_H / 2 (two components of amplitude p0/2)."""
    al, be = s.real, s.imag
    n = np.arange(len(s) - 1)
    y_h = 8.0 / x**2 * np.sum(
        (-1.0) ** (n + 1) * (n + 1) * (be[:-1] * (1 + 2 * al[1:]) - be[1:] * (1 + 2 * al[:-1]))
    )
    return float(y_h / 2.0)


@pytest.mark.parametrize(
    ("material", "ka"),
    [(PS, 0.3), (PS, 1.0), (PS, 1.5), (PS, 2.0), (PS, 2.5), (PDMS, 2.4), (PDMS, 3.0), (PDMS, 3.4)],
)
def test_plane_waves_give_the_published_force_functions(material: Material, ka: float) -> None:
    """Travelling wave p = p0 e^{i(ωt − k ê·r)} along z, x and y: F = Yp π a² E ê;
    standing wave p = p0 cos(kz): F_z = Ys π a² E_ac sin(2kz); both from the general
    coefficient formula fed with the plane wave's coefficients a_nm = 4π i^n conj(Y_nm(ê))."""
    part = sphere_of_ka(material, ka)
    model = PartialWaveForce(part, MEDIUM, F_HZ)
    area = math.pi * part.radius_m**2
    yp = _yp_hasegawa(model.s, model.ka)
    for e in np.eye(3):
        a = plane_wave_coefficients(model.order, K, e, [1e-3, -2e-3, 0.5e-3])
        f = force_from_coefficients(a[None], model.s, K, MEDIUM)[0]
        assert np.allclose(f / (area * energy_travelling()), yp * e, rtol=1e-9, atol=1e-9 * abs(yp))
    z0 = 0.37 / K
    centre = np.array([0.0, 0.0, z0])
    a = 0.5 * (
        plane_wave_coefficients(model.order, K, [0, 0, 1], centre)
        + plane_wave_coefficients(model.order, K, [0, 0, -1], centre)
    )
    f = force_from_coefficients(a[None], model.s, K, MEDIUM)[0]
    e_ac = KAPPA0 / 4.0
    ys = f[2] / (area * e_ac * math.sin(2 * K * z0))
    assert ys == pytest.approx(_ys_published(model.s, model.ka), rel=1e-9, abs=1e-12)
    assert abs(f[0]) + abs(f[1]) < 1e-9 * abs(f[2])


def test_standing_wave_force_function_tends_to_gorkov() -> None:
    """ka → 0: Ys → 4 Φ ka, Φ = f1/3 + f2/2 (Gor'kov in p0 cos kz: F = 4πa³kΦ E_ac sin 2kz);
    and Yp → 0 like (ka)⁴ (no O(ka) travelling-wave force)."""
    for mat in (PS, PDMS):
        part = sphere_of_ka(mat, 0.02)
        model = PartialWaveForce(part, MEDIUM, F_HZ)
        phi = mat.f1(MEDIUM) / 3 + mat.f2(MEDIUM) / 2
        assert _ys_published(model.s, model.ka) == pytest.approx(4 * phi * model.ka, rel=1e-3)
        assert abs(_yp_hasegawa(model.s, model.ka)) < 1e-6


# ---------------------------------------------------------------------------------------
# the array field


def test_expansion_reproduces_the_propagator() -> None:
    """Σ a_nm j_n(kρ) Y_nm(ρ̂) = conj(p) from common.acoustics.field at |ρ| = 0.35 mm:
    point-like elements to the propagator's float32 rounding (1e-6); the real 1 mm elements,
    whose directivity the expansion carries to first order about the centre, to 1e-3."""
    from common.acoustics.field import pressure

    rng = np.random.default_rng(2)
    rho = rng.normal(size=(6, 3))
    rho *= 0.35e-3 / np.linalg.norm(rho, axis=1)[:, None]
    order = 12
    nn = np.concatenate([[n] * (2 * n + 1) for n in range(order + 1)])
    jn = special.spherical_jn(nn[None, :], K * np.linalg.norm(rho, axis=1)[:, None])
    y = sph_harm(order, rho)
    phases = synthesize("octahedron", GEOM, CENTRE, {})
    for geom, tol in ((GEOM_POINT, 1e-6), (GEOM, 1e-3)):
        a = array_coefficients(geom, phases, CENTRE[None], order)[0]
        rec = np.sum(a[None] * jn * y, axis=1)
        ref = np.conj(pressure(geom, phases, CENTRE + rho))
        assert np.max(np.abs(rec - ref) / np.abs(ref)) < tol


def _random_sparse_field(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random multi-element field: 5-40 random elements, random phases and amplitudes
    (5-40 Pa·m), at a random point of the workspace."""
    n = int(rng.integers(5, 41))
    amp = np.zeros(GEOM.n_elements)
    amp[rng.choice(GEOM.n_elements, n, replace=False)] = rng.uniform(5, 40, n)
    phases = rng.uniform(0, 2 * np.pi, GEOM.n_elements)
    lo, hi = np.array(RIG.workspace.min_m), np.array(RIG.workspace.max_m)
    return phases, amp, lo + rng.uniform(size=3) * (hi - lo)


@pytest.mark.parametrize("material", [PS, PDMS])
def test_small_ka_equals_gorkov_in_random_array_fields(material: Material) -> None:
    """ka = 0.02 (d = 4 µm): the partial-wave force equals Gor'kov's
    F = −∇U, U = V [f1 |p|²/(4ρ0c0²) − 3 f2 |∇p|²/(8ρ0ω²)] (common.acoustics.gorkov, with the
    propagator's analytic ∇p, ∇∇p and the real 1 mm elements' directivity) within 1 %
    in 8 random multi-element fields; the difference is O((ka)²) and the directivity's
    second order (measured ≤ 5e-4)."""
    rng = np.random.default_rng(11 if material is PS else 12)
    part = sphere_of_ka(material, 0.02)
    model = PartialWaveForce(part, MEDIUM, F_HZ)
    for _ in range(8):
        phases, amp, pt = _random_sparse_field(rng)
        f = model.force(GEOM, phases, pt[None], amp)[0]
        g = gorkov_force(GEOM, phases, pt[None], part, MEDIUM, amp)[0]
        assert np.linalg.norm(f - g) < 0.01 * np.linalg.norm(g)


def _momentum_flux_force(a: np.ndarray, s: np.ndarray, radius_m: float) -> np.ndarray:
    """F = −∮_S [ (κ0 |p|²/4 − ρ0 |v|²/4) n + (ρ0/2) Re((n·v) v*) ] dS (time-averaged
    radiation stress of the total field, e.g. Sapozhnikov & Bailey 2013 Eq. 1), S a sphere of
    radius ``radius_m`` about the particle, p = Σ a_nm [j_n + s_n h_n^(1)](kr) Y_nm,
    v = ∇p/(iωρ0) (e^{−iωt}) by central differences; Gauss-Legendre × uniform quadrature."""
    order = round(math.sqrt(a.size)) - 1
    nn = np.concatenate([[n] * (2 * n + 1) for n in range(order + 1)])
    sn = s[nn]

    def field(pts: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(pts, axis=1)[:, None]
        radial = special.spherical_jn(nn[None, :], K * r) + sn[None, :] * (
            special.spherical_jn(nn[None, :], K * r) + 1j * special.spherical_yn(nn[None, :], K * r)
        )
        return np.sum(a[None, :] * radial * sph_harm(order, pts), axis=1)

    n_t, n_p = 2 * order + 4, 4 * order + 6
    xg, wg = np.polynomial.legendre.leggauss(n_t)
    phi = np.arange(n_p) * 2 * np.pi / n_p
    ct, ph = np.meshgrid(xg, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    nvec = np.stack([st * np.cos(ph), st * np.sin(ph), ct], axis=-1).reshape(-1, 3)
    weights = (wg[:, None] * np.full(n_p, 2 * np.pi / n_p)[None, :]).ravel() * radius_m**2
    pts = radius_m * nvec
    p = field(pts)
    h = 1e-4 / K
    grad = np.stack([(field(pts + h * e) - field(pts - h * e)) / (2 * h) for e in np.eye(3)], 1)
    omega = K * MEDIUM.sound_speed_m_s
    v = grad / (1j * omega * MEDIUM.density_kg_m3)
    rho0 = MEDIUM.density_kg_m3
    lag = KAPPA0 * np.abs(p) ** 2 / 4 - rho0 * np.sum(np.abs(v) ** 2, axis=1) / 4
    vn = np.sum(nvec * v, axis=1)
    integrand = lag[:, None] * nvec + 0.5 * rho0 * np.real(vn[:, None] * np.conj(v))
    return -np.sum(weights[:, None] * integrand, axis=0)


@pytest.mark.parametrize(
    ("material", "diameter_m", "loss"), [(PS, 520e-6, 0.0), (PDMS, 700e-6, 0.0), (PS, 310e-6, 0.05)]
)
def test_coefficient_formula_equals_momentum_flux_integral(
    material: Material, diameter_m: float, loss: float
) -> None:
    """In an off-centre octahedral field the coefficient formula equals the momentum flux
    of the total (incident + scattered) field through a sphere of radius 1.4 a, all three
    components, to 1e-6 of |F|: an independent check of the formula, its x/y ladder terms and
    the scattered wave's convention; also for an absorbing PS sphere near its resonance
    (wave speeds × (1 − iη/2), η = 0.05), where |S_n| < 1."""
    part = Particle(material, diameter_m)
    f_lossy = 1.0 - 0.5j * loss
    sphere = SphereElastic(
        material.density_kg_m3,
        material.longitudinal_speed_m_s * f_lossy,
        material.c_shear_m_s * f_lossy,
    )
    model = PartialWaveForce(part, MEDIUM, F_HZ, sphere=sphere)
    pt = CENTRE + np.array([1.3e-3, -0.7e-3, 0.4e-3])
    phases = synthesize("octahedron", GEOM, CENTRE, {})
    a = array_coefficients(GEOM, phases, pt[None], model.order)[0]
    f = force_from_coefficients(a[None], model.s, K, MEDIUM)[0]
    ref = _momentum_flux_force(a, model.s, 1.4 * part.radius_m)
    assert np.linalg.norm(f - ref) < 1e-6 * np.linalg.norm(ref)
    assert np.min(np.abs(ref)) > 1e-4 * np.linalg.norm(ref)  # all components present


def test_sign_convention_a_planted_conjugation_error_is_caught() -> None:
    """The project's p is e^{+iωt}; the model must expand conj(p). A travelling wave
    p = e^{−ikz} (propagating +z) pushes a sphere along +z, and a single focus of the array
    pushes PS and PDMS away from the array (F_z > 0, the scattering force dominates at these
    ka). Leaving the conjugation out (expanding p itself: b_nm = (−1)^m conj(a_{n,−m}))
    reverses both, and the same checks reject it."""

    def unconjugated(a: np.ndarray, order: int) -> np.ndarray:
        out = np.empty_like(a)
        for n in range(order + 1):
            for m in range(-n, n + 1):
                out[..., index(n, m)] = (-1) ** m * np.conj(a[..., index(n, -m)])
        return out

    def pushes_along(f: np.ndarray, e: np.ndarray) -> bool:
        return float(f @ e) > 0.9 * np.linalg.norm(f)

    for mat, d in ((PS, 400e-6), (PDMS, 500e-6)):
        model = PartialWaveForce(Particle(mat, d), MEDIUM, F_HZ)
        ez = np.array([0.0, 0.0, 1.0])
        a = plane_wave_coefficients(model.order, K, ez, [0, 0, 0])
        assert pushes_along(force_from_coefficients(a[None], model.s, K, MEDIUM)[0], ez)
        bad = unconjugated(a, model.order)
        assert not pushes_along(force_from_coefficients(bad[None], model.s, K, MEDIUM)[0], ez)
        focus = synthesize("focus", GEOM, CENTRE, {})
        a = array_coefficients(GEOM, focus, CENTRE[None], model.order)
        assert force_from_coefficients(a, model.s, K, MEDIUM)[0, 2] > 0
        bad = unconjugated(a, model.order)
        assert force_from_coefficients(bad, model.s, K, MEDIUM)[0, 2] < 0


@pytest.mark.parametrize(
    ("material", "diameter_m", "kind"), [(PS, 520e-6, "octahedron"), (PDMS, 700e-6, "focus")]
)
def test_orders_converge(material: Material, diameter_m: float, kind: str) -> None:
    """The default order L = ceil(ka) + 5 (PS 520 µm: ka 2.5 → 8; PDMS 700 µm: ka 3.4 → 9)
    changes the force by < 1e-6 of |F| when raised by 4, off the trap centre (measured 9e-8 and
    4e-10); L = ceil(ka) + 1 is still off by > 1e-5 (so the check can fail)."""
    part = Particle(material, diameter_m)
    pt = CENTRE + np.array([0.3e-3, 0.2e-3, -0.25e-3])
    phases = synthesize(kind, GEOM, CENTRE, {})
    lo = default_order(part.ka(GEOM))
    f = {
        L: PartialWaveForce(part, MEDIUM, F_HZ, order=L).force(GEOM, phases, pt[None])[0]
        for L in (math.ceil(part.ka(GEOM)) + 1, lo, lo + 4)
    }
    ref = f[lo + 4]
    assert np.linalg.norm(f[lo] - ref) < 1e-6 * np.linalg.norm(ref)
    assert np.linalg.norm(f[math.ceil(part.ka(GEOM)) + 1] - ref) > 1e-5 * np.linalg.norm(ref)


def test_gradient_operators_and_analytic_jacobian() -> None:
    """∂a_nm/∂r0 from the recurrences equals finite differences of the coefficients
    (point-like elements: exact expansion), and the analytic Jacobian ∂F_a/∂x_b equals central
    differences of the force (step λ/400) to 1e-4 (point-like) and 5e-3 (1 mm elements, whose
    directivity is re-expanded about each centre) of max |J|."""
    phases = synthesize("octahedron", GEOM, CENTRE, {})
    pt = CENTRE + np.array([0.2e-3, -0.1e-3, -0.2e-3])
    order, h = 8, 1e-7
    a = array_coefficients(GEOM_POINT, phases, pt[None], order)
    g = gradient_coefficients(a, K)
    for b in range(3):
        e = np.eye(3)[b] * h
        fd = (
            array_coefficients(GEOM_POINT, phases, (pt + e)[None], order)
            - array_coefficients(GEOM_POINT, phases, (pt - e)[None], order)
        )[0, : order * order] / (2 * h)
        assert np.max(np.abs(g[b, 0] - fd)) < 1e-6 * np.max(np.abs(fd))
    model = PartialWaveForce(Particle(PS, 520e-6), MEDIUM, F_HZ)
    step = GEOM.wavelength_m / 400
    for geom, tol in ((GEOM_POINT, 1e-4), (GEOM, 5e-3)):
        _, jac = model.force_and_jacobian(geom, phases, pt)
        fd = np.stack(
            [
                (
                    model.force(geom, phases, (pt + step * e)[None])[0]
                    - model.force(geom, phases, (pt - step * e)[None])[0]
                )
                / (2 * step)
                for e in np.eye(3)
            ],
            axis=1,
        )
        assert np.max(np.abs(jac - fd)) < tol * np.max(np.abs(jac))
        assert np.allclose(model.stiffness(geom, phases, pt[None])[0], -np.diag(jac))


def test_cache_matches_direct_evaluation() -> None:
    """The per-hologram cache (anchor + Taylor translation of the coefficients) gives the
    force within 1e-3 of a direct evaluation anywhere in its 50 µm ball, and re-anchors when
    the particle leaves it."""
    phases = synthesize("focus", GEOM, CENTRE, {})
    model = PartialWaveForce(Particle(PDMS, 700e-6), MEDIUM, F_HZ)
    cache = model.cache(GEOM, phases)
    rng = np.random.default_rng(5)
    cache.force_n(CENTRE)
    for _ in range(5):
        d = rng.normal(size=3)
        x = CENTRE + d / np.linalg.norm(d) * rng.uniform(0, 49e-6)
        f, p_abs = cache.force_n(x)
        ref = model.force(GEOM, phases, x[None])[0]
        assert np.linalg.norm(f - ref) < 1e-3 * np.linalg.norm(ref)
        from common.acoustics.field import pressure

        assert p_abs == pytest.approx(abs(pressure(GEOM, phases, x)[0]), rel=1e-3)
    assert cache.anchors == 1
    fj, jac = cache.force_and_jacobian(CENTRE + np.array([0, 0, 30e-6]))
    f_ref, j_ref = model.force_and_jacobian(GEOM, phases, CENTRE + np.array([0, 0, 30e-6]))
    assert np.linalg.norm(fj - f_ref) < 1e-3 * np.linalg.norm(f_ref)
    assert np.max(np.abs(jac - j_ref)) < 1e-3 * np.max(np.abs(j_ref))
    cache.force_n(CENTRE + np.array([0, 0, 80e-6]))
    assert cache.anchors == 2


def test_cache_wider_ball_and_anchor_ahead() -> None:
    """A per-call ball of 150 µm keeps the force within 1e-2 of the direct evaluation
    (Taylor remainder (k δ)^7 / 7! ≈ 1e-3 of the coefficients at k δ = 1.47), and a new anchor
    goes ``ahead_m`` from the point: a point 0.1 mm along a straight path stays in the ball
    anchored 0.12 mm ahead of its start; an ``ahead_m`` as long as the radius is refused."""
    phases = synthesize("focus", GEOM, CENTRE, {})
    model = PartialWaveForce(Particle(PDMS, 700e-6), MEDIUM, F_HZ)
    cache = model.cache(GEOM, phases)
    heading = np.array([0.0, 0.6, -0.8])
    start = CENTRE + np.array([1e-4, 0.0, 2e-4])
    cache.force_n(start, 150e-6, 120e-6 * heading)
    for step_m in (0.0, 100e-6, 260e-6):
        x = start + step_m * heading
        f, _ = cache.force_n(x, 150e-6, 120e-6 * heading)
        ref = model.force(GEOM, phases, x[None])[0]
        assert np.linalg.norm(f - ref) < 1e-2 * np.linalg.norm(ref), step_m
    assert cache.anchors == 1  # 260 µm: 120 µm behind to 140 µm past the one anchor
    cache.force_n(start + 280e-6 * heading, 150e-6, 120e-6 * heading)
    assert cache.anchors == 2
    with pytest.raises(ValueError, match="ahead_m"):
        cache.force_n(CENTRE + 1e-3, 150e-6, 150e-6 * heading)


def test_force_models_share_one_interface() -> None:
    """Both models satisfy ForceModel; Gor'kov's is the existing gorkov_force/stiffness."""
    part = Particle(PS, 400e-6)
    phases = synthesize("octahedron", GEOM, CENTRE, {})
    pts = CENTRE[None] + np.array([[0, 0, 0], [1e-4, 0, -2e-4]])
    for kind in FORCE_MODELS:
        model = make_force_model(kind, part, MEDIUM, F_HZ)
        assert isinstance(model, ForceModel)
        f, jac = model.forces_and_jacobians(GEOM, phases, pts)
        assert f.shape == (2, 3) and jac.shape == (2, 3, 3)
        assert np.allclose(model.force(GEOM, phases, pts), f)
    g = GorkovForce(part, MEDIUM)
    assert np.allclose(g.force(GEOM, phases, pts), gorkov_force(GEOM, phases, pts, part, MEDIUM))
    assert np.allclose(g.stiffness(GEOM, phases, pts), stiffness(GEOM, phases, pts, part, MEDIUM))
    with pytest.raises(ValueError, match="force model"):
        make_force_model("ray", part, MEDIUM, F_HZ)
    with pytest.raises(ValueError, match="differs"):
        PartialWaveForce(part, MEDIUM, 1.0e6).force(GEOM, phases, pts)


def test_simulator_field_can_use_the_partial_wave_force() -> None:
    """services.simulator.field.AppliedField(force_model="partial-wave") gives the partial-wave
    force (through its per-hologram cache) and |p|; Gor'kov stays the default; a new hologram
    drops the cache; an unknown model is refused."""
    from services.simulator.field import AppliedField

    part = Particle(PDMS, 500e-6)
    focus = synthesize("focus", GEOM, CENTRE, {})
    default = AppliedField(GEOM, MEDIUM)
    assert default.force_model == "gorkov"
    field = AppliedField(GEOM, MEDIUM, force_model="partial-wave")
    field.set_phases(focus, enabled=True)
    model = PartialWaveForce(part, MEDIUM, F_HZ)
    x = CENTRE + np.array([20e-6, 0.0, -30e-6])
    f, p_abs = field.force_n(x, part)
    ref = model.force(GEOM, focus, x[None], GEOM.source_pa_m)[0]
    assert np.linalg.norm(f - ref) < 1e-3 * np.linalg.norm(ref)
    from common.acoustics.field import pressure

    assert p_abs == pytest.approx(abs(pressure(GEOM, focus, x)[0]), rel=1e-3)
    field.set_phases(synthesize("octahedron", GEOM, CENTRE, {}), enabled=True)
    f2, _ = field.force_n(x, part)
    assert not np.allclose(f2, f)
    field.set_phases(focus, enabled=False)
    assert np.all(field.force_n(x, part)[0] == 0)
    with pytest.raises(ValueError, match="force_model"):
        AppliedField(GEOM, MEDIUM, force_model="ray")
