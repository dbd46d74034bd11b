"""Carrying a held particle on the whole process set (router, CAN server, FPGA emulator,
gateway, hologram, simulator, cameras, locator, timing, controller), driven by the trial
runner's code: a held PDMS 700 µm particle (focus) is carried ~10 mm sideways and a held PS
520 µm particle (vortex) ~10 mm down the axis; truth from the simulator's SimTruth key.

A drop that is not trapped is dropped again (at most three per particle; trapping itself is
tested in test_end_to_end). The carry of the first held particle must keep it: arrived,
still held afterwards at the target, the true path close to the straight segment."""

from __future__ import annotations

import numpy as np
import pytest

from services.controller.config import ControllerConfig
from tests.harness import REPO, RigProcesses
from tools.trials import System, material_of, run_trial

pytestmark = pytest.mark.integration

SCENARIOS = REPO / "deploy" / "scenarios"
RIG = "move"
# The controller's own limit on a carry (move_timeout_s, 30 s shipped). A retry catches the
# particle lower, so a carry can be 20 mm instead of 10, and beside two busy loops on 2 cores
# the simulated rig renders frames late and the closed-loop carrot waits for them (a PDMS
# 700 µm carry of 21 mm had done 18.8 mm when the 30 s were up): the test is about keeping the
# particle, not about speed, so it allows the loaded machine 90 s.
MOVE_TIMEOUT_S = 90.0


def carry(system: System, scenario: str, target_m: np.ndarray, first_seed: int) -> None:
    contrast, label, diameter = material_of(SCENARIOS / scenario, RIG)
    records = []
    for k in range(3):
        rec = run_trial(system, k + 1, first_seed + k, contrast, label, diameter, "",
                        hold_s=2.0, timeout_s=20.0, move_to_m=target_m, move_hold_s=1.0,
                        move_timeout_s=MOVE_TIMEOUT_S + 10.0)
        records.append(rec)
        if rec.trapped:
            break
    held = [r for r in records if r.trapped]
    assert held, f"{label}: no drop held: {[r.outcome for r in records]}"
    r = held[0]
    assert r.move_kept, f"{label}: {r.move_outcome}"
    assert r.move_outcome.startswith("arrived")
    assert r.move_distance_m is not None and r.move_distance_m > 0.006
    assert r.move_time_s is not None and r.move_time_s > 0
    # the speed is limited: 10 mm is not done in a single jump
    assert r.move_time_s > r.move_distance_m / ControllerConfig().move_max_speed_m_s
    # near the path: 0.1 mm RMS on an idle machine (tools.trials, docs/results.md); on a loaded
    # one frames are dropped and the loop sees the particle late (PDMS 700 µm: 0.73 mm in a CI
    # run, 1.1-1.8 mm and 17-27 s beside two busy loops on 2 cores): what is asserted is that
    # it followed the path, not how closely (held 2 s first: a fresh catch still settles)
    assert r.path_error_rms_m is not None and r.path_error_rms_m < 3e-3
    assert r.move_final_deviation_m is not None and r.move_final_deviation_m < 5e-4
    status = system.rig.status("controller")
    assert status.details["last_move"]["kept"] is True
    # a beam trap's carry is governed by the measured lag (how fast it went depends on the
    # machine's t_trans: no figure here, tools.trials --move-to measures it)
    gov = status.details["last_move"]["governor"]
    assert gov["peak_lag_ratio"] > 0 and gov["final_speed_m_s"] > 0, gov


def test_held_particles_are_carried_to_the_target() -> None:
    # the rig's default force (partial-wave): PS in the vortex, PDMS in the 53-kPa focus, both
    # beam traps, so the carry's speed follows the measured lag (the speed governor) and the
    # rest error found at the start and along the path is corrected
    with RigProcesses(rig_name=RIG) as rig:
        system = System(rig, SCENARIOS / "move_ps520.toml", [f"move_timeout_s={MOVE_TIMEOUT_S}"])
        try:
            system.start()
            carry(system, "move_ps520.toml", np.array([0.025, 0.025, 0.040]), 41)
            system.restart_simulator(SCENARIOS / "move_pdms700.toml")
            carry(system, "move_pdms700.toml", np.array([0.025, 0.025, 0.046]), 31)
        finally:
            system.stop()
