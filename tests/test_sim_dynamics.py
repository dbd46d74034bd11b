"""Particle dynamics of the simulator: Schiller-Naumann terminal velocity, walls, stability."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from common.acoustics.gorkov import PDMS, PS, Material, Particle
from common.rig import load_rig
from services.simulator.dynamics import Body, ParticleState, step

RIG = load_rig()
G = 9.80665


def schiller_naumann_terminal_speed(rho_p: float, d: float, rho_f: float, mu: float) -> float:
    """Solve (ρp − ρf) V g = ½ ρf C_D (π d²/4) w², C_D = 24/Re (1 + 0.15 Re^0.687), for w."""
    volume = math.pi * d**3 / 6
    weight = abs(rho_p - rho_f) * volume * G

    def balance(w: float) -> float:
        re = rho_f * w * d / mu
        cd = 24.0 / re * (1.0 + 0.15 * re**0.687)
        return 0.5 * rho_f * cd * math.pi * d**2 / 4 * w**2 - weight

    return brentq(balance, 1e-9, 1.0)


def body_of(density: float, d: float) -> Body:
    """A sphere of the given density (a made-up material; only its density matters here)."""
    return Body(Particle(Material("test", density, 4e-10), d), RIG.medium)


@pytest.mark.parametrize(
    ("label", "rho_p", "d"),
    [("PS 400 µm", 1050.0, 400e-6), ("PDMS 700 µm", 1030.0, 700e-6)],
)
def test_terminal_velocity_matches_schiller_naumann(label: str, rho_p: float, d: float) -> None:
    m = RIG.medium
    material = {"PS": PS, "PDMS": PDMS}[label.split()[0]]
    assert material.density_kg_m3 == rho_p  # the literature value the test's balance uses
    body = Body(Particle(material, d), m)
    expected = schiller_naumann_terminal_speed(rho_p, d, m.density_kg_m3, m.viscosity_pa_s)
    s = ParticleState(np.array([0.025, 0.025, 0.055]), np.zeros(3))
    dt = 1e-3
    for _ in range(int(0.5 / dt)):  # ~35 drag times
        s = step(s, body, RIG.tank, dt)
    got = -s.velocity_m_s[2]
    assert abs(got - expected) / expected < 0.05, (label, got, expected)
    # and it fell that far: position consistent with the speed
    assert s.position_m[2] < 0.055 - 0.5 * expected * 0.5


def test_falls_to_bottom_and_rests_there() -> None:
    body = body_of(1050.0, 400e-6)
    s = ParticleState(np.array([0.025, 0.025, 0.010]), np.zeros(3))
    for _ in range(int(5.0 / 1e-3)):
        s = step(s, body, RIG.tank, 1e-3)
    assert s.on_bottom
    assert s.position_m[2] == pytest.approx(RIG.tank.min_m[2] + 200e-6)
    assert s.velocity_m_s[2] == 0.0


def test_light_particle_rises_to_surface() -> None:
    body = body_of(900.0, 500e-6)
    s = ParticleState(np.array([0.025, 0.025, 0.055]), np.zeros(3))
    for _ in range(int(5.0 / 1e-3)):
        s = step(s, body, RIG.tank, 1e-3)
    assert s.at_surface
    assert s.position_m[2] == pytest.approx(RIG.tank.max_m[2] - 250e-6)


def test_side_wall_stops_particle() -> None:
    body = body_of(1050.0, 400e-6)
    s = ParticleState(np.array([RIG.tank.max_m[0] - 0.001, 0.025, 0.03]), np.array([0.1, 0, 0]))
    for _ in range(200):
        s = step(s, body, RIG.tank, 1e-3)
    assert s.position_m[0] <= RIG.tank.max_m[0] - 200e-6 + 1e-15


def test_particle_follows_uniform_flow() -> None:
    """A neutrally buoyant sphere in a uniform flow ends at the flow's speed."""
    body = body_of(RIG.medium.density_kg_m3, 500e-6)
    u = np.array([0.002, -0.001, 0.0])
    s = ParticleState(np.array([0.025, 0.025, 0.03]), np.zeros(3))
    for _ in range(500):
        s = step(s, body, RIG.tank, 1e-3, lambda x, v: (np.zeros(3), u))
    np.testing.assert_allclose(s.velocity_m_s, u, atol=1e-7)


def test_harmonic_trap_is_stable_and_energy_bounded() -> None:
    """A stiff spring trap (ω dt ≈ 0.5) with drag: the semi-implicit step neither blows up nor
    leaves the equilibrium it must settle to, x_eq = x0 + W/k (W the net weight, k the
    stiffness)."""
    body = body_of(1050.0, 400e-6)
    k = 0.25 * body.effective_mass_kg / (1e-3) ** 2  # ω dt = 0.5
    x0 = np.array([0.025, 0.025, 0.040])

    def spring(x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return -k * (x - x0), np.zeros(3)

    s = ParticleState(x0 + np.array([1e-4, -1e-4, 3e-4]), np.zeros(3))
    for _ in range(3000):
        s = step(s, body, RIG.tank, 1e-3, spring)
    expected = x0 + body.net_weight_n / k
    np.testing.assert_allclose(s.position_m, expected, atol=1e-9)


