"""Learning where an unknown particle rests (``rest_learning``): the trap centre moves so that
the particle rests on the target, converging without overshoot, bounded (pure machine; the
particle rests at centre + b for a b the controller is not told)."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from common import messages as m
from common.acoustics.plan import rest_height_prior_m
from services.controller.config import ControllerConfig
from services.controller.learning import relaxation_rest, zone_offset
from services.controller.machine import HOLDING, TrappingMachine
from tests.test_controller_machine import RIG, acquire, apply, arm, machine, now, pstate


def hold_in(mc: TrappingMachine, b: np.ndarray,
            material: str = "positive") -> tuple[m.TrapCommand, int]:
    """Arm ``mc``, catch, and feed the particle at rest at the first trap's centre + ``b``
    until it is held; returns that trap command and the next trigger."""
    arm(mc, material)
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(3))
    tid = 4
    while mc.state != HOLDING and tid < 40:
        mc.particle(pstate(tid, cmd.position_m + b, (0, 0, 0)), now(tid))
        tid += 1
    assert mc.state == HOLDING
    return cmd, tid


def held(b: np.ndarray, **cfg) -> tuple[TrappingMachine, np.ndarray, int]:
    mc = machine(confirm_s=0.2, rest_learning=True, rest_compensation=False, **cfg)
    cmd, tid = hold_in(mc, b)
    return mc, cmd.position_m.copy(), tid


def apply_due(mc: TrappingMachine, pending: list[tuple[int, m.TrapCommand]], t: int,
              centre: np.ndarray) -> np.ndarray:
    """Apply the sent traps whose time ``due`` (ns) has come by ``t``; returns the centre of
    the field applied now (the last one applied, else ``centre``)."""
    for due, cmd in list(pending):
        if due <= t:
            apply(mc, cmd, due)
            centre = cmd.position_m.copy()
            pending.remove((due, cmd))
    return centre


def run(mc: TrappingMachine, b: np.ndarray, tid: int, frames: int, noise_m: float = 0.0,
        seed: int = 0) -> tuple[list[float], int]:
    """The particle rests at the applied centre + b (+ noise); each trap applied 0.1 s after
    it was sent. Returns the error to the target per frame and the next trigger."""
    rng = np.random.default_rng(seed)
    centre = mc.current.position_m.copy()
    pending: list[tuple[int, m.TrapCommand]] = []
    errors = []
    for _ in range(frames):
        t = now(tid)
        centre = apply_due(mc, pending, t, centre)
        p = centre + b + rng.normal(0.0, noise_m, 3)
        out = mc.particle(pstate(tid, p, (0, 0, 0)), t)
        pending += [(t + 100_000_000, c) for c in out.traps]
        errors.append(float(np.linalg.norm(centre + b - mc.target_m)))
        tid += 1
    return errors, tid


@pytest.mark.parametrize("b", [np.array([44e-6, 1e-6, -271e-6]),   # PS in the octahedron
                               np.array([0.0, 0.0, 8e-4])])         # a bead far above it
def test_the_particle_comes_to_rest_on_the_target_without_overshoot(b):
    mc, target, tid = held(b)
    errors, _ = run(mc, b, tid, 45)  # 3 s at 15 FPS
    np.testing.assert_allclose(mc.target_m, target)  # the target itself never moves
    assert errors[0] == pytest.approx(np.linalg.norm(b))
    assert errors[-1] <= mc.cfg.learn_deadband_m + 1e-9
    assert all(b2 <= a2 + 1e-9 for a2, b2 in itertools.pairwise(errors)), \
        "the error never grows: no overshoot, no oscillation"
    np.testing.assert_allclose(mc.rest_offset, b, atol=mc.cfg.learn_deadband_m)
    assert mc.details()["learn_updates"] >= 1
    st = mc.snapshot(now(tid))
    np.testing.assert_allclose(st.target_m, target)


def test_noise_does_not_make_it_wander():
    b = np.array([0.0, 0.0, -3e-4])
    mc, _target, tid = held(b)
    errors, _ = run(mc, b, tid, 150, noise_m=3e-5, seed=3)  # 10 s, 30 µm noise per axis
    assert max(errors[60:]) < 6e-5


def test_the_offset_is_bounded_and_never_winds_up():
    b = np.array([0.0, 0.0, 1.1e-3])  # rests 1.1 mm off; the offset is capped at 0.6 mm
    mc, _target, tid = held(b, learn_max_offset_m=6e-4)
    run(mc, b, tid, 90)
    assert np.linalg.norm(mc.rest_offset) == pytest.approx(mc.cfg.learn_max_offset_m)
    assert mc.details()["learn_clamps"] >= 1
    lo, hi = np.asarray(RIG.workspace.min_m), np.asarray(RIG.workspace.max_m)
    assert np.all(mc.current.position_m >= lo) and np.all(mc.current.position_m <= hi)


def test_nothing_is_learned_while_the_particle_moves_or_when_switched_off():
    b = np.array([0.0, 0.0, -3e-4])
    mc, target, tid = held(b)
    for k in range(20):  # moving at 5 mm/s: not at rest
        mc.particle(pstate(tid + k, target + b, (0, 0, 0.005)), now(tid + k))
    assert mc.learn_updates == 0
    mc = machine(confirm_s=0.2)  # default: rest_learning off
    arm(mc)
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(3))
    for k in range(4, 40):
        out = mc.particle(pstate(k, cmd.position_m + b, (0, 0, 0)), now(k))
        assert not out.traps


def test_at_the_workspace_edge_the_target_moves_instead_of_winding_up():
    b = np.array([0.0, 0.0, -3e-4])  # rests below the centre; caught at the workspace's top
    top = RIG.workspace.max_m[2]
    # no rest window: the catch point itself is the target (with one it is lowered first,
    # below), so the centre meets the workspace's edge
    mc = machine(confirm_s=0.2, rest_learning=True, rest_compensation=False,
                 learn_window_above_m=0.0, learn_window_below_m=0.0)
    arm(mc)
    (cmd,) = acquire(mc, pos=np.array([0.025, 0.025, top - 1e-4]), vel=(0, 0, 0))
    apply(mc, cmd, now(3))
    tid = 4
    while mc.state != HOLDING and tid < 40:
        mc.particle(pstate(tid, cmd.position_m + b, (0, 0, 0)), now(tid))
        tid += 1
    errors, _ = run(mc, b, tid, 60)
    assert mc.current.position_m[2] == pytest.approx(top)  # the centre stays inside
    assert errors[-1] <= mc.cfg.learn_deadband_m + 1e-9  # it rests on the (moved) target
    np.testing.assert_allclose(mc.rest_offset, b, atol=mc.cfg.learn_deadband_m)
    assert mc.target_m[2] == pytest.approx(top + b[2], abs=mc.cfg.learn_deadband_m)
    assert "clamped into the workspace" in mc.details()["last_note"]


def run_lagging(mc: TrappingMachine, b: np.ndarray, tid: int, frames: int, tau_s: float,
                delay_s: float = 0.1) -> list[np.ndarray]:
    """A slow plant: after each applied move the particle relaxes to centre + b with time
    constant ``tau_s`` (first order: a soft trap in viscous water, τ = 3πμd / K), and reports
    its true velocity; each trap is applied ``delay_s`` after it was sent. Returns the learned
    offset after every frame."""
    from tests.test_controller_machine import FRAME_NS
    dt = FRAME_NS * 1e-9
    centre = mc.current.position_m.copy()
    p = centre + b
    pending: list[tuple[int, m.TrapCommand]] = []
    offsets = []
    for _ in range(frames):
        t = now(tid)
        centre = apply_due(mc, pending, t, centre)
        goal = centre + b
        p_new = goal + (p - goal) * np.exp(-dt / tau_s)
        v = (p_new - p) / dt
        p = p_new
        out = mc.particle(pstate(tid, p, v), t)
        pending += [(t + round(delay_s * 1e9), c) for c in out.traps]
        offsets.append(mc.rest_offset.copy())
        tid += 1
    return offsets


@pytest.mark.parametrize("tau_s", [0.05, 0.4, 1.5])
def test_a_slow_plant_does_not_make_it_overshoot_or_oscillate(tau_s):
    """The particle takes τ to reach its new rest point (τ = 3πμd/K: 40 ms for PS 400 in the
    octahedron at 40 Pa·m, 10× that for a trap 10× softer, more with the locator's filter):
    samples taken while it still creeps toward the old rest point must not be integrated a
    second time, whatever τ (a fixed settle time alone would, for τ ≫ learn_settle_s)."""
    b = np.array([0.0, 0.0, 6e-4])
    mc, _target, tid = held(b)
    offsets = np.array(run_lagging(mc, b, tid, 15 * 20, tau_s))[:, 2]  # 20 s
    band = mc.cfg.learn_deadband_m
    # the offset approaches b from below and never passes it (no overshoot) ...
    assert np.all(offsets <= b[2] + band), f"overshoot to {offsets.max() * 1e6:.0f} µm"
    assert np.all(np.diff(offsets) >= -1e-12), "the offset reversed: oscillation"
    # ... and gets there (within the dead band and the plant's remaining creep)
    assert offsets[-1] == pytest.approx(b[2], abs=2 * band)


def test_relaxation_rest_finds_where_a_creeping_particle_will_stop():
    """p(t) = p∞ + B e^{−t/τ} sampled at 15 frames/s for 0.7 s with 3 µm of noise: the fit's
    p∞ is within 30 µm for τ = 0.2-0.6 s, where the mean of the last four states is 40-330 µm
    short; a particle at rest gives its mean (or None: the caller keeps its mean); too few
    states, or a τ longer than the states' span (a decay not yet seen: it cannot be told from
    a drift), give None."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 0.7, 1 / 15)
    p_inf = np.array([0.0187, 0.0139, 0.0480])
    step = np.array([0.0, 2e-4, -6e-4])
    for tau in (0.2, 0.4, 0.6):
        p = p_inf - np.outer(np.exp(-t / tau), step) + rng.normal(0.0, 3e-6, (t.size, 3))
        fit = relaxation_rest(t, p)
        assert fit is not None, tau
        assert np.linalg.norm(fit[0] - p_inf) < 30e-6, (tau, fit)
        assert fit[1] == pytest.approx(tau, rel=0.35)
        assert np.linalg.norm(p[-4:].mean(axis=0) - p_inf) > 35e-6
    still = p_inf + rng.normal(0.0, 3e-6, (t.size, 3))
    fit = relaxation_rest(t, still)
    assert fit is None or np.linalg.norm(fit[0] - p_inf) < 6e-6  # None: the caller's mean
    assert relaxation_rest(t[:5], still[:5]) is None
    slow = p_inf - np.outer(np.exp(-t / 3.0), step)
    assert relaxation_rest(t, slow) is None


def test_extrapolating_the_creep_measures_the_rest_error_without_the_creep_counted_twice():
    """A soft trap (τ = 0.5 s, like PDMS 500 µm 10 mm off the axis under the focus): each
    unclamped update is gain × the rest error it measured. With the rest point extrapolated
    from the creep that error is within 10 % (+ 5 µm) of the true remaining error b − offset;
    the plain mean of at-rest states, taken while the particle still creeps, overstates it by
    more (the creep the last step already corrected, counted again: in the loop the particle
    then came to rest 0.1-0.15 mm past its target)."""
    b = np.array([0.0, 0.0, 6e-4])
    worst = {}
    for extrapolate in (True, False):
        mc, _target, tid = held(b, learn_extrapolate=extrapolate)
        offsets = np.array(run_lagging(mc, b, tid, 15 * 8, 0.5))[:, 2]
        assert np.all(offsets <= b[2] + mc.cfg.learn_deadband_m)
        changes = [(offsets[i - 1], offsets[i]) for i in range(1, len(offsets))
                   if offsets[i] != offsets[i - 1]]
        rel = [abs((new - old) / mc.cfg.learn_gain - (b[2] - old)) / (b[2] - old)
               for old, new in changes
               if new - old < mc.cfg.learn_max_step_m - 1e-9 and b[2] - old > 5e-5]
        assert rel, changes
        worst[extrapolate] = max(rel)
        if extrapolate:
            assert mc.learn_extrapolated >= 1
    assert worst[True] < 0.1, worst
    assert worst[False] > worst[True], worst


# -- a beam trap under the partial-wave model: the particle rests mm above the centre ---------

PW_RIG = replace(RIG, array=replace(RIG.array, force_model="partial-wave"))


def pw_machine(**cfg) -> TrappingMachine:
    mc = TrappingMachine(PW_RIG, ControllerConfig(**cfg), first_trap_id=100)
    for dep in ("locator", "hologram", "gateway"):
        mc.dependency(dep, True, now(0))
    return mc


def test_zone_offset_is_the_distance_to_the_rest_window():
    """The zone is a capsule: the ball of the zone radius about the vertical segment from
    ``below`` under to ``above`` over the expected rest point."""
    e = np.array([0.02, 0.02, 0.04])
    cases = [((1e-4, 0, 3e-3), 1e-3, 4.5e-3, (1e-4, 0, 0)),        # in the segment's reach
             ((0, 0, 5e-3), 1e-3, 4.5e-3, (0, 0, 5e-4)),           # above its top
             ((0, 2e-4, -1.5e-3), 1e-3, 4.5e-3, (0, 2e-4, -5e-4)),  # below its bottom
             ((3e-4, 0, 2e-3), 0.0, 0.0, (3e-4, 0, 2e-3))]         # no window: a ball
    for d, below, above, want in cases:
        np.testing.assert_allclose(zone_offset(e + np.array(d), e, below, above), want,
                                   atol=1e-15)


@pytest.mark.parametrize("height_m", [0.9e-3, 1.8e-3, 3.2e-3, 4.2e-3])
def test_a_particle_resting_mm_above_the_vortex_is_held_and_brought_to_the_target(height_m):
    """Under the partial-wave model the planned vortex rests PS 1.8-3.2 mm above its focus
    (docs/acoustics.md §9.9) and a dense bead 0.9 mm: the catch places the focus the prior
    2.5 mm below the point the particle should rest on, the zone admits the rest window on the
    trap's vertical, and the beam trap's step limit brings the particle onto the target in a
    few updates (15 FPS, each trap applied 0.1 s after it is sent, a plant with τ = 0.2 s:
    3πμd/K for PS 400 µm at K ≈ 20 µN/m), the error never growing."""
    b = np.array([0.0, 0.0, height_m])
    mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    cmd, tid = hold_in(mc, b)
    assert cmd.kind == "vortex" and "rest_material" not in cmd.params
    target = mc.target_m.copy()
    prior = rest_height_prior_m("positive", "partial-wave")
    np.testing.assert_allclose(target, cmd.position_m + np.array([0.0, 0.0, prior]))
    offsets = np.array(run_lagging(mc, b, tid, 15 * 3, tau_s=0.2))[:, 2]  # 3 s of holding
    assert mc.state == HOLDING
    gap = np.abs(offsets - height_m)
    # past the rest point by at most what the follow check lets through (learning.py: the
    # creep a step may leave, ≤ max(tolerance × step, dead band), times the gain; the first
    # step is the prior's whole error), and never oscillating back out
    cfg = mc.cfg
    first = abs(height_m - prior)
    bound = cfg.learn_gain * max(cfg.learn_follow_tolerance * first, cfg.learn_deadband_m)
    assert np.all((offsets - height_m) * np.sign(height_m - prior) <= bound + 1e-12), "overshoot"
    assert np.all(np.diff(gap)[1:] <= bound + 1e-12)
    assert gap[-1] <= 1e-4, f"{gap[-1] * 1e6:.0f} µm from the target after 3 s of holding"
    np.testing.assert_allclose(mc.target_m, target)


def test_without_learning_a_particle_resting_that_high_is_never_confirmed():
    b = np.array([0.0, 0.0, 3.0e-3])
    mc = pw_machine(confirm_s=0.2, rest_compensation=False)
    arm(mc)
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(3))
    for tid in range(4, 30):
        mc.particle(pstate(tid, cmd.position_m + b, (0, 0, 0)), now(tid))
    assert mc.state != HOLDING


def test_a_particle_that_falls_out_of_the_window_is_lost():
    """The window is on the trap's vertical, not a wider ball: 1.5 mm to the side, or below
    the window, the particle is out of the zone."""
    b = np.array([0.0, 0.0, 2.5e-3])
    for leaves in (np.array([2.0e-3, 0.0, 2.5e-3]), np.array([0.0, 0.0, -3.0e-3])):
        mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
        cmd, tid = hold_in(mc, b)
        mc.particle(pstate(tid, cmd.position_m + leaves, (0, 0, 0)), now(tid))
        assert mc.state != HOLDING and "left the trapping zone" in mc.reason


def test_a_restarted_controller_resumes_with_the_learned_offset():
    """The gateway reports the committed centre and the last ControllerState (its target):
    the offset it was placed under is target − centre, so the particle resting on the target
    is confirmed in it again (and learning goes on from there). (The octahedron's zone is a
    ball, no rest window: the particle rests within its radius of the centre.)"""
    b = np.array([0.0, 0.0, 6e-4])
    mc, target, tid = held(b)
    run(mc, b, tid, 45)
    centre = mc.current.position_m.copy()
    np.testing.assert_allclose(centre + mc.rest_offset, target, atol=1e-12)
    again = machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    committed = {"trap_id": mc.current.trap_id, "kind": mc.current.kind,
                 "position_m": centre.tolist(), "enabled": True}
    last = {"state": HOLDING, "material": "positive", "strategy": "paper",
            "target_m": target.tolist(), "attempts": 1}
    again.resume(committed, last, now(tid))
    np.testing.assert_allclose(again.rest_offset, mc.rest_offset)
    for k in range(tid, tid + 10):
        again.particle(pstate(k, centre + b, (0, 0, 0)), now(k))
    assert again.state == HOLDING


def test_a_catch_near_the_top_rests_the_particle_where_both_cameras_see_it():
    """Learning: the point the particle should rest on is kept learn_window_above_m below the
    workspace's top (the cameras' common view with margin), so that a particle resting
    anywhere in the window is still seen by both cameras and can be confirmed."""
    top = PW_RIG.workspace.max_m[2]
    mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    arm(mc)
    (cmd,) = acquire(mc, pos=np.array([0.025, 0.025, top - 2e-4]), vel=(0, 0, 0))
    assert mc.target_m[2] == pytest.approx(top - mc.cfg.learn_window_above_m)
    prior = rest_height_prior_m("positive", "partial-wave")
    assert cmd.position_m[2] == pytest.approx(mc.target_m[2] - prior)


def test_a_small_last_step_counts_as_followed_within_what_the_rest_point_resolves():
    """A 70 µm step the particle has followed to within 15 µm: below the 20 µm floor (the
    dead band, what a mean of locator states resolves) it has arrived; at 10 % of the step
    alone (7 µm) it would wait for the timeout."""
    from services.controller.learning import Follow
    step = np.array([0.0, 0.0, -7e-5])
    f = Follow(np.array([0.02, 0.02, 0.04]), step, now(0))
    rest = f.expected_m - step / np.linalg.norm(step) * 1.5e-5  # 15 µm short along the step
    assert f.followed(rest, now(3), 0.1, 5.0) == ""
    assert f.followed(rest, now(3), 0.1, 5.0, floor_m=2e-5) == "arrived"
    assert f.followed(rest, now(3) + 5 * 10**9, 0.1, 5.0) == "timeout"


def test_a_rest_point_that_moves_more_than_the_centre_is_still_learned_in_time():
    """Under a beam trap the particle's height above the focus grows with the focus's depth:
    lowering the centre by Δ lowers the rest point by 1.1 Δ (PDMS 500 µm at z ≈ 45 mm; PS in
    the vortex 1.08 Δ). Each step then arrives beyond where it was expected, and the next one
    may point back: it must be measured from where the particle rests, not wait for the
    follow timeout (5 s). Exaggerated here to 1.8 Δ, so that at gain 0.7 every step
    overshoots by a quarter of the error (0.7 × 1.8 = 1.26) and the next points back while
    the error is still large: measured from the expected point instead, the second step
    waits for the timeout. (A rest point moving less than 0.9 Δ waits until its creep shows
    it stopped: the check alone cannot tell it from one still creeping, the slow-plant test is
    why; test_a_particle_that_stops_short_of_a_correction_is_corrected_again_in_time.)"""
    gain_on_centre = 1.8
    prior = rest_height_prior_m("negative", "partial-wave")
    b0 = np.array([0.0, 0.0, prior + 1.2e-3])  # rests 1.2 mm above the prior's point
    mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    cmd, tid = hold_in(mc, b0, "negative")
    c0 = cmd.position_m.copy()
    held_tid, centre, pending = tid, c0.copy(), []
    for _ in range(15 * 3):  # 3 s of holding at 15 FPS, each trap applied 0.1 s after
        t = now(tid)
        centre = apply_due(mc, pending, t, centre)
        rest = c0 + b0 + gain_on_centre * (centre - c0)  # d rest / d centre
        out = mc.particle(pstate(tid, rest, (0, 0, 0)), t)
        pending += [(t + 100_000_000, c) for c in out.traps]
        tid += 1
    err = float(np.linalg.norm(rest - mc.target_m))
    assert err <= 5e-5, f"{err * 1e6:.0f} µm from the target {(tid - held_tid) / 15:.0f} s after"


@pytest.mark.parametrize("stopped", [True, False])
def test_a_particle_that_stops_short_of_a_correction_is_corrected_again_in_time(stopped):
    """The rest point moves only 0.7 × the centre's step (over an imperfect array PDMS 700 µm
    moved 0.29 mm for a 0.41-mm step and rested 0.24 mm under its target for the rest of the
    hold): the follow check waits for 90 % of the step or its 5-s timeout. With
    ``learn_follow_stopped`` a particle whose creep has decayed (the relaxation fit's end point
    within the dead band of where it rests) has followed as far as it will, and the next
    correction comes (τ = 0.2 s: four in the 3 s after holding, 0.11 mm from the target);
    without it one, and 0.5 mm from the target, waiting."""
    from tests.test_controller_machine import FRAME_NS
    gain_on_centre, tau_s = 0.7, 0.2
    prior = rest_height_prior_m("negative", "partial-wave")
    b0 = np.array([0.0, 0.0, prior - 1.0e-3])  # rests 1 mm below the prior's point
    mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False,
                    learn_follow_stopped=stopped)
    cmd, tid = hold_in(mc, b0, "negative")
    c0 = cmd.position_m.copy()
    centre, pending = c0.copy(), []
    p = c0 + b0
    dt = FRAME_NS * 1e-9
    for _ in range(15 * 3):  # 3 s of holding at 15 FPS, each trap applied 0.1 s after
        t = now(tid)
        centre = apply_due(mc, pending, t, centre)
        goal = c0 + b0 + gain_on_centre * (centre - c0)
        p_new = goal + (p - goal) * np.exp(-dt / tau_s)
        v, p = (p_new - p) / dt, p_new
        out = mc.particle(pstate(tid, p, v), t)
        pending += [(t + 100_000_000, c) for c in out.traps]
        tid += 1
    err = float(np.linalg.norm(p - mc.target_m))
    if stopped:  # each update takes 1 − 0.7 × 0.7 of the error: 1 → 0.51 → 0.26 → 0.13 mm
        assert mc.learn_updates >= 3 and err <= 1.5e-4, (mc.learn_updates, err)
    else:  # one update, then the wait for the timeout
        assert mc.learn_updates == 1 and err > 4e-4, (mc.learn_updates, err)


def caught(material: str, learning: bool, **cfg) -> tuple[TrappingMachine, m.TrapCommand]:
    """A partial-wave machine (rest learning on or off) armed for ``material`` whose first
    trap has been placed and applied."""
    if learning:
        cfg.update(rest_learning=True, rest_compensation=False)
    mc = pw_machine(**cfg)
    arm(mc, material)
    (cmd,) = acquire(mc)
    apply(mc, cmd, now(3))
    return mc, cmd


@pytest.mark.parametrize("learning", [True, False])
def test_a_particle_that_escapes_the_planned_beam_is_tried_in_the_other_one(learning):
    """An unknown particle (rest learning) that left the planned vortex is caught again with
    the negative contrast's trap (the 53-kPa focus) on the retry: at ka ≈ 2-3 the contrast's
    sign does not decide which beam holds it (a ρ 1100 kg/m³ elastic bead of 450 µm has no
    stable point in the vortex at any level 0.09-0.24 and is held by the focus in the twin).
    With the operator's material known (no learning) the planned trap stays."""
    mc, cmd = caught("positive", learning, confirm_s=0.5, lost_after_s=0.2)
    assert cmd.kind == "vortex" and cmd.params["level"] == pytest.approx(0.135)
    centre = cmd.position_m + mc.rest_offset
    mc.particle(pstate(4, centre, (0, 0, 0)), now(4))
    assert mc.state == "confirming"
    out = mc.particle(pstate(5, centre + np.array([0.004, 0.0, -0.004]), (0, 0, -0.01)),
                      now(5))  # thrown out of the vortex sideways and down
    reasons = [st.reason for st in out.states]
    assert any(st.state == "lost" for st in out.states), reasons
    assert mc.state == "acquiring"
    (again,) = acquire(mc, first=20, pos=centre + np.array([0.004, 0.0, -0.012]))
    if learning:
        assert again.kind == "focus" and again.params == {"pressure_pa": pytest.approx(53e3)}
        assert mc.details()["planned_as"] == "negative"
        assert any("next with the focus" in r for r in reasons)
    else:
        assert again.kind == "vortex" and mc.details()["planned_as"] == "positive"


def test_a_particle_lifted_far_above_the_beam_gets_a_weaker_drive():
    """A light bead (ρ 1020 kg/m³, 300 µm) rests 5-6.6 mm above the planned vortex's focus at
    level 0.135, where the diverging beam hardly moves with the centre: learning weakens the
    drive (level × 0.8 per step, not below 0.6 of the plan) instead of moving the centre,
    and a particle within the plan's 1.0-3.2 mm band keeps the planned level."""
    mc = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    cmd, tid = hold_in(mc, np.array([0.0, 0.0, 5.0e-3]))
    levels = [cmd.params["level"]]
    for _ in range(60):  # the particle stays 5 mm above every centre it is given
        t = now(tid)
        out = mc.particle(pstate(tid, mc.current.position_m + np.array([0, 0, 5.0e-3]),
                                 (0, 0, 0)), t)
        for c in out.traps:  # applied at once
            apply(mc, c, t)
            levels.append(c.params["level"])
        tid += 1
    planned = 0.135
    assert levels[0] == pytest.approx(planned)
    assert levels[1] == pytest.approx(0.8 * planned)
    assert min(levels) >= 0.6 * planned - 1e-12
    assert mc.details()["drive_changes"] == 2  # 0.8, 0.64; a third (0.512) is below 0.6
    # a new catch starts again from the planned drive
    mc2 = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    cmd2, _ = hold_in(mc2, np.array([0.0, 0.0, 2.5e-3]))
    assert cmd2.params["level"] == pytest.approx(planned) and mc2.drive_scale == 1.0


def test_a_particle_orbiting_in_the_beam_gets_a_weaker_drive():
    """In the zone of the focus but never at rest (it orbits: the ρ 1100 kg/m³ bead of 450 µm
    at 53 kPa): after learn_unrest_s the drive is weakened (pressure_pa × 0.8); at rest it is
    left alone. Without learning nothing changes."""
    for learning in (True, False):
        mc, cmd = caught("negative", learning, confirm_s=0.2, lost_after_s=5.0)
        assert cmd.kind == "focus"
        rest = cmd.position_m + mc.rest_offset
        sent = []
        for k in range(4, 4 + 15 * 3):  # 3 s circling 0.3 mm about the rest point at 2 mm/s
            a = 2 * np.pi * k / 15
            p = rest + 3e-4 * np.array([np.cos(a), np.sin(a), 0.0])
            out = mc.particle(pstate(k, p, 2e-3 * np.array([-np.sin(a), np.cos(a), 0.0])),
                              now(k))
            for c in out.traps:
                apply(mc, c, now(k))
                sent.append(c)
        if learning:
            assert sent and sent[0].params["pressure_pa"] == pytest.approx(0.8 * 53e3)
            assert mc.details()["drive_changes"] >= 1
        else:
            assert not sent and mc.details()["drive_changes"] == 0


def test_a_particle_circling_at_about_the_rest_speed_is_weakened_and_not_confirmed_for_ever():
    """A particle circling in the focus at about ``rest_speed_m_s`` (every other state just
    below it: the estimate's noise) was neither confirmed (never slow for confirm_s on end)
    nor weakened (each slow state restarted the unrest time), and the controller confirmed
    for 23 s (the ρ 1100 kg/m³ bead of 450 µm in the loop). Now only ``confirm_s`` of
    slow states on end count as rest: the drive is weakened after learn_unrest_s, and once
    it may not be weakened further the catch is lost after ``confirm_timeout_s``, and retried."""
    mc, cmd = caught("negative", True, confirm_s=0.5, lost_after_s=5.0, confirm_timeout_s=4.0)
    rest = cmd.position_m + mc.rest_offset
    sent, states = [], []
    for k in range(4, 4 + 15 * 6):  # 6 s
        a = 2 * np.pi * k / 40
        v = (0.9e-3 if k % 2 else 1.1e-3) * np.array([-np.sin(a), np.cos(a), 0.0])
        p = rest + 3e-4 * np.array([np.cos(a), np.sin(a), 0.0])
        out = mc.particle(pstate(k, p, v), now(k))
        out.states += mc.tick(now(k)).states
        for c in out.traps:
            apply(mc, c, now(k))
            sent.append(c)
        states += out.states
    drives = [c.params["pressure_pa"] for c in sent if c.kind == "focus"]
    assert drives[:2] == [pytest.approx(0.8 * 53e3), pytest.approx(0.64 * 53e3)]
    lost = [st.reason for st in states if st.state == "lost"]
    assert lost and "not at rest in the trap within 4.0 s" in lost[0], lost
    assert not any(st.state == "holding" for st in states)
    after = [st for st in states if st.state == "acquiring" and "retry after" in st.reason]
    assert after and "not at rest in the trap" in after[0].reason


def test_a_particle_seen_by_one_camera_while_confirming_gets_a_weaker_drive_not_when_held():
    """A light bead lifted out of camera H's view above the vortex is seen by V alone and so
    never confirmed: after learn_unrest_s of one-view states the drive is weakened (it then
    rests lower, in both views). A held particle seen by one camera (a camera gone) keeps its
    trap as it is."""
    mc, cmd = caught("positive", True, confirm_s=0.2, lost_after_s=5.0)
    rest = cmd.position_m + mc.rest_offset
    mc.particle(pstate(4, rest, (0, 0, 0.002)), now(4))  # caught, still rising
    assert mc.state == "confirming"
    sent = []
    for k in range(5, 5 + 30):  # then 2 s of V only, at rest
        st = replace(pstate(k, rest, (0, 0, 0), cameras="V"), known_axes=[True, True, False])
        for c in mc.particle(st, now(k)).traps:
            apply(mc, c, now(k))
            sent.append(c)
    assert mc.state == "confirming"
    assert [c.params["level"] for c in sent] == [pytest.approx(0.8 * 0.135)]
    mc2 = pw_machine(confirm_s=0.2, rest_learning=True, rest_compensation=False)
    cmd2, tid = hold_in(mc2, np.array([0.0, 0.0, 2.5e-3]))
    sent2 = []
    for k in range(tid, tid + 45):  # 3 s of V only while held
        st = replace(pstate(k, cmd2.position_m + np.array([0, 0, 2.5e-3]), (0, 0, 0),
                            cameras="V"), known_axes=[True, True, False])
        sent2 += mc2.particle(st, now(k)).traps
    assert mc2.state == HOLDING and not sent2


def test_a_particle_at_rest_with_a_fast_state_now_and_then_is_confirmed_and_left_alone():
    """The other side of the rule: a particle at rest whose speed estimate jumps above the
    threshold once a second is confirmed (slow for confirm_s on end in between) and its
    drive is not weakened."""
    mc, cmd = caught("negative", True, confirm_s=0.5, lost_after_s=5.0)
    rest = cmd.position_m + mc.rest_offset
    sent, states = [], []
    for k in range(4, 4 + 15 * 4):
        v = np.array([1.5e-3, 0.0, 0.0]) if k % 15 == 0 else np.zeros(3)
        out = mc.particle(pstate(k, rest, v), now(k))
        for c in out.traps:
            apply(mc, c, now(k))
            sent.append(c)
        states += out.states
    assert any(st.state == "holding" for st in states)
    assert mc.details()["drive_changes"] == 0


def test_a_retry_keeps_the_trap_that_held_the_particle_and_the_drive_it_learned():
    """The focus held an unknown particle after weakening its drive, then lost it: the retry
    uses the focus again (not the vortex, which never held it) at the weakened drive; a
    trap that never held the particle is still swapped for the other contrast's."""
    mc, cmd = caught("positive", True, confirm_s=0.2, lost_after_s=5.0)
    assert cmd.kind == "vortex"
    centre = cmd.position_m + mc.rest_offset
    mc.particle(pstate(4, centre, (0, 0, 0)), now(4))
    out = mc.particle(pstate(5, centre + np.array([0.004, 0.0, -0.004]), (0, 0, -0.01)), now(5))
    assert any("next with the focus" in st.reason for st in out.states)
    (focus,) = acquire(mc, first=20, pos=centre + np.array([0.0, 0.0, -0.012]))
    assert focus.kind == "focus" and focus.params["pressure_pa"] == pytest.approx(53e3)
    apply(mc, focus, now(23))
    rest = focus.position_m + mc.rest_offset
    tid = 24
    for _ in range(15 * 2):  # circling above the rest speed: weakened once
        a = 2 * np.pi * tid / 15
        p = rest + 3e-4 * np.array([np.cos(a), np.sin(a), 0.0])
        for c in mc.particle(pstate(tid, p, 2e-3 * np.array([-np.sin(a), np.cos(a), 0.0])),
                             now(tid)).traps:
            apply(mc, c, now(tid))
        tid += 1
    assert mc.drive_scale == pytest.approx(0.8)
    while mc.state != HOLDING and tid < 120:  # then at rest: held
        mc.particle(pstate(tid, mc.current.position_m + mc.rest_offset, (0, 0, 0)), now(tid))
        tid += 1
    assert mc.state == HOLDING
    out = mc.particle(pstate(tid, rest + np.array([0.0, 0.01, -0.01]), (0, 0, -0.01)),
                      now(tid))
    reasons = [st.reason for st in out.states]
    assert any("again with the focus" in r for r in reasons), reasons
    (again,) = acquire(mc, first=tid + 10, pos=rest + np.array([0.0, 0.0, -0.012]))
    assert again.kind == "focus"
    assert again.params["pressure_pa"] == pytest.approx(0.8 * 53e3)
    # a new particle (armed again) starts from the plan
    mc.command(m.ControllerCommand(action="disarm"), now(tid + 20))
    arm(mc, "negative")
    (fresh,) = acquire(mc, first=tid + 30)
    assert fresh.kind == "focus" and fresh.params["pressure_pa"] == pytest.approx(53e3)


def test_a_particle_resting_outside_the_workspace_is_not_held_however_far_the_zone_reaches():
    """A learned offset (up to 5 mm) and the capsule let a trap's zone reach below the
    workspace: a bead hung 4-7 mm under a focus at z ≈ 17 mm (the workspace ends at 25 mm) was
    counted as held. Outside the workspace the distance counts as out of the zone."""
    def zone_moved_down_after_holding(z_m: float) -> list[str]:
        mc = machine(confirm_s=0.2)
        arm(mc, "negative")
        (cmd,) = acquire(mc, pos=np.array([0.025, 0.025, z_m]))
        apply(mc, cmd, now(3))
        tid = 4
        while mc.state != HOLDING and tid < 40:
            mc.particle(pstate(tid, cmd.position_m, (0, 0, 0)), now(tid))
            tid += 1
        assert mc.state == HOLDING
        # as if learning had moved the zone 9 mm down: the particle at rest on its rest point
        mc.applied = replace(mc.applied, rest_offset_m=np.array([0.0, 0.0, -9e-3]))
        states = []
        for k in range(tid, tid + 10):
            out = mc.particle(pstate(k, mc.applied.rest_point_m, (0, 0, 0)), now(k))
            states += [st.state for st in out.states]
        return states

    bottom = RIG.workspace.min_m[2]
    assert "lost" in zone_moved_down_after_holding(bottom + 1e-3)  # it rests 8 mm below
    assert "lost" not in zone_moved_down_after_holding(bottom + 13e-3)  # inside: still held
