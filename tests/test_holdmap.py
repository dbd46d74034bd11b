"""tools.holdmap: two physical facts of the workspace map (in-process twin, ~7 CPU-s).

1. On the array axis the planned trap (charge-1 vortex at level 0.135, placed by the rest
   table) holds PS 520 µm on its target: the rest table is made on the axis, so the rest
   offset is small (twinhold: 0.03-0.18 mm), and the vortex's dark core gives positive
   stiffness on all three axes (docs/acoustics.md §9.9: K_x ≈ 41-59, K_z ≈ 35-47 µN/m).
2. Beyond the footprint, over the array's edge (x = 2 mm, 23 mm from the axis), it holds
   nothing: the vortex's dark core needs its helical phase ring closed around the target, but
   only the elements at x < 2 mm, 2 of the 50 columns, lie on the outer side, so the core's
   outer wall is missing and no stable equilibrium exists (static search up to 20 mm above
   the centre), though the trap still lifts (F_z > W somewhere above it).
"""

from __future__ import annotations

import numpy as np
import pytest

from common.rig import load_rig
from tools.holdmap import Bench, Job, reason

PLANNED = {"level": 0.135}  # common.acoustics.plan.POSITIVE_VORTEX_LEVEL


@pytest.fixture(scope="module")
def bench() -> Bench:
    return Bench(load_rig(None), "deploy/scenarios/ps520.toml", [])


def test_on_axis_held_on_target_with_positive_stiffness(bench: Bench) -> None:
    row = bench.run(Job("hold", (0.025, 0.025, 0.0375), "vortex", PLANNED, "axis"))
    assert row["held"], row["reason"]
    assert row["rest_distance_m"] < 0.3e-3
    k = np.array(row["k_rest_n_m"])
    # restoring on every axis, tens of µN/m (the design figure of the carry speed is 19 µN/m)
    assert np.all(k > 10e-6), k
    assert row["reason"] == ""


def test_over_the_array_edge_no_stable_equilibrium(bench: Bench) -> None:
    geom = bench.tw.geom
    target = np.array([0.002, 0.025, 0.030])
    outer = float(np.mean(geom.centres_m[:, 0] < target[0]))
    assert outer < 0.05  # 2 of 50 columns form the ring's outer side
    centre, phases, _ = bench.place("vortex", PLANNED, target)
    s = bench.statics(phases, centre, target)
    assert not s["static_stable"]
    assert s["lift_max_over_w"] > 1.0  # it lifts; what is missing is the lateral wall
    row = {**s, "rest_lateral_m": 0.0, "rest_offset_m": [0.0, 0.0, 0.0]}
    assert "equilibrium none" in reason(row, bottom=True, up=False)
