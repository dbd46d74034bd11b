"""Trapping in the simulated world (30 s holds, simulated time): a particle released above
or in a stable trap from common.acoustics settles at the trap's equilibrium (solved here, or
by common.acoustics.trapmetrics, from the shared Gor'kov force) and stays; streaming lifts
the equilibrium by exactly the drag it adds."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import brentq

from common.acoustics.gorkov import GorkovForce, gorkov_force
from common.acoustics.trapmetrics import equilibrium
from common.acoustics.traps import synthesize
from common.rig import load_rig
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

# Gor'kov-specific (the rig's default model is the partial-wave force since issue 16):
# pinned to force_model = "gorkov".
RIG = replace(load_rig(), array=replace(load_rig().array, force_model="gorkov"))
FOCUS = np.array([0.025, 0.025, 0.040])


def twin(name: str, *overrides: str) -> Twin:
    return Twin(RIG, load_scenario(SCENARIO_DIR / f"{name}.toml", RIG, list(overrides)))


def axial_equilibrium_z(tw: Twin, phases: np.ndarray, xy: np.ndarray) -> float:
    """Solve F_z(x, y, z) = W on the vertical line through ``xy`` with the shared Gor'kov force:
    the stable crossing (F_z − W falling through 0 as z rises) nearest the focus."""
    w = tw.particle.net_weight_n(RIG.medium)
    amp = tw.field.amplitude_pa_m

    def excess(z: float) -> float:
        x = np.array([[xy[0], xy[1], z]])
        return gorkov_force(tw.geom, phases, x, tw.particle, RIG.medium, amp)[0, 2] - w

    zs = FOCUS[2] + np.linspace(-3e-3, 1.5e-3, 91)
    ex = [excess(z) for z in zs]
    brackets = [(zs[i], zs[i + 1]) for i in range(90) if ex[i] > 0 >= ex[i + 1]]
    assert brackets, "no stable axial equilibrium: the focus cannot lift this particle"
    lo, hi = min(brackets, key=lambda b: abs(b[0] - FOCUS[2]))
    return brentq(excess, lo, hi, xtol=1e-9)


def test_pdms_released_above_focus_settles_and_stays_30s() -> None:
    """PDMS 700 µm (f1 < 0: drawn to the pressure maximum) released 5 mm above a single focus
    (common.acoustics' focus trap, Eq. 3) settles where the radiation force carries its weight
    (the axial equilibrium solved here from the shared Gor'kov force), and is still there 30 s
    later. At dt = 1 ms (ω·dt ≈ 1.06 laterally, still stable) to keep the test fast."""
    tw = twin("pdms700", "streaming.enabled=false", "physics.dt_s=0.001")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    tw.drop(FOCUS + np.array([0.0002, -0.0001, 0.005]), np.array([0.0, 0.0, -0.002]))
    tw.step(int(2.0 / tw.dt_s))
    settled = tw.truth().position_m
    path = []
    for _ in range(30):
        tw.step(int(1.0 / tw.dt_s))
        path.append(tw.truth().position_m)
    path_a = np.array(path)
    # held near the focus for all of the 30 s (the paper's "stable trapping time > 60 s")
    assert np.max(np.linalg.norm(path_a - settled, axis=1)) < 20e-6
    assert np.hypot(*(settled - FOCUS)[:2]) < 5e-6  # on the axis (the focus is symmetric)
    z_eq = axial_equilibrium_z(tw, tw.field.phases, FOCUS[:2])
    assert settled[2] == pytest.approx(z_eq, abs=5e-6)
    # at the equilibrium the radiation force carries the net weight (force balance)
    t = tw.truth()
    assert t.force_n[2] == pytest.approx(tw.particle.net_weight_n(RIG.medium), rel=1e-3)
    assert np.linalg.norm(t.velocity_m_s) < 1e-6
    assert not t.on_bottom


def test_ps_released_in_octahedron_settles_at_its_equilibrium_and_stays_30s() -> None:
    """PS 400 µm (f1 > 0: pushed out of high pressure) released 0.5 mm above the centre of
    common.acoustics' octahedral trap (inside the six vertices, 1.2 mm out) falls into the
    trap's equilibrium (found by common.acoustics.trapmetrics, a Newton search on the shared
    force) and stays there for 30 s."""
    tw = twin("ps400")
    phases = synthesize("octahedron", tw.geom, FOCUS)
    tw.apply_phases(phases)
    eq, stable = equilibrium(tw.geom, phases, FOCUS, GorkovForce(tw.particle, RIG.medium),
                             tw.field.amplitude_pa_m)
    assert stable
    tw.drop(FOCUS + np.array([0.0, 0.0, 0.0005]), np.array([0.0, 0.0, -0.002]))
    tw.step(int(3.0 / tw.dt_s))
    settled = tw.truth().position_m
    np.testing.assert_allclose(settled, eq, atol=5e-6)
    tw.step(int(30.0 / tw.dt_s))
    t = tw.truth()
    assert np.linalg.norm(t.position_m - settled) < 5e-6 and not t.on_bottom


def test_streaming_lifts_the_equilibrium_by_the_drag_it_adds() -> None:
    """With Eckart streaming u_s = G |p|² ẑ (G written out here), the held particle sits where
    F_ac,z − W + β(|v−u|) u_s = 0 (drag of the upward flow on a particle at rest), i.e. higher
    than without streaming."""
    ref = twin("pdms700", "streaming.enabled=false", "physics.dt_s=0.001")
    ref.apply_phases(synthesize("focus", ref.geom, FOCUS))
    ref.drop(FOCUS + np.array([0.0, 0.0, 0.003]), np.zeros(3))
    ref.step(int(3.0 / ref.dt_s))
    held = ref.truth()
    m = RIG.medium
    alpha = 25e-15 * RIG.array.frequency_hz**2
    gain_per_scale = (
        alpha / (m.density_kg_m3 * m.sound_speed_m_s**2)
        * (0.5e-3) ** 2 / (4 * m.viscosity_pa_s) * (1 + 2 * math.log(0.025 / 0.5e-3))
    )
    # a scale that makes the streaming 5 mm/s where the particle is held without it
    scale = 0.005 / (gain_per_scale * held.pressure_pa**2)
    tw = twin("pdms700", "streaming.enabled=true", f"streaming.scale={scale!r}",
              "streaming.cap_m_s=0.5", "physics.dt_s=0.001")
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    tw.drop(FOCUS + np.array([0.0, 0.0, 0.003]), np.zeros(3))
    tw.step(int(3.0 / tw.dt_s))
    t = tw.truth()
    u = scale * gain_per_scale * t.pressure_pa**2
    re = m.density_kg_m3 * u * 700e-6 / m.viscosity_pa_s
    drag = 3 * math.pi * m.viscosity_pa_s * 700e-6 * (1 + 0.15 * re**0.687) * u
    weight = tw.particle.net_weight_n(m)
    assert np.linalg.norm(t.velocity_m_s) < 1e-6
    assert t.force_n[2] - weight + drag == pytest.approx(0.0, abs=1e-3 * weight)
    assert u > 1e-3
    assert t.position_m[2] > held.position_m[2] + 1e-6
