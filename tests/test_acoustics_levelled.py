"""The drive level in whole phase steps (common.acoustics.traps.levelled_levels): a trap far
below full level keeps its pressure at coarse phase depths.

The level is realised with a checkerboard carrier ±δ, δ = arccos(level) (docs/acoustics.md
§9.9): the trap's pressure is cos δ of the full one. Rounding φ_i ± δ to 2^b levels changes
cos δ element by element; the levelled quantiser rounds φ_i and gives each element a swing of
whole steps whose mean cosine is level / sinc(Δ/2), Δ = 2π / 2^b (the mean phasor of φ's own
rounding, uniform in ±Δ/2, is sinc(Δ/2))."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.acoustics import ArrayGeometry, dequantise, pressure, quantise, synthesize
from common.acoustics.traps import (
    R2_STEPS,
    apply_level,
    checkerboard,
    levelled_levels,
    synthesize_levels,
)
from common.rig import load_rig

RIG = load_rig()
GEOM = ArrayGeometry.from_rig(RIG)
A = RIG.array.source_pa_m
FOCUS = np.array([0.025, 0.025, 0.040])


def focal_ratio(levels: np.ndarray, bits: int) -> float:
    """|p| at the focal point of the hologram over that of the full-level float focus."""
    full = abs(pressure(GEOM, synthesize("focus", GEOM, FOCUS), FOCUS[None, :], A)[0])
    return abs(pressure(GEOM, dequantise(levels, bits), FOCUS[None, :], A)[0]) / full


def test_the_r2_steps_are_the_plastic_numbers_inverses() -> None:
    g = 1.0 / R2_STEPS[0]
    assert g**3 == pytest.approx(g + 1.0, abs=1e-12)  # the plastic number: g³ = g + 1
    assert R2_STEPS[1] == pytest.approx(R2_STEPS[0] ** 2)


def test_at_full_level_it_is_plain_rounding() -> None:
    phases = synthesize("focus", GEOM, FOCUS)
    for bits in (4, 8):
        assert np.array_equal(levelled_levels(GEOM, phases, 1.0, bits), quantise(phases, bits))


@pytest.mark.parametrize("bits", [4, 5, 8])
@pytest.mark.parametrize("level", [0.04, 0.135, 0.5])
def test_each_element_swings_whole_steps_whose_mean_cosine_is_the_level(bits, level) -> None:
    phases = synthesize("focus", GEOM, FOCUS)
    lv = levelled_levels(GEOM, phases, level, bits).astype(np.int64)
    n, step = 1 << bits, 2 * math.pi / (1 << bits)
    q = quantise(phases, bits).astype(np.int64)
    k = np.mod((lv - q) * checkerboard(GEOM).astype(np.int64), n)  # the swing, in steps
    assert set(np.unique(k)) <= {int(math.acos(level) / step), int(math.acos(level) / step) + 1}
    sinc = math.sin(step / 2) / (step / 2)
    assert np.mean(np.cos(k * step)) == pytest.approx(level / sinc, abs=0.02 * level + 1e-3)
    # and so does any 10 × 10 block of the grid (an even spread: no region without the trap)
    grid = np.cos(k * step).reshape(GEOM.ny, GEOM.nx)
    blocks = grid.reshape(5, 10, 5, 10).mean(axis=(1, 3))
    assert np.max(np.abs(blocks - level / sinc)) <= 0.25 * level + 0.01


@pytest.mark.parametrize("bits", [4, 5, 8])
def test_the_focal_pressure_is_the_level_at_coarse_depths(bits) -> None:
    """|p(P)| = level |p_full(P)| within 5 % (8 bits: 1 %), where rounding φ ± δ at 4 bits
    misses it by far more at the planned focus's level 0.04."""
    level = 0.04
    got = focal_ratio(synthesize_levels("focus", GEOM, FOCUS, {"level": level}, bits), bits)
    assert got == pytest.approx(level, rel=0.01 if bits == 8 else 0.05)
    if bits == 4:
        naive = focal_ratio(quantise(apply_level(GEOM, synthesize("focus", GEOM, FOCUS), level),
                                     bits), bits)
        assert abs(naive / level - 1) > 3 * abs(got / level - 1)
