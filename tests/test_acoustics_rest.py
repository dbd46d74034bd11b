"""Rest compensation: a trap placed so that the particle rests on the target under gravity."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common import messages as m
from common.acoustics import PDMS, PS, ArrayGeometry, Particle, synthesize
from common.acoustics.gorkov import GorkovForce
from common.acoustics.rest import RestCompensator
from common.acoustics.trapmetrics import equilibrium
from common.rig import load_rig
from services.hologram.core import CommandRefusedError, HologramBuilder

# Gor'kov-specific (the rig's default model is the partial-wave force since issue 16):
# pinned to force_model = "gorkov".
RIG = replace(load_rig(), array=replace(load_rig().array, force_model="gorkov"))
GEOM = ArrayGeometry.from_rig(RIG)


@pytest.fixture(scope="module")
def comp() -> RestCompensator:
    return RestCompensator(RIG, GEOM)


def test_offsets_have_the_sign_gravity_gives(comp: RestCompensator) -> None:
    """PS (denser than water) in the octahedron hangs below the centre; the offset grows as
    the trap weakens with depth. PDMS in a focus rests near the focal point (within λ/4)."""
    depths, off = comp.table("octahedron", PS)
    assert depths.size >= 5
    assert np.all(off[:, 2] < 0)
    assert np.all(np.abs(off[:, 2]) < RIG.wavelength_m)
    _, off_f = comp.table("focus", PDMS)
    assert np.all(np.abs(off_f[:, 2]) < RIG.wavelength_m / 4)


@pytest.mark.parametrize("z_mm", [30.0, 37.5, 45.0])
def test_compensated_octahedron_rests_ps_on_target(comp: RestCompensator, z_mm: float) -> None:
    lo, hi = RIG.workspace.min_m, RIG.workspace.max_m
    target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z_mm * 1e-3])
    centre = comp.centre_for_rest("octahedron", PS, target)
    phases = synthesize("octahedron", GEOM, centre, {})
    for d in (400e-6, 520e-6):  # the offset does not depend on the diameter
        eq, ok = equilibrium(GEOM, phases, target, GorkovForce(Particle(PS, d), RIG.medium))
        assert ok
        assert np.linalg.norm(eq - target) < 25e-6
    plain, ok = equilibrium(GEOM, synthesize("octahedron", GEOM, target, {}), target,
                            GorkovForce(Particle(PS, 400e-6), RIG.medium))
    # without it the particle hangs ~0.14-0.3 mm below (at 50 Pa·m; the sag goes as 1/A²)
    assert ok and np.linalg.norm(plain - target) > 100e-6


def test_hologram_builder_uses_and_validates_rest_material() -> None:
    b = HologramBuilder(RIG)
    pos = np.array([0.023, 0.025, 0.0375])
    cmd = m.TrapCommand(trap_id=1, kind="octahedron", position_m=pos,
                        params={"rest_material": "PS"})
    holo = b.build(cmd)
    assert np.allclose(holo.position_m, pos)  # the hologram says where the particle rests
    assert b.last_centre_m[2] > pos[2] + 150e-6  # the trap itself sits above it
    with pytest.raises(CommandRefusedError, match="'rest_material' = 'gold'"):
        b.build(m.TrapCommand(trap_id=2, kind="octahedron", position_m=pos,
                              params={"rest_material": "gold"}))


def test_a_computed_table_is_cached_and_read_back_without_computing(tmp_path, monkeypatch,
                                                                     caplog) -> None:
    """A rig no stored table fits (here: a measured amplitude of 47.68 Pa·m) computes its
    table once; the next compensator on the same cache reads it; a corrupt cache is ignored
    with a warning and rewritten; another amplitude does not match the cached entry."""
    import common.acoustics.rest as rest

    rig = replace(RIG, array=replace(RIG.array, source_pa_m=47.68))
    geom = ArrayGeometry.from_rig(rig)
    cache = tmp_path / "c" / "rest_tables.json"
    first = RestCompensator(rig, geom, samples=3, tables_file=None, cache_file=cache)
    seen: list[str] = []
    first.prepare(("focus",), (PDMS,),
                  progress=lambda what, i, n, s, computed: seen.append(f"{what} {computed}"))
    assert seen == ["focus/PDMS full level True"]
    depths, offsets = first.table("focus", PDMS)
    assert cache.exists() and depths.size > 0

    def no_compute(*a, **k):
        raise AssertionError("computed although cached")

    monkeypatch.setattr(rest, "find_equilibrium", no_compute)
    again = RestCompensator(rig, geom, samples=3, tables_file=None, cache_file=cache)
    d2, o2 = again.table("focus", PDMS)
    np.testing.assert_array_equal(d2, depths)
    np.testing.assert_array_equal(o2, offsets)
    # another amplitude: another fingerprint, so the cached table does not fit
    other = replace(rig, array=replace(rig.array, source_pa_m=40.0))
    with pytest.raises(AssertionError, match="computed although cached"):
        RestCompensator(other, ArrayGeometry.from_rig(other), samples=3, tables_file=None,
                        cache_file=cache).table("focus", PDMS)
    monkeypatch.undo()
    cache.write_text("{not json", encoding="utf-8")
    with caplog.at_level("WARNING"):
        third = RestCompensator(rig, geom, samples=3, tables_file=None, cache_file=cache)
    assert "unreadable" in caplog.text
    third.table("focus", PDMS)
    assert '"tables"' in cache.read_text(encoding="utf-8")  # rewritten whole
