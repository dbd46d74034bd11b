"""Trap synthesis: phase-only holograms (N,) rad in element order for each trap kind.

Kinds (``TRAP_KINDS``) and their parameters (all optional; unknown ones are refused):

- ``focus``: single focus by the paper's Eq. 3, φ_i = 2π − mod(−k d_i, 2π) = (k d_i) mod 2π,
  d_i = |c_i − P|. Traps negative-contrast particles (PDMS, f1 < 0) at the pressure maximum.
- ``octahedron``: the paper's octahedral trap by spatial multiplexing (SM): six vertices
  P ± (D/2) e_x, P ± (D/2) e_y, P ± (D/2) e_z; the array split into 2 × 3 blocks, element
  (ix, iy) serving vertex g = (ix mod 2) + 2 (iy mod 3) in that order (+x, −x, +y, −y, +z, −z)
  with φ_i = (k |c_i − V_g| + δ_g) mod 2π. The group phase offsets δ_g and the diameter D are
  the defaults tuned offline for PS by :mod:`common.acoustics.octahedron_tuning`, stored as a
  small depth table in ``octahedron_tuned.json`` and interpolated in z at run time (the paper's
  zero offsets are a lateral saddle for PS in the Gor'kov model). Params: ``diameter_m``,
  ``offsets_rad`` (6 numbers) override the table.
- ``octahedron-paper``: the paper's plain version, D = 2.4 mm, all δ_g = 0. Param: ``diameter_m``.
- ``vortex``: focus plus a helical phase ``charge`` · atan2(y_i − P_y, x_i − P_x)
  (topological charge 1 by default). Param: ``charge`` (non-zero integer).
- ``twin``: focus plus π on the half of the array with x_i > P_x (``axis`` "x") or y_i > P_y
  (``axis`` "y"): two lobes with a null plane through P. Param: ``axis``.
- ``ib``: iterative backpropagation (:mod:`common.acoustics.solver`) for foci and nulls given
  as offsets from P (m). Params: ``foci_m`` (default: the six octahedron vertices of
  ``diameter_m``, default 2.4 mm), ``amplitudes``, ``nulls_m`` (default [[0, 0, 0]]),
  ``iterations`` (20), ``time_budget_s`` (0.004: with set-up and the final evaluation the
  call stays within the 5 ms goal).

Every kind also takes ``level`` (0 < level ≤ 1, default 1): the **drive level**, the fraction
of the trap's full pressure, realised with phases only (the array has no amplitude control,
docs/acoustics.md §5 and §9.9). A checkerboard phase carrier is added to the trap's phases:
element (ix, iy) gets φ_i + s_i δ with s_i = (−1)^(ix+iy) and δ = arccos(level). Then
q_i = A e^{iφ_i} (cos δ + i s_i sin δ), so the field is exactly
p(r) = cos δ · p_φ(r) + i sin δ · p_φs(r), where p_φ is the trap's own field and p_φs the
field of the trap's phases times the checkerboard. The checkerboard is a phase gradient of
π per pitch d along x and y, k_t = (π/d)(±1, ±1) (all four equivalent on the grid): it steers
p_φs into four grating lobes at sin θ = λ/(d√2) along the array's diagonals (θ = 27.1° for
λ = 0.644 mm, d = 1 mm; the next orders, |k_t| = π√10/d > k, are evanescent), i.e. the trap
displaced by z tan θ ≈ 0.51 z along each diagonal, while near the trap the alternating
signs cancel (|p_φs| ≤ 3e-4 |p_φ| at a focus in the workspace, measured). So the trap's
pressure scales by cos δ = level and its force by level², and the rest of the radiated
power, sin²δ, leaves in the four diagonal lobes (:func:`level_lobe_angle_rad`).

A ``focus`` may instead be given ``pressure_pa``: the focal pressure amplitude (Pa) to drive
it at. It is not a :func:`synthesize` parameter (the phases do not know the element
amplitude): :func:`drive_params` turns it into ``level`` = pressure_pa / |p_full(P)|, with
|p_full(P)| the full-level focus's pressure at its focal point by the propagator at the
element amplitude the caller names (clamped to level 1 when the array cannot reach it). The
hologram service, the rest tables and the tools all call it, so a trap command carrying
``pressure_pa`` means the same focus everywhere.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from common.acoustics.fastmath import atan2_fast, wrap_phase
from common.acoustics.field import pressure
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.quantise import quantise
from common.acoustics.solver import iterative_backpropagation

TWO_PI = 2.0 * math.pi
PAPER_OCTAHEDRON_DIAMETER_M = 2.4e-3
TUNED_FILE = Path(__file__).with_name("octahedron_tuned.json")

LEVEL_PARAM = "level"  # every kind's drive level (module doc)
TRAP_KINDS: dict[str, frozenset[str]] = {
    "focus": frozenset({LEVEL_PARAM}),
    "octahedron": frozenset({"diameter_m", "offsets_rad", LEVEL_PARAM}),
    "octahedron-paper": frozenset({"diameter_m", LEVEL_PARAM}),
    "vortex": frozenset({"charge", LEVEL_PARAM}),
    "twin": frozenset({"axis", LEVEL_PARAM}),
    "ib": frozenset(
        {"foci_m", "amplitudes", "nulls_m", "iterations", "time_budget_s", "diameter_m",
         LEVEL_PARAM}
    ),
}

# Unit vectors of the six octahedron vertices, in group order g = 0..5.
VERTEX_DIRECTIONS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float
)


class TrapError(ValueError):
    """A trap request is malformed: the message names the field and the bad value."""


@lru_cache(maxsize=1)
def _tuned_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth_m (T,), diameter_m (T,), offsets_rad (T, 6) unwrapped along depth) from JSON."""
    data = json.loads(TUNED_FILE.read_text(encoding="utf-8"))
    depth = np.asarray(data["depth_m"], dtype=float)
    diameter = np.asarray(data["diameter_m"], dtype=float)
    offsets = np.asarray(data["offsets_rad"], dtype=float)
    if depth.ndim != 1 or diameter.shape != depth.shape or offsets.shape != (depth.size, 6):
        raise TrapError(
            f"{TUNED_FILE}: fields 'depth_m', 'diameter_m', 'offsets_rad' disagree in shape "
            f"({depth.shape}, {diameter.shape}, {offsets.shape})"
        )
    if depth.size > 1 and np.any(np.diff(depth) <= 0):
        raise TrapError(f"{TUNED_FILE}: field 'depth_m' = {depth.tolist()}: must increase")
    return depth, diameter, np.unwrap(offsets, axis=0)


def tuned_octahedron(z_m: float) -> tuple[float, np.ndarray]:
    """(diameter_m, offsets_rad (6,)) of the tuned octahedral trap at depth ``z_m``: linear
    interpolation in z of the table in ``octahedron_tuned.json`` (clamped at its ends)."""
    depth, diameter, offsets = _tuned_table()
    d = float(np.interp(z_m, depth, diameter))
    off = np.array([np.interp(z_m, depth, offsets[:, g]) for g in range(6)])
    return d, off


def check_position(position_m: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """Validate a trap position: 3 finite coordinates in metres with z > 0."""
    pos = np.asarray(position_m, dtype=float)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise TrapError(f"position_m = {position_m!r}: expected 3 finite coordinates in metres")
    if pos[2] <= 0:
        raise TrapError(f"position_m = {position_m!r}: z must be > 0 (in front of the array)")
    return pos


def _number(kind: str, name: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TrapError(f"trap '{kind}': parameter '{name}' = {value!r}: expected a number")
    if not lo <= value <= hi:
        raise TrapError(f"trap '{kind}': parameter '{name}' = {value!r}: must lie in [{lo}, {hi}]")
    return float(value)


def _points(kind: str, name: str, value: Any, allow_empty: bool) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrapError(f"trap '{kind}': parameter '{name}' = {value!r}: not numeric") from exc
    if a.size == 0 and allow_empty:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0 or a.shape[0] > 64:
        raise TrapError(
            f"trap '{kind}': parameter '{name}' = {value!r}: expected 1-64 offsets [dx, dy, dz] (m)"
        )
    if not np.all(np.isfinite(a)) or np.max(np.abs(a)) > 0.02:
        raise TrapError(
            f"trap '{kind}': parameter '{name}' = {value!r}: offsets must be finite and ≤ 20 mm"
        )
    return a


@lru_cache(maxsize=8)
def _centre_columns(geom: ArrayGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous x, y, z columns of the element centres (m), cached per geometry."""
    c = geom.centres_m
    return (
        np.ascontiguousarray(c[:, 0]),
        np.ascontiguousarray(c[:, 1]),
        np.ascontiguousarray(c[:, 2]),
    )


def _distances(
    geom: ArrayGeometry, tx: np.ndarray | float, ty: np.ndarray | float, tz: np.ndarray | float
) -> np.ndarray:
    """|c_i − t_i| (N,) m for per-element (or common) target coordinates."""
    cx, cy, cz = _centre_columns(geom)
    dx, dy, dz = cx - tx, cy - ty, cz - tz
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def focus_phases(geom: ArrayGeometry, point_m: np.ndarray) -> np.ndarray:
    """Eq. 3: φ_i = 2π − mod(−k d_i, 2π), which equals (k d_i) mod 2π; rad in [0, 2π)."""
    dist = _distances(geom, float(point_m[0]), float(point_m[1]), float(point_m[2]))
    return wrap_phase(geom.wavenumber_rad_m * dist)


@lru_cache(maxsize=8)
def _groups(nx: int, ny: int) -> np.ndarray:
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    return ((ix % 2) + 2 * (iy % 3)).ravel()


def octahedron_groups(geom: ArrayGeometry) -> np.ndarray:
    """Vertex index g (N,) of each element: g = (ix mod 2) + 2 (iy mod 3) (2 × 3 SM blocks)."""
    return _groups(geom.nx, geom.ny)


def octahedron_vertices(position_m: np.ndarray, diameter_m: float) -> np.ndarray:
    """The six vertices (6, 3) m on the sphere of ``diameter_m`` around ``position_m``."""
    return np.asarray(position_m, dtype=float)[None, :] + 0.5 * diameter_m * VERTEX_DIRECTIONS


def octahedron_phases(
    geom: ArrayGeometry,
    position_m: np.ndarray,
    diameter_m: float,
    offsets_rad: np.ndarray | tuple[float, ...] | list[float],
) -> np.ndarray:
    """Spatially multiplexed octahedral trap: φ_i = (k |c_i − V_g(i)| + δ_g(i)) mod 2π (Eq. 3
    per group plus the group's phase offset)."""
    groups = octahedron_groups(geom)
    v = octahedron_vertices(position_m, diameter_m)
    dist = _distances(geom, v[groups, 0], v[groups, 1], v[groups, 2])
    offsets = np.asarray(offsets_rad, dtype=float)[groups]
    return wrap_phase(geom.wavenumber_rad_m * dist + offsets)


@lru_cache(maxsize=8)
def checkerboard(geom: ArrayGeometry) -> np.ndarray:
    """s_i = (−1)^(ix+iy) (N,) in element order: the drive level's phase carrier."""
    ix, iy = np.meshgrid(np.arange(geom.nx), np.arange(geom.ny), indexing="xy")
    s = np.where((ix + iy).ravel() % 2 == 0, 1.0, -1.0)
    s.setflags(write=False)
    return s


def check_level(kind: str, value: Any) -> float:
    """Validate a drive level: a number with 0 < level ≤ 1 (fraction of the full pressure)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not (
            math.isfinite(value)):
        raise TrapError(f"trap '{kind}': parameter '{LEVEL_PARAM}' = {value!r}: expected a "
                        f"number, the fraction of the full pressure (0 < level ≤ 1)")
    if not 0.0 < float(value) <= 1.0:
        raise TrapError(f"trap '{kind}': parameter '{LEVEL_PARAM}' = {value!r}: must satisfy "
                        f"0 < level ≤ 1 (the fraction of the full pressure)")
    return float(value)


def level_carrier_rad(level: float) -> float:
    """The carrier's phase swing δ = arccos(level), rad: the trap's pressure scales by cos δ."""
    return math.acos(level)


def level_lobe_angle_rad(geom: ArrayGeometry) -> float:
    """Polar angle θ (rad) of the four diagonal grating lobes the carrier sends the diverted
    power into: sin θ = |k_t| / k with k_t = (π/d)(±1, ±1), i.e. sin θ = λ / (d √2)
    (the grating equation for a phase step of π per pitch d along both axes)."""
    return math.asin(min(1.0, geom.wavelength_m / (geom.pitch_m * math.sqrt(2.0))))


def apply_level(geom: ArrayGeometry, phases: np.ndarray, level: float) -> np.ndarray:
    """Phases (N,) rad in [0, 2π) of the same trap at drive ``level``: φ_i + s_i arccos(level)
    (module doc); ``level`` = 1 returns the phases unchanged (wrapped)."""
    if level >= 1.0:
        return wrap_phase(phases)
    return wrap_phase(phases + checkerboard(geom) * level_carrier_rad(level))


#: the R2 low-discrepancy sequence's steps (1/g, 1/g², g the plastic number, the real root of
#: g³ = g + 1): frac(½ + ix/g + iy/g²) spreads any density of chosen elements evenly over the
#: grid, without the regular period a threshold on a Bayer matrix or a 1-D diffusion leaves
#: (a period of a few pitches would be a grating, with lobes a few degrees off the trap)
_PLASTIC = 1.324717957244746
R2_STEPS = (1.0 / _PLASTIC, 1.0 / _PLASTIC**2)


@lru_cache(maxsize=8)
def _r2_mask(nx: int, ny: int) -> np.ndarray:
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    m = np.mod(0.5 + ix * R2_STEPS[0] + iy * R2_STEPS[1], 1.0).ravel()
    m.setflags(write=False)
    return m


def levelled_levels(geom: ArrayGeometry, phases: np.ndarray, level: float, bits: int
                    ) -> np.ndarray:
    """The hologram's levels (uint16, element order, ``bits`` deep) of a trap whose full-level
    phases are ``phases`` (rad) at drive ``level``, the carrier's swing in whole phase steps.

    Why not ``quantise(apply_level(...))``: the planned partial-wave traps are driven far
    below full level (the 53-kPa focus at level 0.04, δ = 87.7°), where the trap's pressure
    cos δ is the small difference of two large swings, and rounding φ_i ± δ to 22.5° (4 bits)
    changes it element by element with φ_i: in the twin that focus rested PDMS 700 µm 0.58
    mm lower and 24 % stiffer sideways at 4 bits than at 8. Here φ_i is rounded to its level
    q_i and each element gets a swing of k_lo or k_lo + 1 whole steps (Δ = 2π / 2^bits, k_lo Δ
    ≤ arccos(c) < (k_lo + 1) Δ) such that the mean of cos(k_i Δ) is c = level / sinc(Δ/2): the
    larger swing on the fraction f = (cos k_lo Δ − c) / (cos k_lo Δ − cos (k_lo+1) Δ) of the
    elements where the R2 mask is below f (an even spread, :data:`R2_STEPS`). The element's
    phasor is e^{i q_i Δ}(cos k_iΔ + i s_i sin k_iΔ): the trap's apodisation cos k_iΔ averages
    to c over any few elements, and the rounding of φ_i itself (uniform in ±Δ/2, mean phasor
    sinc(Δ/2): 0.987 at 4 bits) is made up by c. At level 1 this is ``quantise``."""
    bits = int(bits)
    n = 1 << bits
    q = quantise(phases, bits).astype(np.int64)
    if level >= 1.0 or n < 4:
        return q.astype(np.uint16)
    step = 2.0 * math.pi / n
    c = min(1.0, float(level) / (math.sin(step / 2) / (step / 2)))
    k_lo = min(n // 4 - 1, int(math.acos(c) / step))
    c_lo, c_hi = math.cos(k_lo * step), math.cos((k_lo + 1) * step)
    f = (c_lo - c) / (c_lo - c_hi)
    k = k_lo + (_r2_mask(geom.nx, geom.ny) < f)
    s = checkerboard(geom).astype(np.int64)
    return np.mod(q + s * k, n).astype(np.uint16)


def synthesize_levels(kind: str, geom: ArrayGeometry,
                      position_m: np.ndarray | list[float] | tuple[float, ...],
                      params: dict[str, Any] | None, bits: int) -> np.ndarray:
    """:func:`synthesize` as the boards' levels (uint16, element order, ``bits`` deep), the
    drive level's carrier in whole phase steps (:func:`levelled_levels`)."""
    prm = {} if params is None else dict(params)
    level = check_level(kind, prm.pop(LEVEL_PARAM)) if LEVEL_PARAM in prm else 1.0
    return levelled_levels(geom, synthesize(kind, geom, position_m, prm), level, bits)


PRESSURE_PARAM = "pressure_pa"  # a focus's drive as a focal pressure (module doc)


def drive_params(
    kind: str,
    geom: ArrayGeometry,
    position_m: np.ndarray | list[float] | tuple[float, ...],
    params: dict[str, Any] | None,
    amplitude_pa_m: float,
) -> dict[str, Any]:
    """``params`` for :func:`synthesize`: a focus's ``pressure_pa`` (Pa, > 0) replaced by the
    ``level`` that drives the focus at ``position_m`` at that focal pressure with elements of
    amplitude ``amplitude_pa_m`` (Pa·m): level = min(1, pressure_pa / |p_full(P)|). Other
    parameters pass unchanged. Raises :class:`TrapError` naming a bad field."""
    prm = {} if params is None else dict(params)
    if PRESSURE_PARAM not in prm:
        return prm
    raw = prm.pop(PRESSURE_PARAM)
    if kind != "focus":
        raise TrapError(f"trap '{kind}': parameter '{PRESSURE_PARAM}' = {raw!r}: only a "
                        f"focus takes a focal pressure (use '{LEVEL_PARAM}')")
    if LEVEL_PARAM in prm:
        raise TrapError(f"trap '{kind}': parameters '{PRESSURE_PARAM}' and '{LEVEL_PARAM}' "
                        f"both given: one drive at a time")
    value = _number(kind, PRESSURE_PARAM, raw, 0.0, 1e8)
    if value <= 0.0:
        raise TrapError(f"trap '{kind}': parameter '{PRESSURE_PARAM}' = {raw!r}: must be > 0 Pa")
    if not (math.isfinite(amplitude_pa_m) and amplitude_pa_m > 0):
        raise TrapError(f"drive_params: amplitude_pa_m = {amplitude_pa_m!r}: must be > 0")
    pos = check_position(position_m)
    full = abs(complex(pressure(geom, focus_phases(geom, pos), pos[None, :],
                                amplitude_pa_m)[0]))
    prm[LEVEL_PARAM] = min(1.0, value / full) if full > 0 else 1.0
    return prm


def synthesize(
    kind: str,
    geom: ArrayGeometry,
    position_m: np.ndarray | list[float] | tuple[float, ...],
    params: dict[str, Any] | None = None,
) -> np.ndarray:
    """Phases (N,) rad in [0, 2π), element order, for a trap of ``kind`` centred at
    ``position_m`` (m, {C_T}); ``params`` as listed in the module doc. Raises :class:`TrapError`
    naming the bad field."""
    if kind not in TRAP_KINDS:
        raise TrapError(f"trap kind = {kind!r}: must be one of {', '.join(TRAP_KINDS)}")
    prm = {} if params is None else dict(params)
    unknown = sorted(set(prm) - TRAP_KINDS[kind])
    if unknown:
        allowed = ", ".join(sorted(TRAP_KINDS[kind])) or "none"
        raise TrapError(f"trap '{kind}': unknown parameter '{unknown[0]}' (allowed: {allowed})")
    pos = check_position(position_m)
    if LEVEL_PARAM in prm:
        level = check_level(kind, prm.pop(LEVEL_PARAM))
        return apply_level(geom, _synthesize(kind, geom, pos, prm), level)
    return _synthesize(kind, geom, pos, prm)


def _synthesize(kind: str, geom: ArrayGeometry, pos: np.ndarray, prm: dict[str, Any]
                ) -> np.ndarray:
    """:func:`synthesize` at full level, for a checked kind, position and parameter set."""
    if kind == "focus":
        return focus_phases(geom, pos)
    if kind in ("octahedron", "octahedron-paper"):
        if kind == "octahedron":
            diameter, offsets = tuned_octahedron(float(pos[2]))
        else:
            diameter, offsets = PAPER_OCTAHEDRON_DIAMETER_M, (0.0,) * 6
        if "diameter_m" in prm:
            diameter = _number(kind, "diameter_m", prm["diameter_m"], 2e-4, 1e-2)
        if "offsets_rad" in prm:
            raw = prm["offsets_rad"]
            if not isinstance(raw, list | tuple | np.ndarray) or len(raw) != 6:
                raise TrapError(f"trap '{kind}': parameter 'offsets_rad' = {raw!r}: need 6 numbers")
            offsets = tuple(_number(kind, "offsets_rad", v, -100.0, 100.0) for v in raw)
        return octahedron_phases(geom, pos, diameter, offsets)
    if kind == "vortex":
        charge = prm.get("charge", 1)
        if isinstance(charge, bool) or not isinstance(charge, int | np.integer) or charge == 0:
            raise TrapError(f"trap 'vortex': parameter 'charge' = {charge!r}: non-zero integer")
        if abs(charge) > 16:
            raise TrapError(f"trap 'vortex': parameter 'charge' = {charge!r}: |charge| ≤ 16")
        cx, cy, _ = _centre_columns(geom)
        helix = charge * atan2_fast(cy - pos[1], cx - pos[0])
        return wrap_phase(focus_phases(geom, pos) + helix)
    if kind == "twin":
        axis = prm.get("axis", "x")
        if axis not in ("x", "y"):
            raise TrapError(f"trap 'twin': parameter 'axis' = {axis!r}: must be x or y")
        a = 0 if axis == "x" else 1
        half = _centre_columns(geom)[a] > pos[a]
        return wrap_phase(focus_phases(geom, pos) + np.pi * half)
    # kind == "ib"
    diameter = _number(
        kind, "diameter_m", prm.get("diameter_m", PAPER_OCTAHEDRON_DIAMETER_M), 2e-4, 1e-2
    )
    foci = (
        _points(kind, "foci_m", prm["foci_m"], allow_empty=False)
        if "foci_m" in prm
        else 0.5 * diameter * VERTEX_DIRECTIONS
    )
    nulls = _points(kind, "nulls_m", prm.get("nulls_m", [[0.0, 0.0, 0.0]]), allow_empty=True)
    amplitudes = None
    if "amplitudes" in prm:
        raw = prm["amplitudes"]
        if not isinstance(raw, list | tuple | np.ndarray) or len(raw) != foci.shape[0]:
            raise TrapError(
                f"trap 'ib': parameter 'amplitudes' = {raw!r}: need {foci.shape[0]} numbers"
            )
        amplitudes = np.array([_number(kind, "amplitudes", v, 1e-6, 1e6) for v in raw])
    iterations = prm.get("iterations", 20)
    if (
        isinstance(iterations, bool)
        or not isinstance(iterations, int)
        or not 1 <= iterations <= 1000
    ):
        raise TrapError(f"trap 'ib': parameter 'iterations' = {iterations!r}: integer in [1, 1000]")
    budget = _number(kind, "time_budget_s", prm.get("time_budget_s", 4e-3), 1e-5, 10.0)
    if np.min((pos[None, :] + foci)[:, 2]) <= 0 or (
        nulls.shape[0] and np.min((pos[None, :] + nulls)[:, 2]) <= 0
    ):
        raise TrapError(f"trap 'ib': foci_m/nulls_m around {pos.tolist()} reach z ≤ 0")
    phases, _ = iterative_backpropagation(
        geom, pos[None, :] + foci, amplitudes, pos[None, :] + nulls, iterations, budget
    )
    return phases
