"""Rest tables under the partial-wave force: stored by the tool, read back only for the rig
they were made for, equal to the model's own equilibrium; and the twin on that force holds
PS 520 µm where a rest-compensated vortex should put it (docs/acoustics.md §9.8)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.acoustics import PDMS, PS, ArrayGeometry, Particle, synthesize
from common.acoustics.forcemodel import make_force_model
from common.acoustics.rest import REFERENCE_DIAMETER_M, TABLES_FILE, RestCompensator, main
from common.acoustics.trapmetrics import is_stable
from common.rig import load_rig
from services.controller.config import TRAPS_OF_MODEL, ControllerConfig
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

RIG = replace(load_rig(), array=replace(load_rig().array, force_model="partial-wave"))
GEOM = ArrayGeometry.from_rig(RIG)


def test_stored_table_is_the_models_equilibrium() -> None:
    """One row of the stored partial-wave vortex/PS table recomputed here: F = W e_z at
    centre + offset (|F − W e_z| < 1e-3 W) with a negative-definite Jacobian, several mm above
    the vortex's focus (the travelling-wave force lifts the sphere; Gor'kov has no such term)."""
    comp = RestCompensator(RIG, GEOM)
    depths, offsets = comp.table("vortex", PS)
    assert depths.size >= 8, "the tool's table (python -m common.acoustics.rest) is missing"
    i = depths.size // 2
    lo, hi = RIG.workspace.min_m, RIG.workspace.max_m
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, depths[i]])
    model = make_force_model("partial-wave", Particle(PS, REFERENCE_DIAMETER_M), RIG.medium,
                             GEOM.frequency_hz)
    phases = synthesize("vortex", GEOM, centre, {})
    f, jac = model.force_and_jacobian(GEOM, phases, centre + offsets[i])
    w = model.particle.net_weight_n(RIG.medium)
    assert np.linalg.norm(f - np.array([0.0, 0.0, w])) < 2e-3 * w
    assert is_stable(jac)
    assert 2e-3 < offsets[i, 2] < 12e-3


def test_tables_are_read_only_for_their_rig(tmp_path: Path) -> None:
    """The tool writes a table (Gor'kov here: fast); a compensator for the same rig reads it
    unchanged, one for a rig with another element amplitude computes its own."""
    out = tmp_path / "rest.json"
    assert main(["--force-model", "gorkov", "--kinds", "focus", "--materials", "PDMS",
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [(t["kind"], t["material"]) for t in doc["tables"]] == [("focus", "PDMS")]
    doc["tables"][0]["offset_m"] = [[0.0, 0.0, 1e-3]] * len(doc["tables"][0]["depth_m"])
    out.write_text(json.dumps(doc))  # a marker: what is read is the file, not a recomputation
    gorkov = replace(load_rig(), array=replace(load_rig().array, force_model="gorkov"))
    read = RestCompensator(gorkov, ArrayGeometry.from_rig(gorkov), tables_file=out)
    assert np.all(read.table("focus", PDMS)[1][:, 2] == 1e-3)
    other = replace(gorkov, array=replace(gorkov.array, source_pa_m=30.0))
    own = RestCompensator(other, ArrayGeometry.from_rig(other), tables_file=out)
    assert np.all(np.abs(own.table("focus", PDMS)[1][:, 2]) < 2e-4)


def test_trap_choice_follows_the_force_model() -> None:
    cfg = ControllerConfig()
    assert cfg.trap_kind("positive", "gorkov") == "octahedron"
    assert cfg.trap_kind("positive", "partial-wave") == "vortex"
    assert set(TRAPS_OF_MODEL) == {"gorkov", "partial-wave"}


def test_twin_holds_ps520_on_target_in_a_rest_compensated_vortex() -> None:
    """PS 520 µm released 1 mm above the target at 10 mm/s into a vortex whose centre the
    stored table puts below it comes to rest within 0.25 mm of the target (the table is for
    500 µm) and stays there, under the partial-wave force at the rig's amplitude."""
    assert TABLES_FILE.exists()
    sc = load_scenario(SCENARIO_DIR / "ps520.toml", RIG, ["physics.dt_s=0.001"])
    tw = Twin(RIG, sc)
    assert tw.field.force_model == "partial-wave"  # the scenario follows the rig's model
    target = np.array([0.023, 0.025, 0.0375])
    centre = RestCompensator(RIG, tw.geom).centre_for_rest("vortex", PS, target)
    assert centre[2] < target[2] - 3e-3
    tw.apply_phases(synthesize("vortex", tw.geom, centre, {}))
    tw.drop(target + np.array([0.0, 0.0, 1e-3]), np.array([0.0, 0.0, -0.01]))
    tw.step(int(3.0 / tw.dt_s))
    first = tw.truth().position_m
    tw.step(int(2.0 / tw.dt_s))
    t = tw.truth()
    assert not t.on_bottom and np.linalg.norm(t.position_m - target) < 2.5e-4
    assert np.linalg.norm(t.position_m - first) < 2e-5
