"""The axis of a focused beam, and carrying a rest offset from one focus to another.

A beam trap (a focus, a vortex) steered off the array's axis is a tilted beam. A particle
held above its focus rests along the beam, pushed by the radiation force along the direction
the sound travels, so the offset from the trap centre to the rest point tilts with the beam.
Carried 10 mm from an off-axis focus to the axis, PDMS 700 µm in the 53-kPa focus of the twin
came to rest 0.3 mm past the target sideways when the offset learned at the start was kept
as it was (docs/results.md, "The rest offset follows the beam").

**The beam's axis at its focus** (``beam_axis``). Every element's wave reaches the focus in
phase, travelling along n̂_i = (f − c_i)/|f − c_i| with amplitude A_i |D(n̂_i)| / r_i (the
propagator of ``common.acoustics.field``: directivity D, spherical spreading 1/r). In the far
field of each element its particle velocity is p_i n̂_i / (ρ c), so the time-averaged
intensity at the focus, I = ½ Re(p* v), is ∝ |p| Σ_i A_i |D_i| / r_i n̂_i: the beam's axis is
that amplitude-weighted mean of the elements' directions. With 1-mm elements at 2.3 MHz
(k a / 2 ≈ 2.4) the directivity weighs the elements under the focus most, so a focus 9.3 mm
off the axis at z = 46 mm is tilted 4.8°, not the 11.5° of the line from the array's
centre. (Checked against the twin: the rest offset of PDMS 700 µm at that focus, 2.24 mm
long, is 0.26 mm sideways; 2.24 mm × sin 4.8° = 0.19 mm, and the rest, 0.07 mm, is the
weight's share across the tilted beam, κ sin θ below.)

**A vortex's axis is vertical** (``trap_axis``). The vortex adds the helix charge · atan2(y_i −
P_y, x_i − P_x) about the vertical through its focus P (``common.acoustics.traps``): the phase
singularity sits on the aperture under P, and the dark core the particle rests in is the line
from there through P, vertical wherever P is. Measured in the twin: PS 520 µm under the
level-0.135 vortex rested 2.88 mm straight above it on the axis and 2.53 mm above it 10 mm off
the axis, only 0.03 mm outwards (the focus's axis there would have put it 0.22 mm out).

**Carrying the offset** (``turn_offset``). At rest the acoustic force balances the particle's
net weight W ẑ. Along the beam's axis b̂ the push balances W (ẑ·b̂), which sets how far
along the beam the particle rests (ℓ); across it the trap's lateral stiffness K must supply
the weight's share across the beam, w = ẑ − (ẑ·b̂) b̂ (|w| = sin θ), so the particle sits
κ w further out, κ = W / K (a length: 0.8 mm for PDMS 700 µm in the 53-kPa focus, from the
numbers above). The offset is therefore

    d = ℓ b̂ − κ w(b̂) + r,

with r what neither term explains (a residual of the rest table or of the learning). Carried
to a focus with the axis b̂', ℓ and κ are kept, b̂ and w are those of the new axis, and r is
turned by the rotation that takes b̂ onto b̂' (Rodrigues' formula for the smallest rotation
between two unit vectors). κ is the particle's, not the array's: ``weight_share`` reads it
from an offset measured under a tilted beam (the part of d along w), and only where the tilt
makes it measurable (sin θ ≥ ``MIN_TILT_FOR_WEIGHT``); near the axis w vanishes and κ is
whatever was learned before (0 for a particle not yet seen off the axis). Linear in the
particle's displacement from the axis: it holds while κ sin θ is inside the trap's linear
range (tenths of a mm).
"""

from __future__ import annotations

import numpy as np

from common.acoustics.directivity import directivity
from common.acoustics.geometry import ArrayGeometry


def beam_axis(geom: ArrayGeometry, focus_m: np.ndarray,
              amplitude: np.ndarray | None = None) -> np.ndarray:
    """Unit vector along which the sound of an array focused at ``focus_m`` (m, {C_T}, z > 0)
    travels there: Σ A_i |D(n̂_i)| / r_i n̂_i, normalised (module docstring). ``amplitude``
    (Pa·m per element; default the geometry's ``source_pa_m`` for all) weighs dead or weak
    elements."""
    f = np.asarray(focus_m, dtype=float).reshape(3)
    if not (np.all(np.isfinite(f)) and f[2] > 0):
        raise ValueError(f"beam_axis: focus_m = {f.tolist()!r}: must be finite with z > 0 "
                         "(in front of the array)")
    d = f[None, :] - geom.centres_m
    r = np.linalg.norm(d, axis=1)
    n = d / r[:, None]
    beta = 0.5 * geom.wavenumber_rad_m * geom.element_size_m
    w = np.abs(directivity(geom.element_shape, beta, n[:, 0], n[:, 1])) / r
    if amplitude is not None:
        a = np.asarray(amplitude, dtype=float)
        if a.shape not in ((), (geom.n_elements,)) or not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"beam_axis: amplitude of shape {a.shape}: must be a scalar or "
                             f"({geom.n_elements},), finite and ≥ 0 (Pa·m)")
        w = w * a
    b = (w[:, None] * n).sum(axis=0)
    norm = float(np.linalg.norm(b))
    if norm == 0.0:
        raise ValueError("beam_axis: no element radiates towards the focus (all amplitudes 0)")
    return b / norm


def trap_axis(geom: ArrayGeometry, kind: str, focus_m: np.ndarray) -> np.ndarray:
    """The line a beam trap of ``kind`` rests its particle along, as a unit vector: the beam's
    axis for a ``focus``, the vertical for a ``vortex`` (its core is the helix's singular line,
    module docstring); refused for other kinds, which are not beam traps."""
    if kind == "focus":
        return beam_axis(geom, focus_m)
    if kind == "vortex":
        return np.array([0.0, 0.0, 1.0])
    raise ValueError(f"trap_axis: kind = {kind!r}: only a focus or a vortex is a beam trap")


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The 3 × 3 rotation that takes the unit vector ``a`` onto ``b`` about their common
    normal (Rodrigues: R = I + [v]× + [v]×² / (1 + a·b), v = a × b); refused for opposite
    vectors, where that axis is not defined."""
    a = np.asarray(a, dtype=float).reshape(3)
    b = np.asarray(b, dtype=float).reshape(3)
    c = float(a @ b)
    if c <= -1.0 + 1e-9:
        raise ValueError(f"rotation_between: a = {a.tolist()!r} and b = {b.tolist()!r} are "
                         "opposite")
    v = np.cross(a, b)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


MIN_TILT_FOR_WEIGHT = 0.035  # sin θ of 2°: below it the weight's share is not read


def across_weight(axis: np.ndarray) -> np.ndarray:
    """The weight's direction across a beam of unit ``axis``: ẑ − (ẑ·b̂) b̂ (|·| = sin θ)."""
    b = np.asarray(axis, dtype=float).reshape(3)
    return np.array([0.0, 0.0, 1.0]) - b[2] * b


def weight_share(offset_m: np.ndarray, axis: np.ndarray) -> float | None:
    """κ = W / K (m, ≥ 0) read from a rest offset measured under the beam ``axis``: −(d·w) /
    |w|² (module docstring); None where the beam is too close to vertical to tell."""
    w = across_weight(axis)
    s2 = float(w @ w)
    if s2 < MIN_TILT_FOR_WEIGHT ** 2:
        return None
    return max(0.0, -float(np.asarray(offset_m, dtype=float).reshape(3) @ w) / s2)


def turn_offset(offset_m: np.ndarray, from_axis: np.ndarray, to_axis: np.ndarray,
                kappa_m: float = 0.0) -> np.ndarray:
    """The rest offset (m) under a beam of unit ``to_axis`` of a particle that rested
    ``offset_m`` from the focus of the beam ``from_axis``: d = ℓ b̂ − κ w + r with ℓ, κ kept
    and r turned (module docstring)."""
    d = np.asarray(offset_m, dtype=float).reshape(3)
    b0 = np.asarray(from_axis, dtype=float).reshape(3)
    b1 = np.asarray(to_axis, dtype=float).reshape(3)
    along = float(d @ b0)
    residual = d - along * b0 + kappa_m * across_weight(b0)
    return along * b1 - kappa_m * across_weight(b1) + rotation_between(b0, b1) @ residual

