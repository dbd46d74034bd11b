"""Options of the trapping controller (``deploy/config/controller.toml``; SI units)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from common.acoustics.plan import (
    TRAPS_OF_MODEL,
    planned_trap,
    rest_height_prior_m,
    rest_height_slope,
)
from common.acoustics.well import lateral_well_radius_m
from services.controller.carry import GovernorConfig
from services.controller.learning import zone_offset

if TYPE_CHECKING:
    import numpy as np

    from common.acoustics.geometry import ArrayGeometry

STRATEGIES = ("paper", "intercept")
# Operator's material choice → trap kind and drive, per the rig's force model
# (``array.force_model``; the table lives in common.acoustics.plan, which the hologram service
# reads too). Gor'kov (the paper, Section III): positive-contrast particles (PS) sit in the
# pressure null of the octahedral trap, negative-contrast ones (PDMS) in a single focus.
# Partial-wave (valid at the particles' ka = 2-3.4; docs/acoustics.md §9): the octahedron gives
# PS no stable equilibrium; a vortex lifts PS by its travelling-wave force and confines it in
# its dark core, several mm above the vortex's focus (the rest-offset table places it); PDMS is
# held by a focus driven at a focal pressure of 53 kPa (params.pressure_pa, realised with
# phases only; docs/acoustics.md §9.9), resting ~1-2.7 mm above it.
TRAP_OF_MATERIAL = TRAPS_OF_MODEL["gorkov"]
# Traps that hold the particle in a beam (a focus, a vortex's core) rather than in a cage: along
# their axis the well is the focal depth (mm), sideways the focal spot (docs/acoustics.md §9)
BEAM_KINDS = ("vortex", "focus")


@dataclass(frozen=True)
class ControllerConfig:
    """Every option of the controller; loaded and validated by the runtime's config loader."""

    RULES: ClassVar[dict[str, Any]] = {
        "strategy": STRATEGIES,
        "acquire_frames": (1, 100),
        "zone_radius_octahedron_m": (1e-5, 0.02),
        "zone_radius_focus_m": (1e-5, 0.02),
        "rest_speed_m_s": (0.0, 1.0),
        "confirm_s": (0.0, 60.0),
        "confirm_timeout_s": (0.1, 600.0),
        "lost_after_s": (0.01, 60.0),
        "hold_lost_after_s": (0.01, 600.0),
        "placing_timeout_s": (0.01, 600.0),
        "max_attempts": (1, 1000),
        "heartbeat_hz": (0.1, 1000.0),
        "state_period_s": (0.05, 3600.0),
        "dependencies": r"^[A-Za-z0-9_\-]*(,[A-Za-z0-9_\-]+)*$",
        "replace_min_move_m": (0.0, 0.01),
        "intercept_lead_s": (-1.0, 5.0),
        "replan_fraction": (0.0, 10.0),
        "max_replans": (0, 1000),
        "leave_factor": (1.0, 10.0),
        "servo_gain": (0.0, 1.0),
        "servo_deadband_m": (0.0, 0.01),
        "servo_sag_m": (-0.01, 0.01),
        "servo_period_s": (0.0, 10.0),
        "move_stiffness_octahedron_n_m": (1e-9, 10.0),
        "move_stiffness_focus_n_m": (1e-9, 10.0),
        "move_stiffness_partial_wave_n_m": (1e-9, 10.0),
        "move_design_diameter_m": (1e-6, 0.01),
        "move_allowed_lag_m": (1e-6, 0.005),
        "move_max_step_m": (1e-6, 0.005),
        "move_min_step_m": (0.0, 0.001),
        "move_max_speed_m_s": (1e-6, 0.1),
        "move_replan_lag_m": (1e-6, 0.01),
        "move_replan_slowdown": (0.05, 1.0),
        "move_max_replans": (0, 100),
        "move_lag_lateral_fraction": (0.01, 2.0),
        "move_lag_axial_m": (1e-6, 0.01),
        "move_raise_factor": (1.0, 4.0),
        "move_raise_below": (0.0, 1.0),
        "move_raise_every_s": (0.0, 10.0),
        "move_min_speed_m_s": (1e-7, 0.1),
        "move_track_gain": (0.0, 1.0),
        "move_track_max_step_m": (0.0, 0.005),
        "move_end_fixes": (0, 100),
        "learn_drive_max_height_m": (0.0, 0.05),
        "learn_unrest_s": (0.1, 60.0),
        "learn_drive_step": (0.1, 1.0),
        "learn_drive_min_scale": (0.05, 1.0),
        "move_arrive_m": (1e-6, 0.005),
        "move_timeout_s": (0.1, 600.0),
        "move_stale_s": (0.01, 10.0),
        "move_pipeline_lead_s": (0.0, 1.0),
        "learn_gain": (0.0, 1.0),
        "learn_settle_s": (0.0, 10.0),
        "learn_samples": (1, 1000),
        "learn_deadband_m": (0.0, 0.005),
        "learn_max_step_m": (1e-6, 0.005),
        "learn_max_offset_m": (0.0, 0.01),
        "learn_max_step_beam_m": (1e-6, 0.01),
        "learn_window_above_m": (0.0, 0.01),
        "learn_window_below_m": (0.0, 0.01),
        "learn_follow_tolerance": (0.0, 1.0),
        "learn_follow_timeout_s": (0.0, 60.0),
        "move_lost_after_s": (0.01, 600.0),
        "blind_hold_max_s": (0.1, 86400.0),
        "leaving_speed_m_s": (0.0, 1.0),
        "view_missing_s": (0.05, 60.0),
        "resume_timeout_s": (0.1, 600.0),
        "resume_query_timeout_s": (0.0, 60.0),
        "rest_material_positive": ("PS", "PDMS"),
        "rest_material_negative": ("PS", "PDMS"),
    }

    strategy: str = "intercept"  # default placement strategy ("paper" or "intercept")
    acquire_frames: int = 3  # consecutive stereo (HV) states before placing (paper: 3)
    # Trapping zone radius around the applied trap's centre, per trap kind (m). The octahedron
    # of 2.4 mm diameter holds PS within ~0.2 mm (Table I); PDMS sits 1.6-2.5 mm above the
    # focus where radiation force balances streaming (Table I), so its zone is larger.
    zone_radius_octahedron_m: float = 0.0012
    zone_radius_focus_m: float = 0.0035
    # Hysteresis: a particle in the zone is only "out" beyond leave_factor × the zone radius.
    leave_factor: float = 1.5
    rest_speed_m_s: float = 0.001  # "at rest": estimated speed below this (m/s)
    confirm_s: float = 0.5  # in the zone and at rest this long → holding (s)
    # In the zone but never at rest for confirm_s this long after confirming began → lost
    # (and the next attempt, e.g. the other trap kind): a particle that circles in its trap
    # must not keep the controller confirming for ever (learning weakens the drive after
    # learn_unrest_s first, twice at most before this time runs out).
    confirm_timeout_s: float = 10.0
    lost_after_s: float = 0.6  # no particle state this long while placing → lost (s)
    # No state this long while confirming/holding → lost, but the trap stays on: a particle
    # that is held and merely unseen (frames late under load) would fall if it were switched
    # off; re-acquisition then places the next trap where it is seen again.
    hold_lost_after_s: float = 2.0
    placing_timeout_s: float = 3.0  # placing that never reaches the zone → lost (s)
    max_attempts: int = 5  # placements before giving up (state "failed")
    require_applied: bool = True  # the zone is around the trap the gateway reports applied
    off_on_retry: bool = True  # switch the array off when a placement is lost (not on silence)
    heartbeat_hz: float = 5.0  # Heartbeat rate for the gateway's watchdog
    # In fault with the hologram service gone an "off" command cannot reach the array: stop
    # the heartbeat so that the gateway's watchdog switches the array off.
    fault_stops_heartbeat: bool = True
    state_period_s: float = 1.0  # ControllerState is re-published this often (late joiners)
    dependencies: str = "locator,hologram,gateway"  # services watched by liveliness
    # "paper" strategy: a new prediction re-places the trap only if it moved at least this (m)
    replace_min_move_m: float = 1.0e-4
    # "intercept" strategy: the particle should reach the trap this long after the field is
    # up at the p90 of t_trans (s; 0: the particle is at the centre when the field is up);
    # re-plan when the predicted path misses the trap by more than replan_fraction × zone
    # radius, at most max_replans times per placement.
    intercept_lead_s: float = 0.0
    replan_fraction: float = 0.5
    max_replans: int = 3
    # Hold servo (octahedral traps, any strategy): while confirming/holding, move the trap so
    # that the particle sits at its expected equilibrium servo_sag_m below the trap centre
    # (gravity sag; the Gor'kov equilibrium of the octahedron is 0.2-0.4 mm below it). The
    # move is servo_gain × the error beyond servo_deadband_m, at most every servo_period_s and
    # only once the previous move is applied. It counters slow lateral drift out of a weak well.
    # Off by default: with rest compensation on, its moves kept 3 of 20 PS drops from ever
    # confirming (PS400 trials: 16/20 held with it, 20/20 without).
    servo: bool = False
    servo_gain: float = 0.5
    servo_deadband_m: float = 2.5e-4
    servo_sag_m: float = -3.0e-4
    servo_period_s: float = 0.1
    # Rest compensation (hologram service, common.acoustics.rest): trap commands carry
    # params.rest_material so that the particle rests *on* the commanded point under gravity
    # (the trap centre is shifted by the tabulated equilibrium offset); the servo then expects
    # no sag. The operator gives the contrast only, so each contrast names its material.
    rest_compensation: bool = True  # off in the shipped controller.toml (it learns instead)
    rest_material_positive: str = "PS"
    rest_material_negative: str = "PDMS"
    # Carrying a held particle (``move``; services/controller/carry.py). Speed limit: the drag
    # F = 3πμdv(1 + 0.15 Re^0.687) on the design particle (diameter move_design_diameter_m)
    # must not exceed the trap's restoring force K·δ at the allowed lag δ, with K the
    # trap's softest stiffness on that particle (Gor'kov, 40 Pa·m, docs/acoustics.md §4: the
    # tuned octahedron on PS 400 µm K_z ≈ 0.10 mN/m, the focus on PDMS 500 µm K_z ≈ 4.9 mN/m;
    # K ∝ d³ and drag ∝ d, so larger particles lag less; at the rig's 50 Pa·m since 2026-12-18
    # Gor'kov gives 0.16 and 7.7 mN/m: these stay as conservative design values, and the
    # partial-wave vortex on PS 520 µm is softer, K ≈ 0.02-0.04 mN/m axially, so carrying
    # under that model wants ~1/4 of this speed); and each trap step, one per applied
    # hologram (p90 of t_trans), is at most move_max_step_m; and v ≤ move_max_speed_m_s.
    move_stiffness_octahedron_n_m: float = 1.0e-4
    move_stiffness_focus_n_m: float = 4.9e-3
    # Under the partial-wave model (the rig's default since issue 16) the planned traps are
    # driven below full level and much softer: the softest stiffness of the planned vortex
    # (level 0.135) on PS 400 µm and of the planned focus (53 kPa) on PDMS 500 µm at their rest
    # points is ≈ 19 µN/m (docs/acoustics.md §9.9): the carry's starting speed (0.8-1.5 mm/s
    # for the allowed lag along the path); the speed governor then follows the measured lag.
    move_stiffness_partial_wave_n_m: float = 1.9e-5
    move_design_diameter_m: float = 400e-6
    move_allowed_lag_m: float = 1.5e-4
    move_max_step_m: float = 3.0e-4
    move_min_step_m: float = 2.0e-5  # smaller carrot advances are not sent (except the last)
    move_max_speed_m_s: float = 0.005
    # Re-plan from where the particle is (at replan_slowdown × the speed) when it is off the
    # path by more than move_replan_lag_m, at most move_max_replans times (then: hold it there).
    move_replan_lag_m: float = 4.0e-4
    move_replan_slowdown: float = 0.5
    move_max_replans: int = 3
    # Speed governor for beam traps (services/controller/carry.py, Governor): after the design
    # speed the carry's speed follows the measured lag; allowed lag sideways = this fraction of
    # the trap's lateral well at the target, the half-width of its spot between the nulls
    # (focus) or of the ring around its core (vortex) from the array's field
    # (common.acoustics.well: 0.25 × 0.80 mm = 0.2 mm for the focus at z = 45 mm, 0.25 × 0.52
    # = 0.13 mm for the vortex; in the twin PDMS 700 µm is kept at a largest lag of 0.41 mm
    # and lost at 0.6 mm, tools.holdmap --carry; in the loop 0.43 × and 0.36 × lost 3 and 4
    # sideways PDMS 700 µm carries of 10, at lag ratios 1.05-1.5: the loop's steps reach a
    # full max step; until the thirteenth session this was 0.35 × λ z / D for every kind);
    # along z move_lag_axial_m (PS 520 µm carried down the axis at 3.3 mm/s is kept with a
    # 0.75 mm lag). Raises: × move_raise_factor while the lag < move_raise_below × the allowed,
    # at most once per response time: the loop's measured latency (t_trans p90 + the state's
    # age, ≈ 0.11 s idle, 0.3-0.5 s beside two busy loops) + move_raise_every_s, the particle's
    # share (τ + a frame; the lag shows a change after t_trans + τ + t_dip ≈ 0.3 s idle; × 1.4
    # every 0.25 s overshot to 1.3-2.1 × the allowed). move_governor false: the design speed.
    move_governor: bool = True
    move_lag_lateral_fraction: float = 0.25
    move_lag_axial_m: float = 6.0e-4
    move_raise_factor: float = 1.25
    move_raise_below: float = 0.6
    move_raise_every_s: float = 0.2
    # the governor's floor; a lag that stays above the allowed while the speed sits there is
    # not drag but a rest error along the path: it becomes the lag's new zero
    move_min_speed_m_s: float = 2.0e-4
    # The rest error changes along a path (off the axis a particle rests 0.1-0.5 mm from where
    # the on-axis table aims): per state this fraction of the particle's offset across the path
    # (at most move_track_max_step_m) is added to the rest offset the next steps are aimed
    # with; at the end, at rest beside the target, it is re-aimed by what is left (at most
    # move_end_fixes times, each after the trap has settled learn_settle_s).
    move_track_gain: float = 0.2
    move_track_max_step_m: float = 5.0e-5
    move_end_fixes: int = 5
    move_arrive_m: float = 1.5e-4  # arrived: within this of the target and at rest → holding
    move_timeout_s: float = 30.0  # not arrived this long after the move began → holding there
    # The carrot stops while the latest stereo state is older than move_stale_s (it never runs
    # ahead of a particle it does not see); no state for move_lost_after_s while carried →
    # lost (trap kept on). Longer than hold_lost_after_s: the stopped carrot holds the particle
    # as a static trap does, and the simulated rig's frames can pause for 2 s under load.
    move_stale_s: float = 0.5
    move_lost_after_s: float = 5.0
    # True: the next step of a carry is commanded once the gateway reports the last one on the
    # wire (Sending) and it is due to commit within move_pipeline_lead_s (the newest state
    # that leaves the hologram and its hops time to reach the gateway), not once it is
    # applied; it waits in the gateway's free slot and follows without the loop's 12-ms
    # turn-around, never two waiting (the slot drops none). Off in the shipped config: the
    # steps come 80 ms apart instead of 90, but the governor then holds PDMS 700 µm at the
    # speed its lag allows, and a step decided before the last is applied acts on older
    # states: 5 sideways carries 5.39 s median, 0.050 mm path RMS, against 5.53 s, 0.039 mm
    # (docs/results.md, "The next step while the last is on the wire").
    move_pipeline: bool = False
    move_pipeline_lead_s: float = 0.03
    # Learning where the particle rests (unknown particles: only the contrast is known; use
    # with rest_compensation = false). While holding, once the applied trap has settled for
    # learn_settle_s and the particle is at rest, the mean e of learn_samples states against
    # the target (the point the particle should rest on) moves the trap centre: offset ←
    # offset + learn_gain × e (each change at most learn_max_step_m, the offset at most
    # learn_max_offset_m, nothing below learn_deadband_m), centre = target − offset. A
    # sampled integrator on a settled plant: e shrinks by (1 − gain) per update, monotonic for
    # gain ≤ 1 (no oscillation); no integration while the trap moves, the particle moves or
    # the trap is not applied, and the offset is clamped (and re-based when the centre is
    # clamped into the workspace), so it cannot wind up. Not more than 0.7: under the beam
    # traps the rest point moves 1.1 × each centre step (PDMS 500 µm at z ≈ 45 mm: its height
    # above the focus grows with the focus's depth), so e ← (1 − 1.1 g) e, and g = 1 overshot
    # by 10 % (measured); 0.85 left PS 20-30 µm off instead of 10-20 (more of each sample's
    # noise).
    rest_learning: bool = False  # the shipped deploy/config/controller.toml switches it on
    # learning: after a particle escaped the planned beam trap, the next attempt uses the other
    # contrast's beam trap (machine._alternate_trap: at ka ≈ 2-3 the sign does not decide)
    learn_alternate_traps: bool = True
    # learning: a particle resting more than learn_drive_max_height_m above its beam trap's
    # centre (the plan's traps rest the Table-I particles 1.0-3.2 mm above) is lifted by more
    # than the plan assumed: the drive is scaled by learn_drive_step (force × step²), down to
    # learn_drive_min_scale of the planned one (level 0.135 → 0.081: at 0.07 a light bead
    # falls through the vortex in the twin)
    learn_drive_max_height_m: float = 4.5e-3
    # ... and when the particle in its beam trap is not at rest for learn_unrest_s (it orbits)
    learn_unrest_s: float = 1.5
    learn_drive_step: float = 0.8
    learn_drive_min_scale: float = 0.6
    learn_gain: float = 0.7
    learn_settle_s: float = 0.3
    learn_samples: int = 4
    learn_deadband_m: float = 2.0e-5
    # Each change at most learn_max_step_m for the octahedron (a cage ~2.4 mm across whose
    # linear range is a few tenths of a mm) and learn_max_step_beam_m for the traps that hold a
    # particle on a beam's axis (vortex, focus: the particle rests 1-3.5 mm above the focus,
    # docs/acoustics.md §9.9, and a step of the centre along the axis leaves it where a catch
    # from above would: the beam's capture range, not a cage's).
    learn_max_step_m: float = 3.0e-4
    learn_max_step_beam_m: float = 3.0e-3
    learn_max_offset_m: float = 5.0e-3
    # Where an unknown particle may rest before anything is learned. A catch starts from the
    # planned trap's rest-height prior (common.acoustics.plan.REST_HEIGHT_PRIOR_OF_MODEL: the
    # partial-wave vortex rests PS 1.8-3.2 mm above its focus, the 53-kPa focus PDMS 1.0-2.7
    # mm; Gor'kov: 0), and the zone is the ball of the zone radius about the trap's vertical
    # from learn_window_below_m below to learn_window_above_m above the point the particle
    # should rest on (a capsule): in the twin the vortex rests a ρ 1150, 700 µm bead 0.9 mm
    # above its focus, 1.6 mm below the prior, and lighter particles rest higher.
    learn_window_above_m: float = 2.0e-3
    learn_window_below_m: float = 1.0e-3
    # After a correction the next one waits until the particle has followed it (its rest point
    # moved ≥ (1 − tolerance) of the centre's step) or the timeout (learning.py: a particle
    # still creeping toward its new rest point would be corrected twice and overshoot).
    learn_follow_tolerance: float = 0.1
    learn_follow_timeout_s: float = 5.0
    # A particle that stopped short of where a correction should have put it (the rest is not
    # rigid: over an imperfect array PDMS 700 µm moved 0.29 mm for a 0.41-mm step and rested
    # there 0.24 mm under its target) has followed it as far as it will: when its creep since
    # the trap settled shows the decay done (learning.relaxation_rest: where it will stop is
    # within learn_deadband_m of where it rests), the next correction need not wait for
    # learn_follow_timeout_s. False: only "arrived" or the timeout.
    learn_follow_stopped: bool = True
    # With learn_extrapolate the rest point of an update is where the particle will stop,
    # extrapolated from its creep since the trap settled (learning.relaxation_rest: p(t) = p∞ +
    # B e^{−t/τ}, τ = 3πμd / K) when that creep shows its decay (and such an update does not
    # wait for the follow check); else the mean of the learn_samples states. Off by default:
    # on 16 paired PDMS 500 µm drops released 1-13 mm off the axis it took the median error at
    # 3 s from 0.061 to 0.047 mm (no longer under the target) but left 12 of 16 within 0.1 mm
    # against 13 (docs/results.md, tenth session).
    learn_extrapolate: bool = False
    # A beam trap placed at another point gets the learned rest offset turned with the trap's
    # axis there (common.acoustics.beam.trap_axis: a steered focus rests its particle along its
    # tilted beam, a vortex on the vertical through its focus); false keeps it as learned.
    rest_follows_beam: bool = True

    # Failures (docs/safety.md). A held particle keeps its trap through the loss of a
    # dependency (locator, hologram, gateway: state unchanged, ``degraded`` says what is
    # missing and since when) and through silence: a held particle that is merely unseen for
    # hold_lost_after_s stays held (degraded), for at most blind_hold_max_s, then it is lost
    # and the array switched off. Nothing held: a dependency's loss is a fault (array off).
    # A camera absent from the locator's states for view_missing_s while states come is
    # reported degraded (which camera, since when).
    blind_hold_max_s: float = 600.0
    # ... unless it was leaving: last seen outside the zone radius (inside the hysteresis) and
    # moving away from where it should rest faster than this. Then unseen is the particle
    # gone out of view, not frames gone: lost (a ρ 1130 kg/m³ bead sank out of both views
    # under its focus and was "holding, unseen" for the next blind_hold_max_s).
    leaving_speed_m_s: float = 3.0e-3
    view_missing_s: float = 1.0
    # Restart: at start the controller asks the gateway what the boards hold (its committed
    # trap and the last ControllerState it heard, within resume_query_timeout_s; 0: never);
    # a held trap is resumed (confirming → holding, no new trap), and if the particle is not
    # confirmed in it within resume_timeout_s the array is switched off.
    resume_on_start: bool = True
    resume_query_timeout_s: float = 1.0
    resume_timeout_s: float = 5.0

    def trap_kind(self, material: str, force_model: str) -> str:
        """The trap kind for an operator contrast under the rig's ``force_model``."""
        return TRAPS_OF_MODEL[force_model][material]

    def trap_params(self, material: str, force_model: str) -> dict[str, float]:
        """The drive parameters of that trap (e.g. a focus's ``pressure_pa``, Pa; empty at
        full level), from :mod:`common.acoustics.plan`."""
        return planned_trap(material, force_model)[1]

    def zone_radius_m(self, kind: str) -> float:
        """The trapping zone radius of a trap kind (m)."""
        return self.zone_radius_focus_m if kind == "focus" else self.zone_radius_octahedron_m

    def rest_window_m(self, kind: str) -> tuple[float, float]:
        """How far below and above the point it should rest on (m) a particle may rest on a
        trap of ``kind``'s vertical and count as in the zone: the learning window for the beam
        traps, which rest an unknown particle 1-3.5 mm above their centre; (0, 0) without
        ``rest_learning`` and for the octahedron, a cage that rests it within 0.3 mm (the zone
        is then a ball). With the window the Gor'kov octahedron needed one more catch per drop
        (6 drops of PS 400 µm: 2.5 against 1.7 attempts)."""
        if not self.rest_learning or kind not in BEAM_KINDS:
            return 0.0, 0.0
        return self.learn_window_below_m, self.learn_window_above_m

    def zone_offset_m(self, position_m: np.ndarray, expected_m: np.ndarray,
                      kind: str) -> np.ndarray:
        """The particle's offset (m, 3) from the zone's centre line for a trap of ``kind``
        where it should rest at ``expected_m`` (``learning.zone_offset`` over this kind's
        rest window): inside the zone while its length is ≤ the zone radius, out beyond
        ``leave_factor`` × it (:meth:`leave_radius_m`)."""
        return zone_offset(position_m, expected_m, *self.rest_window_m(kind))

    def leave_radius_m(self, kind: str) -> float:
        """How far from the zone's centre line (m) a particle of a trap of ``kind`` has left
        the zone (the hysteresis beyond the zone radius)."""
        return self.leave_factor * self.zone_radius_m(kind)

    def rest_prior_m(self, material: str, force_model: str) -> float:
        """The height above the trap centre (m) a catch's rest learning starts from: the
        planned trap's prior for the operator's contrast, 0 without ``rest_learning`` (or
        with rest compensation: the hologram's tables place the particle then)."""
        return rest_height_prior_m(material, force_model) if self._aims_itself() else 0.0

    def rest_slope(self, material: str, force_model: str) -> float:
        """How much the rest height above the planned trap's centre grows per metre of the
        centre's z (common.acoustics.plan.REST_HEIGHT_SLOPE_OF_MODEL), for what the controller
        aims itself: 0 with rest compensation (the hologram's table holds the depth)."""
        return rest_height_slope(material, force_model) if self._aims_itself() else 0.0

    def _aims_itself(self) -> bool:
        """The controller places the trap for the rest point itself (learning, no table)."""
        return self.rest_learning and not self.rest_compensation

    def learn_max_step_for(self, kind: str) -> float:
        """The largest change of the learned offset per update for a trap kind (m)."""
        return self.learn_max_step_beam_m if kind in BEAM_KINDS else (
            self.learn_max_step_m)

    def rest_material(self, material: str) -> str | None:
        """The rest_material trap parameter for an operator contrast, or None when off."""
        if not self.rest_compensation:
            return None
        if material == "positive":
            return self.rest_material_positive
        return self.rest_material_negative

    def expected_sag_m(self) -> float:
        """Where the servo expects the particle below the trap centre (0 when compensated)."""
        return 0.0 if self.rest_compensation else self.servo_sag_m

    def move_stiffness_n_m(self, kind: str, force_model: str = "gorkov") -> float:
        """The design stiffness (N/m) of a trap kind under the rig's ``force_model`` for the
        carrying speed limit."""
        if force_model == "partial-wave":
            return self.move_stiffness_partial_wave_n_m
        return self.move_stiffness_focus_n_m if kind == "focus" else (
            self.move_stiffness_octahedron_n_m)

    def governor_config(self, geom: ArrayGeometry, kind: str, target_m: np.ndarray
                        ) -> GovernorConfig:
        """The carry governor's bounds for a beam trap of ``kind`` carried to ``target_m`` (m,
        {C_T}): the allowed lateral lag from that trap's lateral well there."""
        well = lateral_well_radius_m(geom, kind, target_m)
        return GovernorConfig(
            lateral_lag_m=self.move_lag_lateral_fraction * well,
            axial_lag_m=self.move_lag_axial_m, raise_factor=self.move_raise_factor,
            raise_below=self.move_raise_below, raise_every_s=self.move_raise_every_s,
            min_speed_m_s=self.move_min_speed_m_s)

    def dependency_list(self) -> tuple[str, ...]:
        """``dependencies`` as a tuple of service names."""
        return tuple(s for s in self.dependencies.split(",") if s)
