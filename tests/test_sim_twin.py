"""The simulated world: the field cache against the shared propagator, a trapped particle,
the array off, determinism, streaming and the hydrophone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.acoustics.field import pressure, pressure_derivatives
from common.acoustics.gorkov import force_from_derivatives, gorkov_force
from common.acoustics.traps import synthesize
from common.rig import load_rig
from services.simulator.hydrophone import rotation_xyz
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin, UnstableError

# Gor'kov-specific (the twin's local expansion of the Gor'kov force; the rig's default model is
# the partial-wave force since issue 16): pinned to force_model = "gorkov".
RIG = replace(load_rig(), array=replace(load_rig().array, force_model="gorkov"))
FOCUS = np.array([0.025, 0.025, 0.040])


def twin(name: str, *overrides: str) -> Twin:
    return Twin(RIG, load_scenario(SCENARIO_DIR / f"{name}.toml", RIG, list(overrides)))


def test_local_expansion_matches_shared_propagator() -> None:
    """p, ∇p, ∇∇p from the cached expansion within 0.5 % of pressure_derivatives, anywhere in
    the re-anchoring ball, the force within 2 % of gorkov_force, and exact at the anchor."""
    tw = twin("pdms700")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    rng = np.random.default_rng(0)
    anchor = FOCUS + np.array([0.0002, -0.0001, -0.001])
    tw.field.sample(anchor)
    for _ in range(5):
        d = rng.normal(size=3)
        x = anchor + d / np.linalg.norm(d) * 0.95 * tw.field.reanchor_m
        s = tw.field.sample(x)
        p, g, h = pressure_derivatives(tw.geom, tw.field.phases, x[None], tw.field.amplitude_pa_m)
        assert abs(s.p - p[0]) < 0.005 * abs(p[0])
        assert np.linalg.norm(s.grad - g[0]) < 0.005 * np.linalg.norm(g[0])
        assert np.linalg.norm(s.hess - h[0]) < 0.005 * np.linalg.norm(h[0])
        f = force_from_derivatives(
            np.array([s.p]), s.grad[None], s.hess[None], tw.geom, tw.particle, RIG.medium
        )[0]
        ref = gorkov_force(tw.geom, tw.field.phases, x[None], tw.particle, RIG.medium,
                           tw.field.amplitude_pa_m)[0]
        assert np.linalg.norm(f - ref) < 0.02 * np.linalg.norm(ref)
    assert tw.field.anchors == 1  # all inside one anchor's ball
    f, _ = tw.field.force_n(anchor, tw.particle)
    ref = gorkov_force(tw.geom, tw.field.phases, anchor[None], tw.particle, RIG.medium,
                       tw.field.amplitude_pa_m)[0]
    np.testing.assert_allclose(f, ref, rtol=1e-9, atol=1e-12 * np.linalg.norm(ref))


def test_expansion_in_transit_stays_within_5_percent() -> None:
    """A particle moving fast (> 2 µm per sample) keeps its anchor up to 150 µm: the force
    there is still within 5 % of the shared gorkov_force."""
    tw = twin("pdms700")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    start = FOCUS + np.array([0.0001, 0.0, 0.0015])
    step_m = np.array([0.0, 0.0, -5e-6])  # 5 mm/s at 1 kHz
    tw.field.force_n(start, tw.particle)
    anchors = tw.field.anchors
    for i in range(1, 29):
        x = start + i * step_m
        f, _ = tw.field.force_n(x, tw.particle)
        ref = gorkov_force(tw.geom, tw.field.phases, x[None], tw.particle, RIG.medium,
                           tw.field.amplitude_pa_m)[0]
        assert np.linalg.norm(f - ref) < 0.05 * np.linalg.norm(ref), i
    assert tw.field.anchors == anchors  # 140 µm travelled on one anchor


def test_partial_wave_force_in_transit() -> None:
    """The rig's default (partial-wave) force for a particle falling at 5 mm/s through a focus
    stays within 1 % of the direct evaluation while it costs one anchor per ≈ 0.27 mm
    travelled (a 150-µm ball anchored 0.12 mm ahead; at 50 µm it was one per 0.05 mm)."""
    from common.acoustics.partialwave import PartialWaveForce

    rig = load_rig()
    assert rig.array.force_model == "partial-wave"
    tw = Twin(rig, load_scenario(SCENARIO_DIR / "pdms700.toml", rig))
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    model = PartialWaveForce(tw.particle, rig.medium, tw.geom.frequency_hz)
    start = FOCUS + np.array([0.0001, 0.0, 0.0015])
    step_m = np.array([0.0, 0.0, -5e-6])  # 5 mm/s at 1 kHz
    for i in range(400):  # 2 mm
        x = start + i * step_m
        f, _ = tw.field.force_n(x, tw.particle)
        if i % 25 == 0:
            ref = model.force(tw.geom, tw.field.phases, x[None], tw.field.amplitude_pa_m)[0]
            assert np.linalg.norm(f - ref) < 0.01 * np.linalg.norm(ref), i
    cache = tw.field._pw_cache
    assert cache is not None and cache.anchors <= 2.0e-3 / 0.26e-3 + 1


def test_array_off_particle_falls_to_bottom() -> None:
    tw = twin("pdms700", "streaming.enabled=false")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS), enabled=False)
    tw.drop(FOCUS + np.array([0.0, 0.0, 0.005]), np.zeros(3))
    tw.step(int(12.0 / tw.dt_s))  # 45 mm at ~6 mm/s takes ~7.5 s
    t = tw.truth()
    assert t.on_bottom
    assert t.position_m[2] == pytest.approx(RIG.tank.min_m[2] + tw.particle.radius_m)
    assert t.pressure_pa == 0.0


def test_same_seed_same_trajectory_other_seed_other() -> None:
    def run(seed: int) -> np.ndarray:
        tw = twin("pdms500", f"seed={seed}")
        tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
        tw.drop()
        out = []
        for _ in range(20):
            tw.step(50)
            out.append(tw.truth().position_m)
        out.append([tw.hydrophone_read(np.array([0.025, 0.025, 0.04]))] * 3)
        return np.array(out)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_reset_clears_the_particle_and_restarts_the_draws() -> None:
    tw = twin("ps400")
    first = tw.drop().position_m
    tw.step(10)
    tw.reset()
    assert not tw.truth().present and tw.sim_time_s == 0.0 and tw.episode == 1
    np.testing.assert_array_equal(tw.drop().position_m, first)
    tw.reset(seed=77)
    assert not np.array_equal(tw.drop().position_m, first)
    with pytest.raises(ValueError, match="'position_m'"):
        tw.drop(np.array([0.025, 0.025, 0.5]))
    with pytest.raises(ValueError, match="'seed'"):
        tw.reset(seed=-3)


def test_hydrophone_stage_misalignment_and_reading() -> None:
    tw = twin("example", "hydrophone.noise_rel=0.0")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    h = tw.hydrophone
    r = rotation_xyz((0.004, -0.006, 0.012))
    s = np.array([0.02, 0.03, 0.04])
    np.testing.assert_allclose(h.stage_to_tank(s), r @ s + np.array([0.0004, -0.0003, 0.0006]))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    # the stage point whose tip is at the focus reads the focal pressure (averaged over the tip)
    stage_at_focus = r.T @ (FOCUS - np.array([0.0004, -0.0003, 0.0006]))
    reading = tw.hydrophone_read(stage_at_focus)
    peak = abs(pressure(tw.geom, tw.field.phases, FOCUS[None], tw.field.amplitude_pa_m)[0])
    assert 0.9 * peak < reading <= peak * 1.0001
    # 1 mm to the side reads much less
    assert tw.hydrophone_read(stage_at_focus + np.array([0.001, 0, 0])) < 0.5 * reading
    # a point tip reads exactly the propagator
    tw.hydrophone.tip_diameter_m = 0.0
    assert tw.hydrophone_read(stage_at_focus) == pytest.approx(peak, rel=1e-9)
    with pytest.raises(ValueError, match="'stage_m'"):
        tw.hydrophone_read(np.array([0.025, 0.025, 0.2]))


def test_hydrophone_noise_is_relative() -> None:
    tw = twin("example", "hydrophone.noise_rel=0.05")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    stage = tw.hydrophone.rotation.T @ (FOCUS - tw.hydrophone.offset_m)
    readings = np.array([tw.hydrophone_read(stage) for _ in range(400)])
    assert np.std(readings) / np.mean(readings) == pytest.approx(0.05, rel=0.2)


def test_streaming_velocity_is_capped_and_vanishes_without_field() -> None:
    from services.simulator.streaming import EckartStreaming

    s = EckartStreaming.from_parameters(RIG, 25e-15, 0.5e-3, 0.025, 1.0, cap_m_s=0.02)
    assert s.velocity_m_s(0.0)[2] == 0.0
    p_small = 1e5  # Pa: Eckart ∝ |p|², well below the cap
    assert s.velocity_m_s(2 * p_small)[2] == pytest.approx(4 * s.velocity_m_s(p_small)[2])
    assert s.velocity_m_s(1e9)[2] == 0.02
    with pytest.raises(ValueError, match="outer_radius_m"):
        EckartStreaming.from_parameters(RIG, 25e-15, 0.03, 0.025, 1.0)


def test_too_long_a_step_for_the_trap_is_detected() -> None:
    """ω·dt > 2 diverges: with 10× the amplitude the focus is 100× stiffer laterally (ω·dt ≈
    10 at 1 ms); the twin says so and removes the particle rather than fly it off."""
    tw = twin("pdms700", "streaming.enabled=false", "physics.dt_s=0.001",
              "array.amplitude_scale=10.0")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    tw.drop(FOCUS + np.array([0.0001, 0.0, 0.0]), np.zeros(3))
    with pytest.raises(UnstableError, match=r"physics\.dt_s"):
        tw.step(500)
    assert not tw.truth().present


def test_background_flow_carries_the_particle() -> None:
    """With a uniform flow u and the array off, the particle's horizontal velocity becomes u
    (drag relative to the water) while it sinks at its terminal speed."""
    tw = twin("ps400", "flow.velocity_m_s=[0.002, -0.001, 0.0]")
    tw.drop(np.array([0.025, 0.025, 0.05]), np.zeros(3))
    tw.step(300)
    v = tw.truth().velocity_m_s
    np.testing.assert_allclose(v[:2], [0.002, -0.001], rtol=1e-6)
    assert v[2] < -0.003
