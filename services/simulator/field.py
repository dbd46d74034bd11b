"""The applied acoustic field as the simulator uses it: the radiation force at the particle.

The field is the shared propagator's (``common.acoustics.field``) over the hologram the FPGA
boards have committed (``ArrayState``: levels, bits, enabled), with the element amplitude
rig.array.source_pa_m × the scenario's ``array.amplitude_scale``. The force is Gor'kov's
(``common.acoustics.gorkov.force_from_derivatives``): a ka ≪ 1 model used here at ka = 2-3.4
(PS 400 µm to PDMS 700 µm at 2.3 MHz), outside its validity; it is the project's baseline,
right in sign and in which traps hold, indicative only in magnitude. No wall or surface
reflections are modelled (free field, as the propagator).

Speed (the physics runs at ≥ 1 kHz, one point, 2500 elements). The full analytic Hessian
from the propagator costs ~5 ms per point, far too slow per step. The simulator therefore
uses a local plane-wave expansion of the *same* propagator about an anchor point r0 near the
particle:

    p(r0 + δ) ≈ Σ_i c_i exp(−i k n_i·δ),    c_i = H_i(r0) q_i,

with H_i(r0) the propagator's per-element transfer term at r0 (``transfer_matrix``), q_i the
element's complex drive and n_i the unit vector from element i to r0. Its gradient and
Hessian are analytic: ∇p = Σ c_i (−i k n_i) e_i, ∇∇p = −k² Σ c_i n_i n_iᵀ e_i. Neglected are
the 1/r and directivity changes across δ and the wavefront's curvature; with the anchor
renewed whenever |δ| > ``reanchor_m`` (100 µm) or the hologram changes, the relative error of
p, ∇p and ∇∇p stays below ~1 % (tested against ``pressure_derivatives``), far below the
model's own uncertainty. An anchor costs one transfer row (~0.5 ms); a step ~0.1 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.acoustics.field import pressure, source_vector, transfer_matrix
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import Particle, force_from_derivatives
from common.acoustics.quantise import dequantise
from common.rig import MediumConfig

REANCHOR_M = 100e-6


# The six independent Hessian entries in the order the moment matrix holds them.
_HESS_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass
class _Anchor:
    """The expansion's cache: valid for one hologram and a ball of radius reanchor_m.

    ``moments`` (N, 10) holds per element [1, k n (3), k² n_a n_b (6, _HESS_PAIRS)], so that
    p, ∇p and ∇∇p come out of one real (2, N) @ (N, 10) product."""

    origin_m: np.ndarray  # r0 (3,)
    coeff_re: np.ndarray  # Re c_i (N,), Pa
    coeff_im: np.ndarray  # Im c_i (N,), Pa
    kn: np.ndarray  # k n_i (N, 3), rad/m
    moments: np.ndarray  # (N, 10)
    work: np.ndarray  # (2, N) scratch: Re and Im of c_i e^{−i k n_i·δ}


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
    ) -> None:
        if not (np.isfinite(amplitude_scale) and amplitude_scale >= 0):
            raise ValueError(f"AppliedField: amplitude_scale = {amplitude_scale!r}: must be >= 0")
        self.geom = geom
        self.medium = medium
        self.amplitude_pa_m = geom.source_pa_m * float(amplitude_scale)
        self.reanchor_m = float(reanchor_m)
        self.phases = np.zeros(geom.n_elements)
        self.enabled = False
        self.trap_id = 0
        self._q = source_vector(geom, self.phases, self.amplitude_pa_m)
        self._anchor: _Anchor | None = None
        self.anchors = 0  # how many anchors were computed (a performance counter)

    # -- the hologram ----------------------------------------------------------------------
    def set_phases(self, phases: np.ndarray, enabled: bool, trap_id: int = 0) -> None:
        """Apply a phase vector (rad, element order) and the array's on/off state."""
        self._q = source_vector(self.geom, phases, self.amplitude_pa_m)
        self.phases = np.asarray(phases, dtype=float).copy()
        self.enabled = bool(enabled)
        self.trap_id = int(trap_id)
        self._anchor = None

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
        kn = self.geom.wavenumber_rad_m * (d / np.linalg.norm(d, axis=1)[:, None])
        n_el = kn.shape[0]
        moments = np.empty((n_el, 10))
        moments[:, 0] = 1.0
        moments[:, 1:4] = kn
        for j, (a, b) in enumerate(_HESS_PAIRS):
            moments[:, 4 + j] = kn[:, a] * kn[:, b]
        self.anchors += 1
        return _Anchor(
            x.copy(), c.real.copy(), c.imag.copy(), kn, moments, np.empty((2, n_el))
        )

    def sample(self, x_m: np.ndarray) -> FieldSample:
        """p, ∇p, ∇∇p at ``x_m`` (3,) from the local expansion (module docstring)."""
        x = np.asarray(x_m, dtype=float)
        a = self._anchor
        if a is None or np.linalg.norm(x - a.origin_m) > self.reanchor_m:
            a = self._anchor = self._make_anchor(x)
        theta = a.kn @ (x - a.origin_m)
        cos, sin = np.cos(theta), np.sin(theta)
        w = a.work  # c e^{−iθ} = (cr cos θ + ci sin θ) + i (ci cos θ − cr sin θ)
        np.multiply(a.coeff_re, cos, out=w[0])
        w[0] += a.coeff_im * sin
        np.multiply(a.coeff_im, cos, out=w[1])
        w[1] -= a.coeff_re * sin
        m = w @ a.moments  # (2, 10)
        s = m[0] + 1j * m[1]
        hess = np.empty((3, 3), dtype=complex)
        for j, (i, k) in enumerate(_HESS_PAIRS):
            hess[i, k] = hess[k, i] = -s[4 + j]
        return FieldSample(complex(s[0]), -1j * s[1:4], hess)

    def force_n(self, x_m: np.ndarray, particle: Particle) -> tuple[np.ndarray, float]:
        """Gor'kov radiation force (N, (3,)) on ``particle`` centred at ``x_m`` and |p| (Pa)
        there; zero with the array off."""
        if not self.enabled or self.amplitude_pa_m == 0.0:
            return np.zeros(3), 0.0
        s = self.sample(x_m)
        f = force_from_derivatives(
            np.array([s.p]), s.grad[None, :], s.hess[None, :, :], self.geom, particle, self.medium
        )[0]
        return f, abs(s.p)
