"""Does a trap hold a particle? Equilibrium under gravity, stiffness there, lifting margin.

All in the Gor'kov model of :mod:`common.acoustics.gorkov` (ka ≪ 1 assumed; the project's
particles have ka = 2-3.4, so these are model figures, not predictions of the real rig).
Gravity acts along −z: the net weight W = (ρp − ρ0) V g pulls a PS or PDMS sphere down, so the
acoustic force must supply +W at the equilibrium.

Because both the Gor'kov force and the weight scale with the particle volume, ratios such as
``lift_ratio`` are the same for every diameter of one material.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import Particle, gorkov_force, stiffness
from common.rig import MediumConfig


@dataclass(frozen=True)
class HoldResult:
    """How a trap at ``commanded_m`` holds ``particle``.

    Attributes:
        holds: an equilibrium under gravity exists near the commanded point with positive
            stiffness on all three axes.
        equilibrium_m: (3,) the equilibrium (or the last Newton iterate when none), m.
        offset_m: (3,) equilibrium − commanded, m.
        stiffness_n_m: (3,) −∂F_a/∂x_a at the equilibrium, N/m.
        lift_ratio: max over the vertical line below the commanded point (down to
            ``depth_m``) of F_z / W: > 1 means the trap can lift the particle.
    """

    holds: bool
    equilibrium_m: np.ndarray
    offset_m: np.ndarray
    stiffness_n_m: np.ndarray
    lift_ratio: float


def net_force(
    geom: ArrayGeometry,
    phases: np.ndarray,
    points: np.ndarray,
    particle: Particle,
    medium: MediumConfig,
    amplitude: float | np.ndarray | None = None,
) -> np.ndarray:
    """Acoustic force plus net weight (−W e_z), (M, 3) N."""
    f = gorkov_force(geom, phases, points, particle, medium, amplitude)
    f[:, 2] -= particle.net_weight_n(medium)
    return f


def lift_ratio(
    geom: ArrayGeometry,
    phases: np.ndarray,
    position_m: np.ndarray,
    particle: Particle,
    medium: MediumConfig,
    amplitude: float | np.ndarray | None = None,
    depth_m: float = 1.5e-3,
    samples: int = 31,
) -> float:
    """max_{0 ≤ s ≤ depth} F_z(P − s e_z) / W: the peak upward acoustic force below the trap
    in units of the net weight (> 1: the trap lifts the particle back)."""
    pts = np.repeat(np.asarray(position_m, dtype=float)[None, :], samples, axis=0)
    pts[:, 2] -= np.linspace(0.0, depth_m, samples)
    fz = gorkov_force(geom, phases, pts, particle, medium, amplitude)[:, 2]
    return float(np.max(fz) / particle.net_weight_n(medium))


def _force_and_jacobian(
    geom: ArrayGeometry,
    phases: np.ndarray,
    point_m: np.ndarray,
    particle: Particle,
    medium: MediumConfig,
    amplitude: float | np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Acoustic force (3,) N at one point and ∂F_a/∂x_b (3, 3) N/m there by central
    differences (step λ/64) of the analytic force; one propagation of 7 points."""
    h = geom.wavelength_m / 64.0
    pts = np.repeat(np.asarray(point_m, dtype=float)[None, :], 7, axis=0)
    for b in range(3):
        pts[1 + 2 * b, b] += h
        pts[2 + 2 * b, b] -= h
    f = gorkov_force(geom, phases, pts, particle, medium, amplitude)
    jac = np.stack([(f[1 + 2 * b] - f[2 + 2 * b]) / (2 * h) for b in range(3)], axis=1)
    return f[0], jac


def jacobian(
    geom: ArrayGeometry,
    phases: np.ndarray,
    point_m: np.ndarray,
    particle: Particle,
    medium: MediumConfig,
    amplitude: float | np.ndarray | None = None,
) -> np.ndarray:
    """∂F_a/∂x_b (3, 3) N/m at one point, central differences (step λ/64) of the analytic force."""
    return _force_and_jacobian(geom, phases, point_m, particle, medium, amplitude)[1]


def equilibrium(
    geom: ArrayGeometry,
    phases: np.ndarray,
    start_m: np.ndarray,
    particle: Particle,
    medium: MediumConfig,
    amplitude: float | np.ndarray | None = None,
    max_iter: int = 25,
    max_offset_m: float = 2.0e-3,
) -> tuple[np.ndarray, bool]:
    """Newton search for F_acoustic − W e_z = 0 from ``start_m``; steps limited to λ/8.

    Returns (point, converged): converged when |F_net| < 1e-3 W within ``max_offset_m`` of the
    start and the force Jacobian there is negative definite (a stable equilibrium).
    """
    w = particle.net_weight_n(medium)
    start = np.asarray(start_m, dtype=float)
    x = start.copy()
    lim = geom.wavelength_m / 8.0
    for _ in range(max_iter):
        f, jac = _force_and_jacobian(geom, phases, x, particle, medium, amplitude)
        f[2] -= w
        stable = bool(np.all(np.linalg.eigvalsh(0.5 * (jac + jac.T)) < 0))
        if np.linalg.norm(f) < 1e-3 * abs(w):
            return x, stable
        try:
            step = -np.linalg.solve(jac, f)
        except np.linalg.LinAlgError:
            return x, False
        if not stable:
            # Away from a stable well Newton may climb to a saddle: follow the force instead.
            step = f / (np.linalg.norm(f) + 1e-300) * lim
        n = np.linalg.norm(step)
        if n > lim:
            step *= lim / n
        x = x + step
        if np.linalg.norm(x - start) > max_offset_m:
            return x, False
    return x, False


def assess_hold(
    geom: ArrayGeometry,
    phases: np.ndarray,
    commanded_m: np.ndarray,
    particle: Particle,
    medium: MediumConfig,
    amplitude: float | np.ndarray | None = None,
) -> HoldResult:
    """Equilibrium, its offset and stiffness, and the lifting margin of one trap."""
    cmd = np.asarray(commanded_m, dtype=float)
    eq, ok = equilibrium(geom, phases, cmd, particle, medium, amplitude)
    k = stiffness(geom, phases, eq[None, :], particle, medium, amplitude)[0]
    lift = lift_ratio(geom, phases, cmd, particle, medium, amplitude)
    return HoldResult(
        holds=bool(ok and np.all(k > 0)),
        equilibrium_m=eq,
        offset_m=eq - cmd,
        stiffness_n_m=k,
        lift_ratio=lift,
    )
