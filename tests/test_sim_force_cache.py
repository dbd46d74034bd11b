"""The twin's first-order force model about a rest point (services/simulator/twin.py): a held
particle stops costing force evaluations, rests where the exact force puts it, and the model
is dropped when the field changes or the particle leaves its ball. The focus is driven as the
controller plans it for PDMS under the rig's model (partial-wave: 53 kPa, docs/acoustics.md
§9.9; a full-level focus pushes PDMS out of the workspace under that force)."""

from __future__ import annotations

import numpy as np
import pytest

from common.acoustics.plan import planned_trap
from common.acoustics.traps import drive_params, synthesize
from common.rig import load_rig
from services.simulator import twin as twin_mod
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

FOCUS = np.array([0.025, 0.025, 0.040])


def focus_phases(tw: Twin, point: np.ndarray) -> np.ndarray:
    """The planned negative-contrast focus at ``point`` (the rig's model's drive)."""
    kind, prm = planned_trap("negative", tw.rig.array.force_model)
    return synthesize(kind, tw.geom, point, drive_params(kind, tw.geom, point, prm,
                                                         tw.geom.source_pa_m))


def held_twin() -> Twin:
    rig = load_rig()
    sc = load_scenario(SCENARIO_DIR / "pdms700.toml", rig, ["streaming.enabled=false"])
    tw = Twin(rig, sc)
    tw.apply_phases(focus_phases(tw, FOCUS))
    tw.drop(FOCUS + np.array([0.0002, 0.0, 0.002]), np.zeros(3))
    return tw


def test_a_held_particle_rests_where_the_exact_force_puts_it(monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    cached = held_twin()
    cached.step(3000)
    evals = cached.force_evaluations
    cached.step(1000)
    assert cached.force_evaluations == evals and cached.force_linear >= 1000  # no evaluation
    monkeypatch.setattr(twin_mod, "LINEAR_BALL_M", 0.0)  # the exact force at every step
    exact = held_twin()
    exact.step(4000)
    assert exact.force_linear == 0 and exact.force_evaluations >= 4000
    assert cached.state is not None and exact.state is not None
    gap = np.linalg.norm(cached.state.position_m - exact.state.position_m)
    assert gap < 1e-7, gap  # 0.1 µm: far below the 5 µm the trap tests hold the rest point to


def test_the_first_order_force_matches_the_exact_force_within_its_ball() -> None:
    tw = held_twin()
    tw.step(3000)
    assert tw._linear is not None
    x0, f0, k, _ = tw._linear
    rng = np.random.default_rng(1)
    for _ in range(5):
        d = rng.normal(size=3)
        d *= 0.9 * twin_mod.LINEAR_BALL_M / np.linalg.norm(d)
        exact, _ = tw.field.force_n(x0 + d, tw.particle)
        assert np.linalg.norm(f0 + k @ d - exact) < 2e-3 * np.linalg.norm(exact)


def test_a_new_hologram_or_leaving_the_ball_drops_the_model() -> None:
    tw = held_twin()
    tw.step(3000)
    assert tw._linear is not None
    tw.apply_phases(focus_phases(tw, FOCUS + np.array([0.0, 0.0, 0.001])))
    assert tw._linear is None
    evals = tw.force_evaluations
    tw.step(10)  # moving towards the new focus: exact evaluations
    assert tw.force_evaluations >= evals + 10
