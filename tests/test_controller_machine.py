"""The controller's state machine against scripted inputs (pure, no Zenoh, simulated clock)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from common import messages as m
from common.rig import load_rig
from services.controller.config import ControllerConfig
from services.controller.machine import (
    ACQUIRING,
    ARMED,
    CONFIRMING,
    FAILED,
    FAULT,
    HOLDING,
    IDLE,
    LOST,
    PLACING,
    Output,
    TrappingMachine,
    override_config,
)
from services.controller.strategy import (
    InterceptStrategy,
    Latency,
    PaperStrategy,
    closest_approach_m,
)

# Gor'kov-specific (the rig's default model is the partial-wave force since issue 16):
# pinned to force_model = "gorkov".
RIG = replace(load_rig(), array=replace(load_rig().array, force_model="gorkov"))
FRAME_NS = 66_666_667  # 15 FPS
T0 = 1_700_000_000 * 10**9
CENTRE = np.array([0.025, 0.025, 0.040])
FALL = np.array([0.0, 0.0, -0.004])  # m/s, about a PS 400 µm particle's terminal speed


def vec(x: float, y: float, z: float) -> np.ndarray:
    return np.array([x, y, z])


def trace(tid: int) -> m.Trace:
    cap = T0 + tid * FRAME_NS
    return m.Trace(trigger_id=tid, capture_ns=cap, stamps=[m.Stamp(stage="capture", host="sim",
                                                                    t_ns=cap)])


def pstate(tid: int, pos=CENTRE, vel=FALL, cameras: str = "HV") -> m.ParticleState:
    return m.ParticleState(position_m=np.asarray(pos, float), velocity_m_s=np.asarray(vel, float),
                           covariance=np.eye(6) * 1e-10, cameras=cameras,
                           t_ns=T0 + tid * FRAME_NS, trace=trace(tid))


def pred(tid: int, pos=CENTRE, vel=FALL, horizon_s: float = 0.15) -> m.Prediction:
    return m.Prediction(position_m=np.asarray(pos, float), velocity_m_s=np.asarray(vel, float),
                        covariance=np.eye(3) * 1e-10,
                        at_ns=T0 + tid * FRAME_NS + round(horizon_s * 1e9),
                        horizon_s=horizon_s, trace=trace(tid))


def now(tid: int, after_s: float = 0.06) -> int:
    """Arrival time of trigger ``tid``'s messages (t_dip after capture)."""
    return T0 + tid * FRAME_NS + round(after_s * 1e9)


def machine(**overrides) -> TrappingMachine:
    mc = TrappingMachine(RIG, ControllerConfig(**overrides), first_trap_id=100)
    for dep in ("locator", "hologram", "gateway"):
        mc.dependency(dep, True, T0)
    return mc


def arm(mc: TrappingMachine, material: str = "positive", strategy: str = "paper", **params):
    return mc.command(m.ControllerCommand(action="arm", material=material, strategy=strategy,
                                          params=params), T0)


def acquire(mc: TrappingMachine, first: int = 1, pos=CENTRE, vel=FALL) -> list[m.TrapCommand]:
    """Feed three consecutive stereo states with their predictions; return trap commands."""
    traps = []
    for tid in range(first, first + 3):
        traps += mc.particle(pstate(tid, pos, vel), now(tid)).traps
        traps += mc.prediction(pred(tid, pos, vel), now(tid)).traps
    return traps


def apply(mc: TrappingMachine, cmd: m.TrapCommand, t_ns: int) -> Output:
    """The gateway's report that ``cmd`` was committed at ``t_ns``; the machine's reply."""
    return mc.applied_event(m.Applied(trap_id=cmd.trap_id, ok=True, enabled=cmd.kind != "off",
                               t_tx_start_ns=t_ns, t_commit_ns=t_ns, trace=cmd.trace), t_ns)


# -- operator commands -------------------------------------------------------------------


@pytest.mark.parametrize("material,kind", [("positive", "octahedron"), ("negative", "focus")])
def test_arm_picks_the_trap_of_the_material(material, kind):
    mc = machine()
    out = arm(mc, material)
    assert mc.state == ARMED and not out.refused
    assert out.states[-1].state == ARMED and out.states[-1].previous == IDLE
    assert out.states[-1].material == material
    traps = acquire(mc)
    assert mc.state == PLACING
    assert [t.kind for t in traps] == [kind]


def test_nonsense_commands_are_refused_with_a_reason():
    mc = machine()
    out = mc.command(m.ControllerCommand(action="disarm"), T0)
    assert mc.state == IDLE and "already idle" in out.refused
    out = mc.command(m.ControllerCommand(action="arm"), T0)
    assert "material" in out.refused and mc.state == IDLE
    assert out.states[-1].reason == out.refused  # published on controller/state too
    out = arm(mc, strategy="teleport")
    assert "'strategy' = 'teleport'" in out.refused
    out = arm(mc, bogus=1.0)
    assert "'bogus'" in out.refused and mc.state == IDLE
    arm(mc)
    out = arm(mc)
    assert "already armed" in out.refused and mc.state == ARMED
    out = mc.command(m.ControllerCommand(action="reset"), T0)
    assert "reset refused in state armed" in out.refused
    assert mc.details()["last_refusal"] == out.refused


def test_params_override_numeric_options_with_validation():
    cfg = override_config(ControllerConfig(), {"max_attempts": 5.0, "confirm_s": 0.2})
    assert cfg.max_attempts == 5 and isinstance(cfg.max_attempts, int) and cfg.confirm_s == 0.2
    with pytest.raises(ValueError, match=r"'max_attempts' = 2\.5"):
        override_config(ControllerConfig(), {"max_attempts": 2.5})
    with pytest.raises(ValueError, match="'confirm_s' = -1"):
        override_config(ControllerConfig(), {"confirm_s": -1.0})
    with pytest.raises(ValueError, match="not a numeric option"):
        override_config(ControllerConfig(), {"require_applied": 1.0})


def test_disarm_switches_the_array_off_from_any_armed_state():
    mc = machine()
    arm(mc)
    acquire(mc)
    out = mc.command(m.ControllerCommand(action="disarm"), now(4))
    assert mc.state == IDLE
    assert [t.kind for t in out.traps] == ["off"]


# -- acquisition -----------------------------------------------------------------------


def test_three_consecutive_stereo_states_are_needed():
    mc = machine()
    arm(mc)
    mc.particle(pstate(1), now(1))
    assert mc.state == ACQUIRING
    mc.particle(pstate(2), now(2))
    mc.particle(pstate(4), now(4))  # trigger 3 was missed: the streak restarts at 4
    assert mc.state == ACQUIRING and mc.streak == 1
    mc.particle(pstate(5, cameras="H"), now(5))  # one camera only: not a stereo detection
    assert mc.streak == 0
    for tid in (6, 7):
        mc.particle(pstate(tid), now(tid))
    assert mc.state == ACQUIRING
    mc.particle(pstate(8), now(8))
    assert mc.state == PLACING and mc.attempts == 1


def test_paper_strategy_places_at_the_prediction_with_the_controller_stamp():
    mc = machine()
    arm(mc, strategy="paper")
    target = CENTRE + np.array([0.001, -0.001, -0.0006])
    for tid in (1, 2):
        mc.particle(pstate(tid), now(tid))
    mc.prediction(pred(3, target), now(3))  # may arrive before its state
    out = mc.particle(pstate(3), now(3))
    assert mc.state == PLACING
    (cmd,) = out.traps
    np.testing.assert_allclose(cmd.position_m, target)
    assert cmd.trace.trigger_id == 3
    assert [s.stage for s in cmd.trace.stamps] == ["capture", "controller"]
    # re-placed with the next prediction when it moved by more than replace_min_move_m ...
    (cmd2,) = mc.prediction(pred(4, target + vec(0, 0, -0.0003)), now(4)).traps
    assert cmd2.trap_id == cmd.trap_id + 1
    # ... and not when it did not
    assert mc.prediction(pred(5, target + vec(0, 0, -0.00032)), now(5)).traps == []


@settings(max_examples=60, deadline=None)
@given(hs.lists(hs.floats(-0.05, 0.12), min_size=3, max_size=3),
       hs.sampled_from(["paper", "intercept"]))
def test_no_trap_is_ever_commanded_outside_the_workspace(xyz, strategy):
    mc = machine()
    arm(mc, strategy=strategy)
    pos = np.clip(np.array(xyz), -0.03, 0.08)
    traps = acquire(mc, pos=pos)
    for t in traps:
        assert RIG.in_workspace(t.position_m.tolist())
    if strategy == "paper":  # the paper's strategy always places, clamped when it must
        assert traps, "placing always commands a first trap"
        if not RIG.in_workspace(pos.tolist()):
            assert mc.clamps >= 1 and "clamped" in mc.details()["last_note"]


def test_intercept_waits_until_its_point_is_inside_the_workspace():
    s = InterceptStrategy(RIG, ControllerConfig(intercept_lead_s=0.1))
    lat = Latency(0.09, 0.1)
    top = RIG.workspace.max_m[2]
    above = np.array([0.025, 0.025, top + 0.002])  # falling at 4 mm/s: 0.8 mm in 0.2 s
    assert s.decide(pred(3, above, FALL), lat, now(3), 0.0012).action == "keep"
    assert s.current_m is None
    nearly = np.array([0.025, 0.025, top + 0.0002])  # + v · 0.11 s: 0.24 mm inside
    d = s.decide(pred(4, nearly, FALL), lat, now(4), 0.0012)
    assert d.action == "place" and d.position_m[2] < top and not d.clamped


# -- confirming, holding, losing -----------------------------------------------------------


def hold_sequence(mc: TrappingMachine, first_tid: int, n: int, pos, vel=(0, 0, 0)) -> None:
    for tid in range(first_tid, first_tid + n):
        mc.particle(pstate(tid, pos, vel), now(tid))
        mc.tick(now(tid))


def test_confirmed_only_in_the_zone_of_the_applied_trap_and_at_rest():
    mc = machine(confirm_s=0.5)
    arm(mc)
    (cmd,) = acquire(mc)
    trap = cmd.position_m
    # in the zone but the trap is not applied yet: still placing
    mc.particle(pstate(4, trap, (0, 0, 0)), now(4))
    assert mc.state == PLACING
    apply(mc, cmd, now(4))
    mc.particle(pstate(5, trap + vec(0, 0, 0.0003), FALL), now(5))
    assert mc.state == CONFIRMING
    hold_sequence(mc, 6, 4, trap, FALL)  # in the zone but still moving: no confirmation
    assert mc.state == CONFIRMING
    # at rest from trigger 10: holding once 0.5 s of capture time have passed (8 frames)
    hold_sequence(mc, 10, 8, trap + vec(0.0001, 0, 0))
    assert mc.state == CONFIRMING
    hold_sequence(mc, 18, 1, trap)
    assert mc.state == HOLDING and "at rest for 0.53 s" in mc.reason
    # a particle leaving the zone while held is lost and retried
    zone = ControllerConfig().zone_radius_octahedron_m
    out = mc.particle(pstate(19, trap + vec(0, 0, -2 * zone)), now(19))
    assert [s.state for s in out.states] == [LOST, ACQUIRING]
    assert "left the trapping zone while held" in out.states[0].reason
    assert [t.kind for t in out.traps] == ["off"]


def test_a_stale_trap_of_an_earlier_attempt_does_not_count():
    mc = machine()
    arm(mc)
    (first,) = acquire(mc)
    apply(mc, first, now(4))
    mc.tick(now(4) + 10**9)  # no state for 1 s: lost, retry
    assert mc.state == ACQUIRING and mc.attempts == 1
    acquire(mc, first=20)
    assert mc.state == PLACING and mc.attempts == 2
    mc.particle(pstate(23, first.position_m, (0, 0, 0)), now(23))
    assert mc.state == PLACING  # the first attempt's trap is no longer the zone


def test_gives_up_after_max_attempts_with_the_array_off():
    mc = machine(max_attempts=2, placing_timeout_s=1.0)
    arm(mc)
    acquire(mc, first=1)
    for tid in range(4, 20):  # seen all along, never in the zone: placing times out
        mc.particle(pstate(tid, CENTRE + vec(0.005, 0, 0)), now(tid))
        mc.tick(now(tid))
    assert mc.state == ACQUIRING and mc.attempts == 1 and "within 1.00 s" in mc.reason
    acquire(mc, first=30)
    out = mc.tick(now(33) + 2 * 10**9)
    assert [s.state for s in out.states] == [LOST, FAILED]
    assert [t.kind for t in out.traps] == ["off"]
    assert mc.reason.startswith("gave up after 2 attempts")
    out = mc.command(m.ControllerCommand(action="reset"), now(40))
    assert mc.state == ARMED and mc.attempts == 0


# -- dependencies --------------------------------------------------------------------------


def test_dependency_loss_is_a_fault_with_array_off_and_recovers():
    mc = machine()
    arm(mc)
    acquire(mc)
    out = mc.dependency("locator", False, now(4))
    assert mc.state == FAULT and "locator gone" in mc.reason
    assert [t.kind for t in out.traps] == ["off"] and mc.heartbeat_enabled
    assert "still waiting for locator" in mc.command(m.ControllerCommand(action="reset"),
                                                     now(4)).refused
    mc.particle(pstate(5), now(5))  # detections in fault change nothing
    assert mc.state == FAULT
    out = mc.dependency("locator", True, now(6))
    assert mc.state == ARMED and "recovered" in mc.reason
    acquire(mc, first=7)
    assert mc.state == PLACING


def test_without_the_hologram_service_the_heartbeat_stops():
    mc = machine()
    arm(mc)
    acquire(mc)
    out = mc.dependency("hologram", False, now(4))
    assert mc.state == FAULT and out.traps == []  # an off could not reach the array
    assert not mc.heartbeat_enabled  # the gateway's watchdog switches the array off
    mc.dependency("hologram", True, now(5))
    assert mc.state == ARMED and mc.heartbeat_enabled


def test_arming_with_a_dependency_missing_waits_in_fault():
    mc = TrappingMachine(RIG, ControllerConfig(), first_trap_id=1)
    mc.dependency("locator", True, T0)
    mc.dependency("hologram", True, T0)
    out = arm(mc)
    assert [s.state for s in out.states] == [ARMED, FAULT] and "gateway" in mc.reason
    mc.dependency("gateway", True, T0 + 1)
    assert mc.state == ARMED


# -- strategies -----------------------------------------------------------------------------


def test_intercept_places_ahead_with_the_p90_latency_and_then_holds_still():
    cfg = ControllerConfig(intercept_lead_s=0.1, replan_fraction=0.5, max_replans=1)
    s = InterceptStrategy(RIG, cfg)
    lat = Latency(t_trans_median_s=0.09, t_trans_p90_s=0.12)
    p = pred(3, CENTRE, FALL)
    t_now = now(3)
    d = s.decide(p, lat, t_now, 0.0012)
    # x(t) = x_pred + v (t − at), t = now + p90(t_trans) + lead
    t_hit = t_now + round((0.12 + 0.1) * 1e9)
    expected = CENTRE + FALL * (t_hit - p.at_ns) * 1e-9
    assert d.action == "place"
    np.testing.assert_allclose(d.position_m, expected, atol=1e-9)
    # the next prediction on the same path: keep the trap
    assert s.decide(pred(4, CENTRE + FALL / 15, FALL), lat, now(4), 0.0012).action == "keep"
    # a path that drifted sideways by 1 mm: one re-plan, then a miss
    side = np.array([0.001, 0, 0])
    assert s.decide(pred(5, CENTRE + side, FALL), lat, now(5), 0.0012).action == "place"
    assert s.decide(pred(6, CENTRE + 2 * side, FALL), lat, now(6), 0.0012).action == "miss"


def test_paper_strategy_targets_the_prediction_itself():
    s = PaperStrategy(RIG, ControllerConfig())
    d = s.decide(pred(3, CENTRE), Latency(0.09, 0.2), now(3), 0.0012)
    np.testing.assert_allclose(d.position_m, CENTRE)


def test_closest_approach_of_a_ray():
    # point 1 mm beside a vertical ray: 1 mm; point behind the ray's start: the distance to it
    assert closest_approach_m(np.zeros(3), np.array([0, 0, -1.0]),
                              np.array([0.001, 0, -0.5])) == pytest.approx(0.001)
    assert closest_approach_m(np.zeros(3), np.array([0, 0, -1.0]),
                              np.array([0.0, 0.003, 0.004])) == pytest.approx(0.005)


def test_intercept_miss_in_the_machine_is_a_lost_placement():
    mc = machine(max_replans=0)
    arm(mc, strategy="intercept")
    (cmd,) = acquire(mc)
    # until its trap is applied, the intercept strategy does not judge the path
    out = mc.prediction(pred(4, CENTRE + vec(0.003, 0, 0)), now(4))
    assert out.states == [] and out.traps == []
    apply(mc, cmd, now(4))
    out = mc.prediction(pred(5, CENTRE + vec(0.003, 0, 0)), now(5))
    assert [s.state for s in out.states] == [LOST, ACQUIRING]
    assert "misses the trap" in out.states[0].reason


def confirming(mc: TrappingMachine, material: str = "positive") -> m.TrapCommand:
    """Arm, acquire, apply the first trap and bring the particle into its zone."""
    arm(mc, material)
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(4))
    mc.particle(pstate(4, cmd.position_m, (0, 0, 0)), now(4))
    assert mc.state == CONFIRMING
    return cmd


def test_an_unseen_held_particle_keeps_its_trap():
    """Unseen is no evidence of a fall: beyond hold_lost_after_s the state goes on, degraded
    (the trap kept), and only beyond blind_hold_max_s is the particle lost and the array off."""
    mc = machine(lost_after_s=0.5, hold_lost_after_s=2.0, blind_hold_max_s=10.0)
    confirming(mc)
    assert mc.tick(now(4) + 10**9).states == []  # 1 s unseen: beyond lost_after_s, still in
    out = mc.tick(now(4) + 2_100_000_000)
    assert mc.state == CONFIRMING and out.traps == []
    assert "particle unseen" in out.states[0].degraded and "degraded" in out.states[0].reason
    mc.particle(pstate(40, mc.current.position_m, (0, 0, 0)), now(40))  # seen again
    assert mc.state in (CONFIRMING, HOLDING) and mc.degraded_text() == ""
    out = mc.tick(now(40) + 10_100_000_000)
    assert LOST in [s.state for s in out.states] and [t.kind for t in out.traps] == ["off"]
    assert "blind_hold_max_s" in out.states[0].reason


def test_a_particle_last_seen_leaving_its_trap_and_then_unseen_is_lost():
    """The exception to "unseen is no evidence of a fall": last seen outside the zone radius
    (inside the hysteresis) and moving away from the trap faster than leaving_speed_m_s, the
    particle left the cameras' view (a heavy bead sank out of both under its trap); beyond
    hold_lost_after_s it is lost, not held blind. Seen leaving inside the zone radius or
    slowly, it stays held (degraded)."""
    cases = [((0.0, 0.0, -1.4e-3), (0.0, 0.0, -0.01), True),   # 1.4 mm below, sinking
             ((0.0, 0.0, -1.4e-3), (0.0, 0.0, -0.002), False),  # ... at 2 mm/s
             ((0.0, 0.0, -0.8e-3), (0.0, 0.0, -0.01), False),   # inside the zone radius
             ((0.0, 0.0, -1.4e-3), (0.0, 0.0, +0.01), False)]   # coming back
    for off, vel, lost in cases:
        mc = machine(lost_after_s=0.5, hold_lost_after_s=2.0, blind_hold_max_s=600.0)
        cmd = confirming(mc)
        mc.particle(pstate(5, cmd.position_m + np.array(off), vel), now(5))
        assert mc.state == CONFIRMING
        out = mc.tick(now(5) + 2_100_000_000)
        if lost:
            assert LOST in [st.state for st in out.states]
            assert "seen leaving the trap" in out.states[0].reason
            assert "moving away at 10.0 mm/s" in out.states[0].reason
        else:
            assert mc.state == CONFIRMING and "particle unseen" in mc.degraded_text()


def test_zone_exit_has_hysteresis():
    mc = machine(servo=False, leave_factor=1.5)
    cmd = confirming(mc)
    zone = ControllerConfig().zone_radius_octahedron_m
    mc.particle(pstate(5, cmd.position_m + vec(1.3 * zone, 0, 0), (0, 0, 0)), now(5))
    assert mc.state == CONFIRMING  # outside the zone, inside 1.5 × the zone: still in
    mc.particle(pstate(6, cmd.position_m + vec(1.6 * zone, 0, 0), (0, 0, 0)), now(6))
    assert mc.state == ACQUIRING and "left the trapping zone" in mc.reason


def test_hold_servo_follows_a_drifting_particle():
    mc = machine(servo=True, servo_gain=0.5, servo_deadband_m=1e-4, servo_sag_m=-3e-4,
                 servo_period_s=0.1, rest_compensation=False)
    cmd = confirming(mc)
    trap = cmd.position_m
    # at the expected sag below the centre: inside the dead band, no move
    assert mc.particle(pstate(5, trap + vec(0, 0, -3e-4), (0, 0, 0)), now(5)).traps == []
    # drifted 0.4 mm sideways: the trap moves by gain × (p − (T + sag e_z))
    p = trap + vec(4e-4, 0, -3e-4)
    (move,) = mc.particle(pstate(6, p, (0, 0, 0)), now(6)).traps
    np.testing.assert_allclose(move.position_m, trap + 0.5 * (p - (trap + vec(0, 0, -3e-4))))
    assert move.kind == "octahedron" and move.trace.stamps[-1].stage == "controller"
    # not again before that move is applied ...
    assert mc.particle(pstate(7, p, (0, 0, 0)), now(7)).traps == []
    apply(mc, move, now(7))
    # ... then again (the zone is now around the moved trap)
    (again,) = mc.particle(pstate(8, p, (0, 0, 0)), now(8)).traps
    assert again.trap_id == move.trap_id + 1
    assert mc.details()["servo_moves"] == 2


@pytest.mark.parametrize("material,rest", [("positive", "PS"), ("negative", "PDMS")])
def test_rest_compensation_names_the_material_and_the_servo_expects_no_sag(material, rest):
    mc = machine(rest_compensation=True, servo=True, servo_deadband_m=1e-4, servo_gain=0.5)
    cmd = confirming(mc, material)
    assert cmd.params == {"rest_material": rest}
    if material == "positive":  # a particle at the commanded point needs no servo move
        assert mc.particle(pstate(5, cmd.position_m, (0, 0, 0)), now(5)).traps == []
        p = cmd.position_m + vec(0, 0, -3e-4)  # the uncompensated sag is now an error
        (move,) = mc.particle(pstate(6, p, (0, 0, 0)), now(6)).traps
        np.testing.assert_allclose(move.position_m, cmd.position_m + 0.5 * (p - cmd.position_m))
    off = mc.command(m.ControllerCommand(action="disarm"), now(7)).traps[0]
    assert off.kind == "off" and off.params == {}


def test_without_rest_compensation_no_params():
    mc = machine(rest_compensation=False)
    assert confirming(mc).params == {}


def test_no_servo_for_a_focus():
    mc = machine(servo=True)
    cmd = confirming(mc, "negative")
    out = mc.particle(pstate(5, cmd.position_m + vec(0, 0, 0.002), (0, 0, 0)), now(5))
    assert out.traps == [] and mc.state == CONFIRMING


def test_a_prediction_older_than_the_newest_state_is_never_placed() -> None:
    """States and predictions arrive on different keys: trigger 1's prediction delivered after
    trigger 3's state must not place a trap (it describes where the particle was going 2
    frames ago); trigger 3's own prediction then does."""
    mc = machine()
    arm(mc)
    for tid in (1, 2, 3):
        mc.particle(pstate(tid, pos=CENTRE + FALL * tid / 15), now(tid))
    assert mc.state == PLACING
    stale = mc.prediction(pred(1, pos=CENTRE + FALL * (1 / 15 + 0.15)), now(3))
    assert stale.traps == []
    fresh = mc.prediction(pred(3, pos=CENTRE + FALL * (3 / 15 + 0.15)), now(3))
    assert len(fresh.traps) == 1
    np.testing.assert_allclose(fresh.traps[0].position_m, CENTRE + FALL * (3 / 15 + 0.15))
