"""``python -m tools.trials --scenario FILE --trials N [--seed S] [--hold-s T] --json FILE``:
repeated automated trapping trials on the whole simulated rig (the paper's Table I).

Starts the full multi-process system on loopback: router, python-can-remote CAN server,
FPGA emulator, gateway, hologram, simulator (with the scenario), cameras H and V, locator,
timing and controller, each through its launch script in ``deploy/launch/`` when there is one
(``python -m services.<name>`` otherwise), with the project's process manager
(``tools/rigctl.py``).

Then N drops in sequence. For each: the controller is disarmed, the simulator reset
(``simulator/reset?seed=S+i``), the controller armed with the scenario's material (positive
contrast → the planned trap of the rig's force model: the vortex or the octahedron;
negative → the focus) and the chosen strategy, the particle dropped (``simulator/drop``). A
trial is *trapped* when the controller reaches "holding" and stays there for ``--hold-s``
seconds before ``--timeout-s``, and the true particle is then inside the zone the controller's
own test would accept (``truth_off_zone_m``: a particle that went out of view is not held
because the controller still says so); it fails when the controller gives up ("failed"), time
runs out, or the truth says otherwise ("not held in truth: ...").

Truth comes from the simulator's SimTruth key (this runner may read it; no loop service
does). Per trial: material, diameter, trapped, time to trap (drop → holding), hold time,
the particle's true position (mean over the last second of the hold), the applied trap's
position, their deviation, t_dip, t_trans and frame-to-field latency (the timing service's
medians at the end of the trial), attempts, frames dropped and the real-time factor, and
where the time went: per-stage samples from the gateway's ``Applied`` traces, capture →
simulator → camera → locator → controller → hologram → gateway → first CAN frame → commit,
with the CAN part next to its wire-time model (``tools/stages.py``).
Printed as a Table-I-like table, written as JSON with a summary (success rate, median and
p90 deviation, latency medians and p90, real-time factor, frames dropped).

``--move-to X,Y,Z`` (mm): once a particle has been held for ``--hold-s``, the runner sends the
controller a ``move`` to that point and records the carry: the time from the command until
the controller reports "arrived" (state holding again), the path error (the true particle's
distance from the straight segment between where it was when the move was sent and the
target: RMS and max over the move), the distance moved, and whether the particle was *kept*:
arrived and still held ``--move-hold-s`` later, within the trap's zone of the target.
``--move-by DX,DY,DZ`` (mm) instead: to the point that far from where the controller holds
the particle (its hold target), so every drop's carry is the same length wherever the drop
was caught; a target outside the workspace is the controller's to refuse, and the record
says so.

``--trace-dir DIR``: each drop's time series (the truth, the locator's states, the trap
commands, the controller's states) as JSON, to see *why* a figure is what it is
(:mod:`tools.trialtrace`).
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.keys import Topic
from common.rig import ConfigError, load_config, load_rig
from common.zsession import get_replies
from services.controller.config import STRATEGIES, ControllerConfig
from services.simulator.scenario import load_scenario
from services.simulator.twin import particle_of
from tools import stages
from tools.rigctl import REPO, LoopbackRig, Proc
from tools.trialtrace import trace_document, write_trace

LAUNCH = REPO / "deploy" / "launch"
_CTL = ControllerConfig()
ZONE_OCTAHEDRON_M = _CTL.zone_radius_octahedron_m  # "kept" after a move: within the zone
ZONE_FOCUS_M = _CTL.zone_radius_focus_m
CONTROLLER_CONFIG = REPO / "deploy" / "config" / "controller.toml"  # what its launch script uses
CAN_CHANNEL = "acoustrap"


def truth_off_zone_m(cfg: ControllerConfig, particle_m: np.ndarray, aim_m: np.ndarray,
                     kind: str) -> float:
    """How far (m) the true particle is outside the zone that the controller, configured by
    ``cfg``, would still call held for a trap of ``kind`` aimed at ``aim_m`` (0 inside).

    "Held" is also checked on the truth with the controller's own zone test: the controller
    keeps a held particle's trap while it is merely unseen (hold_lost_after_s,
    blind_hold_max_s), and a bead that sank out of both cameras' view was "holding" at the
    end of a 3-s hold 16.7 mm under its trap."""
    off = cfg.zone_offset_m(particle_m, aim_m, kind)
    return max(0.0, float(np.linalg.norm(off)) - cfg.leave_radius_m(kind))


# ---------------------------------------------------------------------------------------
# Records


@dataclass
class TrialRecord:
    """One drop (SI units; positions in {C_T})."""

    trial: int
    seed: int
    material: str
    particle: str
    diameter_m: float
    strategy: str
    trapped: bool
    outcome: str  # "held", "failed: <reason>", "timeout in <state>"
    time_to_trap_s: float | None
    hold_time_s: float
    attempts: int
    release_position_m: list[float]
    particle_position_m: list[float] | None
    trap_position_m: list[float] | None
    deviation_m: float | None
    t_dip_s: float | None  # the timing service's medians and p90 at the end of the trial
    t_trans_s: float | None
    # this trial's own capture → commit (its Applied traces); the timing service's 30-s window
    # when it has none: that window still holds the earlier trials' samples, and with one trap
    # command per drop a slow drop weighed on the next ones' figures
    frame_to_field_s: float | None
    t_dip_p90_s: float | None
    t_trans_p90_s: float | None
    frame_to_field_p90_s: float | None
    trap_commands: int
    frames_dropped: int
    real_time_factor: float | None
    duration_s: float
    stages_s: dict[str, list[float]] = field(default_factory=dict)  # tools/stages.py samples
    # frames_dropped per service/instance.counter (simulator late, camera model buffer,
    # cameras' and locator's stale frames)
    frames_dropped_by: dict[str, int] = field(default_factory=dict)
    # --move-to: the carry after the hold (None when no move was asked or none was made)
    move_target_m: list[float] | None = None
    move_distance_m: float | None = None  # from where the particle was to the target
    move_kept: bool | None = None
    move_outcome: str = ""
    move_time_s: float | None = None  # command → "arrived"
    path_error_rms_m: float | None = None
    path_error_max_m: float | None = None
    move_final_deviation_m: float | None = None  # rest point after the move vs the target
    # the controller's account of the move (status last_move): speed governor's final speed,
    # raises, cuts, largest lag ratio (beam traps), re-plans
    move_controller: dict[str, Any] | None = None
    # where the controller meant the particle to rest (ControllerState.target_m while held):
    # the deviation is measured against it when it differs from the trap's centre (the
    # controller learned the rest offset), as against the commanded trap point otherwise
    target_position_m: list[float] | None = None
    # the locator's errors against the truth (m): its state at the capture time of its
    # trigger, and its prediction at the time it predicts for (capture + t_dip + t_trans);
    # median and p90 over the trial, and over the hold alone
    state_error_median_m: float | None = None
    prediction_error_median_m: float | None = None
    prediction_error_p90_m: float | None = None
    prediction_error_held_median_m: float | None = None
    prediction_horizon_median_s: float | None = None


@dataclass
class Observed:
    """Messages the runner watches, gathered by Zenoh callbacks (thread-safe)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    states: queue.Queue = field(default_factory=queue.Queue)
    truth: m.SimTruth | None = None
    truths: list[m.SimTruth] = field(default_factory=list)  # since the trial began
    traps: dict[int, m.TrapCommand] = field(default_factory=dict)
    estimate: m.TimingEstimate | None = None
    estimates: list[m.TimingEstimate] = field(default_factory=list)
    trap_commands: int = 0
    predictions: list[m.Prediction] = field(default_factory=list)  # since the trial began
    states_seen: list[m.ParticleState] = field(default_factory=list)
    # since the trial began, for --trace-dir: (seen at ns, command), (at ns, state, reason)
    trap_log: list[tuple[int, m.TrapCommand]] = field(default_factory=list)
    transitions: list[tuple[int, str, str]] = field(default_factory=list)
    stages: stages.StageLog = field(default_factory=stages.StageLog)  # per-stage samples

    def on_truth(self, msg: m.SimTruth) -> None:
        with self.lock:
            self.truth = msg
            self.truths.append(msg)

    def on_trap(self, msg: m.TrapCommand) -> None:
        with self.lock:
            self.traps[msg.trap_id] = msg
            self.trap_commands += 1
            self.trap_log.append((time.time_ns(), msg))
            if len(self.traps) > 4096:
                for k in sorted(self.traps)[:1024]:
                    del self.traps[k]

    def on_estimate(self, msg: m.TimingEstimate) -> None:
        with self.lock:
            self.estimate = msg
            self.estimates.append(msg)

    def on_prediction(self, msg: m.Prediction) -> None:
        with self.lock:
            self.predictions.append(msg)

    def on_controller_state(self, msg: m.ControllerState) -> None:
        with self.lock:
            self.transitions.append((time.time_ns(), msg.state, msg.reason))
        self.states.put(msg)

    def on_locator_state(self, msg: m.ParticleState) -> None:
        with self.lock:
            self.states_seen.append(msg)

    def begin_trial(self) -> None:
        with self.lock:
            self.truths = []
            self.predictions = []
            self.states_seen = []
            self.trap_log = []
            self.transitions = []
            self.trap_commands = 0
        self.stages.begin()


# ---------------------------------------------------------------------------------------
# The system


def material_of(scenario_path: Path, rig_name: str,
                overrides: list[str] | None = None) -> tuple[str, str, float]:
    """(contrast "positive"/"negative", particle label, diameter m) of a scenario's particle:
    the sign of the monopole contrast f1 (PS ≈ +0.46, PDMS ≈ −1.0) decides the trap."""
    rig = load_rig(overrides=[f"name={rig_name}"])
    sc = load_scenario(scenario_path, rig, overrides)
    particle = particle_of(sc)
    contrast = "positive" if particle.material.f1(rig.medium) > 0 else "negative"
    return contrast, particle.label, particle.diameter_m


class System:
    """The whole process set on one router, and the runner's Zenoh views of it."""

    def __init__(self, rig: LoopbackRig, scenario: Path, controller_sets: list[str],
                 verbose: bool = False, scenario_sets: list[str] | None = None,
                 camera_sets: list[str] | None = None,
                 hologram_sets: list[str] | None = None) -> None:
        self.rig = rig
        self.camera_sets = list(camera_sets or [])
        self.hologram_sets = list(hologram_sets or [])
        self.scenario = scenario
        self.scenario_sets = list(scenario_sets or [])
        self.controller_sets = controller_sets
        # the controller's configuration as it runs (its file and the same --set flags): the
        # runner judges "held" on the truth with it (truth_off_zone_m)
        self.controller_cfg: ControllerConfig = load_config(
            ControllerConfig, CONTROLLER_CONFIG, list(controller_sets))
        self.verbose = verbose
        self.obs = Observed()
        self.procs: dict[str, Proc] = {}

    def _launch(self, service: str, *args: str, instance: str | None = None,
                timeout: float = 60.0) -> Proc:
        """Start one service through its launch script (or ``python -m``) and wait for its
        liveliness token."""
        script = LAUNCH / f"{service}.sh"
        flags = ["--connect", self.rig.endpoint, *self.rig.rig_flags(), *args]
        if instance is not None:
            flags += ["--instance", instance]
        if service == "camera" and not script.exists():
            flags += ["--camera", instance or "H"]
        name = f"{service}-{instance}" if instance else service
        if script.exists():
            # camera.sh takes the camera (H|V) as its first argument
            first = [instance] if service == "camera" and instance else []
            argv = ["bash", str(script), *first, *flags]
        else:
            argv = [sys.executable, "-m", f"services.{service}", *flags]
        proc = self.rig.spawn(name, argv)
        try:
            self.rig.wait_alive(service, instance, timeout=timeout, proc=proc)
        except Exception as exc:
            raise RuntimeError(f"{name} did not come up: {exc}\n{proc.log()[-4000:]}") from exc
        self.procs[name] = proc
        self._say(f"  {name} up (pid {proc.pid})")
        return proc

    def _say(self, text: str) -> None:
        if self.verbose:
            print(text, file=sys.stderr)

    def start(self) -> None:
        rig = self.rig
        _, url = rig.start_can_server(CAN_CHANNEL)
        port = url.rsplit(":", 1)[1].strip("/")
        bus = ["--set", f"bus.port={port}", "--set", f"bus.channel={CAN_CHANNEL}"]
        self._launch("fpga_emulator", *bus)
        self._launch("gateway", *bus)
        # the hologram service computes the rest tables no stored one fits before it is up
        # (~10 s each under the partial-wave force, e.g. at a calibration's measured amplitude;
        # kept in its cache for the next start)
        self._launch("hologram", *[a for c in self.hologram_sets for a in ("--set", c)],
                     timeout=600.0)
        self.restart_simulator(self.scenario, self.scenario_sets)
        cam_flags = [a for c in self.camera_sets for a in ("--set", c)]
        for cam in ("H", "V"):
            self._launch("camera", *cam_flags, instance=cam)
        self._launch("locator")
        self._launch("timing")
        ctl_flags: list[str] = []
        for s in self.controller_sets:
            ctl_flags += ["--set", s]
        self._launch("controller", *ctl_flags)
        k = rig.keys
        s = rig.session
        self._subs = [
            s.declare_subscriber(k.topic("simulator", Topic.TRUTH),
                                 self._decoder(m.SimTruth, self.obs.on_truth)),
            s.declare_subscriber(k.topic("controller", Topic.STATE),
                                 self._decoder(m.ControllerState, self.obs.on_controller_state)),
            s.declare_subscriber(k.topic("controller", Topic.TRAP),
                                 self._decoder(m.TrapCommand, self.obs.on_trap)),
            s.declare_subscriber(k.topic("locator", Topic.PREDICTION),
                                 self._decoder(m.Prediction, self.obs.on_prediction)),
            s.declare_subscriber(k.topic("locator", Topic.STATE),
                                 self._decoder(m.ParticleState, self.obs.on_locator_state)),
            s.declare_subscriber(k.topic("timing", Topic.ESTIMATE),
                                 self._decoder(m.TimingEstimate, self.obs.on_estimate)),
            s.declare_subscriber(k.topic("gateway", Topic.APPLIED),
                                 self._decoder(m.Applied, self.obs.stages.on_applied)),
            s.declare_subscriber(k.topic("hologram", Topic.PHASES),
                                 self._decoder(m.Hologram, self.obs.stages.on_hologram)),
        ]
        self.obs.stages.configure(load_rig(overrides=rig.rig_set))
        self.command_pub = s.declare_publisher(k.topic("controller", Topic.COMMAND))
        deadline = time.monotonic() + 10
        while not self.command_pub.matching_status:
            if time.monotonic() > deadline:
                raise RuntimeError("the controller does not subscribe to its command key")
            time.sleep(0.02)

    def restart_simulator(self, scenario: Path, scenario_sets: list[str] | None = None) -> None:
        """Replace the simulator process by one running another scenario (the rest of the
        system keeps running: cameras, locator, controller do not depend on the particle)."""
        old = self.procs.pop("simulator", None)
        if old is not None:
            old.stop()
        self.scenario, self.scenario_sets = scenario, list(scenario_sets or [])
        sim_flags = ["--set", f"scenario={self.scenario}"]
        for s_ in self.scenario_sets:
            sim_flags += ["--scenario-set", s_]
        self._launch("simulator", *sim_flags)

    @staticmethod
    def _decoder(cls: type, handler: Any) -> Any:
        def on(sample: Any) -> None:
            try:
                handler(m.decode(sample.payload.to_bytes(), sample.encoding, cls))
            except m.MessageError as exc:
                print(f"trials: refused {cls.__name__}: {exc}", file=sys.stderr)

        return on

    # -- controls ---------------------------------------------------------------------------
    def command(self, action: str, material: str = "", strategy: str = "",
                position_m: np.ndarray | None = None) -> None:
        payload, enc = m.encode(m.ControllerCommand(action=action, material=material,
                                                    strategy=strategy, position_m=position_m))
        self.command_pub.put(payload, encoding=enc)

    def query_sim(self, what: str, params: str = "") -> m.SimTruth:
        """Ask one of the simulator's queryables (reset, drop, truth)."""
        key = self.rig.keys.topic("simulator", what) + (f"?{params}" if params else "")
        for reply in get_replies(self.rig.session, key, 10.0):
            if reply.ok is not None:
                return m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.SimTruth)
            raise RuntimeError(f"simulator/{what}: {reply.err.payload.to_bytes().decode()}")
        raise RuntimeError(f"simulator/{what}: no reply")

    def wait_state(self, wanted: tuple[str, ...], timeout: float) -> m.ControllerState | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                st = self.obs.states.get(timeout=0.1)
            except queue.Empty:
                continue
            if st.state in wanted:
                return st
        return None

    def drop_breakdown(self) -> dict[str, int]:
        """Frames lost so far, per ``service[/instance].counter``: the simulator's dropped and
        late frames, those its camera model's frame buffer lost, and the stale frames the
        cameras and the locator dropped (status counters)."""
        out: dict[str, int] = {}
        for service, inst in (("simulator", None), ("camera", "H"), ("camera", "V"),
                              ("locator", None)):
            try:
                st = self.rig.status(service, inst, timeout=2.0)
            except TimeoutError:
                continue
            for k, v in st.counters.items():
                if k.startswith(("frames_dropped", "frames_late", "dropped_stale",
                                 "frames_lost")):
                    out[f"{service}{'/' + inst if inst else ''}.{k}"] = int(v)
        return out

    def stop(self) -> None:
        for sub in getattr(self, "_subs", []):
            sub.undeclare()


# ---------------------------------------------------------------------------------------
# One trial


def _median(stat: m.LatencyStat | None) -> float | None:
    return None if stat is None or stat.source != "measured" else stat.median_s


def _p90(stat: m.LatencyStat | None) -> float | None:
    return None if stat is None or stat.source != "measured" else stat.p90_s


def path_errors_m(points: np.ndarray, start_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (N, 3) from the segment start → end."""
    ab = np.asarray(end_m, float) - np.asarray(start_m, float)
    rel = np.asarray(points, float).reshape(-1, 3) - start_m
    ll = float(ab @ ab)
    t = np.zeros(len(rel)) if ll == 0 else np.clip(rel @ ab / ll, 0.0, 1.0)
    return np.linalg.norm(rel - t[:, None] * ab, axis=1)


def run_move(system: System, target_m: np.ndarray, move_hold_s: float, timeout_s: float,
             zone_m: float) -> dict[str, Any]:
    """Carry the held particle to ``target_m`` (module docstring); the TrialRecord's move_*
    fields."""
    obs = system.obs
    with obs.lock:
        last = obs.truths[-1] if obs.truths else obs.truth
    if last is None or not last.present:
        return {"move_outcome": "no particle in the truth", "move_kept": False}
    start = np.asarray(last.position_m, float)
    while not obs.states.empty():
        obs.states.get_nowait()
    t_cmd = time.monotonic()
    t_cmd_ns = time.time_ns()
    system.command("move", position_m=np.asarray(target_m, float))
    arrived: float | None = None
    outcome = "timeout"
    moving = False
    while time.monotonic() - t_cmd < timeout_s:
        try:
            st = obs.states.get(timeout=0.05)
        except queue.Empty:
            continue
        if st.reason.startswith("move refused"):
            outcome = st.reason
            break
        if st.state == "moving":
            moving = True
            continue
        if st.state == "holding" and not moving:
            continue  # the periodic state from before the move
        if st.state == "holding":
            outcome = st.reason
            if st.reason.startswith("arrived"):
                arrived = time.monotonic()
            break
        outcome = f"{st.state}: {st.reason}"
        break
    t_end_ns = time.time_ns()
    kept = False
    if arrived is not None:
        kept = True
        until = time.monotonic() + move_hold_s
        while time.monotonic() < until:
            try:
                st = obs.states.get(timeout=0.05)
            except queue.Empty:
                continue
            if st.state != "holding":
                kept, outcome = False, f"after arriving: {st.state}: {st.reason}"
                break
    with obs.lock:
        truths = list(obs.truths)
    during = np.array([t.position_m for t in truths
                       if t.present and t_cmd_ns <= t.t_ns <= t_end_ns]).reshape(-1, 3)
    after = [t for t in truths if t.present and t.t_ns >= truths[-1].t_ns - 5 * 10**8]
    final = np.mean([t.position_m for t in after], axis=0) if after else None
    final_dev = None if final is None else float(np.linalg.norm(final - target_m))
    if final_dev is None or final_dev > zone_m:
        kept = False
    err = path_errors_m(during, start, target_m) if len(during) else np.zeros(0)
    try:
        account = system.rig.status("controller", timeout=2.0).details.get("last_move") or None
    except (TimeoutError, ValueError):  # no reply, or one that does not decode: the figures
        # above stand without it
        account = None
    return {
        "move_controller": account,
        "move_target_m": np.asarray(target_m, float).tolist(),
        "move_distance_m": float(np.linalg.norm(np.asarray(target_m) - start)),
        "move_kept": kept, "move_outcome": outcome,
        "move_time_s": None if arrived is None else arrived - t_cmd,
        "path_error_rms_m": float(np.sqrt(np.mean(err ** 2))) if err.size else None,
        "path_error_max_m": float(err.max()) if err.size else None,
        "move_final_deviation_m": final_dev,
    }


def locator_errors(truths: list[m.SimTruth], states: list[m.ParticleState],
                   predictions: list[m.Prediction], held_from_ns: int | None,
                   seen: Any = None) -> dict[str, Any]:
    """The locator's errors against the truth (m). The truth of a trigger is the particle at
    that trigger's capture time (``SimTruth.trigger_id``), and the locator's messages carry
    their trigger's id and capture time: so the state is compared with the truth of its own
    trigger, and a prediction with the truth interpolated at its ``at_ns`` between the
    triggers' capture times. ``held_from_ns``: predictions made from then on count as held.
    ``seen(xyz)``: where the cameras see the particle (the errors of a track that outlived a
    particle fallen out of view are no localisation error); default everywhere."""
    by_trigger = {t.trigger_id: t.position_m for t in truths
                  if t.present and (seen is None or seen(t.position_m))}
    capture = {x.trace.trigger_id: x.trace.capture_ns for x in (*states, *predictions)}
    ids = sorted(i for i in by_trigger if i in capture)
    out: dict[str, Any] = {}
    st = [float(np.linalg.norm(s.position_m - by_trigger[s.trace.trigger_id]))
          for s in states if s.trace.trigger_id in by_trigger]
    out["state_error_median_m"] = _pct(st, 50)
    if len(ids) < 2:
        return out
    t = np.array([capture[i] for i in ids], dtype=np.float64)
    xyz = np.array([by_trigger[i] for i in ids])
    err, held, horizon = [], [], []
    for p in predictions:
        if not t[0] <= p.at_ns <= t[-1]:
            continue
        truth = np.array([np.interp(p.at_ns, t, xyz[:, a]) for a in range(3)])
        e = float(np.linalg.norm(p.position_m - truth))
        err.append(e)
        horizon.append(p.horizon_s)
        if held_from_ns is not None and p.trace.capture_ns >= held_from_ns:
            held.append(e)
    out.update(prediction_error_median_m=_pct(err, 50), prediction_error_p90_m=_pct(err, 90),
               prediction_error_held_median_m=_pct(held, 50),
               prediction_horizon_median_s=_pct(horizon, 50))
    return out


_WORKSPACE = load_rig().workspace


def in_view(xyz_m: np.ndarray, margin_m: float = 0.005) -> bool:
    """Inside the rig's workspace (the cameras' common field of view) with a margin."""
    ws = _WORKSPACE
    return bool(np.all(xyz_m >= np.asarray(ws.min_m) - margin_m)
                and np.all(xyz_m <= np.asarray(ws.max_m) + margin_m))


def run_trial(system: System, trial: int, seed: int, material: str, label: str,
              diameter_m: float, strategy: str, hold_s: float, timeout_s: float,
              move_to_m: np.ndarray | None = None, move_hold_s: float = 2.0,
              move_timeout_s: float = 30.0, trace_dir: Path | None = None,
              move_by_m: np.ndarray | None = None) -> TrialRecord:
    """One drop (and, with ``move_to_m`` or ``move_by_m``, one carry after the hold); module
    docstring. With ``trace_dir`` the drop's time series go to a file there
    (:mod:`tools.trialtrace`)."""
    obs = system.obs
    t_start = time.monotonic()
    system.command("disarm")  # refused when idle already: harmless
    system.query_sim("reset", f"seed={seed}")
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:  # the previous trap off before the next drop
        t = obs.truth
        if t is not None and not t.array_enabled:
            break
        time.sleep(0.05)
    while not obs.states.empty():
        obs.states.get_nowait()
    system.command("arm", material=material, strategy=strategy)
    if system.wait_state(("armed", "acquiring"), 10.0) is None:
        raise RuntimeError("the controller did not arm within 10 s")
    dropped_before = system.drop_breakdown()
    obs.begin_trial()
    release = system.query_sim("drop")
    t_drop = time.monotonic()
    t_drop_ns = time.time_ns()
    state, reason, attempts = "armed", "", 0
    hold_since: float | None = None
    target_m: np.ndarray | None = None
    first_hold: float | None = None
    held_s = 0.0
    trapped = False
    while True:
        now = time.monotonic()
        if hold_since is not None and now - hold_since >= hold_s:
            trapped = True
            held_s = now - hold_since
            break
        if now - t_drop > timeout_s:
            break
        try:
            st = obs.states.get(timeout=0.05)
        except queue.Empty:
            continue
        if st.state != state or st.reason != reason:
            system._say(f"    [{now - t_drop:6.2f} s] {st.state}: {st.reason}")
        state, reason, attempts = st.state, st.reason, max(attempts, st.attempts)
        if state == "holding" and st.target_m is not None:
            target_m = st.target_m
        if state == "holding":
            if hold_since is None:
                hold_since = now
                first_hold = first_hold or now
        elif hold_since is not None:
            held_s = max(held_s, now - hold_since)
            hold_since = None
        if state == "failed":
            break
    moved: dict[str, Any] = {}
    goal_m = move_to_m
    if move_by_m is not None and target_m is not None:
        goal_m = np.asarray(target_m, float) + move_by_m  # from where it is held
    if trapped and goal_m is not None:
        zone = (ZONE_FOCUS_M if material == "negative" else ZONE_OCTAHEDRON_M)
        moved = run_move(system, goal_m, move_hold_s, move_timeout_s, zone)
        if moved.get("move_target_m") is not None:
            target_m = np.asarray(moved["move_target_m"])  # the deviation is after the move
    end = time.monotonic()
    with obs.lock:
        truths = list(obs.truths)
        traps = dict(obs.traps)
        estimate = obs.estimate
        n_traps = obs.trap_commands
        predictions = list(obs.predictions)
        states_seen = list(obs.states_seen)
        trap_log, transitions = list(obs.trap_log), list(obs.transitions)
    if trace_dir is not None:
        write_trace(trace_dir, trial, seed,
                    trace_document(t_drop_ns, truths, states_seen, trap_log, transitions))
    errors = locator_errors(truths, states_seen, predictions,
                            None if first_hold is None else t_drop_ns + round(
                                (first_hold - t_drop) * 1e9), seen=in_view)
    # The particle's position: mean of the truth over the last second of the hold.
    particle = trap = deviation = None
    unheld = ""  # why the truth says the particle was not held, though the controller did
    if trapped:
        window = [t for t in truths if t.present and t.t_ns >= truths[-1].t_ns - 10**9]
        if window:
            particle_arr = np.mean([t.position_m for t in window], axis=0)
            applied = traps.get(window[-1].array_trap_id)
            if applied is not None and applied.kind != "off":
                trap_arr = applied.position_m
                aim = trap_arr if target_m is None else target_m
                deviation = float(np.linalg.norm(particle_arr - aim))
                trap = trap_arr.tolist()
                beyond = truth_off_zone_m(system.controller_cfg, particle_arr, aim,
                                          applied.kind)
                if beyond > 0.0:
                    unheld = (f"not held in truth: the particle was {deviation * 1e3:.3f} mm "
                              f"from the target, {beyond * 1e3:.3f} mm outside the "
                              f"{applied.kind}'s zone")
            elif applied is not None:  # the array switched off (an unknown id: not judged)
                unheld = "not held in truth: the array was off at the end of the hold"
            particle = particle_arr.tolist()
        else:
            unheld = "not held in truth: no particle in the simulated tank in the last second"
        trapped = not unheld
    rtf = [t.real_time_factor for t in truths if t.real_time_factor > 0]
    if trapped:
        outcome = "held"
    elif unheld:
        outcome = unheld
    elif state == "failed":
        outcome = f"failed: {reason}"
    else:
        outcome = f"timeout in {state}"
    system.command("disarm")
    stage_samples = obs.stages.snapshot()
    own_f2f = stage_samples.get(stages.TOTAL) or []  # this drop's trap commands' traces
    f2f_median, f2f_p90 = ((_pct(own_f2f, 50), _pct(own_f2f, 90)) if own_f2f else
                           (_median(estimate.frame_to_field), _p90(estimate.frame_to_field))
                           if estimate else (None, None))
    after = system.drop_breakdown()
    dropped = {k: v - dropped_before.get(k, 0) for k, v in after.items()
               if v - dropped_before.get(k, 0) > 0}
    return TrialRecord(
        trial=trial, seed=seed, material=material, particle=label, diameter_m=diameter_m,
        strategy=strategy, trapped=trapped, outcome=outcome,
        time_to_trap_s=None if first_hold is None else first_hold - t_drop,
        hold_time_s=held_s, attempts=attempts,
        release_position_m=release.position_m.tolist(),
        particle_position_m=particle, trap_position_m=trap, deviation_m=deviation,
        t_dip_s=_median(estimate.t_dip) if estimate else None,
        t_trans_s=_median(estimate.t_trans) if estimate else None,
        frame_to_field_s=f2f_median,
        t_dip_p90_s=_p90(estimate.t_dip) if estimate else None,
        t_trans_p90_s=_p90(estimate.t_trans) if estimate else None,
        frame_to_field_p90_s=f2f_p90,
        trap_commands=n_traps,
        frames_dropped=max(0, sum(dropped.values())),
        frames_dropped_by=dropped,
        real_time_factor=float(np.mean(rtf)) if rtf else None,
        duration_s=end - t_start,
        stages_s=stage_samples,
        target_position_m=None if target_m is None else np.asarray(target_m).tolist(),
        **errors,
        **moved,
    )


# ---------------------------------------------------------------------------------------
# Summary and table


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarise(records: list[TrialRecord], estimate: m.TimingEstimate | None) -> dict[str, Any]:
    """Success rate, deviation median/p90, latencies (medians and p90), RTF, frames lost."""
    n = len(records)
    ok = [r for r in records if r.trapped]
    dev = [r.deviation_m for r in ok if r.deviation_m is not None]
    ttt = [r.time_to_trap_s for r in ok if r.time_to_trap_s is not None]
    rtf = [r.real_time_factor for r in records if r.real_time_factor is not None]

    def lat(name: str, samples: list[float] | None = None) -> dict[str, Any]:
        """median_s / p90_s: of ``samples`` when given (every trap command's own trace: with
        one or two per drop a median of per-drop p90s would be a median again), else medians
        over the trials of the timing service's per-trial median and p90 (its window is
        shorter than a run); window_*: its last window."""
        stat = getattr(estimate, name) if estimate is not None else None
        if samples:
            median, p90, source = _pct(samples, 50), _pct(samples, 90), "traces"
        else:
            median = _pct([v for r in records if (v := getattr(r, f"{name}_s")) is not None], 50)
            p90 = _pct([v for r in records if (v := getattr(r, f"{name}_p90_s")) is not None],
                       50)
            source = stat.source if stat is not None else "none"
        return {
            "median_s": median,
            "p90_s": p90,
            "window_median_s": stat.median_s if stat is not None else None,
            "window_p90_s": stat.p90_s if stat is not None else None,
            "window_count": stat.count if stat is not None else 0,
            "source": source,
        }

    moves = [r for r in records if r.move_kept is not None]
    kept = [r for r in moves if r.move_kept]
    rms = [r.path_error_rms_m for r in moves if r.path_error_rms_m is not None]
    mx = [r.path_error_max_m for r in moves if r.path_error_max_m is not None]
    mt = [r.move_time_s for r in moves if r.move_time_s is not None]
    md = [r.move_distance_m for r in moves if r.move_distance_m is not None]
    move = {
        "moves": len(moves), "kept": len(kept),
        "kept_rate": len(kept) / len(moves) if moves else None,
        "path_error_rms_median_m": _pct(rms, 50), "path_error_rms_max_m": max(rms, default=None),
        "path_error_max_m": max(mx, default=None),
        "move_time_median_s": _pct(mt, 50), "move_time_max_s": max(mt, default=None),
        "move_distance_median_m": _pct(md, 50),
    }
    return {
        "move": move,
        "trials": n,
        "trapped": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        "deviation_median_m": _pct(dev, 50),
        "deviation_p90_m": _pct(dev, 90),
        "time_to_trap_median_s": _pct(ttt, 50),
        "attempts_mean": float(np.mean([r.attempts for r in records])) if records else None,
        "trap_commands_mean": float(np.mean([r.trap_commands for r in records]))
        if records else None,
        "t_dip": lat("t_dip"),
        "t_trans": lat("t_trans"),
        "frame_to_field": lat("frame_to_field",
                              [v for r in records for v in r.stages_s.get(stages.TOTAL, [])]),
        "real_time_factor_mean": float(np.mean(rtf)) if rtf else None,
        "real_time_factor_min": float(np.min(rtf)) if rtf else None,
        "frames_dropped": int(sum(r.frames_dropped for r in records)),
        "frames_dropped_by": {k: int(sum(r.frames_dropped_by.get(k, 0) for r in records))
                              for k in sorted({k for r in records for k in r.frames_dropped_by})},
        **{f"{name}_median_m": _pct([v for r in records if (v := getattr(r, f"{name}_median_m"))
                                     is not None], 50)
           for name in ("state_error", "prediction_error", "prediction_error_held")},
        "prediction_error_p90_m": _pct([r.prediction_error_p90_m for r in records
                                        if r.prediction_error_p90_m is not None], 50),
        "prediction_horizon_median_s": _pct([r.prediction_horizon_median_s for r in records
                                             if r.prediction_horizon_median_s is not None], 50),
        "stages": stages.summarise([r.stages_s for r in records]),
    }


def _xyz(v: list[float] | None) -> str:
    return "-" if v is None else ", ".join(f"{x * 1e3:.3f}" for x in v)


def _num(v: float | None, scale: float = 1.0, fmt: str = ".3f") -> str:
    return "-" if v is None or not math.isfinite(v) else format(v * scale, fmt)


def table(records: list[TrialRecord], summary: dict[str, Any]) -> str:
    """A Table-I-like text table (mm, s) and the summary lines."""
    head = (f"{'No.':>3}  {'Material':<9} {'Size':>6}  {'Trapped':<7} {'to trap s':>9} "
            f"{'held s':>7} {'att':>3}  {'Particle position (mm)':<26} "
            f"{'Trap position (mm)':<26} {'Dev. mm':>7}")
    lines = [head, "-" * len(head)]
    for r in records:
        lines.append(
            f"{r.trial:>3}  {r.particle.split()[0]:<9} {r.diameter_m * 1e6:>4.0f}µm  "
            f"{'yes' if r.trapped else 'no':<7} {_num(r.time_to_trap_s, 1, '.2f'):>9} "
            f"{r.hold_time_s:>7.1f} {r.attempts:>3}  {_xyz(r.particle_position_m):<26} "
            f"{_xyz(r.trap_position_m):<26} {_num(r.deviation_m, 1e3):>7}"
        )
    s = summary
    lines += [
        "-" * len(head),
        f"success {s['trapped']}/{s['trials']} ({100 * s['success_rate']:.0f} %)   deviation "
        f"median {_num(s['deviation_median_m'], 1e3)} mm, p90 {_num(s['deviation_p90_m'], 1e3)} "
        f"mm   time to trap median {_num(s['time_to_trap_median_s'], 1, '.2f')} s",
        "latency, median / p90 (ms; t_dip and t_trans: over the trials, of the timing "
        "service's per-trial figures; frame_to_field: over every trap command's own trace): "
        + "   ".join(
            f"{name} {_num(s[name]['median_s'], 1e3, '.1f')} / {_num(s[name]['p90_s'], 1e3, '.1f')}"
            f" ({s[name]['source']})"
            for name in ("t_dip", "t_trans", "frame_to_field")
        ),
        f"real-time factor mean {_num(s['real_time_factor_mean'], 1, '.3f')} (min "
        f"{_num(s['real_time_factor_min'], 1, '.3f')})   frames dropped {s['frames_dropped']}"
        f"   trap commands per trial {_num(s['trap_commands_mean'], 1, '.1f')}",
        "frames dropped where: " + (", ".join(
            f"{k} {v}" for k, v in s.get("frames_dropped_by", {}).items()) or "none"),
        f"locator error (median over trials, mm): state at capture "
        f"{_num(s.get('state_error_median_m'), 1e3)}   prediction at its time "
        f"{_num(s.get('prediction_error_median_m'), 1e3)} (p90 "
        f"{_num(s.get('prediction_error_p90_m'), 1e3)}; held "
        f"{_num(s.get('prediction_error_held_median_m'), 1e3)})   horizon "
        f"{_num(s.get('prediction_horizon_median_s'), 1e3, '.1f')} ms",
        *stages.format_lines(s.get("stages", {})),
    ]
    mv = s.get("move", {})
    if mv.get("moves"):
        lines.append(f"{'No.':>3}  {'move to (mm)':<26} {'dist mm':>7} {'time s':>6} "
                     f"{'path RMS mm':>11} {'max mm':>6} {'final mm':>8}  kept")
        for r in records:
            if r.move_kept is None:
                continue
            lines.append(
                f"{r.trial:>3}  {_xyz(r.move_target_m):<26} {_num(r.move_distance_m, 1e3):>7} "
                f"{_num(r.move_time_s, 1, '.2f'):>6} {_num(r.path_error_rms_m, 1e3):>11} "
                f"{_num(r.path_error_max_m, 1e3):>6} {_num(r.move_final_deviation_m, 1e3):>8}"
                f"  {'yes' if r.move_kept else 'no: ' + r.move_outcome}")
        lines.append(
            f"moves kept {mv['kept']}/{mv['moves']}   path error RMS median "
            f"{_num(mv['path_error_rms_median_m'], 1e3)} mm, worst "
            f"{_num(mv['path_error_rms_max_m'], 1e3)} mm, max {_num(mv['path_error_max_m'], 1e3)}"
            f" mm   time median {_num(mv['move_time_median_s'], 1, '.2f')} s, max "
            f"{_num(mv['move_time_max_s'], 1, '.2f')} s   distance median "
            f"{_num(mv['move_distance_median_m'], 1e3, '.2f')} mm")
    return "\n".join(lines)


def progress(i: int, n: int, trapped: int, width: int = 30) -> None:
    """A one-line progress bar on stderr."""
    done = round(width * i / n) if n else width
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} trials, {trapped} trapped")
    sys.stderr.flush()
    if i == n:
        sys.stderr.write("\n")


# ---------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.trials", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", required=True, help="simulator scenario TOML file")
    p.add_argument("--trials", type=int, default=5, help="number of drops (default 5)")
    p.add_argument("--seed", type=int, default=1, help="trial i resets the simulator with S+i")
    p.add_argument("--hold-s", type=float, default=5.0,
                   help="seconds the particle must stay held to count as trapped (default 5)")
    p.add_argument("--timeout-s", type=float, default=25.0,
                   help="give up a trial this long after the drop (default 25)")
    p.add_argument("--strategy", choices=STRATEGIES, default=None,
                   help="controller strategy (default: the controller config's)")
    p.add_argument("--material", choices=("positive", "negative"), default=None,
                   help="override the contrast derived from the scenario's particle")
    p.add_argument("--controller-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="extra --set flag for the controller (repeatable)")
    p.add_argument("--scenario-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one key of the scenario (repeatable)")
    p.add_argument("--hologram-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="extra --set flag for the hologram service, e.g. "
                        "'rest_kinds=[\"vortex\", \"focus\"]' (the rest tables it prepares)")
    p.add_argument("--camera-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="extra --set flag for both camera services, e.g. roi.enabled=false")
    p.add_argument("--rig-set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one rig field for every process, e.g. can.fd=true")
    p.add_argument("--move-to", default=None, metavar="X,Y,Z",
                   help="after the hold, carry the particle to this point (mm, {C_T})")
    p.add_argument("--move-by", default=None, metavar="DX,DY,DZ",
                   help="after the hold, carry the particle this far from where it is held "
                        "(mm; instead of --move-to)")
    p.add_argument("--move-hold-s", type=float, default=2.0,
                   help="after arriving, held this long to count as kept (default 2)")
    p.add_argument("--move-timeout-s", type=float, default=30.0,
                   help="give up waiting for the arrival after this long (default 30)")
    p.add_argument("--json", required=True, help="write the records and summary here")
    p.add_argument("--trace-dir", type=Path, default=None, metavar="DIR",
                   help="write each drop's time series (truth, locator states, trap commands, "
                        "controller states) to DIR/trial-N-seed-S.json (tools/trialtrace.py)")
    p.add_argument("--verbose", action="store_true", help="print processes and transitions")
    return p


def _mm_triple(flag: str, text: str, names: str) -> np.ndarray:
    """Three comma-separated numbers in mm → (3,) m; ConfigError naming ``flag`` otherwise."""
    try:
        xyz = [float(v) * 1e-3 for v in text.split(",")]
    except ValueError:
        xyz = []
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise ConfigError(f"{flag} = {text!r}: expected {names} in mm")
    return np.array(xyz)


def validate(args: argparse.Namespace) -> Path:
    """Refuse bad arguments with the flag's name and value; returns the scenario path."""
    if args.trials < 1:
        raise ConfigError(f"--trials = {args.trials}: must be at least 1")
    if not (args.hold_s >= 0 and math.isfinite(args.hold_s)):
        raise ConfigError(f"--hold-s = {args.hold_s}: must be a finite number ≥ 0")
    if not (args.timeout_s > args.hold_s and math.isfinite(args.timeout_s)):
        raise ConfigError(f"--timeout-s = {args.timeout_s}: must exceed --hold-s")
    if args.seed < 0:
        raise ConfigError(f"--seed = {args.seed}: must be ≥ 0")
    rig = load_rig(overrides=args.rig_set)  # a bad --rig-set is refused before anything starts
    args.move_to_m = args.move_by_m = None
    if getattr(args, "move_by", None) is not None:
        if getattr(args, "move_to", None) is not None:
            raise ConfigError(f"--move-by = {args.move_by!r} with --move-to = "
                              f"{args.move_to!r}: give one of them")
        args.move_by_m = _mm_triple("--move-by", args.move_by, "DX,DY,DZ")
    if getattr(args, "move_to", None) is not None:
        xyz = _mm_triple("--move-to", args.move_to, "X,Y,Z")
        if not rig.in_workspace(tuple(xyz)):
            raise ConfigError(f"--move-to = {args.move_to!r}: outside the workspace "
                              f"{[v * 1e3 for v in rig.workspace.min_m]} .. "
                              f"{[v * 1e3 for v in rig.workspace.max_m]} mm")
        args.move_to_m = xyz
    if args.move_to_m is not None or args.move_by_m is not None:
        for flag in ("move_hold_s", "move_timeout_s"):
            v = getattr(args, flag)
            if not (v >= 0 and math.isfinite(v)):
                raise ConfigError(f"--{flag.replace('_', '-')} = {v}: must be finite, ≥ 0")
    trace_dir = getattr(args, "trace_dir", None)
    if trace_dir is not None:  # made now, so that a bad one is refused before any drop
        try:
            trace_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"--trace-dir = {str(trace_dir)!r}: cannot make the folder "
                              f"({e.strerror or e})") from e
    path = Path(args.scenario)
    if not path.is_absolute():
        path = (Path.cwd() / path).resolve()
    if not path.is_file():
        raise ConfigError(f"--scenario = {args.scenario!r}: no such file")
    return path


RIG_NAME = "trials"  # the rig id of the runner's system (its own key space)


def run(args: argparse.Namespace, scenario: Path,
        particle: tuple[str, str, float],
        watch: Callable[[LoopbackRig], Callable[[], None]] | None = None) -> dict[str, Any]:
    """Start the system, run every trial, return the JSON document. ``particle`` is
    :func:`material_of` of the scenario. ``watch(rig)``, when given, is called once the
    system is up and returns what to call when the last trial is over (``tools.bench loop``
    measures the processes' CPU that way)."""
    rig_name = RIG_NAME
    material, label, diameter = particle
    material = args.material or material
    strategy = args.strategy or ""
    records: list[TrialRecord] = []
    t0 = time.monotonic()
    with LoopbackRig(rig_name=rig_name, rig_set=args.rig_set) as rig:
        system = System(rig, scenario, args.controller_set, verbose=args.verbose,
                        scenario_sets=args.scenario_set, camera_sets=args.camera_set,
                        hologram_sets=getattr(args, "hologram_set", []))
        try:
            system.start()
            status = rig.status("controller")
            strategy = strategy or status.details["strategy"]
            done = watch(rig) if watch is not None else None
            progress(0, args.trials, 0)
            for i in range(args.trials):
                rec = run_trial(system, i + 1, args.seed + i, material, label, diameter,
                                strategy, args.hold_s, args.timeout_s,
                                getattr(args, "move_to_m", None),
                                getattr(args, "move_hold_s", 2.0),
                                getattr(args, "move_timeout_s", 30.0),
                                getattr(args, "trace_dir", None),
                                getattr(args, "move_by_m", None))
                records.append(rec)
                system._say(f"  trial {i + 1}: {rec.outcome}")
                progress(i + 1, args.trials, sum(r.trapped for r in records))
            if done is not None:
                done()
            estimate = system.obs.estimate
        except BaseException:
            print(f"trials: process logs in {rig.tmp}", file=sys.stderr)
            raise
        finally:
            system.stop()
    summary = summarise(records, estimate)
    summary["wall_time_s"] = time.monotonic() - t0
    return {
        "scenario": str(scenario),
        "particle": label,
        "material": material,
        "strategy": strategy,
        "hold_s": args.hold_s,
        "timeout_s": args.timeout_s,
        "seed": args.seed,
        "controller_set": args.controller_set,
        "scenario_set": args.scenario_set,
        "camera_set": args.camera_set,
        "move_to_m": None if getattr(args, "move_to_m", None) is None
        else args.move_to_m.tolist(),
        "move_by_m": None if getattr(args, "move_by_m", None) is None
        else args.move_by_m.tolist(),
        "trials": [asdict(r) for r in records],
        "summary": summary,
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scenario = validate(args)
        particle = material_of(scenario, RIG_NAME, args.scenario_set)
    except ConfigError as exc:
        print(f"trials: {exc}", file=sys.stderr)
        return 2
    doc = run(args, scenario, particle)
    records = [TrialRecord(**r) for r in doc["trials"]]
    print(f"{doc['particle']} ({doc['material']} contrast), strategy {doc['strategy']}, "
          f"scenario {Path(doc['scenario']).name}")
    print(table(records, doc["summary"]))
    Path(args.json).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
