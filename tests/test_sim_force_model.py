"""The twin on the partial-wave force (scenario key ``array.force_model``): the particle feels
the model the scenario names, and a PDMS sphere (ka ≈ 3.4) in a single focus comes to rest
where that force carries its weight, far above Gor'kov's equilibrium, pushed away from the
array by the travelling-wave part that Gor'kov's ka ≪ 1 limit does not have."""

from __future__ import annotations

import numpy as np
import pytest

from common.acoustics.forcemodel import make_force_model
from common.acoustics.traps import synthesize
from common.rig import load_rig
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

RIG = load_rig()
FOCUS = np.array([0.025, 0.025, 0.040])


def twin(*overrides: str) -> Twin:
    sc = load_scenario(SCENARIO_DIR / "pdms700.toml", RIG, list(overrides))
    return Twin(RIG, sc)


def test_scenario_chooses_the_force_model_and_partial_wave_is_the_default() -> None:
    """The rig's model (paper.toml: partial-wave since issue 16) unless the scenario names one."""
    assert RIG.array.force_model == "partial-wave"
    assert twin().field.force_model == "partial-wave"
    assert twin("array.force_model=gorkov").field.force_model == "gorkov"
    assert twin("array.force_model=partial-wave").field.force_model == "partial-wave"


def test_pdms_rests_above_a_focus_where_the_partial_wave_force_carries_its_weight() -> None:
    """At 2.5 Pa·m per element (scale 0.05 of the rig's 50; 40 Pa·m lifts PDMS ~700 × its
    weight under this force) and no streaming, PDMS 700 µm released 2.5 mm above the focus
    settles on the axis where F_z = W (force balance; the force from an independent
    ForceModel of that kind), 1-3 mm above the focus. Under Gor'kov the same field cannot
    carry it at all (its axial lift scales as A²: 192 W at 40 Pa·m, docs/acoustics.md §9, so
    ≈ 0.75 W here): it falls."""
    overrides = ("array.force_model=partial-wave", "array.amplitude_scale=0.05",
                 "streaming.enabled=false", "physics.dt_s=0.001")
    tw = twin(*overrides)
    phases = synthesize("focus", tw.geom, FOCUS)
    tw.apply_phases(phases)
    tw.drop(FOCUS + np.array([0.0, 0.0, 0.0025]), np.zeros(3))
    tw.step(int(4.0 / tw.dt_s))
    t = tw.truth()
    assert not t.on_bottom and np.linalg.norm(t.velocity_m_s) < 2e-5
    w = tw.particle.net_weight_n(RIG.medium)
    model = make_force_model("partial-wave", tw.particle, RIG.medium, RIG.array.frequency_hz)
    f = model.force(tw.geom, phases, t.position_m[None], tw.field.amplitude_pa_m)[0]
    assert f[2] == pytest.approx(w, rel=0.02)  # it rests where the force carries the weight
    assert np.hypot(*(t.position_m - FOCUS)[:2]) < 20e-6  # on the axis
    assert 1e-3 < t.position_m[2] - FOCUS[2] < 3e-3
    gorkov = twin("array.force_model=gorkov", *overrides[1:])  # the same field, Gor'kov
    gorkov.apply_phases(phases)
    gorkov.drop(FOCUS + np.array([0.0, 0.0, 0.0025]), np.zeros(3))
    gorkov.step(int(4.0 / gorkov.dt_s))
    assert gorkov.truth().position_m[2] < FOCUS[2] - 5e-3
