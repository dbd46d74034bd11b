"""The trapping controller's state machine (the paper's Fig. 9), with no Zenoh inside.

It is fed catalogue messages and the wall clock (``now_ns``, ``time.time_ns()``; the same
clock the messages' stamps use) and answers with an :class:`Output`: the trap commands to
send and the state changes to publish. The service in ``__main__.py`` only moves messages.

States and transitions::

    idle ──arm(material)──► armed ──first stereo state──► acquiring
    acquiring ──acquire_frames consecutive stereo states (consecutive triggers)──► placing
    placing ──particle inside the zone of the applied trap──► confirming
    confirming ──in the zone and slower than rest_speed for confirm_s──► holding
    placing / confirming / holding ──lost (no state for lost_after_s while placing or
        hold_lost_after_s while confirming/holding, left the zone, placing timed out, not at
        rest within confirm_timeout_s of confirming, the strategy's path misses)──► lost ──►
        acquiring (retry)
        or, after max_attempts placements, ──► failed (array off, reason kept)
    any armed state but confirming/holding/moving ──a dependency's liveliness token gone──►
        fault (array off) ──all back──► armed
    confirming / holding / moving ──a dependency gone, or no particle state for
        hold_lost_after_s──► the same state, degraded (the trap is kept: a held particle is
        never dropped for a failure elsewhere; a move stops and holds); unseen for
        blind_hold_max_s ──► lost (array off). ``degraded`` in ControllerState and the status
        says what is missing and since when (also a camera absent from the locator's states)
    (start) ──the gateway reports a held trap committed on the boards (``resume``)──►
        confirming in that trap (no new trap) ──► holding; not confirmed within
        resume_timeout_s ──► lost (array off)
    any state but idle ──disarm──► idle (array off)
    any state ──off──► idle (array off now; the heartbeat is withheld until the gateway
        reports the array off, so the watchdog switches it off if the command cannot get there)
    idle / manual / failed ──trap(kind, position)──► manual (the operator's own trap, the
        paper's manual mode; the strategy does not run) ──disarm / off──► idle
    holding / moving ──move(position_m, waypoints_m)──► moving (the trap carries the
        particle along the path, closed loop on the locator's state, services/controller/
        carry.py) ──arrived (within move_arrive_m of the target, at rest), or move_timeout_s,
        or the re-plans used up──► holding; moving ──left the zone / unseen──► lost as holding

While confirming/holding an octahedral trap, the hold servo (``servo_target``) re-centres
the trap on the particle when it drifts; a zone exit counts only beyond ``leave_factor`` ×
the zone radius (hysteresis); a held particle that is merely unseen keeps its trap.

With ``rest_learning`` (and rest compensation off) the controller needs only the contrast: while
holding it learns where the particle rests against the target (``target_m``, published in
ControllerState) and moves the trap centre to target − offset (``_learn``: a bounded sampled
integrator, config.py says what bounds it). A catch starts from the planned trap's rest-height
prior (common.acoustics.plan), and the zone is then a capsule on the trap's vertical around the
point each trap was placed for (``learning.zone_offset``): an unknown particle may rest anywhere
in that window; the target is kept the window's height below the workspace's top so that both
cameras see it wherever it rests.

The operator's material picks the trap: positive contrast (PS) → "octahedron", negative
(PDMS) → "focus" (paper, Section III). Every trap position is clamped into
``rig.workspace`` and the clamp is reported. Commands that make no sense in the current
state are refused with a reason (``Output.refused``) and change nothing.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from common import messages as m
from common.acoustics.beam import trap_axis, turn_offset, weight_share
from common.acoustics.geometry import ArrayGeometry
from common.rig import RigConfig
from services.controller.carry import (
    Carrier,
    CarryConfig,
    Governor,
    Path,
    SpeedLimit,
    speed_limit_m_s,
)
from services.controller.config import (
    BEAM_KINDS,
    STRATEGIES,
    TRAP_OF_MATERIAL,
    ControllerConfig,
)
from services.controller.learning import Follow, learn_step, relaxation_rest
from services.controller.strategy import (
    Latency,
    Strategy,
    clamp_to_workspace,
    make_strategy,
    servo_target,
)

STAGE = "controller"  # the stamp the timing service measures t_trans from

IDLE, ARMED, ACQUIRING, PLACING = "idle", "armed", "acquiring", "placing"
CONFIRMING, HOLDING, LOST, FAILED, FAULT = "confirming", "holding", "lost", "failed", "fault"
MANUAL = "manual"  # a trap the operator placed by hand (``trap`` command)
MOVING = "moving"  # carrying a held particle (``move`` command)
STATES = (IDLE, ARMED, ACQUIRING, PLACING, CONFIRMING, HOLDING, MOVING, LOST, FAILED, FAULT,
          MANUAL)
TRAPPING = (PLACING, CONFIRMING, HOLDING, MOVING)  # a trap is (being) placed for the particle
HELD = (CONFIRMING, HOLDING, MOVING)  # the particle is in the trap's zone
ARMED_STATES = (ARMED, ACQUIRING, PLACING, CONFIRMING, HOLDING, MOVING)
OFF_PATH = ("hologram", "gateway")  # services an "off" command must pass to reach the array
_CREEP_MAX_STATES = 90  # learn_extrapolate's fit looks at most this far back (6 s at 15 fps)


@dataclass
class Output:
    """What one input produced: trap commands to send, state changes to publish, the reason
    an operator command was refused (empty when accepted) and notes worth logging."""

    traps: list[m.TrapCommand] = field(default_factory=list)
    states: list[m.ControllerState] = field(default_factory=list)
    refused: str = ""
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class PlacedTrap:
    """A trap the controller commanded: id, kind, position (m, {C_T}), and the learned rest
    offset it was placed under (m; the particle should rest at position + offset)."""

    trap_id: int
    kind: str
    position_m: np.ndarray
    rest_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def rest_point_m(self) -> np.ndarray:
        """Where the particle should rest in this trap (m): the zone's centre."""
        return self.position_m + self.rest_offset_m


def _mm(x: np.ndarray | float) -> str:
    if isinstance(x, np.ndarray):
        return "[" + ", ".join(f"{v * 1e3:.3f}" for v in x) + "] mm"
    return f"{x * 1e3:.3f} mm"


def override_config(cfg: ControllerConfig, params: dict[str, float]) -> ControllerConfig:
    """``cfg`` with numeric fields replaced from an arm command's ``params``; ValueError
    naming the field and value for unknown fields, wrong types or values outside RULES."""
    known = {f.name: f for f in fields(cfg)}
    changes: dict[str, Any] = {}
    for name, value in params.items():
        if name not in known:
            raise ValueError(f"param '{name}' = {value!r}: not a controller option")
        default = getattr(cfg, name)
        if isinstance(default, bool) or not isinstance(default, int | float):
            raise ValueError(f"param '{name}' = {value!r}: not a numeric option")
        if isinstance(default, int):
            if float(value) != int(value):
                raise ValueError(f"param '{name}' = {value!r}: expected an integer")
            value = int(value)
        lo, hi = ControllerConfig.RULES.get(name, (-np.inf, np.inf))
        if not lo <= value <= hi:
            raise ValueError(f"param '{name}' = {value!r}: must lie in [{lo}, {hi}]")
        changes[name] = value
    return replace(cfg, **changes)


class TrappingMachine:
    """The controller's logic (module docstring). Not thread-safe: the service locks."""

    def __init__(
        self, rig: RigConfig, cfg: ControllerConfig, first_trap_id: int = 1
    ) -> None:
        self.rig, self.base_cfg, self.cfg = rig, cfg, cfg
        self.state, self.previous, self.reason = IDLE, IDLE, "started"
        self.material, self.kind = "", ""
        # the contrast whose planned trap (kind, drive, rest prior) is in use: the operator's,
        # or, learning an unknown particle, the other one after the first did not hold it
        self.plan_as = ""
        # learning: the planned drive (level, pressure_pa) × this; a particle lifted far above
        # its beam trap's centre gets a weaker drive (machine._learn)
        self.drive_scale = 1.0
        self.drive_by_kind: dict[str, float] = {}  # learned drive scale per trap kind (this arm)
        self.held_in_attempt = False  # this attempt's trap reached holding
        self.drive_changes = 0
        self.unrest_since_ns: int | None = None  # in the trap and moving since (learning)
        self.calm_since_ns: int | None = None  # ... and slow in every state since
        self.strategy: Strategy = make_strategy(cfg.strategy, rig, cfg)
        self.attempts = 0
        self.next_trap_id = first_trap_id
        self.placement_first_id = first_trap_id  # traps of the current placement: id ≥ this
        self.commanded: OrderedDict[int, PlacedTrap] = OrderedDict()
        self.current: PlacedTrap | None = None  # last trap commanded in this placement
        self.applied: PlacedTrap | None = None  # last trap the gateway reported applied
        self.streak = 0
        self.last_trigger: int | None = None
        self.last_seen_ns: int | None = None
        self.placing_since_ns = 0
        self.zone_since_ns: int | None = None
        self.latest_prediction: m.Prediction | None = None
        self.used_trigger = -1  # trigger of the last prediction a strategy decided on
        self.estimate: m.TimingEstimate | None = None
        self.deps: dict[str, bool] = {name: False for name in cfg.dependency_list()}
        self.last_refusal = ""
        self.last_note = ""
        self.clamps = 0
        self.servo_moves = 0
        self.last_servo_ns = 0
        self.t_changed_ns = 0
        # trap id of an operator's off not yet reported applied by the gateway (0: none)
        self.off_pending = 0
        self.last_state: m.ParticleState | None = None  # last stereo state while trapping
        self.carrier: Carrier | None = None  # the move in progress (state moving)
        self.carry_seen: m.ParticleState | None = None  # the last state the governor read
        # (commit ns, trap) of the last applied traps: the one on the array at a frame's capture
        self.applied_log: deque[tuple[int, PlacedTrap]] = deque(maxlen=16)
        self.move_limit: SpeedLimit | None = None
        self.last_move: dict[str, Any] = {}  # how the last move ended (status)
        # where the particle should rest (m) and the learned rest offset: the trap centre is
        # target − rest_offset (rest_learning; zero otherwise)
        self.target_m: np.ndarray | None = None
        self.rest_offset = np.zeros(3)
        # the beam's axis at the centre where rest_offset holds (common.acoustics.beam): a beam
        # trap placed elsewhere gets the offset turned with the beam (rest_follows_beam). None:
        # the offset is not yet tied to a beam (a catch's prior, zero): the first trap takes it
        # as it is
        self.offset_axis: np.ndarray | None = None
        self.offset_kappa = 0.0  # κ = W / K (m): how far the weight's tilted share pushes it out
        self.geom = ArrayGeometry.from_rig(rig)
        self.learn_ready_ns = 0  # the applied trap has settled from then on
        self.learn_buf: list[np.ndarray] = []
        # every stereo state (capture time s, position m) since the applied trap settled: the
        # creep toward the rest point that learning.relaxation_rest extrapolates
        self.creep: list[tuple[float, np.ndarray]] = []
        self.learn_extrapolated = 0  # updates whose rest point came from the creep's fit
        self.learn_follow: Follow | None = None  # the last correction the particle must follow
        self.learn_updates = 0
        self.learn_clamps = 0
        # what is missing while the machine goes on: name → (since, wall ns; why)
        self.degraded: dict[str, tuple[int, str]] = {}
        self.view_seen_ns: dict[str, int] = {}  # when each camera was last in a state
        self.resume_deadline_ns = 0  # resuming a restarted controller's held trap until then
        self.resumed: dict[str, Any] = {}  # what the last resume found (status)

    # -- views --------------------------------------------------------------------------
    def snapshot(self, now_ns: int) -> m.ControllerState:
        """The current state as a ControllerState (reason of the last transition)."""
        return m.ControllerState(
            state=self.state, previous=self.previous, reason=self.reason,
            material=self.material, strategy=self.strategy.name,
            trap_id=self.current.trap_id if self.current else 0, attempts=self.attempts,
            t_ns=now_ns,
            target_m=None if self.current is None or self.target_m is None
            else self.target_m.copy(),
            degraded=self.degraded_text(),
        )

    def degraded_text(self) -> str:
        """One line on what is missing and since when (UTC), empty when nothing is."""
        parts = []
        for name, (since, why) in sorted(self.degraded.items()):
            t = time.strftime("%H:%M:%S", time.gmtime(since / 1e9))
            parts.append(f"{name} {why} since {t}.{(since // 10**8) % 10} UTC")
        return "; ".join(parts)

    @property
    def heartbeat_enabled(self) -> bool:
        """False in fault when the off command cannot reach the array: the gateway's
        watchdog then switches it off (``fault_stops_heartbeat``)."""
        if self.off_pending:
            return False  # until the operator's off is applied: the watchdog backs it up
        return not (
            self.state == FAULT and self.cfg.fault_stops_heartbeat and not self._off_path_up()
        )

    def details(self) -> dict[str, Any]:
        """Runtime details for the status queryable."""
        def trap(t: PlacedTrap | None) -> Any:
            if t is None:
                return None
            return {"trap_id": t.trap_id, "kind": t.kind, "position_m": t.position_m.tolist()}

        return {
            "state": self.state, "previous": self.previous, "reason": self.reason,
            "material": self.material, "trap_kind": self.kind, "planned_as": self.plan_as,
            "strategy": self.strategy.name,
            "attempts": self.attempts, "max_attempts": self.cfg.max_attempts,
            "streak": self.streak, "trap": trap(self.current), "applied": trap(self.applied),
            "dependencies": dict(self.deps), "heartbeat": self.heartbeat_enabled,
            "last_refusal": self.last_refusal, "last_note": self.last_note,
            "clamped_targets": self.clamps, "servo_moves": self.servo_moves,
            "off_pending": self.off_pending, "move": self._move_details(),
            "last_move": dict(self.last_move),
            "target_m": None if self.target_m is None else self.target_m.tolist(),
            "rest_offset_m": self.rest_offset.tolist(), "rest_learning": self.cfg.rest_learning,
            "learn_updates": self.learn_updates, "learn_clamps": self.learn_clamps,
            "learn_extrapolated": self.learn_extrapolated,
            "drive_scale": self.drive_scale, "drive_changes": self.drive_changes,
            "degraded": {name: {"since_ns": since, "why": why}
                         for name, (since, why) in sorted(self.degraded.items())},
            "resumed": dict(self.resumed),
        }

    def _move_details(self) -> dict[str, Any] | None:
        c = self.carrier
        if c is None:
            return None
        lim = self.move_limit
        return {
            "target_m": c.target_m.tolist(), "path_m": c.path.points.tolist(),
            "speed_m_s": c.speed_m_s, "limited_by": lim.by if lim else "",
            "progress_m": c.s_cmd_m, "length_m": c.path.length_m, "replans": c.replans,
            "max_off_path_m": c.max_off_path_m, **self._governor_details(c),
        }

    # -- helpers ------------------------------------------------------------------------
    def _go(self, state: str, reason: str, now_ns: int, out: Output) -> None:
        if state != MOVING and self.carrier is not None:
            self._end_move(reason, now_ns, kept=state in (HOLDING,))
        self.previous, self.state, self.reason = self.state, state, reason
        self.t_changed_ns = now_ns
        out.states.append(self.snapshot(now_ns))

    def _missing(self) -> list[str]:
        return [name for name, up in self.deps.items() if not up]

    def _off_path_up(self) -> bool:
        return all(self.deps.get(name, True) for name in OFF_PATH)

    def _degrade(self, name: str, why: str, since_ns: int, now_ns: int, out: Output) -> None:
        """Note that ``name`` is missing (the state goes on); published once per change."""
        if name in self.degraded:
            return
        self.degraded[name] = (since_ns, why)
        out.notes.append(f"degraded in {self.state}: {name} {why}")
        out.states.append(replace(self.snapshot(now_ns), previous=self.state,
                                  reason=f"degraded: {name} {why}; {self.state} goes on"))

    def _recover(self, name: str, now_ns: int, out: Output) -> None:
        if self.degraded.pop(name, None) is None:
            return
        out.notes.append(f"{name} back in {self.state}")
        out.states.append(replace(self.snapshot(now_ns), previous=self.state,
                                  reason=f"{name} back; {self.state} goes on"))

    def _views(self, st: m.ParticleState, now_ns: int, out: Output) -> None:
        """Which cameras the locator's states use: a camera missing for view_missing_s is
        reported (degraded), its return too."""
        for cam in st.cameras:
            self.view_seen_ns[cam] = now_ns
            self._recover(f"camera {cam}", now_ns, out)
        for cam in ("H", "V"):
            seen = self.view_seen_ns.setdefault(cam, now_ns)
            if cam not in st.cameras and (now_ns - seen) * 1e-9 > self.cfg.view_missing_s:
                other = "H" if cam == "V" else "V"
                self._degrade(f"camera {cam}", f"not in the locator's states (single view "
                              f"from {other})", seen, now_ns, out)

    def _place_rest(self, kind: str, rest_m: np.ndarray, trace: m.Trace | None,
                    out: Output) -> PlacedTrap:
        """A trap whose particle should rest at ``rest_m``: the centre at rest_m − the
        learned rest offset, clamped into the workspace. When the centre had to be clamped the
        point cannot be held from inside the workspace: the target becomes where the particle
        rests under the clamped centre (centre + offset), so the integrator does not wind up
        against the workspace's edge."""
        rest = np.asarray(rest_m, dtype=float).copy()
        # learning: the point stays the rest window's height inside the workspace (the
        # cameras' common view), so that wherever in the window the particle rests both
        # cameras see it (above camera H's view it could never be confirmed)
        below, above = self.cfg.rest_window_m(kind)
        lo, hi = self.rig.workspace.min_m[2] + below, self.rig.workspace.max_m[2] - above
        if lo <= hi and not lo <= rest[2] <= hi:
            rest[2] = min(max(rest[2], lo), hi)
            self.last_note = (f"rest point kept {_mm(above if rest[2] == hi else below)} "
                              f"inside the workspace (the rest window): {_mm(rest)}")
        if kind in BEAM_KINDS:
            self._turn_offset(kind, rest)
        centre, clamped = clamp_to_workspace(self.rig, rest - self.rest_offset)
        if clamped:
            self.clamps += 1
            rest = centre + self.rest_offset
            self.last_note = (f"trap centre clamped into the workspace: the particle rests at "
                              f"{_mm(rest)} instead of {_mm(np.asarray(rest_m, float))}")
        self.target_m = rest
        return self._command(kind, centre, trace, out)

    def _turn_offset(self, kind: str, rest_m: np.ndarray) -> None:
        """The rest offset for a beam trap of ``kind`` whose particle should rest at ``rest_m``:
        turned from the trap's axis where it was learned onto the axis at the new centre (a
        focus's beam axis, a vortex's vertical core; common.acoustics.beam.trap_axis; ≈ rest −
        offset; the angle changes by ~1e-4 rad per 0.1 mm of offset, so one pass). Under a
        tilted beam the particle rests along it: carried 10 mm from an off-axis focus to the
        axis with the offset kept, PDMS 700 µm came to rest 0.3 mm past the target
        (common.acoustics.beam). A catch's prior is not turned: it is a height made on the
        axis for the planned particle, not this one's, and the first learning update measures
        its error sideways too (turned, 32 off-axis PDMS 500 µm drops rested 0.02-0.03 mm
        lower at 3 s: the learner's corrections came during the creep, docs/results.md)."""
        if not self.cfg.rest_follows_beam:
            return
        guess = np.asarray(rest_m, float) - self.rest_offset
        if not guess[2] > 0:
            return
        axis = trap_axis(self.geom, kind, guess)
        if self.offset_axis is not None:
            self.rest_offset = turn_offset(self.rest_offset, self.offset_axis, axis,
                                           self.offset_kappa)
        self.offset_axis = axis

    def _read_weight_share(self, offset_m: np.ndarray) -> None:
        """κ from ``offset_m``, where the particle was just seen resting from the applied beam
        trap's centre (the part of it along the weight's share across a tilted beam,
        common.acoustics.beam.weight_share); kept as it was where the beam is too close to
        vertical to tell."""
        k = None if self.offset_axis is None else weight_share(offset_m, self.offset_axis)
        if k is not None:
            self.offset_kappa = min(k, self.cfg.learn_max_offset_m)

    def _command(self, kind: str, position_m: np.ndarray, trace: m.Trace | None,
                 out: Output) -> PlacedTrap:
        trap = PlacedTrap(self.next_trap_id, kind, np.asarray(position_m, dtype=float),
                          self.rest_offset.copy())
        self.next_trap_id += 1
        rest = self.cfg.rest_material(self.plan_as) if kind != "off" and self.plan_as else None
        # the planned trap's drive (a focus's pressure_pa for negative contrast under the
        # partial-wave model) goes with every trap of the armed kind
        params: dict[str, Any] = (
            self.cfg.trap_params(self.plan_as, self.rig.array.force_model)
            if self.plan_as and kind == self.kind else {})
        for name in ("level", "pressure_pa"):  # the field ∝ the drive: force × scale²
            if name in params and self.drive_scale != 1.0:
                params[name] = float(params[name]) * self.drive_scale
        if rest is not None:
            params["rest_material"] = rest
        out.traps.append(m.TrapCommand(
            trap_id=trap.trap_id, kind=kind, position_m=trap.position_m.copy(),
            params=params, trace=trace,
        ))
        self.commanded[trap.trap_id] = trap
        while len(self.commanded) > 64:
            self.commanded.popitem(last=False)
        if not self.cfg.require_applied and kind != "off":
            self.applied = trap
        return trap

    def _off(self, out: Output) -> None:
        centre = (np.asarray(self.rig.workspace.min_m) + np.asarray(self.rig.workspace.max_m)) / 2
        pos = self.current.position_m if self.current is not None else centre
        self._command("off", pos, None, out)
        self.current = None
        self.target_m = None
        if not self.cfg.require_applied:
            self.applied = None

    def _restart_acquisition(self) -> None:
        self.streak, self.last_trigger, self.zone_since_ns = 0, None, None
        self.last_state = None

    def _alternate_trap(self) -> str:
        """Learning an unknown particle (``rest_learning`` and ``learn_alternate_traps``):
        the planned beam trap of the other contrast for the next attempt, when both contrasts
        plan beam traps (the partial-wave model). At ka ≈ 2-3 the contrast's sign does not
        decide which beam holds a sphere: an elastic bead of ρ 1100 kg/m³, c_L 2400, c_T 1150
        m/s, 450 µm (positive contrast) finds no stable point in the vortex at any level from
        0.09 to 0.24 and is held by the 40-53 kPa focus (``tools.holdmap``, docs/results.md).
        A trap that held the particle in this attempt (it reached holding and was lost later)
        is kept: the other one has not been shown to do better (the 450-µm bead above, held
        by the focus for 2 s and lost, was next dropped by the vortex within 0.4 s).
        Returns the note for the retry's reason ("" when nothing changed)."""
        if not (self.cfg.rest_learning and self.cfg.learn_alternate_traps and self.plan_as):
            return ""
        if self.held_in_attempt:
            return f"; again with the {self.kind} (it held the particle)"
        model = self.rig.array.force_model
        other = "negative" if self.plan_as == "positive" else "positive"
        kinds = (self.cfg.trap_kind(self.plan_as, model), self.cfg.trap_kind(other, model))
        if kinds[0] == kinds[1] or not all(k in BEAM_KINDS for k in kinds):
            return ""
        self.plan_as, self.kind = other, kinds[1]
        return (f"; next with the {kinds[1]} ({other} contrast's trap: the {kinds[0]} did "
                "not hold it)")

    def _enter_placing(self, now_ns: int, out: Output) -> None:
        self.attempts += 1
        self.strategy.reset()
        self.placement_first_id = self.next_trap_id
        self.current = None
        self.placing_since_ns = now_ns
        self.zone_since_ns = None
        # a new catch: the particle is expected at the planned trap's rest height above the
        # centre (0 without learning), which learning then corrects
        self.rest_offset = np.array([0.0, 0.0, self.cfg.rest_prior_m(
            self.plan_as, self.rig.array.force_model)]) if self.plan_as else np.zeros(3)
        self.offset_axis, self.offset_kappa = None, 0.0
        self.learn_buf = []
        self.creep = []
        self.learn_follow = None
        # the drive this particle was last weakened to in this trap kind (a retry keeps it:
        # the same particle, the same balance of push and restoring force)
        self.drive_scale = self.drive_by_kind.get(self.kind, 1.0)
        self.held_in_attempt = False
        self._go(PLACING, f"{self.streak} consecutive stereo detections: placing "
                          f"({self.strategy.name}, attempt {self.attempts}/"
                          f"{self.cfg.max_attempts})", now_ns, out)
        pred = self.latest_prediction
        if pred is not None and pred.trace.trigger_id >= (self.last_trigger or 0):
            self._decide(pred, now_ns, out)

    def _lose(self, why: str, now_ns: int, out: Output, keep_trap: bool = False) -> None:
        """Lost: retry (array off unless ``keep_trap``) or, out of attempts, fail (off)."""
        was_in_trap = self.state in (CONFIRMING, *HELD)
        self._go(LOST, why, now_ns, out)
        if self.attempts >= self.cfg.max_attempts:
            self._off(out)
            self._restart_acquisition()
            self._go(FAILED, f"gave up after {self.attempts} attempts; last: {why}", now_ns, out)
            return
        if self.cfg.off_on_retry and not keep_trap:
            self._off(out)
        self._restart_acquisition()
        self.resume_deadline_ns = 0
        switched = self._alternate_trap() if was_in_trap else ""
        self._go(ACQUIRING, f"retry after: {why}{switched}", now_ns, out)
        missing = self._missing()
        if missing:  # nothing held any more: a missing dependency is a fault again
            self.degraded.clear()
            self._fault(f"{', '.join(missing)} gone (nothing held any more)", now_ns, out)

    def _zone_trap(self) -> PlacedTrap | None:
        """The applied trap of the current placement, if any."""
        t = self.applied
        if t is None or t.trap_id < self.placement_first_id or t.kind == "off":
            return None
        return t

    def _may_step(self, now_ns: int) -> bool:
        """A carry may command its next step: the last trap commanded is applied, or (with
        ``move_pipeline``) on the wire and due to commit within ``move_pipeline_lead_s``, so
        the next hologram waits in the gateway's free slot and follows it at once; the trap's
        jump is still one step (Carrier.sending). Never two waiting there: the gateway's
        latest-wins slot drops none."""
        if self._settled():
            return True
        c = self.carrier
        if not (self.cfg.move_pipeline and c is not None and self.current is not None
                and c.base_id == self.current.trap_id):  # the last commanded is on the wire
            return False
        return now_ns >= c.wire_end_ns - round(self.cfg.move_pipeline_lead_s * 1e9)

    def _settled(self) -> bool:
        """The last trap commanded in this placement is the one applied (or none yet)."""
        return self.current is None or (
            self.applied is not None and self.applied.trap_id == self.current.trap_id
        )

    def _fault(self, why: str, now_ns: int, out: Output) -> None:
        if self._off_path_up():
            self._off(out)
        else:
            self.current = None
        self._restart_acquisition()
        self._go(FAULT, why, now_ns, out)

    def _decide(self, pred: m.Prediction, now_ns: int, out: Output) -> None:
        self.used_trigger = pred.trace.trigger_id
        latency = Latency.of(self.estimate, self.rig)
        decision = self.strategy.decide(pred, latency, now_ns, self.cfg.zone_radius_m(self.kind))
        if decision.note:
            self.last_note = decision.note
        if decision.action == "miss":
            self._lose(f"strategy {self.strategy.name}: {decision.note}", now_ns, out)
            return
        if decision.action != "place":
            return
        if decision.clamped:
            self.clamps += 1
            out.notes.append(f"trap target clamped: {decision.note}")
        pos, _ = clamp_to_workspace(self.rig, decision.position_m)  # never outside, whatever
        self.current = self._place_rest(self.kind, pos, pred.trace.stamped(STAGE), out)

    # -- inputs -------------------------------------------------------------------------
    def command(self, cmd: m.ControllerCommand, now_ns: int) -> Output:
        """An operator command (arm, disarm, reset, off, trap, move)."""
        out = Output()
        s = self.state
        if cmd.action in ("off", "trap", "move"):
            return self._operator(cmd, now_ns, out)
        if cmd.action == "arm":
            if s == MANUAL:
                return self._refuse("arm refused in state manual: a manual trap is on "
                                    "(off or disarm first)", out)
            if s not in (IDLE, FAILED):
                return self._refuse(f"arm refused in state {s}: already armed (disarm first)", out)
            if cmd.material not in TRAP_OF_MATERIAL:
                return self._refuse("arm refused: field 'material' = "
                                    f"{cmd.material!r}: choose 'positive' (PS) or "
                                    "'negative' (PDMS)", out)
            name = cmd.strategy or self.base_cfg.strategy
            if name not in STRATEGIES:
                return self._refuse(f"arm refused: field 'strategy' = {name!r}: must be one "
                                    f"of {', '.join(STRATEGIES)}", out)
            try:
                cfg = override_config(self.base_cfg, dict(cmd.params))
            except ValueError as exc:
                return self._refuse(f"arm refused: {exc}", out)
            self.cfg = replace(cfg, strategy=name)
            self.strategy = make_strategy(name, self.rig, self.cfg)
            self.material = self.plan_as = cmd.material
            self.kind = self.cfg.trap_kind(cmd.material, self.rig.array.force_model)
            self._new_particle()
            self._restart_acquisition()
            self._go(ARMED, f"armed by operator: {self.material} contrast → {self.kind} trap, "
                            f"strategy {name}", now_ns, out)
            missing = self._missing()
            if missing:
                self._fault(f"waiting for {', '.join(missing)} (no liveliness token)",
                            now_ns, out)
            return out
        if cmd.action == "disarm":
            if s == IDLE:
                return self._refuse("disarm refused: already idle (the array is off)", out)
            self._off(out)
            self._restart_acquisition()
            self._go(IDLE, "disarmed by operator: array off", now_ns, out)
            return out
        # reset
        if s == FAILED:
            self.attempts = 0
            self._restart_acquisition()
            self._go(ARMED, "reset by operator after failure", now_ns, out)
            return out
        if s == FAULT:
            return self._refuse(f"reset refused: still waiting for {', '.join(self._missing())}",
                                out)
        return self._refuse(f"reset refused in state {s}: reset clears failed or fault only; "
                            "use disarm", out)

    def _operator(self, cmd: m.ControllerCommand, now_ns: int, out: Output) -> Output:
        """The operator's off, manual trap and move commands."""
        s = self.state
        if cmd.action == "off":
            self._off(out)
            self.off_pending = self.next_trap_id - 1
            self._restart_acquisition()
            self._go(IDLE, f"array off by operator (was {s})", now_ns, out)
            return out
        pos = cmd.position_m
        if cmd.action == "move":
            return self._move(cmd, now_ns, out)
        # trap: the operator's own trap (manual mode)
        if s not in (IDLE, MANUAL, FAILED):
            return self._refuse(f"trap refused in state {s}: the controller is trapping "
                                "automatically (disarm first)", out)
        if cmd.kind in ("", "off"):
            return self._refuse(f"trap refused: field 'kind' = {cmd.kind!r}: name a trap kind "
                                "(use off to switch the array off)", out)
        if pos is None:
            return self._refuse("trap refused: field 'position_m' is missing", out)
        if not self.rig.in_workspace(tuple(float(v) for v in pos)):
            ws = self.rig.workspace
            return self._refuse(
                f"trap refused: field 'position_m' = {_mm(pos)}: outside the workspace "
                f"{_mm(np.asarray(ws.min_m))} .. {_mm(np.asarray(ws.max_m))}", out)
        self.material = self.plan_as = cmd.material
        self.off_pending = 0
        self._restart_acquisition()
        self.rest_offset, self.offset_axis = np.zeros(3), None
        self.current = self._place_rest(cmd.kind, pos, None, out)
        self._go(MANUAL, f"manual {cmd.kind} trap {self.current.trap_id} at {_mm(pos)} by "
                         "operator", now_ns, out)
        return out

    # -- carrying a held particle ------------------------------------------------------------
    def _outside(self, p: np.ndarray) -> bool:
        return not self.rig.in_workspace(tuple(float(v) for v in p))

    def _move(self, cmd: m.ControllerCommand, now_ns: int, out: Output) -> Output:
        """Start (or re-target) carrying the held particle along waypoints to position_m."""
        s = self.state
        if s not in (HOLDING, MOVING):
            return self._refuse(f"move refused in state {s}: no particle is held", out)
        ws = self.rig.workspace
        where = f"the workspace {_mm(np.asarray(ws.min_m))} .. {_mm(np.asarray(ws.max_m))}"
        if cmd.position_m is None:
            return self._refuse("move refused: field 'position_m' is missing (the target)", out)
        if self._outside(cmd.position_m):
            return self._refuse(f"move refused: field 'position_m' = {_mm(cmd.position_m)}: "
                                f"outside {where}", out)
        waypoints = (np.zeros((0, 3)) if cmd.waypoints_m is None
                     else np.asarray(cmd.waypoints_m, float).reshape(-1, 3))
        for i, w in enumerate(waypoints):
            if self._outside(w):
                return self._refuse(f"move refused: field 'waypoints_m[{i}]' = {_mm(w)}: "
                                    f"outside {where}", out)
        cap = self.cfg.move_max_speed_m_s
        for name, value in cmd.params.items():
            if name != "speed_m_s":
                return self._refuse(f"move refused: param '{name}' = {value!r}: a move takes "
                                    "only speed_m_s", out)
            if not 0 < value <= 1.0:
                return self._refuse(f"move refused: param 'speed_m_s' = {value!r}: must lie "
                                    "in (0, 1] m/s", out)
            cap = min(cap, float(value))
        st, trap = self.last_state, self._zone_trap()
        if st is None or trap is None:
            return self._refuse("move refused: no stereo particle state in the applied trap "
                                "yet", out)
        start = np.asarray(st.position_m, float)
        path = Path(np.vstack([start, waypoints, np.asarray(cmd.position_m, float)]))
        latency = Latency.of(self.estimate, self.rig)
        governed = self.cfg.move_governor and trap.kind in BEAM_KINDS
        step, lag = self.cfg.move_max_step_m, self.cfg.move_allowed_lag_m
        gcfg = None
        if governed:
            gcfg = self.cfg.governor_config(self.geom, trap.kind,
                                            np.asarray(cmd.position_m, float))
            # held to the allowed lag along the path: the design speed starts from it, and no
            # step is longer (a step is a jump of the trap against the particle: in the twin
            # PDMS 700 µm carried sideways in 0.3 mm steps was lost, in 0.225 mm kept)
            allowed = [gcfg.allowed_along(path.direction_at(s)) for s in path.cum[:-1]]
            lag = allowed[0]
            step = min(step, *allowed)
        lim = speed_limit_m_s(
            self.cfg.move_stiffness_n_m(trap.kind, self.rig.array.force_model), lag,
            self.cfg.move_design_diameter_m, self.rig.medium.density_kg_m3,
            self.rig.medium.viscosity_pa_s, step, latency.t_trans_p90_s, cap)
        if self.carrier is not None:
            self._end_move("re-targeted by operator", now_ns, kept=True)
        # The particle rests ε from where this trap was meant to rest it (the hologram's rest
        # table is made on the axis for one size: PDMS 700 µm rests ~0.7 mm below where the
        # 500-µm table puts it): every carry step would add ε to the path's start, and a
        # re-plan from the particle would repeat it. So ε joins the rest offset: each step's
        # trap is aimed ε short, and the particle rests on the path. (Re-targeted while moving
        # the particle trails its trap by the drag lag, which is not a rest error.)
        eps = start - trap.rest_point_m if s == HOLDING else np.zeros(3)
        self.rest_offset = self.rest_offset + eps
        if s == HOLDING and trap.kind in BEAM_KINDS:
            self._read_weight_share(self.rest_offset)  # start − the trap's centre
        governor = None
        if gcfg is not None:  # its ceiling is the carrier's (one step per transfer, the cap)
            governor = Governor(gcfg, max_speed_m_s=math.inf, reference_m=np.zeros(3))
        self.carrier = Carrier(path, lim.speed_m_s, CarryConfig(
            max_step_m=step, min_step_m=self.cfg.move_min_step_m,
            replan_lag_m=self.cfg.move_replan_lag_m, allowed_lag_m=self.cfg.move_allowed_lag_m,
            replan_slowdown=self.cfg.move_replan_slowdown,
            max_replans=self.cfg.move_max_replans, arrive_m=self.cfg.move_arrive_m,
            max_speed_m_s=cap),
            started_ns=now_ns, t_cmd_ns=now_ns, governor=governor, step_limit_m_s=lim.step_m_s)
        self.move_limit = lim
        self._go(MOVING, f"moving {_mm(path.length_m)} to {_mm(path.points[-1])} via "
                         f"{len(waypoints)} waypoints (rest {_mm(eps)} from the trap's "
                         f"aim, corrected) at {lim.speed_m_s * 1e3:.2f} mm/s "
                         f"(limited by {lim.by}: drag {lim.drag_m_s * 1e3:.2f}, step "
                         f"{lim.step_m_s * 1e3:.2f}, cap {lim.cap_m_s * 1e3:.2f} mm/s"
                 + (")" if governor is None else
                    f"; then governed by the lag, allowed "
                    f"{governor.cfg.lateral_lag_m * 1e3:.2f} mm sideways, "
                    f"{governor.cfg.axial_lag_m * 1e3:.2f} mm along z)"),
                 now_ns, out)
        return out

    def _trap_felt(self, t_ns: int | None, particle_m: np.ndarray) -> PlacedTrap | None:
        """The trap a state's particle was following: the one on the array at ``t_ns`` (the
        frame's capture) or one applied after it, whichever it is nearest to rest at. The lag
        is against the trap the particle felt, not one committed while the frame was on its
        way (with a step per transfer half the states are a step old, and the lag against the
        newer trap a step too long); and a particle already nearer a later trap's rest point
        felt that one: on a loaded machine the twin falls behind the wall clock and applies a
        hologram at an earlier simulated time than its commit's stamp (beside a busy loop a
        PDMS 700 µm carry read a lag of −0.4 mm, two steps ahead of its trap, and was cut to
        the floor)."""
        if not t_ns:
            return None
        felt = [trap for commit_ns, trap in self.applied_log if commit_ns <= t_ns][-1:]
        later = [trap for commit_ns, trap in self.applied_log if commit_ns > t_ns]
        candidates = felt + later
        if not candidates:
            return None
        p = np.asarray(particle_m, float)
        return min(candidates, key=lambda t: float(np.linalg.norm(t.rest_point_m - p)))

    def _end_move(self, why: str, now_ns: int, kept: bool) -> None:
        c = self.carrier
        if c is None:
            return
        self.last_move = {
            "target_m": c.target_m.tolist(), "kept": kept, "why": why,
            "duration_s": (now_ns - c.started_ns) * 1e-9, "replans": c.replans,
            "max_off_path_m": c.max_off_path_m, **self._governor_details(c, history=True),
        }
        self.carrier = None

    @staticmethod
    def _governor_details(c: Carrier, history: bool = False) -> dict[str, Any]:
        """The governor's account; ``history`` (per state: t s, speed m/s, lag ratio, lag x,
        y, z m) only for the finished move, not in every status reply while moving."""
        g = c.governor
        if g is None:
            return {}
        out: dict[str, Any] = {"final_speed_m_s": c.speed_m_s, "raises": g.raises,
                               "cuts": g.cuts, "rebases": g.rebases,
                               "peak_lag_ratio": g.peak_ratio, "lag_ratio": g.ratio}
        if history:
            out["history"] = [list(h) for h in g.history]
        return {"governor": out}

    def _carry(self, st: m.ParticleState, now_ns: int, out: Output) -> None:
        """One step of the move in progress (on a stereo state or a tick)."""
        c = self.carrier
        trap = self._zone_trap()
        if c is None or trap is None:
            return
        p = np.asarray(st.position_m, float)
        # the state's age since its capture, and the loop's latency for it: the command's way
        # to the field (t_trans p90) plus that age
        age_s = max(0.0, (now_ns - (st.t_ns or now_ns)) * 1e-9)
        loop_s = Latency.of(self.estimate, self.rig).t_trans_p90_s + age_s
        if st is not self.carry_seen:  # each state once (ticks repeat the last one)
            self.carry_seen = st
            felt = self._trap_felt(st.t_ns, p) or trap
            c.observe(felt.trap_id, felt.rest_point_m, p, now_ns, loop_s)
            self._track(c, trap, p)
        if not self._may_step(now_ns):
            return
        speed = float(np.linalg.norm(st.velocity_m_s))
        if c.at_end():
            if not self._settled():
                return
            goal = c.target_m if self.target_m is None else self.target_m  # after any clamp
            dist = float(np.linalg.norm(p - goal))
            at_rest = speed < self.cfg.rest_speed_m_s
            if dist <= self.cfg.move_arrive_m and at_rest:
                self._go(HOLDING, f"arrived: {_mm(dist)} from the target "
                                  f"{_mm(goal)} after "
                                  f"{(now_ns - c.started_ns) * 1e-9:.2f} s, {c.replans} "
                                  f"re-plans, {c.end_fixes} end corrections", now_ns, out)
            elif (at_rest and now_ns >= self.learn_ready_ns
                  and c.end_fixes < self.cfg.move_end_fixes):
                # at rest beside the target: the rest error here is not the start's (a rest
                # table made on the axis); aim again by what is left
                self.rest_offset = self.rest_offset + (p - trap.rest_point_m)
                if trap.kind in BEAM_KINDS:
                    self._read_weight_share(self.rest_offset)
                c.end_fixes += 1
                self.current = self._place_rest(trap.kind, c.target_m, st.trace.stamped(STAGE),
                                                out)
                c.placed_s_m[self.current.trap_id] = c.path.length_m
            return
        if age_s > self.cfg.move_stale_s:
            return  # not seen lately: the carrot waits (closed loop)
        action, point = c.next_point(p, now_ns, loop_s)
        if action == "replan":
            out.notes.append(f"move re-planned ({c.replans}/{self.cfg.move_max_replans}) "
                             f"from {_mm(p)} at {c.speed_m_s * 1e3:.2f} mm/s")
            action, point = c.next_point(p, now_ns, loop_s)
        if action == "give-up":
            self.current = self._place_rest(trap.kind, p, st.trace.stamped(STAGE), out)
            self._go(HOLDING, f"move stopped: the particle is {_mm(c.max_off_path_m)} off "
                              f"the path after {c.replans} re-plans; holding it where it is",
                     now_ns, out)
            return
        if action == "place" and point is not None:
            self._follow_depth(c, trap.kind, point)
            self.current = self._place_rest(trap.kind, point, st.trace.stamped(STAGE), out)
            c.placed_s_m[self.current.trap_id] = c.s_cmd_m

    def _follow_depth(self, c: Carrier, kind: str, point: np.ndarray) -> None:
        """A carry's next aim at another height: above a beam trap's centre the particle rests
        higher the higher the centre (``ControllerConfig.rest_slope``: 0.07-0.08 per mm; 0
        with the hologram's rest tables, which hold the depth), so the offset learned where the
        carry began changes by slope / (1 + slope) of the aim's change in z (the centre moves
        1 / (1 + slope) of it). Without it PS 520 µm carried 8 mm down came to rest 0.6 mm past
        the target before the end's re-aim."""
        if kind not in BEAM_KINDS or not self.plan_as:
            return
        slope = self.cfg.rest_slope(self.plan_as, self.rig.array.force_model)
        dz, c.aim_z_m = float(point[2]) - c.aim_z_m, float(point[2])
        self.rest_offset = self.rest_offset + np.array([0.0, 0.0, slope / (1 + slope) * dz])

    def _track(self, c: Carrier, trap: PlacedTrap, p: np.ndarray) -> None:
        """Cross-track correction while carried: the particle's offset from the path (along
        it the particle trails by the drag lag, the governor's business) is the rest error
        changing along the path (an off-axis rest differs from the table's on-axis one by
        0.1-0.5 mm); a fraction of it per state joins the rest offset that the next steps are
        aimed with. Its effect shows after t_trans + τ ≈ 3 states, so gain × 3 < 1."""
        if trap.trap_id not in c.placed_s_m or c.at_end():
            return
        s_p, _ = c.path.project(p)
        across = p - c.path.at(s_p)  # from the nearest point of the path (a corner: its vertex)
        corr = self.cfg.move_track_gain * across
        n = float(np.linalg.norm(corr))
        if n > self.cfg.move_track_max_step_m:
            corr *= self.cfg.move_track_max_step_m / n
        self.rest_offset = self.rest_offset + corr

    def _weaken(self, trap: PlacedTrap, why: str, trace: m.Trace | None, out: Output) -> bool:
        """Scale the beam trap's drive by ``learn_drive_step`` and re-place it for the same
        target (False when that would go below ``learn_drive_min_scale``)."""
        weaker = self.drive_scale * self.cfg.learn_drive_step
        if trap.kind not in BEAM_KINDS or weaker < self.cfg.learn_drive_min_scale - 1e-12:
            return False
        self.drive_scale = self.drive_by_kind[trap.kind] = weaker
        self.drive_changes += 1
        self.learn_follow = None
        target = self.target_m if self.target_m is not None else trap.rest_point_m
        self.current = self._place_rest(trap.kind, target, trace, out)
        out.notes.append(f"drive × {self.drive_scale:.3f}: {why}")
        return True

    def _calm(self, st: m.ParticleState, trap: PlacedTrap, now_ns: int, out: Output,
              one_view: bool = False) -> None:
        """Learning: a particle in a beam trap that does not come to rest for
        ``learn_unrest_s`` (confirming or held) orbits it: the wall's restoring force is
        weaker than the beam's non-conservative push, and both scale with the drive's square
        only for the same particle, so the balance is the particle's: weaken the drive. (A
        ρ 1100 kg/m³ elastic bead of 450 µm in the focus: K_lat +2 µN/m at 30 kPa, −12 at 40,
        −20 at 53; held at rest at 30 kPa in the twin.)

        "At rest" here is what confirming needs: slow for ``confirm_s`` on end. A single slow
        state does not restart the unrest time (a particle circling at about
        ``rest_speed_m_s`` is slow in every other state, and with that reset it was neither
        weakened nor confirmed: 23 s confirming, the bead above in the loop). A state of one
        camera only (``one_view``, while confirming) is never "at rest": the particle cannot be
        confirmed in one view, and a light bead that the drive lifts out of camera H's view
        stays there until the drive is weakened."""
        if not (self.cfg.rest_learning and self._settled()
                and self.state in (CONFIRMING, HOLDING)):
            self.unrest_since_ns = self.calm_since_ns = None
            return
        if not one_view and float(np.linalg.norm(st.velocity_m_s)) < self.cfg.rest_speed_m_s:
            if self.calm_since_ns is None:
                self.calm_since_ns = now_ns
            if (now_ns - self.calm_since_ns) * 1e-9 >= self.cfg.confirm_s:
                self.unrest_since_ns = None
            return
        self.calm_since_ns = None
        if self.unrest_since_ns is None:
            self.unrest_since_ns = now_ns
        elif (now_ns - self.unrest_since_ns) * 1e-9 >= self.cfg.learn_unrest_s:
            self.unrest_since_ns = now_ns
            why = (f"seen by camera {st.cameras} only for {self.cfg.learn_unrest_s:.1f} s"
                   if one_view else f"not at rest in the trap for "
                                    f"{self.cfg.learn_unrest_s:.1f} s")
            self._weaken(trap, why, st.trace.stamped(STAGE), out)

    # -- learning where the particle rests ---------------------------------------------------
    def _learn(self, st: m.ParticleState, now_ns: int, out: Output) -> None:
        """One step of the rest-offset integrator (config ``rest_learning``, its bounds)."""
        cfg = self.cfg
        trap = self._zone_trap()
        if (not cfg.rest_learning or self.state != HOLDING or trap is None
                or self.target_m is None or not self._settled()
                or trap.kind != self.kind or now_ns < self.learn_ready_ns):
            return
        t_s = (st.t_ns or now_ns) * 1e-9  # the capture time of the state's trigger
        if ((cfg.learn_extrapolate or cfg.learn_follow_stopped)
                and (not self.creep or t_s > self.creep[-1][0])):
            self.creep.append((t_s, np.asarray(st.position_m, float)))
            del self.creep[:-_CREEP_MAX_STATES]
        if float(np.linalg.norm(st.velocity_m_s)) >= cfg.rest_speed_m_s:
            self.learn_buf = []  # only a particle at rest tells where it rests
            return
        self.learn_buf.append(np.asarray(st.position_m, float))
        if len(self.learn_buf) < cfg.learn_samples:
            return
        rest = np.mean(self.learn_buf, axis=0)
        self.learn_buf = []
        # still creeping toward its rest point (slower than the rest speed): where it will
        # stop, not where it is (learning.relaxation_rest)
        fit = self._creep_fit() if cfg.learn_extrapolate else None
        creep_note = ""
        if fit is not None:
            creep_note = (f"; {_mm(float(np.linalg.norm(fit[0] - rest)))} past the mean, "
                          f"from the creep, τ {fit[1]:.2f} s")
            rest = fit[0]
            self.learn_extrapolated += 1
        height = float(rest[2] - trap.position_m[2])
        # lifted far above the centre: the drive is too strong for this particle, and the
        # diverging beam up there hardly moves with the centre (a ρ 1020 kg/m³ bead of 300 µm
        # rests 6.6 mm above the vortex's focus at 0.135 and stayed there when the centre
        # moved 1.7 mm down): weaken the drive (force × step²), same target
        if height > cfg.learn_drive_max_height_m and self._weaken(
                trap, f"the particle rests {_mm(height)} above the trap's centre",
                st.trace.stamped(STAGE), out):
            return
        follow = self.learn_follow  # learning.py: has it followed the last correction?
        if follow is not None and follow.trap_id != trap.trap_id:
            follow = None  # another trap since (a carry, a resume): no correction to follow
        # the follow check keeps a correction from being taken mid-creep; a rest point fitted
        # from the creep is where the particle will stop, followed or not (under a beam trap
        # the rest is not rigid: PDMS 500 µm off the axis stopped 40-60 µm short of where a
        # rigid step put it, and the check then waited learn_follow_timeout_s for it)
        how = "timeout" if follow is None else "arrived" if fit is not None else follow.followed(
            rest, now_ns, cfg.learn_follow_tolerance, cfg.learn_follow_timeout_s,
            cfg.learn_deadband_m)
        if not how and cfg.learn_follow_stopped and self._creep_stopped(rest):
            how = "stopped"  # short of where it was expected, and no longer creeping
        if not how:
            return
        e = rest - self.target_m
        if trap.kind in BEAM_KINDS:  # the weight's share, from where it rests under this trap
            self._read_weight_share(rest - trap.position_m)
        if float(np.linalg.norm(e)) <= cfg.learn_deadband_m:
            return
        new = learn_step(self.rest_offset, e, cfg.learn_gain, cfg.learn_max_step_for(trap.kind),
                         cfg.learn_max_offset_m)
        self.learn_clamps += int(new.clamped)
        self.rest_offset = new.offset_m
        self.learn_updates += 1
        before = trap.position_m.copy()
        self.current = self._place_rest(trap.kind, self.target_m, st.trace.stamped(STAGE), out)
        step = self.current.position_m - before
        tid = self.current.trap_id
        self.learn_follow = (Follow(rest + step, step, now_ns, tid) if follow is None
                             else follow.after(how, rest, step, now_ns, tid))
        self.creep = []
        out.notes.append(f"rest offset learned: {_mm(self.rest_offset)} (rest error "
                         f"{_mm(float(np.linalg.norm(e)))}{creep_note})")

    def _creep_fit(self) -> tuple[np.ndarray, float] | None:
        """Where the particle's creep since the trap settled will stop, and its τ
        (learning.relaxation_rest), or None."""
        if not self.creep:
            return None
        return relaxation_rest(np.array([c[0] for c in self.creep]),
                               np.array([c[1] for c in self.creep]))

    def _creep_stopped(self, rest_m: np.ndarray) -> bool:
        """The creep's decay is done: where it will stop is within the dead band of where it
        rests (``rest_m``, the mean of the last at-rest states)."""
        fit = self._creep_fit()
        return fit is not None and float(np.linalg.norm(fit[0] - rest_m)) <= (
            self.cfg.learn_deadband_m)

    def _refuse(self, why: str, out: Output) -> Output:
        self.last_refusal = why
        out.refused = why
        out.states.append(replace(self.snapshot(self.t_changed_ns), previous=self.state,
                                  reason=why))
        return out

    def timing(self, est: m.TimingEstimate) -> None:
        """The latest latency estimate (the intercept strategy's p90 of t_trans)."""
        self.estimate = est

    def particle(self, st: m.ParticleState, now_ns: int) -> Output:
        """A ParticleState from the locator."""
        out = Output()
        self.last_seen_ns = now_ns
        stereo = st.cameras == "HV"
        tid = st.trace.trigger_id
        t_ns = st.t_ns or now_ns
        if self.state == ARMED and stereo:
            self.streak, self.last_trigger = 1, tid
            self._go(ACQUIRING, "particle seen by both cameras", now_ns, out)
            if self.streak >= self.cfg.acquire_frames:
                self._enter_placing(now_ns, out)
        elif self.state == ACQUIRING:
            if not stereo:
                self._restart_acquisition()
            elif self.last_trigger is None or tid != self.last_trigger:
                consecutive = self.last_trigger is not None and tid == self.last_trigger + 1
                self.streak = self.streak + 1 if consecutive else 1
                self.last_trigger = tid
                if self.streak >= self.cfg.acquire_frames:
                    self._enter_placing(now_ns, out)
        elif self.state in TRAPPING and (stereo or self.state in HELD):
            # a held particle seen by one camera only is still checked against its zone
            # (the locator fills the unseen axis from its held model of the trap)
            if stereo:
                self.last_state = st
            self._zone_check(st, t_ns, now_ns, out, stereo)
        if self.state != IDLE:
            self._views(st, now_ns, out)
        self._recover("particle", now_ns, out)
        return out

    def _zone_check(self, st: m.ParticleState, t_ns: int, now_ns: int, out: Output,
                    stereo: bool = True) -> None:
        trap = self._zone_trap()
        if trap is None:
            return
        radius = self.cfg.zone_radius_m(trap.kind)
        leave = self.cfg.leave_radius_m(trap.kind)
        off = self.cfg.zone_offset_m(np.asarray(st.position_m, float), trap.rest_point_m,
                                     trap.kind)
        if not stereo:  # one view: only the axes that camera measures (the rest is a model)
            off = off[np.asarray(st.known_axes, bool)] if len(st.known_axes) == 3 else off
        dist = float(np.linalg.norm(off))
        if stereo:
            # a particle outside the workspace is not held there, whatever the trap's zone (a
            # learned offset reaches 5 mm: a bead hung 4-7 mm under a focus at z ≈ 17 mm, the
            # workspace ending at 25 mm, counted as held)
            dist = max(dist, self._outside_workspace_m(np.asarray(st.position_m, float)))
        speed = float(np.linalg.norm(st.velocity_m_s))
        inside = dist <= radius
        if self.state == PLACING:
            if inside:
                self.zone_since_ns = t_ns if speed < self.cfg.rest_speed_m_s else None
                self.unrest_since_ns = self.calm_since_ns = None  # this catch's own times
                self._go(CONFIRMING, f"particle {_mm(dist)} from trap {trap.trap_id} (zone "
                                     f"{_mm(radius)})", now_ns, out)
            return
        if dist > leave:
            where = {HOLDING: "while held", MOVING: "while carried"}.get(
                self.state, "while confirming")
            self._lose(f"particle left the trapping zone {where}: {_mm(dist)} from trap "
                       f"{trap.trap_id} > {_mm(leave)} (off by {_mm(off)})"
                       + ("" if stereo else f" (camera {st.cameras} only, on the axes it "
                          "sees)"), now_ns, out)
            return
        if not stereo:
            # one view: the zone check only (no confirming, servo, learning, carry); while
            # confirming, an unknown particle seen by one camera for learn_unrest_s counts as
            # not at rest (a light bead lifted out of camera H's view above its trap is never
            # confirmed: the drive is weakened so that it rests lower)
            if self.state == CONFIRMING:
                self._calm(st, trap, now_ns, out, one_view=True)
            return
        if self.state == MOVING:
            self._carry(st, now_ns, out)
            return
        self._servo(st, trap, now_ns, out)
        self._calm(st, trap, now_ns, out)
        self._learn(st, now_ns, out)
        if self.state == CONFIRMING:
            if speed >= self.cfg.rest_speed_m_s:
                self.zone_since_ns = None
                return
            if self.zone_since_ns is None:
                self.zone_since_ns = t_ns
            rest_s = (t_ns - self.zone_since_ns) * 1e-9
            if rest_s >= self.cfg.confirm_s:
                how = " (resumed after a restart, same trap)" if self.resume_deadline_ns else ""
                self.resume_deadline_ns = 0
                self.held_in_attempt = True
                self._go(HOLDING, f"held: in the zone ({_mm(dist)} from trap {trap.trap_id}) "
                                  f"and at rest for {rest_s:.2f} s{how}", now_ns, out)

    def _leaving(self) -> str:
        """Why the last stereo state shows the particle leaving its trap ("" if it does not):
        outside the zone radius (the capsule about where it should rest) and moving away
        from it faster than ``leaving_speed_m_s``."""
        st, trap = self.last_state, self._zone_trap()
        if st is None or trap is None:
            return ""
        off = self.cfg.zone_offset_m(np.asarray(st.position_m, float), trap.rest_point_m,
                                     trap.kind)
        dist = float(np.linalg.norm(off))
        if dist <= self.cfg.zone_radius_m(trap.kind):
            return ""
        away = float(np.dot(np.asarray(st.velocity_m_s, float), off)) / dist
        if away <= self.cfg.leaving_speed_m_s:
            return ""
        return f"{_mm(dist)} from where it should rest, moving away at {away * 1e3:.1f} mm/s"

    def _outside_workspace_m(self, p: np.ndarray) -> float:
        """How far ``p`` (m) lies outside the rig's workspace box (0 inside)."""
        return float(np.linalg.norm(p - clamp_to_workspace(self.rig, p)[0]))

    def _servo(self, st: m.ParticleState, trap: PlacedTrap, now_ns: int, out: Output) -> None:
        """Hold servo for octahedral traps (see :func:`servo_target`)."""
        if not self.cfg.servo or trap.kind != "octahedron" or not self._settled():
            return
        if (now_ns - self.last_servo_ns) * 1e-9 < self.cfg.servo_period_s:
            return
        target = servo_target(trap.position_m, st.position_m, self.cfg)
        if target is None:
            return
        pos, clamped = clamp_to_workspace(self.rig, target)
        if clamped:
            self.clamps += 1
            out.notes.append(f"servo target clamped into the workspace: {_mm(target)}")
        self.last_servo_ns = now_ns
        self.servo_moves += 1
        self.current = self._command(trap.kind, pos, st.trace.stamped(STAGE), out)

    def prediction(self, pred: m.Prediction, now_ns: int) -> Output:
        """A Prediction from the locator: the strategy places the trap while placing."""
        out = Output()
        tid = pred.trace.trigger_id
        # States and predictions travel on different keys and may arrive out of order: a
        # prediction older than the newest state seen is stale and never placed.
        if self.latest_prediction is None or tid >= self.latest_prediction.trace.trigger_id:
            self.latest_prediction = pred
        if self.state != PLACING or tid <= self.used_trigger or tid < (self.last_trigger or 0):
            return out
        if self.strategy.waits_for_applied and not self._settled():
            return out
        self._decide(pred, now_ns, out)
        return out

    def applied_event(self, ev: m.Applied, now_ns: int) -> Output:
        """The gateway's report that a hologram was committed on every board."""
        out = Output()
        if not ev.ok:
            out.notes.append(f"trap {ev.trap_id} not applied: {ev.error}")
            return out
        if not ev.enabled:
            self.applied = None
            # the off's own report, or any switch-off after it (the gateway's own, trap 0)
            if self.off_pending and (ev.trap_id >= self.off_pending or ev.trap_id == 0):
                self.off_pending = 0
            return out
        trap = self.commanded.get(ev.trap_id)
        if trap is not None:
            self.applied = trap
            self.applied_log.append((int(ev.t_commit_ns), trap))
            if self.carrier is not None:
                self.carrier.applied(ev.trap_id, ev.t_tx_start_ns, ev.t_commit_ns)
            self.learn_ready_ns = now_ns + round(self.cfg.learn_settle_s * 1e9)
            self.learn_buf = []
            self.creep = []
            if self.state == MOVING and self.carrier is not None and self.last_state is not None:
                # the next step at once, not on the next tick: a carry's step period is the
                # transfer plus this turn-around (docs/results.md, "Holograms back to back"),
                # and the wait for the tick was up to 20 ms of it
                self._carry(self.last_state, now_ns, out)
        return out

    def sending_event(self, ev: m.Sending, now_ns: int) -> Output:
        """The gateway's report that a hologram's transfer began: with ``move_pipeline`` a
        carry's next step may be commanded once this one is due to commit within
        ``move_pipeline_lead_s`` (:meth:`_may_step`; at once if the lead is longer than the
        transfer); it goes on the wire as this one commits."""
        out = Output()
        c = self.carrier
        if c is None or not self.cfg.move_pipeline:  # off: the steps wait for Applied
            return out
        c.sending(ev.trap_id, now_ns, Latency.of(self.estimate, self.rig).t_trans_median_s)
        if (self.state == MOVING and self.last_state is not None and self.current is not None
                and ev.trap_id == self.current.trap_id):
            self._carry(self.last_state, now_ns, out)
        return out

    def dependency(self, service: str, alive: bool, now_ns: int) -> Output:
        """A liveliness change of a service (only the configured dependencies matter)."""
        out = Output()
        if service not in self.deps or self.deps[service] == alive:
            return out
        self.deps[service] = alive
        if alive:
            self._recover(service, now_ns, out)
            if (service in OFF_PATH and self.state in HELD and self.current is not None
                    and not self._settled()):
                # a trap sent while the hologram service or the gateway was away: again
                self.current = self._command(self.current.kind, self.current.position_m,
                                             None, out)
        if not alive and self.state in HELD:
            # a held particle keeps its trap: the boards drive the committed hologram
            self._degrade(service, "gone (liveliness token deleted)", now_ns, now_ns, out)
            if self.state == MOVING and service == "locator":
                self._go(HOLDING, "move stopped: locator gone; holding where the trap is",
                         now_ns, out)
        elif not alive and self.state in ARMED_STATES:
            self._fault(f"{service} gone (liveliness token deleted) during {self.state}",
                        now_ns, out)
        elif alive and self.state == FAULT and not self._missing():
            self._off(out)
            self._go(ARMED, f"recovered: {service} back, all of "
                            f"{', '.join(self.deps)} alive", now_ns, out)
        return out

    def resume(self, committed: dict[str, Any] | None, last: dict[str, Any] | None,
               now_ns: int) -> Output:
        """Take over after a restart from what the gateway reports (its status details):
        ``committed``, the hologram the boards drive (trap_id, kind, position_m, enabled), and
        ``last``, the last ControllerState it heard (state, material, strategy, trap_id,
        target_m, attempts). A held trap is resumed as it is (confirming, then holding; no
        new trap is sent); a manual trap stays manual; an armed controller is armed again
        (array off: nothing was held). Anything else: idle, as started."""
        out = Output()
        last = last or {}
        was = str(last.get("state", ""))
        c = committed or {}
        on = bool(c.get("enabled")) and c.get("kind") not in (None, "", "off")
        self.resumed = {"committed": dict(c), "last_state": was, "t_ns": now_ns}
        material = str(last.get("material", ""))
        if on:
            kind = str(c["kind"])
            pos = np.asarray(c["position_m"], dtype=float)
            tgt = last.get("target_m")
            target = pos.copy() if tgt is None or was not in TRAPPING else np.asarray(
                tgt, dtype=float)
            # the offset the trap was placed under (target = centre + offset); without
            # learning the commanded point is the target
            offset = target - pos if self.cfg.rest_learning else np.zeros(3)
            trap = PlacedTrap(int(c["trap_id"]), kind, pos, offset)
            self.commanded[trap.trap_id] = trap
            self.current = self.applied = trap
            self.placement_first_id = trap.trap_id
            where = f"trap {trap.trap_id} ({kind} at {_mm(pos)}) committed on the boards"
            if was == MANUAL or material not in TRAP_OF_MATERIAL or (
                    self.cfg.trap_kind(material, self.rig.array.force_model) != kind):
                self.material = self.plan_as = material
                self._go(MANUAL, f"resumed after a restart: {where}, kept as a manual trap "
                                 f"(was {was or 'unknown'})", now_ns, out)
                return out
            self._arm_as(material, str(last.get("strategy", "")))
            if was in TRAPPING:  # held, or placed for a particle that may be in it by now
                self.attempts = max(1, int(last.get("attempts", 1) or 1))
                self.target_m = target.copy()
                self.rest_offset = offset.copy()
                self.offset_axis = (trap_axis(self.geom, kind, pos)
                                    if kind in BEAM_KINDS and pos[2] > 0 else None)
                self.placing_since_ns = now_ns
                self.resume_deadline_ns = now_ns + round(self.cfg.resume_timeout_s * 1e9)
                self.learn_ready_ns = now_ns + round(self.cfg.learn_settle_s * 1e9)
                self._go(CONFIRMING, f"resuming after a restart: {where}, the last state "
                                     f"{was}: confirming the particle in it (no new trap)",
                         now_ns, out)
                return out
            self._off(out)
            self._go(ARMED, f"re-armed after a restart: {where} but the last state was "
                            f"{was or 'unknown'} (nothing held): array off", now_ns, out)
            return out
        if was in ARMED_STATES and material in TRAP_OF_MATERIAL:
            self._arm_as(material, str(last.get("strategy", "")))
            self._go(ARMED, f"re-armed after a restart (was {was}; the array is off)",
                     now_ns, out)
        return out

    def _arm_as(self, material: str, strategy: str) -> None:
        """Armed with ``material`` and ``strategy`` (the configured one if unknown)."""
        name = strategy if strategy in STRATEGIES else self.base_cfg.strategy
        self.cfg = replace(self.base_cfg, strategy=name)
        self.strategy = make_strategy(name, self.rig, self.cfg)
        self.material = self.plan_as = material
        self.kind = self.cfg.trap_kind(material, self.rig.array.force_model)
        self._new_particle()

    def _new_particle(self) -> None:
        """Armed for a new particle: no attempts yet, no off pending, every trap kind at its
        planned drive (what was learned about the last particle does not carry over)."""
        self.attempts = 0
        self.off_pending = 0
        self.drive_by_kind = {}

    def tick(self, now_ns: int) -> Output:
        """Time-outs: no particle state for lost_after_s, placing for too long."""
        out = Output()
        silent_s = (now_ns - self.last_seen_ns) * 1e-9 if self.last_seen_ns else 0.0
        held = self.state in HELD
        limit = self.cfg.hold_lost_after_s if held else self.cfg.lost_after_s
        if self.state == MOVING:
            limit = self.cfg.move_lost_after_s
        if held and silent_s > limit:
            # unseen is no evidence of a fall: keep the trap (degraded), bounded; unless the
            # last state showed the particle leaving the zone
            leaving = self._leaving() if self.state != MOVING else ""
            if leaving:
                self._lose(f"no particle state for {silent_s:.1f} s after it was seen leaving "
                           f"the trap ({leaving})", now_ns, out)
                return out
            if silent_s > self.cfg.blind_hold_max_s:
                self._lose(f"no particle state for {silent_s:.1f} s while {self.state} "
                           f"(> blind_hold_max_s {self.cfg.blind_hold_max_s:.0f} s): array "
                           "off", now_ns, out)
                return out
            if self.deps.get("locator", True):
                self._degrade("particle", "unseen (no state from the locator)",
                              self.last_seen_ns or now_ns, now_ns, out)
            if self.state == MOVING:
                self._go(HOLDING, f"move stopped: no particle state for {silent_s:.2f} s; "
                                  "holding where the trap is", now_ns, out)
        elif (self.resume_deadline_ns and self.state == CONFIRMING
              and now_ns > self.resume_deadline_ns and self.deps.get("locator", True)):
            self.resume_deadline_ns = 0
            self._lose(f"resumed trap not confirmed within {self.cfg.resume_timeout_s:.1f} s "
                       "of the restart: nothing held, array off", now_ns, out)
        elif (self.state == CONFIRMING and not self.resume_deadline_ns
              and (now_ns - self.t_changed_ns) * 1e-9 > self.cfg.confirm_timeout_s):
            self._lose(f"not at rest in the trap within {self.cfg.confirm_timeout_s:.1f} s of "
                       f"reaching its zone (confirm_timeout_s)", now_ns, out)
        elif self.state in TRAPPING and not held and silent_s > limit:
            self._lose(f"no particle state for {silent_s:.2f} s", now_ns, out)
        elif (
            self.state == PLACING
            and (now_ns - self.placing_since_ns) * 1e-9 > self.cfg.placing_timeout_s
        ):
            self._lose(f"particle not in the trapping zone within "
                       f"{self.cfg.placing_timeout_s:.2f} s", now_ns, out)
        elif self.state == ACQUIRING and self.streak and silent_s > self.cfg.lost_after_s:
            self._restart_acquisition()
        elif self.state == MOVING and self.carrier is not None:
            c = self.carrier
            if (now_ns - c.started_ns) * 1e-9 > self.cfg.move_timeout_s:
                self._go(HOLDING, f"move timed out after {self.cfg.move_timeout_s:.1f} s: "
                                  f"{_mm(c.s_cmd_m)} of {_mm(c.path.length_m)} done; holding",
                         now_ns, out)
            elif self.last_state is not None:
                self._carry(self.last_state, now_ns, out)  # the next step once applied
        return out
