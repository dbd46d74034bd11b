"""Carrying a held particle (``move``): the speed limit, the path, the closed loop (pure
machine, simulated clock; the particle follows the applied trap with a first-order lag)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common import messages as m
from common.acoustics.geometry import ArrayGeometry
from services.controller.carry import (
    Path,
    drag_limited_speed_m_s,
    drag_n,
    speed_limit_m_s,
)
from services.controller.config import ControllerConfig
from services.controller.machine import HOLDING, LOST, MOVING, Output, TrappingMachine
from tests.test_controller_machine import (
    CENTRE,
    FRAME_NS,
    RIG,
    T0,
    acquire,
    apply,
    arm,
    hold_sequence,
    machine,
    now,
    pstate,
)

GEOM = ArrayGeometry.from_rig(RIG)

MU, RHO = RIG.medium.viscosity_pa_s, RIG.medium.density_kg_m3


def test_drag_is_stokes_at_low_reynolds_and_grows_with_schiller_naumann():
    d = 500e-6
    v = 1e-3  # Re = 0.5
    stokes = 3 * math.pi * MU * d * v
    re = RHO * v * d / MU
    assert drag_n(v, d, RHO, MU) == pytest.approx(stokes * (1 + 0.15 * re ** 0.687))
    assert drag_n(1e-5, d, RHO, MU) == pytest.approx(3 * math.pi * MU * d * 1e-5, rel=1e-2)


def test_speed_limit_balances_drag_against_the_trap_at_the_allowed_lag():
    k, lag, d = 1e-4, 1.5e-4, 400e-6
    v = drag_limited_speed_m_s(k, lag, d, RHO, MU)
    assert drag_n(v, d, RHO, MU) == pytest.approx(k * lag, rel=1e-6)
    assert 3e-3 < v < 4e-3  # Stokes alone: K δ / (3 π μ d) = 4.0 mm/s; Re ≈ 1.3 adds 18 %
    # stiffer trap → faster, less than in proportion (Re ≈ 8: drag × 1.6)
    v10 = drag_limited_speed_m_s(10 * k, lag, d, RHO, MU)
    assert 5 * v < v10 < 10 * v and drag_n(v10, d, RHO, MU) == pytest.approx(10 * k * lag)
    lim = speed_limit_m_s(k, lag, d, RHO, MU, max_step_m=3e-4, update_period_s=0.1,
                          cap_m_s=0.005)
    assert lim.by == "step" and lim.speed_m_s == pytest.approx(3e-3)
    lim = speed_limit_m_s(k, lag, d, RHO, MU, 3e-4, 0.01, 0.005)
    assert lim.by == "drag" and lim.speed_m_s == pytest.approx(v)
    assert speed_limit_m_s(1.0, lag, d, RHO, MU, 3e-4, 0.01, 0.002).by == "cap"


def test_path_projection_and_arc_length():
    p = Path(np.array([[0, 0, 0], [1e-3, 0, 0], [1e-3, 1e-3, 0]], float))
    assert p.length_m == pytest.approx(2e-3)
    np.testing.assert_allclose(p.at(1.5e-3), [1e-3, 0.5e-3, 0])
    s, d = p.project(np.array([0.5e-3, 0.2e-3, 0.0]))
    assert s == pytest.approx(0.5e-3) and d == pytest.approx(0.2e-3)


def held_machine(material: str = "positive") -> tuple[TrappingMachine, m.TrapCommand, int]:
    """A machine holding a particle at its applied trap; returns it, the trap, next trigger."""
    mc = machine(confirm_s=0.2)
    arm(mc, material)
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(3))
    hold_sequence(mc, 4, 6, cmd.position_m)
    assert mc.state == HOLDING
    return mc, cmd, 10


def move(mc: TrappingMachine, target, t_ns: int, **kw) -> m.ControllerState | str:
    out = mc.command(m.ControllerCommand(action="move", position_m=np.asarray(target, float),
                                         **kw), t_ns)
    return out.refused or out.states[-1]


def run_move(mc: TrappingMachine, start: np.ndarray, tid: int, tau_s: float = 0.03,
             lag_extra: float = 1.0, t_trans_s: float = 0.09, frames: int = 200,
             applied_log: list[np.ndarray] | None = None, rest_error_m=(0.0, 0.0, 0.0),
             sending: bool = True, dropped: list[m.TrapCommand] | None = None,
             ) -> tuple[list[np.ndarray], list[m.TrapCommand]]:
    """Simulate: the particle relaxes toward the applied trap with time constant tau_s (× a
    factor ``lag_extra`` on the step it makes); the gateway sends one trap at a time, each
    taking t_trans_s, and of those sent meanwhile keeps only the newest (as the real one; the
    ones it replaced go to ``dropped``), reporting each transfer's start (``Sending``, unless
    ``sending`` is False: a gateway without it) and its commit (``Applied``); the machine sees
    the particle every frame and ticks every 20 ms (``applied_log`` gets the applied trap's
    position at every tick). The particle rests ``rest_error_m`` from where the trap was
    commanded (a rest table made for another size; a function of the trap's position: a
    table made on the axis)."""
    p = np.array(start, float)
    applied = None
    on_wire: tuple[int, m.TrapCommand] | None = None  # (commit ns, trap)
    waiting: m.TrapCommand | None = None  # the newest sent while one is on the wire
    traps: list[m.TrapCommand] = []
    path = [p.copy()]

    def send(cmd: m.TrapCommand, t_ns: int) -> None:
        nonlocal waiting
        traps.append(cmd)
        if on_wire is None:
            start_wire(cmd, t_ns)
            return
        if waiting is not None and dropped is not None:
            dropped.append(waiting)
        waiting = cmd  # latest wins

    def start_wire(cmd: m.TrapCommand, t_ns: int) -> None:
        nonlocal on_wire
        on_wire = (t_ns + round(t_trans_s * 1e9), cmd)
        if sending:  # the next step may come with the report that this one is on the wire
            ev = m.Sending(trap_id=cmd.trap_id, t_tx_start_ns=t_ns)
            for nxt in mc.sending_event(ev, t_ns).traps:
                send(nxt, t_ns)

    t = now(tid)
    dt = 0.02
    end = t + frames * FRAME_NS
    next_frame = t
    while t < end and mc.state == MOVING:
        t += round(dt * 1e9)
        outs = []
        while on_wire is not None and on_wire[0] <= t:
            done_ns, applied = on_wire
            on_wire = None
            reply = apply(mc, applied, done_ns)  # the next step may come with the report
            if waiting is not None:  # the next goes on the wire as the last commits
                nxt, waiting = waiting, None
                start_wire(nxt, done_ns)
            for cmd in reply.traps:
                send(cmd, done_ns)
        if applied is not None:
            err = rest_error_m(applied.position_m) if callable(rest_error_m) else rest_error_m
            rest = applied.position_m + np.asarray(err, float)
            p = p + (rest - p) * (1 - math.exp(-dt / tau_s)) / lag_extra
        path.append(p.copy())
        if applied_log is not None:
            applied_log.append(start if applied is None else applied.position_m)
        outs.append(mc.tick(t))
        if t >= next_frame:
            next_frame += FRAME_NS
            tid += 1
            st = pstate(tid, p, (0, 0, 0))
            st = m.ParticleState(position_m=p.copy(), velocity_m_s=np.zeros(3),
                                 covariance=st.covariance, t_ns=t, trace=st.trace)
            outs.append(mc.particle(st, t))
        for out in outs:
            for cmd in out.traps:
                send(cmd, t)
    return path, traps


@pytest.mark.parametrize("material", ["positive", "negative"])
def test_a_held_particle_is_carried_to_the_target_at_the_limited_speed(material):
    mc, cmd, tid = held_machine(material)
    start = cmd.position_m
    target = start + np.array([0.0, 0.0, -0.010])  # 10 mm down the axis
    st = move(mc, target, now(tid))
    assert isinstance(st, m.ControllerState) and st.state == MOVING
    assert "limited by step" in st.reason
    speed = mc.details()["move"]["speed_m_s"]
    assert speed == pytest.approx(3e-4 / RIG.timing.t_trans_default_s)
    path, traps = run_move(mc, start, tid)
    assert mc.state == HOLDING and "arrived" in mc.reason
    assert mc.last_move["kept"] and mc.last_move["replans"] == 0
    np.testing.assert_allclose(traps[-1].position_m, target)
    steps = np.linalg.norm(np.diff([start] + [t.position_m for t in traps], axis=0), axis=1)
    assert steps.max() <= 3e-4 + 1e-12  # never more than one step ahead
    # on the straight path (the particle follows the trap's line)
    off = [Path(np.array([start, target])).project(q)[1] for q in path]
    assert max(off) < 1e-6
    took = mc.last_move["duration_s"]
    assert 0.010 / speed <= took <= 0.010 / speed + 2.0


def test_a_lagging_particle_holds_the_carrot_back():
    mc, cmd, tid = held_machine()
    start = cmd.position_m
    target = start + np.array([0.0, 0.0, 0.008])
    move(mc, target, now(tid))
    # a particle ten times more sluggish than the trap's step rate: the carrot waits for it
    path, traps = run_move(mc, start, tid, tau_s=0.03, lag_extra=20.0, frames=60)
    lead = [np.linalg.norm(t.position_m - start) for t in traps]
    assert mc.state == MOVING
    seen = Path(np.array([start, target]))
    got = seen.project(path[-1])[0]
    lim = 2 * 3e-4 + mc.cfg.move_allowed_lag_m + mc.details()["move"]["speed_m_s"] * (
        RIG.timing.t_trans_default_s + 0.1)
    assert lead[-1] <= got + lim + 1e-9  # never more than the lead ahead of the particle
    assert lead[-1] < 0.008 - 1e-3  # unheld, the carrot would have reached it in 2.4 s


def test_a_particle_pushed_off_the_path_is_replanned_then_held_where_it_is():
    mc, cmd, tid = held_machine()
    start = cmd.position_m
    move(mc, start + np.array([0.0, 0.0, -0.008]), now(tid))
    t = now(tid) + 10**8
    for i in range(mc.cfg.move_max_replans + 1):
        # off the (re-planned) path by 0.45 mm, alternating sides, inside the zone
        side = start + np.array([4.5e-4 * ((i + 1) % 2), 0.0, 0.0])
        st = m.ParticleState(position_m=side, velocity_m_s=np.zeros(3),
                             covariance=np.eye(6) * 1e-10, t_ns=t,
                             trace=pstate(tid + i + 1, side).trace)
        out = mc.particle(st, t)
        t += 10**8
        if i < mc.cfg.move_max_replans:
            assert mc.state == MOVING and any("re-planned" in n for n in out.notes)
            assert mc.carrier.replans == i + 1
            np.testing.assert_allclose(mc.carrier.path.points[0], side)
            for c in out.traps:
                apply(mc, c, t)
    assert mc.state == HOLDING and "move stopped" in mc.reason
    assert mc.last_move["replans"] == mc.cfg.move_max_replans
    np.testing.assert_allclose(mc.current.position_m, side)  # the trap stays where it is


def test_move_refusals_name_the_field_and_the_workspace():
    mc = machine()
    assert "no particle is held" in move(mc, CENTRE, T0)
    mc, _cmd, tid = held_machine()
    far = np.array([0.025, 0.025, 0.055])
    why = move(mc, far, now(tid))
    assert "field 'position_m' = [25.000, 25.000, 55.000] mm: outside the workspace" in why
    why = move(mc, CENTRE, now(tid), waypoints_m=np.array([CENTRE, far]))
    assert "field 'waypoints_m[1]' = [25.000, 25.000, 55.000] mm" in why
    assert "param 'spin'" in move(mc, CENTRE, now(tid), params={"spin": 1.0})
    assert "'speed_m_s' = -1.0" in move(mc, CENTRE, now(tid), params={"speed_m_s": -1.0})
    assert "'position_m' is missing" in mc.command(m.ControllerCommand(action="move"),
                                                   now(tid)).refused
    assert mc.state == HOLDING


def test_waypoints_and_the_operator_speed():
    mc, cmd, tid = held_machine()
    start = cmd.position_m
    via = start + np.array([0.002, 0.0, 0.0])
    target = via + np.array([0.0, 0.0, -0.002])
    st = move(mc, target, now(tid), waypoints_m=np.array([via]), params={"speed_m_s": 0.001})
    assert st.state == MOVING and "limited by cap" in st.reason
    _path, traps = run_move(mc, start, tid)
    assert mc.state == HOLDING
    route = Path(np.array([start, via, target]))
    # on the route, to the cross-track correction's re-aim where the particle cuts the corner
    assert max(route.project(t.position_m)[1] for t in traps) < 1e-6
    assert mc.last_move["duration_s"] >= 0.004 / 0.001


def test_a_particle_leaving_the_zone_while_carried_is_lost():
    mc, cmd, tid = held_machine()
    move(mc, cmd.position_m + np.array([0, 0, -0.005]), now(tid))
    away = cmd.position_m + np.array([0.0, 0.0, 0.003])
    out = mc.particle(pstate(tid + 1, away, (0, 0, 0)), now(tid + 1))
    assert out.states[0].state == LOST and "while carried" in out.states[0].reason
    assert mc.carrier is None and not mc.last_move["kept"]


def test_an_unseen_carried_particle_stops_the_carrot_and_is_lost_only_later():
    mc, cmd, tid = held_machine()
    move(mc, cmd.position_m + np.array([0, 0, -0.005]), now(tid))
    t = now(tid)
    seen = mc.last_state
    sent = 0
    for k in range(1, 200):  # 4 s of ticks with no new state
        t = now(tid) + k * 20_000_000
        out = mc.tick(t)
        for c in out.traps:
            apply(mc, c, t)
            sent += 1
        if (t - seen.t_ns) * 1e-9 > mc.cfg.move_stale_s + 0.05:
            assert not out.traps, "the carrot runs ahead of a particle it does not see"
    assert sent >= 1
    lead = 2 * mc.cfg.move_max_step_m + mc.cfg.move_allowed_lag_m + mc.carrier.speed_m_s * (
        RIG.timing.t_trans_default_s + mc.cfg.move_stale_s)
    assert np.linalg.norm(mc.current.position_m - seen.position_m) <= lead + 1e-9
    assert mc.state == MOVING  # 4 s unseen: still carried (move_lost_after_s = 5 s)
    out = mc.tick(seen.t_ns + round((mc.cfg.move_lost_after_s + 0.1) * 1e9))
    # unseen is no evidence of a fall: the move stops, the trap stays where it is (degraded)
    assert mc.state == HOLDING and "move stopped" in mc.reason and mc.current is not None
    assert out.traps == [] and "particle unseen" in mc.degraded_text()
    assert LOST not in [s.state for s in out.states]


def test_stiffness_scales_with_the_square_of_the_measured_amplitude():
    """The radiation force is quadratic in the field: K at amplitude A is K_design (A/A_d)²
    (the controller applies it to move_stiffness_* with the calibration's source_pa_m)."""
    from services.controller.carry import stiffness_scale

    assert stiffness_scale(35.0, 50.0) == pytest.approx(0.49)
    assert stiffness_scale(65.0, 50.0) == pytest.approx(1.69)
    with pytest.raises(ValueError, match="source_pa_m = nan"):
        stiffness_scale(float("nan"), 50.0)


# -- the speed governor (beam traps) ----------------------------------------------------


def test_the_allowed_lateral_lag_is_a_fraction_of_the_traps_own_well():
    """The governor's δ_lat is move_lag_lateral_fraction × the trap's lateral well at the
    target (common.acoustics.well): the vortex's ring is narrower than the focus's spot, so
    a vortex carry is allowed less lag (and shorter steps)."""
    from common.acoustics.well import lateral_well_radius_m

    frac = ControllerConfig().move_lag_lateral_fraction
    target = np.array([0.025, 0.03, 0.045])
    for kind in ("focus", "vortex"):
        g = ControllerConfig().governor_config(GEOM, kind, target)
        assert g.lateral_lag_m == pytest.approx(frac * lateral_well_radius_m(GEOM, kind, target))
    assert (mc_cfg_governor(target, "vortex").lateral_lag_m
            < 0.8 * mc_cfg_governor(target).lateral_lag_m)


def mc_cfg_governor(target_m: np.ndarray, kind: str = "focus"):
    return ControllerConfig().governor_config(GEOM, kind, np.asarray(target_m, float))


def test_the_governor_weighs_the_lag_against_an_ellipsoid_and_rises_only_when_it_has_shown():
    from services.controller.carry import Governor, GovernorConfig

    gc = GovernorConfig(lateral_lag_m=3e-4, axial_lag_m=6e-4, raise_factor=1.4,
                        raise_below=0.7, raise_every_s=0.25, min_speed_m_s=2e-4)
    g = Governor(gc, max_speed_m_s=3e-3, reference_m=np.zeros(3))
    assert gc.lag_ratio(np.array([3e-4, 0, 0])) == pytest.approx(1.0)
    assert gc.lag_ratio(np.array([0, 0, -6e-4])) == pytest.approx(1.0)
    assert gc.lag_ratio(np.array([1.8e-4, 2.4e-4, 0])) == pytest.approx(1.0)
    assert gc.allowed_along(np.array([0.6, 0.8, 0.0])) == pytest.approx(3e-4)
    assert gc.allowed_along(np.array([0.0, 0.0, -1.0])) == pytest.approx(6e-4)
    d45 = np.array([1.0, 0.0, -1.0]) / math.sqrt(2)
    assert gc.lag_ratio(gc.allowed_along(d45) * d45) == pytest.approx(1.0)
    z = np.zeros(3)
    # small lag: one raise per raise_every_s after the first state (the lag shows from there,
    # not from the command), never above the ceiling
    assert g.update(1e-3, z, z, now_ns=T0) == 1e-3
    v = g.update(1e-3, z, z, now_ns=T0 + 3 * 10**8)
    assert v == pytest.approx(1.4e-3)
    assert g.update(v, z, z, now_ns=T0 + 4 * 10**8) == v  # too soon
    v = 2.9e-3
    assert g.update(v, z, z, now_ns=T0 + 6 * 10**8) == pytest.approx(3e-3)
    # the particle 0.9 mm above its trap's rest point while going down: cut at once, by 1/r
    g2 = Governor(replace(gc, smoothing=1.0), 3e-3, np.zeros(3))
    v = g2.update(3e-3, np.array([0, 0, 0.0]), np.array([0, 0, 0.9e-3]), T0)
    assert v == pytest.approx(3e-3 / 1.5) and g2.cuts == 1
    # what is the lag's zero (after a re-base) is not lag
    g3 = Governor(replace(gc, smoothing=1.0), 3e-3, np.array([0, 0, 1e-3]))
    assert g3.update(1e-3, np.array([0, 0, 1e-3]), z, T0) == 1e-3  # starts the clock
    assert g3.update(1e-3, np.array([0, 0, 1e-3]), z, T0 + 10**9) > 1e-3


def test_a_slow_loop_spaces_the_raises_by_its_latency():
    """A speed change shows in the lag t_trans + the state's age after it, plus the particle's
    τ (raise_every_s): on a loaded host whose states arrive 0.3 s old the raises wait for that
    too (at a fixed 0.3 s they came before the last had shown and PS 520 µm was lost)."""
    from services.controller.carry import Governor, GovernorConfig

    gc = GovernorConfig(lateral_lag_m=2e-4, axial_lag_m=6e-4, raise_factor=1.25,
                        raise_below=0.6, raise_every_s=0.2, min_speed_m_s=2e-4)
    z = np.zeros(3)
    idle, loaded = (Governor(gc, max_speed_m_s=3e-3, reference_m=z) for _ in range(2))
    for g, loop_s in ((idle, 0.1), (loaded, 0.4)):
        assert g.update(1e-3, z, z, T0, loop_s) == 1e-3  # the clock starts
    assert idle.update(1e-3, z, z, T0 + 3 * 10**8, 0.1) == pytest.approx(1.25e-3)
    assert loaded.update(1e-3, z, z, T0 + 3 * 10**8, 0.4) == 1e-3  # not yet shown
    assert loaded.response_s() == pytest.approx(0.6)
    assert loaded.update(1e-3, z, z, T0 + 6 * 10**8, 0.4) == pytest.approx(1.25e-3)


def test_the_governor_raises_a_stiffly_held_carry_to_the_step_limit():
    """A design stiffness 500 × too low (design speed ≈ 0.6 mm/s) on a particle that follows
    within τ = 20 ms: the measured lag is small, so the speed rises to the step limit."""
    mc = machine(confirm_s=0.2, move_stiffness_focus_n_m=1e-5)
    arm(mc, "negative")
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(3))
    hold_sequence(mc, 4, 6, cmd.position_m)
    start, tid = cmd.position_m, 10
    target = start + np.array([0.010, 0.0, 0.0])
    st = move(mc, target, now(tid))
    assert "governed by the lag" in st.reason
    design = mc.details()["move"]["speed_m_s"]
    assert design < 1e-3
    run_move(mc, start, tid, tau_s=0.02, frames=300)
    assert mc.state == HOLDING and "arrived" in mc.reason
    gov = mc.last_move["governor"]
    # sideways no step is longer than the allowed lateral lag (0.19 mm at z = 40 mm)
    step_limit = mc_cfg_governor(target).lateral_lag_m / RIG.timing.t_trans_default_s
    assert 0.9 * step_limit <= gov["final_speed_m_s"] <= step_limit + 1e-12
    assert gov["cuts"] == 0 and gov["raises"] >= 4
    assert gov["history"] and all(len(h) == 6 for h in gov["history"])
    assert mc.last_move["duration_s"] < 0.5 * 0.010 / design  # at the design speed: 14 s


def test_the_governor_slows_a_sluggish_particle_to_the_allowed_lag():
    """A particle with τ = 0.4 s (the drag over a stiffness ~20 × lower than the design's) at
    the step-limited 2.0 mm/s would trail its trap by v τ ≈ 0.8 mm, four times the allowed
    0.18 mm (0.35 λ z / D at z = 40 mm): the governor slows the carry until its lag is about
    the allowed, and the particle arrives."""
    mc, cmd, tid = held_machine("negative")
    start = cmd.position_m
    target = start + np.array([0.0, 0.006, 0.0])
    move(mc, target, now(tid))
    allowed = mc_cfg_governor(target).lateral_lag_m
    # the step limit: a sideways step is at most the allowed lateral lag
    assert mc.details()["move"]["speed_m_s"] == pytest.approx(
        allowed / RIG.timing.t_trans_default_s)
    log: list[np.ndarray] = []
    path, _ = run_move(mc, start, tid, tau_s=0.4, frames=400, applied_log=log)
    assert mc.state == HOLDING and "arrived" in mc.reason and mc.last_move["kept"]
    gov = mc.last_move["governor"]
    assert gov["cuts"] >= 1
    assert gov["final_speed_m_s"] < 1.2e-3  # ≈ δ / τ ≈ 0.5-0.7 mm/s, not the 2.0 it began at
    lag = np.array(log)[:, 1] - np.array(path[1:])[:, 1]  # the applied trap − the particle
    # at the design speed it would have reached 1.3 mm; after the first cuts (2 s) it stays
    # within a step of the allowed lag
    assert lag.max() < 1.3e-3
    assert lag[100:].max() < allowed + 3e-4
    # without the governor: the same particle trails by more (the carrot's lead bounds it)
    mc2, _, tid2 = held_machine("negative")
    mc2.cfg = replace(mc2.cfg, move_governor=False)
    move(mc2, target, now(tid2))
    log2: list[np.ndarray] = []
    path2, _ = run_move(mc2, start, tid2, tau_s=0.4, frames=400, applied_log=log2)
    lag2 = np.array(log2)[:, 1] - np.array(path2[1:])[:, 1]
    assert lag2[100:].max() > 1.5 * lag[100:].max()


@pytest.mark.parametrize("material", ["positive", "negative"])
def test_a_particle_resting_off_its_trap_is_carried_onto_the_path_and_the_target(material):
    """PDMS 700 µm rests ~0.7 mm below where the 500-µm rest table aims (partial-wave twin):
    without the correction each step (and each re-plan from the particle) sank it by that much
    and the move gave up 0.45 mm off the path (0/10 in the loop). The rest error found at the
    start joins the rest offset: the particle stays on the path and rests on the target."""
    eps = np.array([0.0, 0.0, -0.7e-3])
    mc, cmd, tid = held_machine(material)
    start = cmd.position_m + eps
    hold_sequence(mc, tid, 2, start)  # seen resting ε below the trap's aim
    tid += 2
    target = start + np.array([0.0, 0.008, 0.0])
    st = move(mc, target, now(tid))
    assert "rest [0.000, 0.000, -0.700] mm from the trap's aim" in st.reason
    path, traps = run_move(mc, start, tid, tau_s=0.03, frames=300, rest_error_m=eps)
    assert mc.state == HOLDING and "arrived" in mc.reason, mc.reason
    assert mc.last_move["replans"] == 0
    off = [Path(np.array([start, target])).project(q)[1] for q in path]
    assert max(off) < 5e-5
    assert np.linalg.norm(path[-1] - target) <= mc.cfg.move_arrive_m  # arrived on it
    # aimed ε short (turned with the focus's axis, 8 mm off the array's: 0.04 mm here)
    np.testing.assert_allclose(traps[-1].position_m, target - eps, atol=5e-5)


def test_a_rest_error_that_changes_along_the_path_is_tracked_and_the_target_reached():
    """Off the axis PDMS 700 µm rests up to 0.4 mm from where the on-axis table aims, on the
    axis 0.7 mm below: carried from r = 8 mm to the axis its rest error changes by 0.4 mm.
    Without the cross-track correction and the re-aim at the end the particle ended 0.36-0.43
    mm from the target (never "arrived": 0.15 mm) and the path error was ~0.4 mm RMS in the
    loop; with them it stays within 0.1 mm of the path and arrives."""
    y0 = float(CENTRE[1]) - 0.008

    def rest_error(trap_m: np.ndarray) -> np.ndarray:  # −0.7 mm at the start, −1.1 at the end
        return np.array([0.0, 0.0, -0.3e-3 - 0.05 * (float(trap_m[1]) - y0)])

    mc, cmd, tid = held_machine("negative")
    start = cmd.position_m + rest_error(cmd.position_m)
    hold_sequence(mc, tid, 2, start)
    tid += 2
    target = start + np.array([0.0, 0.008, 0.0])
    move(mc, target, now(tid))
    path, _ = run_move(mc, start, tid, tau_s=0.05, frames=400, rest_error_m=rest_error)
    assert mc.state == HOLDING and "arrived" in mc.reason, mc.reason
    off = [Path(np.array([start, target])).project(q)[1] for q in path]
    assert max(off) < 1.0e-4
    assert np.linalg.norm(path[-1] - target) <= mc.cfg.move_arrive_m


def test_a_lag_that_persists_at_the_floor_speed_is_taken_as_a_rest_error():
    """A particle resting 0.4 mm ahead of its aim along the path: cut to the floor the 'lag'
    does not shrink (v τ ≈ 0 there), so after rebase_after states it becomes the lag's zero
    and the speed may rise again (without, the carry crept at the floor until its timeout)."""
    from services.controller.carry import Governor, GovernorConfig

    g = Governor(GovernorConfig(2e-4, 6e-4, raise_factor=1.25, raise_below=0.6,
                                raise_every_s=0.0, min_speed_m_s=2e-4, rebase_after=10),
                 3e-3, np.zeros(3))
    aim, seen = np.zeros(3), np.array([4e-4, 0.0, 0.0])
    v = 3e-3
    for k in range(40):
        v = g.update(v, aim, seen, T0 + k * FRAME_NS)
        if g.rebases:
            break
    assert g.rebases == 1 and v == pytest.approx(2e-4)
    np.testing.assert_allclose(g.reference_m, aim - seen)
    assert g.update(v, aim, seen, T0 + 50 * FRAME_NS) > v  # zero lag now: it rises


def test_the_carrot_runs_at_most_one_step_ahead_of_the_applied_trap():
    """Transfers slower than the speed assumed (a loaded machine): the carrot waits for the
    applied trap, so no applied step is longer than max_step; and the governor's ceiling
    becomes one step per measured transfer."""
    from services.controller.carry import Carrier, CarryConfig, Governor, GovernorConfig

    cfg = CarryConfig(max_step_m=2e-4, min_step_m=1e-5, replan_lag_m=1e-3,
                      allowed_lag_m=1.5e-4, replan_slowdown=0.5, max_replans=3,
                      arrive_m=1.5e-4, max_speed_m_s=5e-3)
    gov = Governor(GovernorConfig(2e-4, 6e-4, 2.0, 0.6, 0.3, 2e-4), max_speed_m_s=5e-3,
                   reference_m=np.zeros(3))
    path = Path(np.array([[0.0, 0.0, 0.04], [0.01, 0.0, 0.04]]))
    c = Carrier(path, 4e-3, cfg, started_ns=T0, t_cmd_ns=T0, governor=gov)
    placed = []
    for k in range(1, 40):  # 20 ms ticks, the particle on the carrot, nothing applied
        t = T0 + k * 20_000_000
        action, point = c.next_point(path.at(c.s_cmd_m), t, 0.05)
        if action == "place":
            c.placed_s_m[100 + len(placed)] = c.s_cmd_m
            placed.append(point)
    assert placed and c.s_cmd_m == pytest.approx(cfg.max_step_m)  # one step, then it waits
    # the step is applied after a 200-ms transfer: the ceiling is 0.2 mm / 0.2 s = 1 mm/s
    tid = max(c.placed_s_m)
    c.applied(tid, T0, T0 + 200_000_000)
    assert c.s_applied_m == pytest.approx(cfg.max_step_m)
    assert gov.max_speed_m_s == pytest.approx(1e-3) and c.speed_m_s <= 1e-3 + 1e-12
    action, point = c.next_point(path.at(c.s_cmd_m), T0 + 10**9, 0.05)
    assert action == "place" and c.s_cmd_m <= 2 * cfg.max_step_m + 1e-12
    # a trap of another carry, or an older one, changes nothing
    c.applied(7, T0, T0 + 10**6)
    c.applied(100, T0, T0 + 10**6)
    assert c.s_applied_m == pytest.approx(cfg.max_step_m)
    assert gov.max_speed_m_s == pytest.approx(1e-3)


def test_a_carry_along_z_follows_the_rest_height_s_depth_slope():
    """Under a beam trap the particle rests higher above the centre the higher the centre
    (plan.REST_HEIGHT_SLOPE_OF_MODEL, 0.073 per mm for the PS vortex): a learning controller
    carrying it 8 mm down moves the centre 1 / (1 + slope) of each step, so it comes to rest on
    the target; aimed with the constant offset learned at the start, it ended 0.58 mm past it
    (and needed the end's re-aims)."""
    from common.acoustics.plan import rest_height_slope
    from tests.test_controller_learning import pw_machine

    slope = rest_height_slope("positive", "partial-wave")
    mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    arm(mc, "positive")
    (cmd,) = acquire(mc, pos=CENTRE + np.array([0.0, 0.0, 0.006]))
    apply(mc, cmd, now(3))
    c0, h0 = cmd.position_m.copy(), float(mc.rest_offset[2])

    def rest_error(centre_m: np.ndarray) -> np.ndarray:  # height above the centre, m
        return np.array([0.0, 0.0, h0 + slope * (float(centre_m[2]) - float(c0[2]))])

    start = c0 + rest_error(c0)
    hold_sequence(mc, 4, 8, start)
    assert mc.state == HOLDING, mc.reason
    target = start - np.array([0.0, 0.0, 0.008])
    move(mc, target, now(12))
    path, _ = run_move(mc, start, 12, tau_s=0.05, frames=400, rest_error_m=rest_error)
    assert mc.state == HOLDING and "arrived" in mc.reason, mc.reason
    assert min(q[2] for q in path) >= target[2] - 1e-4  # never more than 0.1 mm past it
    assert "0 end corrections" in mc.reason


def test_the_next_step_goes_out_with_the_report_that_the_last_was_applied():
    """A carry's step period is the transfer plus the loop's turn-around: the next step is
    commanded in reply to the gateway's report, not on the controller's next 20-ms tick, so
    the trap moves one step per transfer (the governor's ceiling is that rate)."""
    mc, cmd, tid = held_machine("negative")
    start = cmd.position_m
    st = move(mc, start + np.array([0.0, 0.008, 0.0]), now(tid))
    assert isinstance(st, m.ControllerState) and st.state == MOVING
    t = now(tid) + 100_000_000
    first = mc.tick(t).traps
    assert len(first) == 1
    t += 81_000_000  # its transfer ends between two ticks
    seen = pstate(tid + 1, start, (0, 0, 0))
    mc.particle(m.ParticleState(position_m=start.copy(), velocity_m_s=np.zeros(3),
                                covariance=seen.covariance, t_ns=t - 5_000_000,
                                trace=seen.trace), t - 4_000_000)
    reply = apply(mc, first[0], t)
    assert len(reply.traps) == 1 and reply.traps[0].trap_id > first[0].trap_id
    assert mc.tick(t + 1_000_000).traps == []  # and the tick does not send it again


def _sending(mc: TrappingMachine, cmd: m.TrapCommand, t_ns: int) -> Output:
    return mc.sending_event(m.Sending(trap_id=cmd.trap_id, t_tx_start_ns=t_ns), t_ns)


@pytest.mark.parametrize("pipeline", [True, False])
def test_the_next_step_goes_out_while_the_last_is_on_the_wire(pipeline):
    """With ``move_pipeline`` the next step is commanded once the gateway has reported the
    last one's transfer begun (Sending) and it is due to commit within
    ``move_pipeline_lead_s`` (a transfer after the report): it waits in the gateway's free
    slot and goes on the wire as the last commits, so the loop's turn-around (12 ms of 87 in
    the twin) leaves the step period. Never two waiting (the slot would drop one and the trap
    would jump two steps): no step before the report for the last one, however many ticks,
    states or reports of older ones come; and each is at most one step beyond the one on the
    wire. Off: nothing until the last is applied."""
    mc, cmd, tid = held_machine("negative")
    mc.cfg = replace(mc.cfg, move_pipeline=pipeline)
    lead_ns = round(mc.cfg.move_pipeline_lead_s * 1e9)
    transfer_ns = round(RIG.timing.t_trans_default_s * 1e9)  # no estimate, no transfer yet
    start = cmd.position_m
    st = move(mc, start + np.array([0.0, 0.008, 0.0]), now(tid))
    assert isinstance(st, m.ControllerState) and st.state == MOVING
    t = now(tid) + 100_000_000
    (first,) = mc.tick(t).traps
    t_on = t + 7_000_000  # the report that it is on the wire
    due = t_on + transfer_ns  # when it should commit
    seen = pstate(tid + 1, start, (0, 0, 0))

    def state(at_ns: int) -> m.ParticleState:
        return m.ParticleState(position_m=start.copy(), velocity_m_s=np.zeros(3),
                               covariance=seen.covariance, t_ns=at_ns, trace=seen.trace)

    assert _sending(mc, first, t_on).traps == []  # due a whole transfer later
    assert mc.particle(state(t_on + 10_000_000), t_on + 15_000_000).traps == []
    early = due - lead_ns - 10_000_000
    assert mc.tick(early).traps == []
    if not pipeline:
        assert mc.tick(due - lead_ns + 1_000_000).traps == []
        return
    (second,) = mc.tick(due - lead_ns + 1_000_000).traps
    assert second.trap_id > first.trap_id
    # a step of the carrot's speed over one transfer, not of the 7 ms since the last command
    gap = np.linalg.norm(second.position_m - first.position_m)
    assert 0.5 * mc.carrier.speed_m_s * transfer_ns * 1e-9 < gap <= mc.cfg.move_max_step_m
    # nothing more until the second is on the wire: ticks, states, the first's report again
    assert mc.particle(state(due - 5_000_000), due - 4_000_000).traps == []
    assert mc.tick(due + 10_000_000).traps == []
    assert _sending(mc, first, due + 11_000_000).traps == []
    assert apply(mc, first, due + 12_000_000).traps == []  # the second is not on the wire yet
    t2 = due + 13_000_000
    assert _sending(mc, second, t2).traps == []
    (third,) = mc.tick(t2 + transfer_ns - lead_ns + 1_000_000).traps
    assert np.linalg.norm(third.position_m - second.position_m) <= mc.cfg.move_max_step_m


def test_a_pipelined_carry_drops_no_step_and_the_array_never_jumps_more_than_one():
    """The whole carry against a gateway that reports Sending and keeps only the newest of
    the holograms waiting: none is dropped, the array's steps are at most ``move_max_step_m``,
    and the particle arrives."""
    mc, cmd, tid = held_machine("negative")
    mc.cfg = replace(mc.cfg, move_pipeline=True)
    start = cmd.position_m
    target = start + np.array([0.0, 0.008, 0.0])
    move(mc, target, now(tid))
    dropped: list[m.TrapCommand] = []
    log: list[np.ndarray] = []
    _, traps = run_move(mc, start, tid, applied_log=log, dropped=dropped)
    assert mc.state == HOLDING and "arrived" in mc.reason
    assert dropped == [] and len(traps) > 20
    jumps = np.linalg.norm(np.diff(np.array(log), axis=0), axis=1)
    assert jumps.max() <= mc.cfg.move_max_step_m + 1e-12


@pytest.mark.parametrize("follows", [True, False])
def test_the_rest_offset_turns_with_the_beam_of_a_carried_focus(follows):
    """Under a focus steered off the array's axis the particle rests along the tilted beam and
    is pushed out by the weight's share across it (common.acoustics.beam). The plant here
    does: 3 mm up the beam's axis, κ = W/K = 0.8 mm. Caught and held 8 mm off the array's
    axis (the beam tilted 3.4°) and carried 8 mm to it, the controller that turns the offset
    with the beam, and reads κ from where the particle rested at the start, aims the last step
    so that it rests on the target and arrives with no re-aim at the end; keeping the offset
    as learned, the last step rests it (3 + 0.8) mm × sin 3.4° ≈ 0.22 mm past the target (in
    the twin: PDMS 700 µm, 0.3 mm, and 0.7 s of a 6-s carry to re-aim)."""
    from common.acoustics.beam import beam_axis

    mc = machine(confirm_s=0.2, rest_follows_beam=follows)
    geom = mc.geom

    def rest_error(centre_m: np.ndarray) -> np.ndarray:  # 3 mm up the beam, κ 0.8 mm
        b = beam_axis(geom, centre_m)
        return 3.0e-3 * b - 0.8e-3 * (np.array([0.0, 0.0, 1.0]) - b[2] * b)

    arm(mc, "negative")
    (cmd,) = acquire(mc, pos=CENTRE + np.array([0.0, -0.008, 0.0]))
    apply(mc, cmd, now(3))
    start = cmd.position_m + rest_error(cmd.position_m)
    hold_sequence(mc, 4, 6, start)
    assert mc.state == HOLDING
    tid = 10
    target = start + np.array([0.0, 0.008, 0.0])
    move(mc, target, now(tid))
    _, traps = run_move(mc, start, tid, tau_s=0.05, frames=400, rest_error_m=rest_error)
    assert mc.state == HOLDING and "arrived" in mc.reason, mc.reason
    fixes = int(mc.reason.split(" re-plans, ")[1].split()[0])
    last_carried = traps[-1 - fixes]  # the carry's last step, before any re-aim at the end
    rest_there = last_carried.position_m + rest_error(last_carried.position_m)
    miss = float(np.linalg.norm(rest_there - target))
    if follows:
        assert fixes == 0 and miss < 2e-5
        assert mc.offset_kappa == pytest.approx(0.8e-3, rel=1e-6)
    else:
        assert 1.9e-4 < miss < 2.6e-4


def test_the_lag_is_against_the_trap_the_particle_followed_when_its_frame_was_taken():
    """The trap on the array at the frame's capture, not a newer one committed while the frame
    was on its way; but a particle already nearer a later trap's rest point followed that one
    (the twin on a loaded machine applies a hologram at an earlier simulated time than its
    commit's stamp: the carry read two steps of negative lag and was cut to the floor)."""
    mc, cmd, tid = held_machine("negative")
    move(mc, cmd.position_m + np.array([0.0, 0.008, 0.0]), now(tid))
    traps = []
    for k in range(3):  # three steps of 0.2 mm committed 80 ms apart
        pos = cmd.position_m + np.array([0.0, 2e-4 * (k + 1), 0.0])
        trap = mc._command("focus", pos, None, Output())
        apply(mc, m.TrapCommand(trap_id=trap.trap_id, kind="focus", position_m=pos),
              now(tid) + (k + 1) * 80_000_000)
        traps.append(trap)
    t_between = now(tid) + 120_000_000  # after the first commit, before the second
    behind = traps[0].rest_point_m - np.array([0.0, 5e-5, 0.0])
    assert mc._trap_felt(t_between, behind) is traps[0]
    ahead = traps[2].rest_point_m + np.array([0.0, 1e-5, 0.0])
    assert mc._trap_felt(t_between, ahead) is traps[2]
    assert mc._trap_felt(now(tid) + 10**9, behind) is traps[2]  # after all: the last only
    assert mc._trap_felt(None, behind) is None
