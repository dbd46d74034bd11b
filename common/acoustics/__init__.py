"""Acoustic field model of the phased array, Gor'kov forces and trap synthesis.

Public API (the hologram service, the simulator and the tools import these names):

- :class:`ArrayGeometry` (``ArrayGeometry.from_rig(rig)``): element order i = iy * nx + ix,
  centres ((ix + 0.5) p, (iy + 0.5) p, 0) in {C_T}.
- :func:`pressure`, :func:`pressure_derivatives`, :func:`transfer_matrix`: the one propagator
  p(r) = Σ A D(θ_i) exp(i (φ_i − k r_i)) / r_i (ARCHITECTURE §2) with analytic ∇p and ∇∇p.
- :class:`Material`, :data:`PS`, :data:`PDMS`, :class:`Particle`; :func:`gorkov_potential`,
  :func:`gorkov_force`, :func:`stiffness` (Gor'kov, ka ≪ 1 model; the project's particles
  have ka = 2-3.4, see :mod:`common.acoustics.gorkov`).
- :func:`synthesize` (kinds in :data:`TRAP_KINDS`), :func:`quantise`, :func:`dequantise`.
"""

from common.acoustics.field import pressure, pressure_derivatives, transfer_matrix
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import (
    GRAVITY_M_S2,
    MATERIALS,
    PDMS,
    PS,
    Material,
    Particle,
    gorkov_force,
    gorkov_potential,
    stiffness,
)
from common.acoustics.quantise import dequantise, quantise
from common.acoustics.traps import TRAP_KINDS, TrapError, synthesize

__all__ = [
    "GRAVITY_M_S2",
    "MATERIALS",
    "PDMS",
    "PS",
    "TRAP_KINDS",
    "ArrayGeometry",
    "Material",
    "Particle",
    "TrapError",
    "dequantise",
    "gorkov_force",
    "gorkov_potential",
    "pressure",
    "pressure_derivatives",
    "quantise",
    "stiffness",
    "synthesize",
    "transfer_matrix",
]
