"""The axis of a focused beam and the rest offset carried with it (common.acoustics.beam)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.acoustics.beam import (
    across_weight,
    beam_axis,
    rotation_between,
    turn_offset,
    weight_share,
)
from common.acoustics.geometry import ArrayGeometry
from common.rig import load_rig

GEOM = ArrayGeometry.from_rig(load_rig())
CENTRE = GEOM.centre_m


def at(dx: float, dy: float, z: float) -> np.ndarray:
    """A point (m) dx, dy from the array's centre, z in front of it."""
    return CENTRE + np.array([dx, dy, z])


def tilt_deg(v: np.ndarray) -> float:
    return math.degrees(math.acos(float(v[2])))


def test_on_the_axis_the_beam_goes_straight_up():
    np.testing.assert_allclose(beam_axis(GEOM, at(0, 0, 0.045)), [0, 0, 1], atol=1e-12)


def test_off_the_axis_the_directivity_tilts_the_beam_less_than_the_line_from_the_centre():
    """A focus 9.3 mm off the axis at z = 46 mm: the line from the array's centre is tilted
    atan(9.3 / 46) = 11.4°; 1-mm elements at 2.3 MHz (k a / 2 = 2.4) send most of their sound
    straight ahead (square-piston directivity sinc(β n_x) sinc(β n_y)), so the elements under
    the focus weigh most and the beam is tilted less: 4.8° (the twin's PDMS 700 µm rested
    2.24 mm above that focus and 0.26 mm sideways, 6.6°: the weight's share across the
    beam, module docstring)."""
    focus = at(0.0, -0.0093, 0.046)
    b = beam_axis(GEOM, focus)
    assert b[0] == pytest.approx(0.0, abs=1e-12) and b[1] < 0  # away from the axis, in y
    assert 4.0 < tilt_deg(b) < 5.5 < math.degrees(math.atan(9.3 / 46))
    # elements that radiate alike in all directions (size → 0): the 1/r-weighted mean of the
    # elements' directions, tilted nearly as the line from the centre
    tiny = replace(GEOM, element_size_m=1e-6)
    d = focus[None, :] - GEOM.centres_m
    r = np.linalg.norm(d, axis=1)
    mean = (d / r[:, None] ** 2).sum(axis=0)
    np.testing.assert_allclose(beam_axis(tiny, focus), mean / np.linalg.norm(mean), atol=1e-6)
    assert 9.0 < tilt_deg(beam_axis(tiny, focus)) < 11.4
    # with the half of the array under the focus dead, the sound comes from the far half only:
    # tilted more (the weights are the elements' amplitudes too)
    amp = np.where(GEOM.centres_m[:, 1] < CENTRE[1], 0.0, 1.0)
    assert beam_axis(GEOM, focus, amplitude=amp)[1] < 2 * b[1]


def test_the_offset_turns_with_the_beam_and_keeps_its_length():
    up = np.array([0.0, 0.0, 2.0e-3])
    here, there = beam_axis(GEOM, at(0, 0, 0.044)), beam_axis(GEOM, at(0.0, -0.0093, 0.046))
    off = turn_offset(up, here, there)
    assert np.linalg.norm(off) == pytest.approx(2.0e-3, rel=1e-12)
    np.testing.assert_allclose(off / 2.0e-3, there, atol=1e-12)
    np.testing.assert_allclose(turn_offset(off, there, here), up, atol=1e-15)


def test_rotation_between_unit_vectors():
    a = np.array([0.0, 0.0, 1.0])
    b = np.array([0.6, 0.0, 0.8])
    rot = rotation_between(a, b)
    np.testing.assert_allclose(rot @ a, b, atol=1e-15)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(rot @ [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)  # the axis
    np.testing.assert_allclose(rotation_between(a, a), np.eye(3))
    with pytest.raises(ValueError, match="opposite"):
        rotation_between(a, -a)


def test_bad_focus_and_amplitudes_are_refused_by_name():
    with pytest.raises(ValueError, match="focus_m"):
        beam_axis(GEOM, [0.025, 0.025, -0.01])
    with pytest.raises(ValueError, match="focus_m"):
        beam_axis(GEOM, [0.025, math.nan, 0.04])
    with pytest.raises(ValueError, match="amplitude"):
        beam_axis(GEOM, at(0, 0, 0.04), amplitude=np.ones(3))
    with pytest.raises(ValueError, match="all amplitudes 0"):
        beam_axis(GEOM, at(0, 0, 0.04), amplitude=np.zeros(GEOM.n_elements))


def plant_offset(axis: np.ndarray, along_m: float, kappa_m: float) -> np.ndarray:
    """Where a particle rests from the focus of a beam ``axis``: ``along_m`` up the beam and
    pushed out by the weight's share across it (W/K = ``kappa_m``): the force balance of the
    module docstring, d = ℓ b̂ − κ (ẑ − (ẑ·b̂) b̂)."""
    b = np.asarray(axis, float)
    return along_m * b - kappa_m * (np.array([0.0, 0.0, 1.0]) - b[2] * b)


def test_the_weight_s_share_across_a_tilted_beam_is_read_and_carried():
    """A particle resting 2.24 mm up the beam and κ = 0.8 mm (PDMS 700 µm in the twin's 53-kPa
    focus, 9.3 mm off the axis): its offset is 0.26 mm sideways (0.19 up the tilted beam,
    0.07 from the weight's share); κ is read back from it, and the offset carried to the axis
    is the plant's there (straight up, nothing sideways)."""
    off_axis = beam_axis(GEOM, at(0.0, -0.0093, 0.046))
    on_axis = beam_axis(GEOM, at(0.0, 0.0, 0.044))
    d0 = plant_offset(off_axis, 2.24e-3, 0.8e-3)
    assert -0.29e-3 < d0[1] < -0.24e-3  # the twin's 0.25-0.29 mm
    kappa = weight_share(d0, off_axis)
    assert kappa == pytest.approx(0.8e-3, rel=1e-9)
    np.testing.assert_allclose(turn_offset(d0, off_axis, on_axis, kappa),
                               plant_offset(on_axis, 2.24e-3, 0.8e-3), atol=1e-12)
    # and back out: the weight's share reappears, on the other side for a focus at +y
    other = beam_axis(GEOM, at(0.0, 0.0093, 0.046))
    np.testing.assert_allclose(
        turn_offset(plant_offset(on_axis, 2.24e-3, 0.8e-3), on_axis, other, kappa),
        plant_offset(other, 2.24e-3, 0.8e-3), atol=1e-12)
    # without κ the turn alone leaves the share behind (0.07 mm sideways at the axis)
    miss = turn_offset(d0, off_axis, on_axis) - plant_offset(on_axis, 2.24e-3, 0.8e-3)
    assert 0.05e-3 < abs(miss[1]) < 0.09e-3
    # on the axis the share cannot be read; a residual it does not explain is turned, kept
    assert weight_share(plant_offset(on_axis, 2e-3, 0.8e-3), on_axis) is None
    assert weight_share(np.array([0.0, 0.0005, 0.002]), off_axis) == 0.0  # pushed in: not W
    np.testing.assert_allclose(np.linalg.norm(across_weight(off_axis)),
                               math.sin(math.acos(off_axis[2])), rtol=1e-12)


def test_a_vortex_rests_its_particle_on_the_vertical_a_focus_on_its_beam():
    """The vortex's helix is about the vertical through its focus, so its dark core is
    vertical wherever it is steered (in the twin PS 520 µm rested 0.03 mm outwards 10 mm off
    the axis, where the focus's beam axis would have put it 0.22 mm out)."""
    from common.acoustics.beam import trap_axis

    p = at(0.0, 0.010, 0.044)
    np.testing.assert_allclose(trap_axis(GEOM, "vortex", p), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(trap_axis(GEOM, "focus", p), beam_axis(GEOM, p))
    with pytest.raises(ValueError, match="kind = 'octahedron'"):
        trap_axis(GEOM, "octahedron", p)
