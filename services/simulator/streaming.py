"""Acoustic streaming in the focal column: an Eckart (bulk, absorption-driven) model.

The paper explains its PDMS offsets (held 1.6-2.5 mm above the focus, Table I) with
streaming pushing the particle upwards out of the focal zone (Section V.C). This model lets
the simulator study that; it is off by default (scenario ``[streaming]``).

Model (Eckart 1948, Lighthill 1978). Absorption of a travelling wave of intensity I puts a
body force f = 2 α I / c0 (N/m³) on the fluid, along the propagation direction (+z, away from
the array). For a beam column of radius R driving creeping (Stokes) flow inside a coaxial
region of radius R0 where the flow vanishes, μ ∇²u = −f gives on the axis

    u_axis = f R² / (4 μ) · (1 + 2 ln(R0 / R)).

The simulator uses it with the *local* intensity, I = |p|² / (2 ρ0 c0) at the particle's
centre (|p| from the shared propagator), so the streaming is confined to where the field is
strong (the focal column) and vanishes with the array off:

    u_s(r) = ẑ · scale · (2 α |p(r)|² / (2 ρ0 c0²)) · R² / (4 μ) · (1 + 2 ln(R0 / R)),

with α = α0 f² (water: α0 ≈ 25e-15 Np s²/m, α ≈ 0.13 Np/m at 2.3 MHz). ``scale`` is a
dimensionless tuning factor: the local-intensity, no-return-flow, steady, creeping-flow
assumptions make this an order-of-magnitude model (real focal jets also carry the nonlinear
harmonics' extra absorption, which raises the velocity), so it is meant for studying how an
upward drag shifts the equilibrium, not for predicting the paper's offsets from first
principles.

The creeping-flow solution stops holding once the jet's own Reynolds number over the column
(ρ u R / μ) reaches order 10, and at MPa focal pressures the linear absorption model does
too; the velocity is therefore capped at ``cap_m_s`` (default 2 cm/s, Re ≈ 10 over a 0.5 mm
column): u_s = min(u_Eckart, cap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.rig import RigConfig


@dataclass(frozen=True)
class EckartStreaming:
    """u_s = min(gain · |p|², cap) along +z (module docstring); gain in (m/s)/Pa²."""

    gain_m_s_per_pa2: float
    cap_m_s: float = 0.02

    @classmethod
    def from_parameters(
        cls,
        rig: RigConfig,
        absorption_np_m_hz2: float,
        beam_radius_m: float,
        outer_radius_m: float,
        scale: float,
        cap_m_s: float = 0.02,
    ) -> EckartStreaming:
        """Build the model for ``rig``'s medium and frequency (SI arguments, see module)."""
        if not outer_radius_m > beam_radius_m > 0:
            raise ValueError(
                f"EckartStreaming: field 'outer_radius_m' = {outer_radius_m!r} must exceed "
                f"'beam_radius_m' = {beam_radius_m!r} > 0"
            )
        m = rig.medium
        alpha = absorption_np_m_hz2 * rig.array.frequency_hz**2  # Np/m
        # f = 2 α I / c0 with I = |p|² / (2 ρ0 c0): f = α |p|² / (ρ0 c0²)
        body_force_per_pa2 = alpha / (m.density_kg_m3 * m.sound_speed_m_s**2)
        column = beam_radius_m**2 / (4.0 * m.viscosity_pa_s) * (
            1.0 + 2.0 * math.log(outer_radius_m / beam_radius_m)
        )
        return cls(scale * body_force_per_pa2 * column, float(cap_m_s))

    def velocity_m_s(self, pressure_amplitude_pa: float) -> np.ndarray:
        """Streaming velocity (m/s, (3,)) where the pressure amplitude is |p| (Pa)."""
        u = min(self.gain_m_s_per_pa2 * pressure_amplitude_pa**2, self.cap_m_s)
        return np.array([0.0, 0.0, u])
