"""Issue 19 on the real services: one simulated rig (router, CAN server, FPGA emulator,
gateway, hologram, simulator, cameras H and V, locator, timing, controller, each its own
process), a PS 520 µm particle trapped and held, then each process SIGKILLed in turn during
the hold and started again (``tools/killtable.py``, the same cases as the full table).

For every process (camera H, locator, timing, controller, hologram, router, gateway): the
particle (truth from the simulator) stays within 0.3 mm of where it was and the array stays
on with the same catch's trap (the rest learner may re-aim it), and once the process is back
the controller is ``holding`` it again, the same attempt, nothing degraded, within 5 s of
the restarted process's liveliness token. Also: the gateway killed during a CAN transfer
(the boards keep the committed trap; the restarted gateway commits the trap the controller
waited for), the controller killed during placement (the restarted one takes over without an
operator), two failures in a row (locator, then controller), the operator's off with the
hologram service dead (array off at once), and the controller gone for good (the gateway
keeps the held trap for watchdog.hold_max_s, then off).

CI time budget: the watch after each kill is WATCH_S = 2 s here, not the issue's 30 s;
``python -m tools.killtable --watch-s 30`` runs the full table (docs/results.md, Failures).
Camera V is left to the full table: camera H is the harder loss (with the top view alone
the falling axis z is the locator's model, and the zone is judged on x and y only).
"""

from __future__ import annotations

import pytest

from tests.harness import RigProcesses
from tools.killtable import KillRecord, run_table, table

pytestmark = pytest.mark.integration

WATCH_S = 2.0  # the issue asks 30 s: the full table (tools.killtable) watches that long
RESUME_S = 5.0
KEEP_M = 3e-4
EXPIRY_HOLD_S = 3.0
CASES = ["camera-H", "locator", "timing", "controller", "hologram", "router",
         "gateway-in-transfer", "locator+controller", "off-without-hologram",
         "controller-in-placement", "gateway", "hold-expiry"]
SINGLE = ("camera-H", "locator", "timing", "controller", "hologram", "router", "gateway",
          "locator+controller")


def test_a_held_particle_survives_each_failure_and_the_restart_takes_over() -> None:
    records: list[KillRecord] = []
    with RigProcesses(rig_name="failover") as rig:
        records = run_table(rig, WATCH_S, RESUME_S, KEEP_M, CASES,
                            gateway_restart=("--set", f"watchdog.hold_max_s={EXPIRY_HOLD_S}"))
    print(table(records))
    by = {r.case: r for r in records}
    assert list(by) == CASES
    for case in SINGLE:
        r = by[case]
        assert r.kept and r.array_stayed_on, (case, r)
        assert r.max_displacement_m is not None and r.max_displacement_m <= KEEP_M, (case, r)
        assert r.resumed and r.time_to_resume_s is not None, (case, r)
        # the same catch, never re-placed (the rest learner may re-aim it while holding)
        assert r.trap_after >= r.trap_before and r.attempts_after == r.attempts_before, (case, r)
    # what the controller said while a dependency was gone
    assert any("locator gone" in d for d in by["locator"].degraded_seen), by["locator"]
    assert any("hologram gone" in d for d in by["hologram"].degraded_seen), by["hologram"]
    assert any("camera H" in d for d in by["camera-H"].degraded_seen), by["camera-H"]
    assert "confirming" in by["controller"].states_seen  # resumed, then confirmed
    # the transfer: the boards kept the committed trap, the new gateway took over
    r = by["gateway-in-transfer"]
    assert r.kept and r.array_stayed_on and r.resumed, r
    # placement: a restarted controller takes over without an operator (armed again, or
    # confirming the particle in the placed trap)
    assert by["controller-in-placement"].resumed, by["controller-in-placement"]
    # the operator's off with the hologram service dead: the gateway switches off at once
    r = by["off-without-hologram"]
    assert r.resumed and r.time_to_resume_s is not None and r.time_to_resume_s < 1.5, r
    # no controller for good: the gateway's watchdog trips after 2 s of silence (which began at
    # the last heartbeat, up to a beat period and the controller's scheduling before the kill:
    # hence 1 s of slack below), keeps the held trap hold_max_s and then decides the off (on
    # its 50-ms tick); the array is seen off once the switch-off has crossed the emulated bus
    # and reached the simulator (how long that takes is the machine's load: not asserted)
    r = by["hold-expiry"]
    assert not r.array_stayed_on and "hold_max_s" in r.note, r
    assert r.watchdog_trip_s is not None and 1.0 <= r.watchdog_trip_s <= 3.5, r
    assert r.watchdog_off_s is not None, r
    assert EXPIRY_HOLD_S <= r.watchdog_off_s - r.watchdog_trip_s <= EXPIRY_HOLD_S + 1.0, r
    assert r.array_off_s is not None and r.array_off_s >= r.watchdog_off_s - 0.1, r
