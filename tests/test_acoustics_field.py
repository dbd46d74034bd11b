"""The propagator, directivity, analytic derivatives, Gor'kov force and quantisation.

Every physical check compares against a formula written out here, independent of the code
under test (direct summation with numpy's own exp and sinc, scipy's j1, finite differences).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from common.acoustics import (
    PDMS,
    PS,
    ArrayGeometry,
    Material,
    Particle,
    dequantise,
    gorkov_force,
    gorkov_potential,
    pressure,
    pressure_derivatives,
    quantise,
    stiffness,
    synthesize,
)
from common.rig import load_rig

RIG = load_rig()
GEOM = ArrayGeometry.from_rig(RIG)
MEDIUM = RIG.medium
LAM = GEOM.wavelength_m
K = GEOM.wavenumber_rad_m
P0 = np.array([0.025, 0.025, 0.040])


def direct_sum(phases: np.ndarray, points: np.ndarray, geom: ArrayGeometry = GEOM) -> np.ndarray:
    """Independent direct summation: p = Σ A sinc(k a nx/2) sinc(k a ny/2) e^{i(φ − k r)}/r."""
    c = geom.centres_m
    d = points[:, None, :] - c[None, :, :]
    r = np.linalg.norm(d, axis=2)
    a = geom.element_size_m
    dirv = np.sinc(K * a / 2 * d[..., 0] / r / np.pi) * np.sinc(K * a / 2 * d[..., 1] / r / np.pi)
    return (geom.source_pa_m * dirv * np.exp(1j * (phases[None, :] - K * r)) / r).sum(axis=1)


def fwhm(s: np.ndarray, mag: np.ndarray) -> float:
    """Full width at half maximum of a sampled single-peaked profile (linear interpolation)."""
    half = mag.max() / 2
    i0 = int(np.argmax(mag))
    lo = i0
    while lo > 0 and mag[lo] > half:
        lo -= 1
    hi = i0
    while hi < len(mag) - 1 and mag[hi] > half:
        hi += 1
    left = np.interp(half, [mag[lo], mag[lo + 1]], [s[lo], s[lo + 1]])
    right = np.interp(half, [mag[hi], mag[hi - 1]], [s[hi], s[hi - 1]])
    return float(right - left)


def one_element(shape: str) -> ArrayGeometry:
    return ArrayGeometry.build(1, 1, 1e-3, 1e-3, shape, 2.3e6, 1482.0, 998.0, 2.0)


def test_element_order_and_centres() -> None:
    c = GEOM.centres_m
    assert c.shape == (2500, 3)
    for ix, iy in [(0, 0), (1, 0), (0, 1), (49, 0), (7, 33), (49, 49)]:
        i = iy * 50 + ix
        assert GEOM.index(ix, iy) == i
        np.testing.assert_allclose(c[i], [(ix + 0.5) * 1e-3, (iy + 0.5) * 1e-3, 0.0])
    grid = GEOM.as_grid(np.arange(2500))
    assert grid[3, 5] == 3 * 50 + 5


@pytest.mark.parametrize("shape", ["square", "circle"])
def test_single_element_directivity_is_the_exact_formula(shape: str) -> None:
    geom = one_element(shape)
    c = geom.centres_m[0]
    rng = np.random.default_rng(3)
    # Directions from broadside to 80°, including tiny angles (series branch) and nulls.
    theta = np.concatenate([[0.0, 1e-5, 1e-3, 0.05], rng.uniform(0, 1.4, 40)])
    az = rng.uniform(0, 2 * np.pi, theta.size)
    r = 0.03
    n = np.stack([np.sin(theta) * np.cos(az), np.sin(theta) * np.sin(az), np.cos(theta)], 1)
    pts = c + r * n
    beta = K * 1e-3 / 2
    if shape == "square":
        dirv = np.sinc(beta * n[:, 0] / np.pi) * np.sinc(beta * n[:, 1] / np.pi)
    else:
        u = beta * np.sin(theta)
        us = np.where(u == 0, 1.0, u)
        dirv = np.where(u == 0, 1.0, 2 * special.j1(us) / us)
    expected = 2.0 * dirv * np.exp(-1j * K * r) / r
    got = pressure(geom, np.zeros(1), pts)
    np.testing.assert_allclose(got, expected, rtol=0, atol=2e-6 * np.abs(expected).max())


@pytest.mark.parametrize("shape", ["square", "circle"])
def test_analytic_gradient_and_hessian_match_finite_differences(shape: str) -> None:
    geom = ArrayGeometry.build(12, 9, 1e-3, 0.9e-3, shape, 2.3e6, 1482.0, 998.0, 3.0)
    rng = np.random.default_rng(7)
    phases = rng.uniform(0, 2 * np.pi, geom.n_elements)
    pts = np.column_stack(
        [rng.uniform(-0.005, 0.017, 6), rng.uniform(-0.005, 0.014, 6), rng.uniform(0.004, 0.03, 6)]
    )
    # include a point right above an element centre (directivity series branch)
    pts = np.vstack([pts, geom.centres_m[40] + [0, 0, 0.01]])
    p, grad, hess = pressure_derivatives(geom, phases, pts)
    np.testing.assert_allclose(p, pressure(geom, phases, pts), rtol=1e-12)
    h = 2e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (pressure(geom, phases, pts + e) - pressure(geom, phases, pts - e)) / (2 * h)
        np.testing.assert_allclose(grad[:, a], fd, atol=1e-4 * np.abs(grad).max())
        gp = pressure_derivatives(geom, phases, pts + e, order=1)[1]
        gm = pressure_derivatives(geom, phases, pts - e, order=1)[1]
        fd_h = (gp - gm) / (2 * h)
        np.testing.assert_allclose(hess[:, :, a], fd_h, atol=1e-4 * np.abs(hess).max())
    np.testing.assert_allclose(hess, np.swapaxes(hess, 1, 2), atol=1e-9 * np.abs(hess).max())


def test_propagator_matches_direct_summation() -> None:
    rng = np.random.default_rng(11)
    phases = rng.uniform(0, 2 * np.pi, GEOM.n_elements)
    pts = rng.uniform([0.0, 0.0, 0.01], [0.05, 0.05, 0.055], (40, 3))
    np.testing.assert_allclose(
        pressure(GEOM, phases, pts), direct_sum(phases, pts), rtol=0, atol=1e-6 * 2500 * 3 / 0.01
    )


def test_focus_peak_on_commanded_point_and_widths_match_direct_sum() -> None:
    phases = synthesize("focus", GEOM, P0)
    # Peak search on a fine 3-D grid around P.
    lat = np.linspace(-0.3e-3, 0.3e-3, 13)
    ax = np.linspace(-2.0e-3, 2.0e-3, 41)
    gx, gy, gz = np.meshgrid(lat, lat, ax, indexing="ij")
    pts = P0 + np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    mag = np.abs(pressure(GEOM, phases, pts))
    peak = pts[np.argmax(mag)]
    assert np.hypot(*(peak[:2] - P0[:2])) <= LAM / 10
    assert abs(peak[2] - P0[2]) <= LAM / 2
    # Lateral and axial profiles: same widths as the independent direct summation.
    s_lat = np.linspace(-1.5e-3, 1.5e-3, 121)
    s_ax = np.linspace(-12e-3, 12e-3, 241)
    line_x = P0 + np.column_stack([s_lat, 0 * s_lat, 0 * s_lat])
    line_z = P0 + np.column_stack([0 * s_ax, 0 * s_ax, s_ax])
    for s, line in [(s_lat, line_x), (s_ax, line_z)]:
        w_model = fwhm(s, np.abs(pressure(GEOM, phases, line)))
        w_direct = fwhm(s, np.abs(direct_sum(phases, line)))
        assert w_model == pytest.approx(w_direct, rel=0.01)
    # Diffraction estimates for a uniform square aperture L = 50 mm: lateral ≈ 0.89 λ z / L
    # (0.46 mm), axial ≈ 7 λ (z/L)² (2.9 mm); the element directivity (1 mm > λ) apodises the
    # aperture, so the real focus is wider, up to about twice (ARCHITECTURE §2: 4.4 mm axial).
    lat_w = fwhm(s_lat, np.abs(pressure(GEOM, phases, line_x)))
    ax_w = fwhm(s_ax, np.abs(pressure(GEOM, phases, line_z)))
    assert 0.89 * LAM * 0.040 / 0.050 < lat_w < 2.0 * 0.89 * LAM * 0.040 / 0.050
    assert 7 * LAM * (0.040 / 0.050) ** 2 < ax_w < 2.0 * 7 * LAM * (0.040 / 0.050) ** 2


def test_conjugate_phases_defocus_the_array() -> None:
    """The opposite sign convention makes Eq. 3 defocus (ARCHITECTURE §2)."""
    phases = synthesize("focus", GEOM, P0)
    s_ax = np.linspace(-25e-3, 15e-3, 401)
    line = P0 + np.column_stack([0 * s_ax, 0 * s_ax, s_ax])
    good = np.abs(pressure(GEOM, phases, line))
    # p with exp(+i(φ + k r)) is the complex conjugate of p with phases −φ in this propagator.
    bad = np.abs(pressure(GEOM, -phases, line))
    assert abs(s_ax[np.argmax(good)]) <= LAM / 2
    assert s_ax[np.argmax(bad)] == pytest.approx(-3.4e-3, abs=0.5e-3)
    assert bad.max() < 0.2 * good.max()
    assert fwhm(s_ax, bad) > 1.5 * fwhm(s_ax, good)


def test_contrast_factors_of_the_literature_materials() -> None:
    assert PS.f1(MEDIUM) == pytest.approx(0.46, abs=0.01)
    assert PS.f2(MEDIUM) == pytest.approx(0.034, abs=0.002)
    assert PDMS.f1(MEDIUM) == pytest.approx(-1.0, abs=0.02)
    assert PDMS.f2(MEDIUM) == pytest.approx(0.02, abs=0.002)
    kappa = 1 / (1050 * (2350**2 - 4 / 3 * 1120**2))
    assert PS.compressibility_1_pa == pytest.approx(kappa)


def test_gorkov_force_is_minus_gradient_of_potential() -> None:
    rng = np.random.default_rng(5)
    phases = synthesize("twin", GEOM, P0) + rng.normal(0, 0.3, GEOM.n_elements)
    pts = P0 + rng.uniform(-0.6e-3, 0.6e-3, (8, 3))
    for mat in (PS, PDMS, Material.fluid("oil", 900.0, 1400.0)):
        part = Particle(mat, 500e-6)
        f = gorkov_force(GEOM, phases, pts, part, MEDIUM)
        h = 1e-6
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            du = gorkov_potential(GEOM, phases, pts + e, part, MEDIUM) - gorkov_potential(
                GEOM, phases, pts - e, part, MEDIUM
            )
            np.testing.assert_allclose(f[:, a], -du / (2 * h), atol=2e-4 * np.abs(f).max())


def test_gorkov_potential_formula_at_a_point() -> None:
    phases = synthesize("focus", GEOM, P0)
    pt = P0 + np.array([1e-4, -2e-4, 3e-4])
    p, grad, _ = pressure_derivatives(GEOM, phases, pt[None, :])
    part = Particle(PS, 400e-6)
    rho, c, w = MEDIUM.density_kg_m3, MEDIUM.sound_speed_m_s, GEOM.omega_rad_s
    v = grad[0] / (1j * w * rho)  # velocity amplitude
    p2_mean = abs(p[0]) ** 2 / 2
    v2_mean = np.sum(np.abs(v) ** 2) / 2
    vol = math.pi * 400e-6**3 / 6
    u = vol * (PS.f1(MEDIUM) * p2_mean / (2 * rho * c * c) - PS.f2(MEDIUM) * 0.75 * rho * v2_mean)
    assert gorkov_potential(GEOM, phases, pt, part, MEDIUM)[0] == pytest.approx(u, rel=1e-9)


def test_focus_attracts_pdms_and_repels_ps_laterally() -> None:
    phases = synthesize("focus", GEOM, P0)
    k_pdms = stiffness(GEOM, phases, P0, Particle(PDMS, 500e-6), MEDIUM)[0]
    k_ps = stiffness(GEOM, phases, P0, Particle(PS, 400e-6), MEDIUM)[0]
    assert np.all(k_pdms > 0)  # f1 < 0: drawn to the pressure maximum, stable on all axes
    assert k_ps[0] < 0 and k_ps[1] < 0  # f1 > 0: pushed out of the focus sideways
    # Lateral stiffness from the formula K = −2 K1 ∂²|p|²/∂x² (the |∇p|² term is ~f2/f1 smaller):
    p, grad, hess = pressure_derivatives(GEOM, phases, P0[None, :])
    d2 = 2 * (np.abs(grad[0, 0]) ** 2 + np.real(np.conj(p[0]) * hess[0, 0, 0]))
    vol = math.pi * 500e-6**3 / 6
    k1 = vol * PDMS.f1(MEDIUM) / (4 * MEDIUM.density_kg_m3 * MEDIUM.sound_speed_m_s**2)
    assert k_pdms[0] == pytest.approx(k1 * d2, rel=0.1)


@pytest.mark.parametrize("bits", [1, 2, 4, 8, 12, 16])
def test_quantisation_error_bound(bits: int) -> None:
    rng = np.random.default_rng(bits)
    phases = rng.uniform(-20, 20, 5000)
    levels = quantise(phases, bits)
    assert levels.dtype == np.uint16
    assert levels.min() >= 0 and int(levels.max()) < 2**bits
    back = dequantise(levels, bits)
    err = np.angle(np.exp(1j * (back - phases)))
    assert np.max(np.abs(err)) <= math.pi / 2**bits + 1e-9
    # round trip of exact levels is exact
    np.testing.assert_array_equal(quantise(dequantise(levels, bits), bits), levels)


def test_bad_inputs_name_the_field() -> None:
    phases = np.zeros(GEOM.n_elements)
    with pytest.raises(ValueError, match="points"):
        pressure(GEOM, phases, np.array([[0.01, 0.01, -0.01]]))
    with pytest.raises(ValueError, match="points"):
        pressure(GEOM, phases, np.array([[0.01, np.nan, 0.01]]))
    with pytest.raises(ValueError, match="phases"):
        pressure(GEOM, np.zeros(10), P0)
    with pytest.raises(ValueError, match="amplitude"):
        pressure(GEOM, phases, P0, amplitude=-np.ones(GEOM.n_elements))
    with pytest.raises(ValueError, match="bits"):
        quantise(phases, 0)
    with pytest.raises(ValueError, match="levels"):
        dequantise(np.array([256], dtype=np.uint16), 8)
    with pytest.raises(ValueError, match="diameter_m"):
        Particle(PS, -1.0)
    with pytest.raises(ValueError, match="element_shape"):
        ArrayGeometry.build(2, 2, 1e-3, 1e-3, "hexagon", 2.3e6, 1482.0, 998.0, 1.0)
