"""End to end: the whole process set (router, CAN server, FPGA emulator, gateway, hologram,
simulator, cameras H and V, locator, timing, controller) traps and holds a falling PS
particle and a falling PDMS particle, driven by the trial runner's
code (``tools/trials.py``). Truth comes from the simulator's SimTruth key.

A drop that is not held is retried (at most three drops per material): the paper itself
reports a success rate above 80 %, so one drop alone would make a flaky test. What must hold
for the drop that was trapped is checked against the contracts: the trap kind of the
material under the rig's force model (partial-wave: a vortex at a drive level for PS, a focus
at 53 kPa for PDMS; Gor'kov: octahedron and focus), the particle inside the trapping zone of
the applied trap, latencies measured through the real chain (controller stamp → commit)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.rig import load_rig
from services.controller.config import ControllerConfig
from tests.harness import REPO, RigProcesses
from tools.trials import System, material_of, run_trial
from tools.trialtrace import hold_view, load_trace

pytestmark = pytest.mark.integration

SCENARIOS = REPO / "deploy" / "scenarios"
RIG = "e2e"
HOLD_S = 2.0


def trap_and_hold(system: System, scenario: str, first_seed: int,
                  trace_dir: Path | None = None) -> None:
    contrast, label, diameter = material_of(SCENARIOS / scenario, RIG)
    records = []
    for k in range(3):
        rec = run_trial(system, k + 1, first_seed + k, contrast, label, diameter, "",
                        hold_s=HOLD_S, timeout_s=20.0, trace_dir=trace_dir)
        records.append(rec)
        if rec.trapped:
            break
    held = [r for r in records if r.trapped]
    assert held, f"{label}: no drop held: {[r.outcome for r in records]}"
    r = held[0]
    kind = ControllerConfig().trap_kind(contrast, load_rig().array.force_model)
    assert r.hold_time_s >= HOLD_S and r.time_to_trap_s is not None
    assert r.deviation_m is not None
    assert r.deviation_m < ControllerConfig().zone_radius_m(kind) * ControllerConfig().leave_factor
    kinds = {t.kind for t in system.obs.traps.values()}
    assert kinds <= {kind, "off"} and kind in kinds
    assert r.t_trans_s is not None and 0.0 < r.t_trans_s < 1.0
    assert r.frame_to_field_s is not None and r.frame_to_field_s > 0.0
    if trace_dir is not None:
        check_trace(trace_dir / f"trial-{r.trial}-seed-{r.seed}.json", r)


def check_trace(path: Path, r) -> None:
    """The drop's time series (``--trace-dir``) tell the trial's story: the truth at every
    frame of the hold, the locator's states of the same triggers close to it, the trap that
    held it among the commands, the controller through holding; and the particle's mean over
    the last second of the truth is the record's position."""
    doc = json.loads(path.read_text())
    truth = np.array([row[:5] for row in doc["truth"]], float)
    assert len(truth) >= 15 * HOLD_S  # 15 frames/s at least over the hold
    assert np.all(np.diff(truth[:, 0]) >= 0)
    by_trigger = {int(row[1]): row[2:5] for row in truth}
    errors = [np.linalg.norm(np.subtract(s[2:5], by_trigger[s[1]]))
              for s in doc["states"] if s[1] in by_trigger and s[8] == "HV"]
    assert errors and float(np.median(errors)) < 0.5e-3, np.median(errors)
    assert [t for t in doc["traps"] if t[2] != "off"], doc["traps"]
    assert "holding" in [s for _, s, _ in doc["transitions"]]
    last = truth[truth[:, 0] >= truth[-1, 0] - 1.0, 2:5].mean(axis=0)
    np.testing.assert_allclose(last, r.particle_position_m, atol=1e-4)
    # and it reads back (python -m tools.trialtrace): its last row is a frame of the last
    # second, and its error against the record's target differs from the record's deviation
    # (the record's position, the last second's mean, against that target) by at most that
    # frame's distance from it (triangle inequality; a PS 400 µm sphere in the vortex swings
    # by tenths of a mm about its rest point)
    assert r.target_position_m is not None
    hv = hold_view(load_trace(path), np.asarray(r.target_position_m), every_s=0.1,
                   span_s=truth[-1, 0] - min(s[0] for s in doc["transitions"]
                                             if s[1] == "holding"))
    assert hv is not None and hv["truth"]
    row = np.asarray(hv["truth"][-1], float)
    np.testing.assert_allclose(row[1:4] - np.asarray(r.target_position_m), row[4:7])
    off_mean = float(np.linalg.norm(row[1:4] - np.asarray(r.particle_position_m)))
    assert off_mean < 1e-3  # a frame of the hold's end, not of the catch
    assert abs(float(np.linalg.norm(row[4:7])) - r.deviation_m) <= off_mean + 1e-5


def test_ps_and_pdms_drops_are_trapped_and_held(tmp_path: Path) -> None:
    with RigProcesses(rig_name=RIG) as rig:
        system = System(rig, SCENARIOS / "ps400.toml", [])
        try:
            system.start()
            trap_and_hold(system, "ps400.toml", first_seed=11, trace_dir=tmp_path)
            with system.obs.lock:
                system.obs.traps.clear()
            system.restart_simulator(SCENARIOS / "pdms700.toml")
            trap_and_hold(system, "pdms700.toml", first_seed=21)
        finally:
            system.stop()
