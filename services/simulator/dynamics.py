"""The particle's equation of motion and its fixed-step integrator.

A rigid sphere of diameter d and density ρ_p moves in a fluid of density ρ_f and viscosity μ
whose local velocity is u (background flow plus acoustic streaming). With V = π d³ / 6:

    (ρ_p + C_m ρ_f) V dv/dt = (ρ_p − ρ_f) V g + F_ac + F_D

- gravity and buoyancy: (ρ_p − ρ_f) V g with g = −9.80665 m/s² ẑ (``Particle.net_weight_n``;
  z points up, from the array into the water, ARCHITECTURE §2);
- added mass C_m = 0.5 (a sphere in an unbounded fluid); the fluid's own acceleration
  (Du/Dt) is neglected, which is exact for the uniform background flow and a small error in
  the streaming column, whose velocity changes over millimetres;
- drag, Schiller-Naumann: C_D = 24/Re (1 + 0.15 Re^0.687), Re = ρ_f |v − u| d / μ, i.e.
  F_D = −3 π μ d (1 + 0.15 Re^0.687) (v − u) (valid for Re ≲ 800; the paper's particles
  fall at Re 1-6);
- F_ac: any other force (the acoustic radiation force) from a callback.

Integration is semi-implicit Euler at a fixed step: the drag coefficient β = 3πμd(1 + 0.15
Re^0.687) is frozen at the start of the step and the linear drag solved implicitly,

    v₁ = (m v₀ + Δt (F + β u)) / (m + Δt β),   x₁ = x₀ + Δt v₁,

which is unconditionally stable for the drag (the particle's drag time m/β is ~10 ms for the
paper's particles, so an explicit step at 1 kHz would be marginal) and symplectic for the
conservative trap force, so a trapped particle neither gains nor loses energy numerically.
At steady state v₁ = v₀ and the step reproduces the exact Schiller-Naumann force balance.

The tank (rig.tank) is a box: the array face is the bottom (z = tank.min z) and the water
surface the top (tank.max z). A particle touching a wall is put back at contact distance and
loses its velocity component into the wall (at these Reynolds numbers the fluid film stops
it; there is no bounce).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from common.acoustics.gorkov import Particle
from common.rig import MediumConfig, TankConfig

ADDED_MASS_COEFFICIENT = 0.5

# (position m (3,), velocity m/s (3,)) -> (external force N (3,), fluid velocity m/s (3,)).
# "External" means everything except gravity, buoyancy and drag (i.e. the radiation force).
Environment = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Body:
    """The sphere (``common.acoustics.Particle``: material and diameter) in the rig's fluid,
    with what the equation of motion needs: masses, net weight, drag."""

    particle: Particle
    medium: MediumConfig

    @property
    def radius_m(self) -> float:
        return self.particle.radius_m

    @property
    def diameter_m(self) -> float:
        return self.particle.diameter_m

    @cached_property
    def effective_mass_kg(self) -> float:
        """(ρ_p + C_m ρ_f) V: the particle's mass plus the added mass of the fluid."""
        rho_p = self.particle.material.density_kg_m3
        return (rho_p + ADDED_MASS_COEFFICIENT * self.medium.density_kg_m3) * (
            self.particle.volume_m3
        )

    @cached_property
    def net_weight_n(self) -> np.ndarray:
        """Gravity plus buoyancy, (ρ_p − ρ_f) V g, along −z (N, shape (3,); read-only)."""
        w = np.array([0.0, 0.0, -self.particle.net_weight_n(self.medium)])
        w.setflags(write=False)
        return w

    def reynolds(self, relative_speed_m_s: float) -> float:
        """Re = ρ_f |v − u| d / μ."""
        m = self.medium
        return m.density_kg_m3 * relative_speed_m_s * self.diameter_m / m.viscosity_pa_s

    def drag_coefficient_n_s_m(self, relative_speed_m_s: float) -> float:
        """β such that F_D = −β (v − u): 3 π μ d (1 + 0.15 Re^0.687) (Schiller-Naumann)."""
        re = self.reynolds(relative_speed_m_s)
        mu = self.medium.viscosity_pa_s
        return 3.0 * math.pi * mu * self.diameter_m * (1.0 + 0.15 * re**0.687)


@dataclass
class ParticleState:
    """Position (m, {C_T}) and velocity (m/s) of the particle's centre, and wall contact."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    on_bottom: bool = False
    at_surface: bool = False

    def copy(self) -> ParticleState:
        return ParticleState(
            self.position_m.copy(), self.velocity_m_s.copy(), self.on_bottom, self.at_surface
        )


def step(
    state: ParticleState,
    body: Body,
    tank: TankConfig,
    dt_s: float,
    environment: Environment | None = None,
) -> ParticleState:
    """Advance ``state`` by one semi-implicit step of ``dt_s`` seconds (module docstring)."""
    x = state.position_m
    v = state.velocity_m_s
    if environment is None:
        force = np.zeros(3)
        u = np.zeros(3)
    else:
        force, u = environment(x, v)
    total = body.net_weight_n + force
    w = v - u
    rel = math.sqrt(float(w @ w))
    beta = body.drag_coefficient_n_s_m(rel)
    m = body.effective_mass_kg
    v1 = (m * v + dt_s * (total + beta * u)) / (m + dt_s * beta)
    x1 = x + dt_s * v1
    return _apply_walls(ParticleState(x1, v1), body.radius_m, tank)


@lru_cache(maxsize=16)
def _bounds(tank: TankConfig, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the sphere's centre may be: the tank shrunk by the radius (m, read-only)."""
    lo = np.asarray(tank.min_m, dtype=float) + radius_m
    hi = np.asarray(tank.max_m, dtype=float) - radius_m
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


def _apply_walls(state: ParticleState, radius_m: float, tank: TankConfig) -> ParticleState:
    """Keep the sphere inside the tank; remove the velocity component into a touched wall."""
    x, v = state.position_m, state.velocity_m_s
    lo, hi = _bounds(tank, radius_m)
    below = x < lo
    above = x > hi
    if below.any() or above.any():
        x = np.clip(x, lo, hi)
        v = v.copy()
        v[below & (v < 0)] = 0.0
        v[above & (v > 0)] = 0.0
    return ParticleState(x, v, on_bottom=bool(x[2] <= lo[2]), at_surface=bool(x[2] >= hi[2]))
