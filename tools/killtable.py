"""``python -m tools.killtable [--watch-s 30] [--json FILE]``: the failure table of issue 19.

On one simulated rig (every process of ``tools/trials.py``'s system, each through its launch
script), a particle is trapped and held; then, one process after the other (camera V, camera
H, locator, timing, controller, hologram, gateway, router), the process is killed with
SIGKILL, the particle watched for ``--watch-s`` seconds (truth from the simulator's SimTruth
key; no loop service reads it), the process started again, and the time measured until the
controller says ``holding`` again in the same catch (the trap it held before the kill, or a
later re-aim of it by the rest learner, still committed on the boards, the same attempt, and
nothing degraded any more). Then the special cases: a kill
of the gateway during a CAN transfer (at the first hologram of a small move), of the
controller during placement, and two failures in a row (locator, then controller).

One row per case: kept (the particle within ``--keep-m`` of where it was, all the watch
long, the array on with that catch's trap), the largest displacement, resumed (holding
again in the same catch within ``--resume-s`` of the restarted process's liveliness
token), the time to resume, how long the restart took (spawn → token), and what the
controller reported meanwhile. The table is printed, and written as JSON with the load
average before and after.

``tests/test_failover.py`` runs the same cases with a shorter watch (CI time budget).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.keys import Topic
from common.rig import load_rig
from tools.ctl import Console, RefusedError, UnreachableError
from tools.rigctl import REPO, LoopbackRig, Proc, wait_port
from tools.trials import System, material_of

SCENARIO = REPO / "deploy" / "scenarios" / "ps520.toml"
PROCESSES = ("camera-V", "camera-H", "locator", "timing", "controller", "hologram",
             "gateway", "router")
SPECIAL = ("gateway-in-transfer", "controller-in-placement", "locator+controller",
           "off-without-hologram", "hold-expiry")
HELD = ("confirming", "holding", "moving")
# gateway late: its restart shortens watchdog.hold_max_s for hold-expiry, which comes last
DEFAULT_ORDER = ("camera-V", "camera-H", "locator", "timing", "controller", "hologram",
                 "router", "gateway-in-transfer", "locator+controller", "off-without-hologram",
                 "controller-in-placement", "gateway", "hold-expiry")


@dataclass
class KillRecord:
    """One kill (SI units)."""

    case: str
    process: str
    kept: bool
    max_displacement_m: float | None
    watch_s: float
    truth_gap_s: float  # longest time without a SimTruth sample during the watch
    array_stayed_on: bool
    resumed: bool
    time_to_resume_s: float | None  # restarted process's token → controller holding again
    restart_s: float | None  # spawn → liveliness token of the restarted process
    trap_before: int
    trap_after: int
    attempts_before: int = 0  # the controller's placement count: the same catch if unchanged
    attempts_after: int = 0
    degraded_seen: list[str] = field(default_factory=list)  # what the controller reported
    states_seen: list[str] = field(default_factory=list)
    note: str = ""
    # hold-expiry: the gateway's watchdog trip and its off decision, s after the kill
    watchdog_trip_s: float | None = None
    watchdog_off_s: float | None = None
    array_off_s: float | None = None  # the array seen off (SimTruth), s after the kill


class FailoverSystem(System):
    """The trial runner's system, remembering how each process was launched (to restart it)
    and following the controller's latest state."""

    def __init__(self, rig: LoopbackRig, scenario: Path, controller_sets: list[str],
                 verbose: bool = False) -> None:
        super().__init__(rig, scenario, controller_sets, verbose)
        self.launch_args: dict[str, tuple[str, tuple[str, ...], str | None]] = {}
        self.lock = threading.Lock()
        self.latest: m.ControllerState | None = None
        self.log: list[m.ControllerState] = []
        self.applied: list[tuple[float, m.Applied]] = []  # (monotonic s, report)
        # called with each hologram the hologram service publishes (a case's trigger); the
        # subscriber is declared once at start, so a case after a router restart does not
        # depend on a new declaration reaching the hologram service in time
        self.on_hologram: Any = None

    def _launch(self, service: str, *args: str, instance: str | None = None,
                timeout: float = 60.0) -> Proc:
        name = f"{service}-{instance}" if instance else service
        self.launch_args[name] = (service, args, instance)
        return super()._launch(service, *args, instance=instance, timeout=timeout)

    def start(self) -> None:
        super().start()
        k, session = self.rig.keys, self.rig.session
        self._subs.append(session.declare_subscriber(
            k.topic("controller", Topic.STATE), self._decoder(m.ControllerState, self._on_state)))
        self._subs.append(session.declare_subscriber(
            k.topic("gateway", Topic.APPLIED), self._decoder(m.Applied, self._on_applied)))
        self._subs.append(session.declare_subscriber(
            k.topic("hologram", Topic.PHASES), self._hologram_published))

    def _hologram_published(self, sample: Any) -> None:
        hook = self.on_hologram
        if hook is not None:
            hook(sample)

    def command(self, action: str, material: str = "", strategy: str = "",
                position_m: np.ndarray | None = None) -> str:
        """Send an operator command as the console does (a query the controller answers with
        its state or its refusal), again while no controller answers (after a router or
        controller restart a plain put can be lost). Returns the refusal ("" if accepted)."""
        console = Console(self.rig.session, self.rig.keys, timeout_s=3.0)
        cmd = m.ControllerCommand(action=action, material=material, strategy=strategy,
                                  position_m=position_m)
        for _ in range(4):
            try:
                console.command(cmd)
                return ""
            except RefusedError as exc:
                return str(exc)
            except UnreachableError:
                continue
        raise RuntimeError(f"no controller answered the {action!r} command (4 tries)")

    def _on_state(self, st: m.ControllerState) -> None:
        with self.lock:
            self.latest = st
            self.log.append(st)
            del self.log[:-2000]

    def _on_applied(self, ev: m.Applied) -> None:
        with self.lock:
            self.applied.append((time.monotonic(), ev))
            del self.applied[:-500]

    # -- processes ------------------------------------------------------------------------
    def proc(self, name: str) -> Proc:
        if name == "router":
            return next(p for p in self.rig.procs if p.name == "router")
        return self.procs[name]

    def kill(self, name: str) -> None:
        """SIGKILL one process, by its PID (the launch scripts exec the service)."""
        p = self.proc(name)
        p.popen.send_signal(signal.SIGKILL)
        p.popen.wait(10)

    def restart(self, name: str, *extra: str) -> float:
        """Start a killed process again as it was started (plus ``extra`` flags); returns
        spawn → token (s)."""
        t0 = time.monotonic()
        if name == "router":
            old = self.proc("router")
            self.rig.procs.remove(old)
            new = self.rig.spawn("router", list(old.popen.args))
            wait_port(self.rig.port, timeout=30, proc=new.popen)
            self.rig.wait_alive("router", timeout=60, proc=new)
            return time.monotonic() - t0
        service, args, instance = self.launch_args[name]
        self.procs.pop(name, None)
        self._launch(service, *args, *extra, instance=instance)
        return time.monotonic() - t0

    # -- views -----------------------------------------------------------------------------
    def state(self) -> m.ControllerState | None:
        with self.lock:
            return self.latest

    def states_since(self, t_ns: int) -> list[m.ControllerState]:
        with self.lock:
            return [s for s in self.log if s.t_ns >= t_ns]

    def truths_since(self, t_ns: int) -> list[m.SimTruth]:
        with self.obs.lock:
            return [t for t in self.obs.truths if t.t_ns >= t_ns]


def hold_particle(system: FailoverSystem, material: str, seed: int, timeout_s: float = 25.0,
                  settle_s: float = 1.5, tries: int = 6) -> m.ControllerState:
    """Drop and trap a particle until the controller has been holding it for ``settle_s``."""
    for k in range(tries):
        system.command("disarm")
        system.query_sim("reset", f"seed={seed + k}")
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            t = system.obs.truth
            if t is not None and not t.array_enabled:
                break
            time.sleep(0.05)
        system.command("arm", material=material)
        if not wait_until(lambda: (s := system.state()) is not None and s.state in (
                "armed", "acquiring"), 10.0):
            continue
        system.obs.begin_trial()
        system.query_sim("drop")
        since = None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = system.state()
            if st is not None and st.state == "holding":
                since = since or time.monotonic()
                if time.monotonic() - since >= settle_s:
                    return st
            else:
                since = None
                if st is not None and st.state == "failed":
                    break
            time.sleep(0.05)
        st = system.state()
        system._say(f"  drop {k + 1} not held: {st.state}: {st.reason}" if st else
                    f"  drop {k + 1} not held: no controller state")
    raise RuntimeError(f"no particle held after {tries} drops")


def wait_until(pred: Any, timeout_s: float, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period_s)
    return bool(pred())


def settle(system: FailoverSystem, speed_m_s: float = 2e-4, span_s: float = 0.5,
           timeout_s: float = 8.0) -> bool:
    """Wait until the held particle is at rest (true speed below ``speed_m_s`` for
    ``span_s``): after a move or a catch it may still be settling into the trap."""

    def still() -> bool:
        t_end = time.time_ns()
        truths = [t for t in system.truths_since(t_end - round(span_s * 1e9)) if t.present]
        return len(truths) >= 3 and all(
            float(np.linalg.norm(t.velocity_m_s)) < speed_m_s for t in truths)

    return wait_until(still, timeout_s)


def reference_position(system: FailoverSystem, span_s: float = 0.5) -> np.ndarray:
    """Where the particle is: mean of the truth over the last ``span_s``."""
    t_end = time.time_ns()
    truths = [t for t in system.truths_since(t_end - round(span_s * 1e9)) if t.present]
    if not truths:
        raise RuntimeError("no truth from the simulator")
    return np.mean([t.position_m for t in truths], axis=0)


def watch(system: FailoverSystem, ref: np.ndarray, since_ns: int, seconds: float,
          trap_id: int) -> tuple[float | None, float, bool]:
    """(max displacement from ``ref`` (m), longest truth gap (s), array on all along with
    the trap ``trap_id`` or a later one: the rest learner re-aims the held trap, a new catch
    would come after an off) over the truth published from ``since_ns`` for ``seconds``."""
    time.sleep(seconds)
    truths = [t for t in system.truths_since(since_ns) if t.present]
    if not truths:
        return None, seconds, False
    pos = np.array([t.position_m for t in truths])
    disp = float(np.max(np.linalg.norm(pos - ref, axis=1)))
    stamps = [since_ns] + [t.t_ns for t in truths] + [time.time_ns()]
    gap = max(b - a for a, b in itertools.pairwise(stamps)) * 1e-9
    on = all(t.array_enabled and (t.array_trap_id >= trap_id or t.array_trap_id == 0)
             for t in truths)
    return disp, gap, on


def resumed_holding(system: FailoverSystem, trap_id: int, attempts: int, process: str,
                    since_ns: int = 0) -> bool:
    """The controller holds the same catch again (trap ``trap_id`` or a re-aim of it, the same
    attempt) and reports nothing about ``process``, in a state stamped at or after
    ``since_ns`` (a restarted controller's own, not the last one its predecessor sent)."""
    st = system.state()
    if (st is None or st.t_ns < since_ns or st.state != "holding" or st.trap_id < trap_id
            or st.attempts != attempts):
        return False
    name = process.replace("-", " ")
    return name not in st.degraded and "particle unseen" not in st.degraded


def kill_case(system: FailoverSystem, case: str, victims: list[str], watch_s: float,
              resume_s: float, keep_m: float, extra: tuple[str, ...] = ()) -> KillRecord:
    """Kill ``victims`` (in order, 1 s apart) during a hold, watch, restart (the last one
    with ``extra`` flags), time the resume."""
    st = system.state()
    assert st is not None and st.state == "holding"
    trap_id, attempts = st.trap_id, st.attempts
    ref = reference_position(system)
    t_kill = time.time_ns()
    for i, v in enumerate(victims):
        if i:
            time.sleep(1.0)
        system.kill(v)
    disp, gap, on = watch(system, ref, t_kill, watch_s, trap_id)
    restart_s = 0.0
    t_restart_ns = time.time_ns()
    for v in victims:
        restart_s += system.restart(v, *(extra if v == victims[-1] else ()))
    t_alive = time.monotonic()
    # a restarted controller has resumed when it says so itself
    since_ns = t_restart_ns if "controller" in victims else 0
    ok = wait_until(lambda: resumed_holding(system, trap_id, attempts, victims[-1], since_ns),
                    resume_s + 10.0)
    t_res = time.monotonic() - t_alive if ok else None
    seen = system.states_since(t_kill)
    after = system.state()
    disp2, gap2, on2 = watch(system, ref, t_kill, 0.0, trap_id)
    return KillRecord(
        case=case, process="+".join(victims),
        kept=disp is not None and disp2 is not None and max(disp, disp2) <= keep_m and on and on2,
        max_displacement_m=None if disp is None or disp2 is None else max(disp, disp2),
        watch_s=watch_s, truth_gap_s=max(gap, gap2), array_stayed_on=on and on2,
        resumed=ok and t_res is not None and t_res <= resume_s, time_to_resume_s=t_res,
        restart_s=restart_s, trap_before=trap_id,
        trap_after=after.trap_id if after is not None else 0, attempts_before=attempts,
        attempts_after=after.attempts if after is not None else 0,
        degraded_seen=sorted({s.degraded for s in seen if s.degraded}),
        states_seen=sorted({s.state for s in seen}))


def transfer_case(system: FailoverSystem, watch_s: float, resume_s: float,
                  keep_m: float) -> KillRecord:
    """Kill the gateway while it sends a hologram: a small move (0.3 mm up, or down near the
    workspace's top) is asked, and the gateway is killed as soon as the first hologram of the
    move is published. The boards' double buffer keeps the committed trap (a partial
    hologram never reaches the outputs); restarted, the gateway gets the unapplied trap again
    and the move goes on."""
    st = system.state()
    assert st is not None and st.state == "holding"
    trap_id = st.trap_id
    ref = reference_position(system)
    gw = system.proc("gateway")
    fired = threading.Event()

    def on(_sample: Any) -> None:
        if not fired.is_set():  # 20 ms into the transfer (the wire takes ~74 ms)
            fired.set()
            threading.Timer(0.02, os.kill, (gw.pid, signal.SIGKILL)).start()

    system.on_hologram = on
    t_kill = time.time_ns()
    try:
        # up, unless that leaves the workspace (a particle resting within 0.3 mm of its top:
        # the controller refuses the move, and the case would test nothing)
        up = ref[2] + 3e-4 <= load_rig(overrides=system.rig.rig_set).workspace.max_m[2]
        target = ref + np.array([0.0, 0.0, 3e-4 if up else -3e-4])
        why = ""
        for _ in range(3):  # accepted, or refused with a reason that may be transient
            refused = system.command("move", position_m=target)
            if not refused and fired.wait(4.0):
                break
            why = refused
            if not refused:
                with contextlib.suppress(Exception):
                    d = system.rig.status("controller").details
                    why = f"accepted, then no hologram: move {d.get('move')!r}, " \
                          f"last move {d.get('last_move')!r}"
            time.sleep(0.5)
        else:
            raise RuntimeError(f"no hologram published after the move command (3 tries: {why})")
    finally:
        system.on_hologram = None
    gw.popen.wait(10)
    emu = system.rig.status("fpga_emulator").details["arrival_ns"]
    mid = emu["begin"] > emu["commit"]  # the last BEGIN had no COMMIT: killed mid-transfer
    disp, gap, on_ = watch(system, ref, t_kill, watch_s, trap_id)
    restart_s = system.restart("gateway")
    t_alive = time.monotonic()

    def committed() -> bool:  # the trap the controller waited for is committed now
        with system.lock:
            return any(t >= t_alive and ev.ok and ev.enabled for t, ev in system.applied)

    ok = wait_until(committed, resume_s + 10.0)
    t_res = time.monotonic() - t_alive if ok else None
    wait_until(lambda: (s := system.state()) is not None and s.state == "holding"
               and not s.degraded, 20.0)
    after = system.state()
    seen = system.states_since(t_kill)
    return KillRecord(
        case="gateway-in-transfer", process="gateway", kept=disp is not None and disp <= keep_m
        and on_, max_displacement_m=disp, watch_s=watch_s, truth_gap_s=gap,
        array_stayed_on=on_, resumed=ok and t_res is not None and t_res <= resume_s,
        time_to_resume_s=t_res, restart_s=restart_s, trap_before=trap_id,
        trap_after=after.trap_id if after else 0,
        degraded_seen=sorted({s.degraded for s in seen if s.degraded}),
        states_seen=sorted({s.state for s in seen}),
        note=("killed mid-transfer (BEGIN without COMMIT on the bus)" if mid else
              "the transfer had ended before the kill") + "; resumed: the restarted gateway "
             "commits the trap the controller still waited for, and the move goes on")


def placement_case(system: FailoverSystem, material: str, seed: int, resume_s: float
                   ) -> KillRecord:
    """Kill the controller while it places a trap for a falling particle. Nothing is held
    yet: the gateway's watchdog switches the trap off unless the restarted controller
    confirms the particle in it first; either way the restarted controller takes over
    (confirming the particle in the placed trap, or armed again) without an operator, and
    the next drop is trapped."""
    system.command("disarm")
    system.query_sim("reset", f"seed={seed}")
    wait_until(lambda: (t := system.obs.truth) is not None and not t.array_enabled, 5.0)
    system.command("arm", material=material)
    wait_until(lambda: (s := system.state()) is not None and s.state == "armed", 10.0)
    system.obs.begin_trial()
    system.query_sim("drop")
    if not wait_until(lambda: (s := system.state()) is not None and s.state == "placing", 20.0):
        raise RuntimeError("the controller never placed a trap")
    t_kill = time.time_ns()
    system.kill("controller")
    restart_s = system.restart("controller")
    t_alive = time.monotonic()
    ok = wait_until(lambda: (s := system.state()) is not None and s.t_ns >= t_kill and s.state in (
        "armed", "acquiring", "confirming", "holding"), resume_s + 10.0)
    t_res = time.monotonic() - t_alive if ok else None
    after = system.state()
    seen = system.states_since(t_kill)
    note = (f"restarted controller: {after.state} ({after.reason})" if after is not None
            else "no state from the restarted controller")
    return KillRecord(
        case="controller-in-placement", process="controller",
        kept=bool(after and after.state in HELD), max_displacement_m=None, watch_s=0.0,
        truth_gap_s=0.0, array_stayed_on=False,
        resumed=ok and t_res is not None and t_res <= resume_s, time_to_resume_s=t_res,
        restart_s=restart_s, trap_before=0, trap_after=after.trap_id if after else 0,
        degraded_seen=sorted({s.degraded for s in seen if s.degraded}),
        states_seen=sorted({s.state for s in seen}), note=note)


def off_case(system: FailoverSystem) -> KillRecord:
    """The operator's off while the hologram service is dead: the off hologram cannot be
    made, the gateway switches the array off at once on the controller's transition to
    idle."""
    st = system.state()
    assert st is not None and st.state == "holding"
    system.kill("hologram")
    wait_until(lambda: "hologram" in (((s := system.state()) and s.degraded) or ""), 5.0)
    t_off = time.time_ns()
    system.command("off")
    off = wait_until(lambda: (t := system.obs.truth) is not None and t.t_ns > t_off
                     and not t.array_enabled, 10.0)
    truths = [t for t in system.truths_since(t_off) if not t.array_enabled]
    dt = (truths[0].t_ns - t_off) * 1e-9 if off and truths else None
    restart_s = system.restart("hologram")
    after = system.state()
    return KillRecord(
        case="off-without-hologram", process="hologram", kept=False, max_displacement_m=None,
        watch_s=0.0, truth_gap_s=0.0, array_stayed_on=not off, resumed=off,
        time_to_resume_s=dt, restart_s=restart_s, trap_before=st.trap_id,
        trap_after=after.trap_id if after else 0, states_seen=[after.state if after else ""],
        note=("array off " + (f"{dt:.2f} s after the operator's off (the gateway, on the "
                              "controller's idle)" if dt is not None else "NOT seen")))


def _s(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds:.2f} s"


def expiry_case(system: FailoverSystem, resume_s: float) -> KillRecord:
    """The controller gone for good during a hold: the gateway keeps the held trap for
    watchdog.hold_max_s after timeout_s of silence, then switches it off; restarted, the
    controller finds the array off and holds nothing."""
    st = system.state()
    assert st is not None and st.state == "holding"
    wd = system.rig.status("gateway").details["watchdog"]
    limit_s = float(wd["hold_max_s"])
    t_kill = time.time_ns()
    system.kill("controller")
    off = wait_until(lambda: (t := system.obs.truth) is not None and not t.array_enabled,
                     limit_s + 15.0)
    truths = [t for t in system.truths_since(t_kill) if not t.array_enabled]
    dt = (truths[0].t_ns - t_kill) * 1e-9 if off and truths else None
    wd = system.rig.status("gateway").details["watchdog"]
    reason = wd["reason"]
    # the gateway's own decisions (its tick: the safety logic), then the array's off (the CAN
    # transfer of the switch-off, the emulator, the simulator: a figure of the machine's load)
    trip_s = (wd["tripped_ns"] - t_kill) * 1e-9 if wd.get("tripped_ns") else None
    decided_s = (wd["off_ns"] - t_kill) * 1e-9 if wd.get("off_ns") else None
    restart_s = system.restart("controller")
    t_alive = time.monotonic()
    ok = wait_until(lambda: (s := system.state()) is not None and s.t_ns > t_kill
                    and s.state in ("idle", "armed", "acquiring"), resume_s + 10.0)
    after = system.state()
    return KillRecord(
        case="hold-expiry", process="controller", kept=False, max_displacement_m=None,
        watch_s=limit_s, truth_gap_s=0.0, array_stayed_on=not off, resumed=ok,
        time_to_resume_s=time.monotonic() - t_alive if ok else None, restart_s=restart_s,
        trap_before=st.trap_id, trap_after=after.trap_id if after else 0,
        states_seen=[after.state if after else ""],
        note=(f"array off {dt:.2f} s after the kill (hold_max_s {limit_s:.1f} s after the "
              f"watchdog's timeout; tripped at {_s(trip_s)}, off decided at {_s(decided_s)}): "
              f"{reason}" if dt is not None else "array NOT switched off"),
        watchdog_trip_s=trip_s, watchdog_off_s=decided_s, array_off_s=dt)


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_table(rig: LoopbackRig, watch_s: float, resume_s: float, keep_m: float,
              cases: list[str], scenario: Path = SCENARIO, seed: int = 520,
              verbose: bool = False, on_record: Any = None,
              gateway_restart: tuple[str, ...] = ()) -> list[KillRecord]:
    """Start the system on ``rig``, run ``cases`` in order, return their records; the
    "gateway" case restarts the gateway with ``gateway_restart`` flags (e.g. a short
    ``watchdog.hold_max_s`` for a later "hold-expiry")."""
    material, _, _ = material_of(scenario, rig.rig_name)
    system = FailoverSystem(rig, scenario, [], verbose=verbose)
    records: list[KillRecord] = []
    try:
        system.start()
        for i, case in enumerate(cases):
            try:
                rec = _one_case(system, case, i, material, seed, watch_s, resume_s, keep_m,
                                gateway_restart)
            except (RuntimeError, AssertionError, TimeoutError) as exc:  # e.g. no drop held
                rec = KillRecord(case=case, process=case, kept=False, max_displacement_m=None,
                                 watch_s=0.0, truth_gap_s=0.0, array_stayed_on=False,
                                 resumed=False, time_to_resume_s=None, restart_s=None,
                                 trap_before=0, trap_after=0, note=f"not run: {exc}")
            records.append(rec)
            if on_record is not None:
                on_record(rec)
    finally:
        system.stop()
    return records


def _one_case(system: FailoverSystem, case: str, i: int, material: str, seed: int,
              watch_s: float, resume_s: float, keep_m: float,
              gateway_restart: tuple[str, ...]) -> KillRecord:
    """One case of :func:`run_table` (a particle held first where the case needs one)."""
    if case == "controller-in-placement":
        rec = placement_case(system, material, seed + 100 + i, resume_s)
    else:
        st = system.state()
        if st is None or st.state != "holding":
            hold_particle(system, material, seed + 10 * i)
        settle(system)
        if case == "gateway-in-transfer":
            rec = transfer_case(system, watch_s, resume_s, keep_m)
        elif case == "locator+controller":
            rec = kill_case(system, case, ["locator", "controller"], watch_s,
                            resume_s, keep_m)
        elif case == "off-without-hologram":
            rec = off_case(system)
        elif case == "hold-expiry":
            rec = expiry_case(system, resume_s)
        else:
            rec = kill_case(system, case, [case], watch_s, resume_s, keep_m,
                            gateway_restart if case == "gateway" else ())
    return rec


def table(records: list[KillRecord]) -> str:
    head = ("| case | kept | max displacement | array on | resumed | time to resume | restart "
            "(spawn → token) | what the controller said |")
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in records:
        disp = "-" if r.max_displacement_m is None else f"{r.max_displacement_m * 1e3:.3f} mm"
        ttr = "-" if r.time_to_resume_s is None else f"{r.time_to_resume_s:.2f} s"
        rs = "-" if r.restart_s is None else f"{r.restart_s:.1f} s"
        said = "; ".join(r.degraded_seen)[:160] or ", ".join(r.states_seen)
        lines.append(f"| {r.case} | {'yes' if r.kept else 'NO'} | {disp} | "
                     f"{'yes' if r.array_stayed_on else 'no'} | "
                     f"{'yes' if r.resumed else 'NO'} | {ttr} | {rs} | {said} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.killtable", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--watch-s", type=float, default=30.0, help="watch after each kill (s)")
    ap.add_argument("--resume-s", type=float, default=5.0, help="resume limit (s)")
    ap.add_argument("--keep-m", type=float, default=3e-4, help="kept: displacement below (m)")
    ap.add_argument("--cases", default=",".join(DEFAULT_ORDER),
                    help="comma-separated cases (processes and " + ", ".join(SPECIAL) + ")")
    ap.add_argument("--scenario", default=str(SCENARIO))
    ap.add_argument("--seed", type=int, default=520)
    ap.add_argument("--json", help="write the records here")
    ap.add_argument("--expiry-hold-max-s", type=float, default=10.0,
                    help="the gateway case restarts the gateway with this watchdog.hold_max_s "
                         "(for hold-expiry; only when hold-expiry is among the cases)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    for c in cases:
        if c not in (*PROCESSES, *SPECIAL):
            ap.error(f"--cases: {c!r} is not one of {', '.join((*PROCESSES, *SPECIAL))}")
    if not args.watch_s > 0 or not args.resume_s > 0 or not args.keep_m > 0:
        ap.error("--watch-s, --resume-s and --keep-m must be positive")
    load_before = loadavg()
    t0 = time.monotonic()

    def show(rec: KillRecord) -> None:
        print(f"{rec.case}: kept={rec.kept} max={rec.max_displacement_m} resumed={rec.resumed} "
              f"t={rec.time_to_resume_s} ({rec.note or ', '.join(rec.states_seen)})",
              file=sys.stderr, flush=True)

    with LoopbackRig(rig_name="killtable") as rig:
        extra = (("--set", f"watchdog.hold_max_s={args.expiry_hold_max_s}")
                 if "hold-expiry" in cases else ())
        records = run_table(rig, args.watch_s, args.resume_s, args.keep_m, cases,
                            Path(args.scenario), args.seed, args.verbose, show, extra)
    out = {"records": [asdict(r) for r in records], "watch_s": args.watch_s,
           "resume_s": args.resume_s, "keep_m": args.keep_m, "nproc": os.cpu_count(),
           "loadavg_before": load_before, "loadavg_after": loadavg(),
           "duration_s": time.monotonic() - t0,
           "command": "python -m tools.killtable " + " ".join(argv or sys.argv[1:])}
    print(table(records))
    print(f"nproc {out['nproc']}, load average before {load_before}, after "
          f"{out['loadavg_after']}; {out['duration_s']:.0f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0 if all(r.kept and r.resumed for r in records if r.case in PROCESSES) else 1


if __name__ == "__main__":
    sys.exit(main())
