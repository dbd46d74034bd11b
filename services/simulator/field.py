"""The applied acoustic field as the simulator uses it: the radiation force at the particle.

The field is the shared propagator's (``common.acoustics.field``) over the hologram the FPGA
boards have committed (``ArrayState``: levels, bits, enabled), with the element amplitude
rig.array.source_pa_m × the scenario's ``array.amplitude_scale`` and, when the scenario
gives them, the true array's per-element phase and amplitude errors (``array_errors.py``).
The force is Gor'kov's (``common.acoustics.gorkov.force_from_derivatives``): a ka ≪ 1
model used here at ka = 2-3.4 (PS 400 µm to PDMS 700 µm at 2.3 MHz), outside its validity;
it is the project's baseline, right in sign and in which traps hold, indicative only in
magnitude. No wall or surface reflections are modelled (free field, as the propagator).

Speed (the physics runs at ≥ 1 kHz, one point, 2500 elements). The propagator's analytic
Hessian costs ~0.6 ms per point, too slow per step on the 2-core machine. The simulator
therefore caches, per hologram, an expansion of the *same* propagator about an anchor point
r0 near the particle. Per element, the term c_i = H_i(r0) q_i (``transfer_matrix`` row times
the complex drive) is carried to r0 + δ with its exact distance r_i = |r0 + δ − c_i| and
frozen directivity:

    p(r0 + δ) ≈ Σ_i c_i (r_i0 / r_i) exp(−i k (r_i − r_i0)),
    ∇p ≈ Σ_i (…) (−i k n_i),     ∇∇p ≈ Σ_i (…) (−k² n_i n_iᵀ),     n_i = (r0 + δ − c_i) / r_i.

These drop the 1/r and directivity derivatives, which matter: the PDMS force is dominated by
Re(p* ∇p) = ½ ∇|p|², a small difference of large terms, and the edge elements sit near their
directivity zero. The anchor therefore also takes the exact p, ∇p, ∇∇p at r0 from
``pressure_derivatives``; the expansion supplies only the change from r0:

    X(r0 + δ) ≈ X_exact(r0) + [X_exp(δ) − X_exp(0)]     for X = p, ∇p, ∇∇p,

exact at the anchor (the expansion itself runs in float32; see ``_expansion``), with an error
that grows about linearly with |δ| (≈ 0.035 % of the force per µm near a focus). The anchor
is renewed:

- when |δ| > ``reanchor_m`` (50 µm: force within 2 % of ``gorkov_force``, tested), or
  > 150 µm while the particle is in transit (moving more than 2 µm per sample: within 5 %,
  tested); a particle in transit gets its new anchor 0.8 of the radius *ahead* of it along
  its last step, so that it crosses the ball's diameter rather than its radius (a particle
  falling at 5 mm/s then costs ~20 anchors/s rather than ~120);
- when the hologram changes;
- when the particle has come to (near) rest, slower than ~0.1 mm/s, more than 2 µm from it,
  so that a held particle sits at the propagator's own equilibrium (tested to 5 µm).

An anchor costs ~1 ms; a step ~0.1 ms (on an idle core).

``force_model="partial-wave"`` (default ``"gorkov"``) takes the force from
``common.acoustics.partialwave`` instead (valid at the particles' ka = 2-3.4): one
``PartialWaveForce`` per particle and, per hologram, its ``PartialWaveCache`` (beam coefficients
at an anchor, Taylor-translated; ``python -m tools.forcecheck --bench`` times it). Its anchor
costs ~13 ms, so the ball is 100 µm (force within 2e-4 of the direct evaluation) and 150 µm in
transit (within 3e-3), with the same anchor-ahead rule: a 5-mm/s fall costs ~20 anchors/s
(0.25 s of CPU per simulated second) instead of ~110 at 50 µm (1.4 s: the twin fell behind the
wall clock during every catch and carry).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.acoustics.field import (
    pressure,
    pressure_derivatives,
    source_vector,
    transfer_matrix,
)
from common.acoustics.forcemodel import FORCE_MODELS
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import Particle, force_from_derivatives
from common.acoustics.partialwave import PartialWaveCache, PartialWaveForce
from common.acoustics.quantise import dequantise
from common.rig import MediumConfig
from services.simulator.array_errors import ArrayErrors

REANCHOR_M = 50e-6
REANCHOR_FAST_M = 150e-6  # ball radius for a particle in transit (force within 5 %)
FAST_STEP_M = 2e-6  # moved more than this since the last sample: in transit (≳ 2 mm/s at 1 kHz)
REFINE_M = 2e-6  # a particle at rest this far from the anchor gets an exact anchor
AT_REST_M = 1e-7  # moved less than this since the last sample (≈ 0.1 mm/s at 1 kHz): at rest
AHEAD_FRACTION = 0.8  # a particle in transit is re-anchored this fraction of the radius ahead
PW_RADIUS_M = 100e-6  # partial-wave cache ball (force within 2e-4, partialwave.py)
PW_RADIUS_TRANSIT_M = 150e-6  # ... for a particle in transit (within 3e-3)


# The six independent Hessian entries in the order the moment matrix holds them.
_HESS_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass
class _Anchor:
    """The expansion's cache: valid for one hologram and a ball of radius reanchor_m."""

    origin_m: np.ndarray  # r0 (3,), float64
    offsets_m: np.ndarray  # r0 − c_i, (3, N): components in rows (contiguous); float32 below
    dist_m: np.ndarray  # |r0 − c_i| (N,)
    dist2_m2: np.ndarray  # |r0 − c_i|² (N,)
    coeff_re: np.ndarray  # Re c_i · |r0 − c_i| (N,), Pa·m
    coeff_im: np.ndarray  # Im c_i · |r0 − c_i| (N,), Pa·m
    moments: np.ndarray  # (10, N) scratch: [1, k n (3), k² n_a n_b (6, _HESS_PAIRS)]
    work: np.ndarray  # (2, N) scratch: Re and Im of the per-element terms
    correction: np.ndarray  # (10,) complex: exact − expansion [p, ∇p, ∇∇p (pairs)] at r0


@dataclass(frozen=True)
class FieldSample:
    """The field at one point: complex pressure (Pa), gradient (Pa/m), Hessian (Pa/m²)."""

    p: complex
    grad: np.ndarray
    hess: np.ndarray


class AppliedField:
    """The array's field for the committed hologram, with the per-particle force cache."""

    def __init__(
        self,
        geom: ArrayGeometry,
        medium: MediumConfig,
        amplitude_scale: float = 1.0,
        reanchor_m: float = REANCHOR_M,
        force_model: str = "gorkov",
        errors: ArrayErrors | None = None,
    ) -> None:
        if not (np.isfinite(amplitude_scale) and amplitude_scale >= 0):
            raise ValueError(f"AppliedField: amplitude_scale = {amplitude_scale!r}: must be >= 0")
        if force_model not in FORCE_MODELS:
            raise ValueError(
                f"AppliedField: force_model = {force_model!r}: must be one of "
                f"{', '.join(FORCE_MODELS)}"
            )
        self.force_model = force_model
        self._pw_models: dict[Particle, PartialWaveForce] = {}
        self._pw_cache: PartialWaveCache | None = None
        self.geom = geom
        self.medium = medium
        # the true array (array_errors.py): per-element amplitudes, phases offset in set_phases
        self.errors = errors
        self.amplitude_pa_m: float | np.ndarray = geom.source_pa_m * float(amplitude_scale)
        if errors is not None:
            self.amplitude_pa_m = errors.amplitudes_pa_m(self.amplitude_pa_m)
        self.reanchor_m = float(reanchor_m)
        self.reanchor_fast_m = max(REANCHOR_FAST_M, self.reanchor_m)
        self.phases = np.zeros(geom.n_elements)
        self.enabled = False
        self.trap_id = 0
        self._q = source_vector(geom, self.phases, self.amplitude_pa_m)
        self._anchor: _Anchor | None = None
        self._last_x: np.ndarray | None = None
        self.anchors = 0  # how many anchors were computed (a performance counter)

    # -- the hologram ----------------------------------------------------------------------
    def set_phases(self, phases: np.ndarray, enabled: bool, trap_id: int = 0) -> None:
        """Apply a phase vector (rad, element order) and the array's on/off state."""
        if self.errors is not None:
            phases = self.errors.true_phases(phases)
        self._q = source_vector(self.geom, phases, self.amplitude_pa_m)
        self.phases = np.asarray(phases, dtype=float).copy()
        self.enabled = bool(enabled)
        self.trap_id = int(trap_id)
        self._anchor = None
        self._pw_cache = None

    def set_levels(self, levels: np.ndarray, bits: int, enabled: bool, trap_id: int = 0) -> None:
        """Apply quantised levels as the FPGA boards hold them ((ny, nx) or (N,), ``bits``)."""
        lv = np.asarray(levels)
        if lv.size != self.geom.n_elements:
            raise ValueError(
                f"ArrayState: field 'levels' has shape {lv.shape}: expected "
                f"({self.geom.ny}, {self.geom.nx}) elements"
            )
        self.set_phases(dequantise(lv.reshape(-1), bits), enabled, trap_id)

    # -- evaluation ------------------------------------------------------------------------
    def pressure_pa(self, points_m: np.ndarray) -> np.ndarray:
        """Exact complex pressure (M,) Pa at points (M, 3) from the shared propagator
        (zero with the array off)."""
        pts = np.atleast_2d(np.asarray(points_m, dtype=float))
        if not self.enabled:
            return np.zeros(pts.shape[0], dtype=complex)
        return pressure(self.geom, self.phases, pts, self.amplitude_pa_m)

    def _make_anchor(self, x: np.ndarray) -> _Anchor:
        c = transfer_matrix(self.geom, x[None, :])[0] * self._q
        d = x[None, :] - self.geom.centres_m
        r = np.sqrt(np.einsum("nc,nc->n", d, d))
        n_el = r.shape[0]
        f32 = np.float32
        moments = np.empty((10, n_el), dtype=f32)
        moments[0] = 1.0
        a = _Anchor(
            x.copy(), np.ascontiguousarray(d.T, dtype=f32), r.astype(f32), (r * r).astype(f32),
            (c.real * r).astype(f32), (c.imag * r).astype(f32), moments,
            np.empty((2, n_el), dtype=f32), np.zeros(10, dtype=complex),
        )
        p, g, h = pressure_derivatives(self.geom, self.phases, x[None, :], self.amplitude_pa_m)
        assert h is not None
        exact = np.concatenate([p, g[0], [h[0, i, j] for i, j in _HESS_PAIRS]])
        a.correction = exact - self._expansion(a, np.zeros(3))
        self.anchors += 1
        return a

    def _expansion(self, a: _Anchor, delta: np.ndarray) -> np.ndarray:
        """[p, ∇p, ∇∇p (_HESS_PAIRS)] (10,) complex at r0 + δ from the frozen-directivity
        terms c_i (r_i0 / r_i) exp(−i k (r_i − r_i0)) (module docstring).

        Evaluated in float32 (numpy's SIMD path, ~2× faster): r_i − r_i0 is formed as
        (2 d_i·δ + |δ|²) / (r_i + r_i0), exact to float32 rounding of the *change* (~1e-7
        relative), so the phase error is ~1e-7 rad; the ten sums carry ~1e-6 relative error,
        and the anchor's correction is formed through the same path, so it cancels at r0."""
        f32 = np.float32
        k = f32(self.geom.wavenumber_rad_m)
        d = delta.astype(f32)
        dv = a.offsets_m + d[:, None]  # (3, N)
        u = f32(2.0) * (d @ a.offsets_m) + d @ d  # |r − c_i|² − |r0 − c_i|²
        r = np.sqrt(a.dist2_m2 + u)
        inv_r = f32(1.0) / r
        theta = k * (u / (r + a.dist_m))  # k (r_i − r_i0), |θ| ≤ k |δ| ≲ 0.5 rad
        sin, cos = np.sin(theta), np.cos(theta)
        cr, ci = a.coeff_re * inv_r, a.coeff_im * inv_r
        w = a.work  # c e^{−iθ} = (cr cos θ + ci sin θ) + i (ci cos θ − cr sin θ)
        np.multiply(cr, cos, out=w[0])
        w[0] += ci * sin
        np.multiply(ci, cos, out=w[1])
        w[1] -= cr * sin
        mom = a.moments
        np.multiply(dv, k * inv_r, out=mom[1:4])  # k n_i
        for j, (ia, ib) in enumerate(_HESS_PAIRS):
            np.multiply(mom[1 + ia], mom[1 + ib], out=mom[4 + j])
        m = (w @ mom.T).astype(float)  # (2, 10)
        s = m[0] + 1j * m[1]
        s[1:4] *= -1j  # ∇ e^{−ikr} = −i k n e^{−ikr}
        s[4:] *= -1.0  # ∇∇ e^{−ikr} ≈ −k² n nᵀ e^{−ikr}
        return s

    def _motion(self, x: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """(the unit direction of the step from the last sample if the particle is in transit,
        moving more than FAST_STEP_M since it, else None; whether it moved less than
        AT_REST_M) for the sample at ``x``; remembers ``x`` as the last sample."""
        last, self._last_x = self._last_x, x.copy()
        if last is None:
            return None, False
        step_m = x - last
        moved = float(np.linalg.norm(step_m))
        return (step_m / moved if moved > FAST_STEP_M else None), moved < AT_REST_M

    def sample(self, x_m: np.ndarray) -> FieldSample:
        """p, ∇p, ∇∇p at ``x_m`` (3,) from the cached expansion (module docstring)."""
        x = np.asarray(x_m, dtype=float)
        a = self._anchor
        dist = np.inf if a is None else float(np.linalg.norm(x - a.origin_m))
        heading, at_rest = self._motion(x)
        radius = self.reanchor_m if heading is None else self.reanchor_fast_m
        if a is None or dist > radius or (at_rest and dist > REFINE_M):
            ahead = 0.0 if heading is None else AHEAD_FRACTION * radius * heading
            a = self._anchor = self._make_anchor(x + ahead)
        s = self._expansion(a, x - a.origin_m) + a.correction
        hess = np.empty((3, 3), dtype=complex)
        for j, (i, k) in enumerate(_HESS_PAIRS):
            hess[i, k] = hess[k, i] = s[4 + j]
        return FieldSample(complex(s[0]), s[1:4].copy(), hess)

    def force_n(self, x_m: np.ndarray, particle: Particle) -> tuple[np.ndarray, float]:
        """Radiation force (N, (3,)) on ``particle`` centred at ``x_m`` and |p| (Pa) there, by
        the ``force_model`` (Gor'kov by default); zero with the array off."""
        if not self.enabled or not np.any(self.amplitude_pa_m):
            return np.zeros(3), 0.0
        if self.force_model == "partial-wave":
            return self._partial_wave_force(np.asarray(x_m, dtype=float), particle)
        s = self.sample(x_m)
        f = force_from_derivatives(
            np.array([s.p]), s.grad[None, :], s.hess[None, :, :], self.geom, particle, self.medium
        )[0]
        return f, abs(s.p)

    def _partial_wave_force(self, x: np.ndarray, particle: Particle) -> tuple[np.ndarray, float]:
        model = self._pw_models.get(particle)
        if model is None:
            model = PartialWaveForce(particle, self.medium, self.geom.frequency_hz)
            self._pw_models[particle] = model
        cache = self._pw_cache
        if cache is None or cache.model is not model:
            cache = self._pw_cache = model.cache(self.geom, self.phases, self.amplitude_pa_m)
        heading, _ = self._motion(x)
        if heading is None:
            return cache.force_n(x, PW_RADIUS_M)
        return cache.force_n(x, PW_RADIUS_TRANSIT_M, AHEAD_FRACTION * PW_RADIUS_TRANSIT_M * heading)
