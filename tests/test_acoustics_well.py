"""The lateral well of a beam trap (common.acoustics.well) against the Fraunhofer focal field."""

from __future__ import annotations

import numpy as np
import pytest

from common.acoustics.geometry import ArrayGeometry
from common.acoustics.well import lateral_well_radius_m
from common.rig import RigConfig

# A small array of near-isotropic elements focused far away: the paraxial (Fraunhofer) regime,
# where the focal plane's field is the aperture's Fourier transform.
F_HZ, C_M_S = 2.3e6, 1480.0
N, PITCH = 20, 1e-3
D = N * PITCH
Z = 0.08  # D / z = 0.25
LAM = C_M_S / F_HZ
SMALL = ArrayGeometry.build(N, N, PITCH, 1e-4, "square", F_HZ, C_M_S, 1000.0, 1.0)
CENTRE = np.array([D / 2, D / 2, Z])


def _fraunhofer_abs(x_m: np.ndarray, charge: int) -> np.ndarray:
    """|Σ_n exp(i ℓ φ_n) exp(−i k x x_n / z)| along x through the focus: the focal field of
    the aperture with the helix ℓ φ (ℓ = 0 a focus) in the Fraunhofer approximation."""
    c = SMALL.centres_m[:, :2] - CENTRE[:2]
    phi = np.arctan2(c[:, 1], c[:, 0])
    k = 2 * np.pi / LAM
    kern = np.exp(-1j * k * np.outer(x_m, c[:, 0]) / Z)
    return np.abs(kern @ np.exp(1j * charge * phi))


def test_a_focus_well_ends_at_the_first_null_lambda_z_over_d():
    """sinc(π D x / (λ z)) has its first null at x = λ z / D (Goodman §4.4)."""
    r = lateral_well_radius_m(SMALL, "focus", CENTRE, reach_m=2 * LAM * Z / D)
    assert r == pytest.approx(LAM * Z / D, rel=0.03)


def test_a_vortex_well_ends_at_its_ring_as_the_fourier_transform_puts_it():
    """The charge-1 vortex's ring radius from the aperture's transform, found on a fine grid
    here; the full propagator (spherical waves, 1/r, directivity) agrees within 3 %."""
    x = np.linspace(0.0, 2 * LAM * Z / D, 4001)
    ring = float(x[np.argmax(_fraunhofer_abs(x, 1))])
    assert 0.3 * LAM * Z / D < ring < LAM * Z / D  # inside the focus's null
    r = lateral_well_radius_m(SMALL, "vortex", CENTRE, reach_m=2 * LAM * Z / D)
    assert r == pytest.approx(ring, rel=0.03)


def test_the_rigs_vortex_well_is_narrower_than_its_focus_and_both_widen_with_depth():
    """The rig's array (50 × 1-mm elements): its directivity and 1/r weigh the elements under
    the focus, so the spot is wider than λ z / D; the vortex's ring lies inside the spot's
    null, and both scale with the depth as the spot does (∝ z)."""
    geom = ArrayGeometry.from_rig(RigConfig())
    lam_z_d = geom.wavelength_m * 0.044 / (geom.nx * geom.pitch_m)
    p44, p30 = np.array([0.025, 0.025, 0.044]), np.array([0.025, 0.025, 0.030])
    f44 = lateral_well_radius_m(geom, "focus", p44)
    v44 = lateral_well_radius_m(geom, "vortex", p44)
    assert lam_z_d < f44 < 1.6 * lam_z_d
    assert 0.5 * f44 < v44 < 0.8 * f44
    assert lateral_well_radius_m(geom, "focus", p30) < f44
    # off the axis the core sits beside the commanded point; the well is measured about it
    off = lateral_well_radius_m(geom, "vortex", np.array([0.025, 0.035, 0.044]))
    assert off == pytest.approx(v44, rel=0.1)


def test_a_trap_with_no_well_within_reach_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="no null of"):
        lateral_well_radius_m(SMALL, "focus", CENTRE, reach_m=0.3 * LAM * Z / D)
    with pytest.raises(ValueError, match="centre_m"):
        lateral_well_radius_m(SMALL, "focus", np.array([np.nan, 0.0, Z]))
