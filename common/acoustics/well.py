"""How wide a beam trap's lateral well is, from the array's field.

A beam trap holds a particle sideways in a feature of the pressure across its focal plane:
a focus draws a negative-contrast particle (PDMS) to its pressure maximum, and the well ends
at the spot's first null; a vortex holds a positive-contrast particle (PS) in its dark core,
and the well ends at the ring of the pressure maximum around it. Beyond that radius the
lateral force points away from the axis (into the side lobe, or off the ring), so a particle
that lags its trap by that much is lost. Both are the extrema of |p| that bound the central
one (a maximum for the focus, a minimum for the vortex), which is how
:func:`lateral_well_radius_m` finds them, for any trap the array makes (no table per kind).

For a uniformly driven square aperture of side D focused at depth z, the Fraunhofer focal
field is the aperture's Fourier transform, sinc(π D x / (λ z)) along x, whose first null is
at λ z / D (Goodman, *Introduction to Fourier Optics*, §4.4); the array's elements do not
radiate uniformly (their directivity and the spreading 1/r weigh the elements under the focus
most), so the spot of the real array is wider: 0.80 mm against λ z / D = 0.57 mm at z =
44 mm for 50 × 1-mm elements at 2.3 MHz. The vortex's ring of the same array is at 0.50 mm
there: its well is ~0.6 of the focus's, which is why PS 520 µm in the vortex follows a
sideways carry at ~1.5 mm/s where PDMS 700 µm in the focus follows at 2.4 (docs/results.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.acoustics.field import pressure
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.traps import synthesize

# sample spacing, × λ (32 µm): with the parabola within 1 % of 0.025 λ, in half the time (40 ms
# per call, once per move)
_SPACING_WL = 0.05


def lateral_well_radius_m(geom: ArrayGeometry, kind: str, centre_m: np.ndarray,
                          params: dict[str, Any] | None = None,
                          reach_m: float | None = None) -> float:
    """Half-width (m) of a trap's lateral well in its focal plane (module docstring): along x
    and along y through ``centre_m`` (m, {C_T}), the central extremum of |p| (a maximum for a
    trap bright at its centre, a focus; a minimum for one dark there, a vortex) and the first
    opposite extremum on either side of it (the nulls around a spot, the ring around a core);
    half their distance, the smaller of the two lines (the narrower side holds the particle
    least). Off the axis a steered beam's core or spot sits a little beside the commanded
    point in the horizontal plane, hence the two sides rather than the distance from
    ``centre_m``. Extrema are refined by a parabola through three samples. ``reach_m``
    (default 2 λ) bounds the search on each side; ValueError when there is no such well
    within it. The focal plane is the trap's scale: a held particle rests millimetres above
    it, where the spot has widened and its nulls have filled in (2 mm above a focus at 44 mm
    |p| has no minimum within 1.3 mm), but the vortex's well stays ~0.6 of the focus's."""
    centre = np.asarray(centre_m, float).reshape(3)
    reach = 2.0 * geom.wavelength_m if reach_m is None else float(reach_m)
    if not (np.all(np.isfinite(centre)) and reach > 0):
        raise ValueError(f"lateral_well_radius_m: centre_m = {centre.tolist()!r}, reach_m = "
                         f"{reach!r}: must be finite, reach > 0")
    phases = synthesize(kind, geom, centre, params)
    n = max(8, round(reach / (_SPACING_WL * geom.wavelength_m)))
    s = np.linspace(-reach, reach, 2 * n + 1)
    halves = []
    for axis in (0, 1):
        pts = np.tile(centre, (s.size, 1))
        pts[:, axis] += s
        halves.append(_half_width(s, np.abs(pressure(geom, phases, pts)), kind, "xy"[axis]))
    return min(halves)


def _half_width(s: np.ndarray, p: np.ndarray, kind: str, axis: str) -> float:
    """Half the distance between the extrema that bound the central one of |p(s)|."""
    mid = s.size // 2
    bright = p[mid] >= 0.5 * float(p.max())
    sign = 1.0 if bright else -1.0  # look for a maximum (bright) or a minimum (dark) first
    near = np.abs(s) <= 0.25 * s[-1]  # the central feature lies near the commanded point
    c = int(np.argmax(np.where(near, sign * p, -np.inf)))
    # from c outwards, the first sample after which sign * p rises again
    ends = []
    for step in (1, -1):
        i = c
        while 0 < i + step < s.size - 1 and sign * (p[i + step] - p[i]) <= 0:
            i += step
        if not 0 < i + step < s.size - 1:
            raise ValueError(f"lateral_well_radius_m: trap {kind!r}: no "
                             f"{'null' if bright else 'ring'} of |p| within "
                             f"{s[-1] * 1e3:.2f} mm along {axis}")
        ends.append(_refine(s, p, i))
    return 0.5 * abs(ends[0] - ends[1])


def _refine(s: np.ndarray, p: np.ndarray, i: int) -> float:
    """The extremum near sample ``i`` from the parabola through samples i−1, i, i+1."""
    y0, y1, y2 = p[i - 1], p[i], p[i + 1]
    den = y0 - 2.0 * y1 + y2
    shift = 0.0 if den == 0 else 0.5 * (y0 - y2) / den
    return float(s[i] + float(np.clip(shift, -0.5, 0.5)) * (s[1] - s[0]))
