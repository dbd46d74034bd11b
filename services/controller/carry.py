"""Carrying a held particle: the path, the speed limit and the trap's next point.

A ``move`` command asks the controller to carry the held particle along a polyline (the
particle's rest point, optional waypoints, the target; m in {C_T}). The trap is a "carrot"
on that path: each new trap point is at most one step ahead of where the particle is seen,
so the loop is closed on the locator's state, and the carrot never advances faster than the
speed limit.

**Speed limit** (``speed_limit_m_s``). A particle dragged through water at speed v by a
trap lags behind the trap centre until the trap's restoring force balances the drag. With the
trap's stiffness K (N/m, its softest axis) and the allowed lag δ (m) the controller requires

    F_drag(v) = 3 π μ d v (1 + 0.15 Re^0.687) ≤ K δ,    Re = ρ₀ v d / μ

(Stokes drag with the Schiller-Naumann correction, valid to Re ≈ 800; here Re < 0.01) and
solves it for v by bisection. K and d are the design particle's (the softest hold per drag the
controller expects: K ∝ d³ and the drag ∝ d, so a larger particle of the same material lags
less). The trap moves in steps, one per applied hologram (period ≈ the p90 of t_trans), and a
step larger than the trap's linear range would throw the particle, so also
v ≤ max_step / T_update; and v ≤ the configured and the commanded maximum.

**Closed loop and re-planning** (``Carrier.next_point``). The carrot at arc length s_c
advances with time at v, but never beyond s_p + lead, where s_p is the particle's measured
progress along the path and lead = 2 max_step + δ + v × latency (the particle trails the
carrot by up to a step plus the drag lag δ; the measured state is t_dip old, and the field
arrives t_trans after the command). A particle that lags therefore stops the carrot
until it catches up. When the particle is off the path by more than ``replan_lag_m`` (it
lagged sideways, or was pushed), the path is re-planned from where it is to the remaining
waypoints at ``replan_slowdown`` × the speed, at most ``max_replans`` times.

**Speed governor** (``Governor``; beam traps: vortex and focus). The design stiffness is a guess
for a particle the controller has not met (the partial-wave traps are driven below full level
and their stiffness depends on the particle's size and material, which the operator does not
give). So the carry starts at the design speed and then *measures* how far the particle trails
the applied trap: the drag lag of a particle following a trap moving at v is v τ, τ = β/K its
relaxation time, so the lag says whether the trap keeps it. The lag vector e = (the applied
trap's rest point − the particle; the rest table's error found at the start is already in the
carry's rest offset, so it is not counted as lag) is weighed against an ellipsoid of allowed
lag, δ_lat sideways and δ_ax along z: r = |(e_x, e_y)| / δ_lat ⊕ e_z / δ_ax (e is against the
trap that was on the array when the frame was taken, and sampled at random phases of the
trap's steps, so it holds the staircase's share of the lag too; the
particle's largest distance from the trap is about v τ + one step, hence no step longer than
the allowed lag along it). r is smoothed over states; above 1 the speed drops at once by 1/r
(at least × 0.6), below ``raise_below`` it rises by ``raise_factor`` at most once per
response time, the loop's measured latency (t_trans p90 + the state's age, ≈ 0.11 s idle, 0.3-0.5
s on a loaded host where the twin renders frames late) plus ``raise_every_s`` (the particle's
share, its relaxation τ and a frame: 0.2 s; fixed at 0.3 s in all, a loaded host's raises came
before the last had shown and PS 520 µm was lost sideways), never
above the step limit (one step per applied hologram, measured while carrying) or the cap. The
first raise is a response time after the first state in a trap of the carry, when the lag at
the design speed has shown, not after the command. A cut comes on every state whose smoothed
ratio is above 1, though the states that follow a cut for a response time still show the lag
it was made for (for PS 520 µm carried sideways that takes the speed from 2 mm/s to the
0.2-mm/s floor in seven states). Holding such second cuts back was tried (one only for a lag
grown 1.25 ×): PS 520 µm sideways took 9.1 s instead of 10.3, but PDMS 500 µm held high in a
far off-axis focus, whose lag runs on for τ ≈ 0.4-1 s and whose well gives way beyond a lag
(the ratio 0.4-0.6 at 1.1 mm/s, 2 at 1.4), was then raised again before its lag had shown and
left the path (2 of 3 carries kept, against 3 of 3); not kept. (A
raise to where the lag would be ``raise_below`` of the allowed, v × raise_below / r since the
lag is ∝ v, was tried: the ratio is noisy, the staircase's share and a lateral oscillation of ±
0.16 mm at 2.9 mm/s, so it reached the ceiling no sooner; tried again in the eleventh
session, × 1.25-1.6 with the lag against the trap felt at the capture: PDMS 700 µm in the focus
5.14 s against 5.23 over 8 carries, but PS 520 µm carried sideways in the soft vortex 10.8 s
against 10.0 and 0.17 mm path RMS against 0.12: a raise before the lag has shown, τ ≈ 0.14-0.19
s there, overshoots.) A lag that stays too large while the
speed sits at its floor is not drag (v τ ≈ 0 there) but where the particle rests along the
path, ahead of or behind the aim: after ``rebase_after`` such states it becomes the lag's zero.
δ_lat is a fraction of the trap's own lateral well at the target (``common.acoustics.well``):
the half-width of a focus's spot between its first nulls (λ z / D for a uniform square aperture,
Goodman §4.4; 0.8 mm for the rig's array at z = 44 mm), of a vortex's ring around its core (0.5
mm there); the restoring force peaks inside it. One fraction for both: with the focus's λ z / D
for the vortex too, PS 520 µm was allowed 1.6 × the lag its narrower well keeps, the governor
raised it past what it follows, and the sideways carries re-planned (path RMS 0.27-0.29 mm
against 0.10 with its own well; docs/results.md). Along z a beam trap's well is the focal depth,
several mm, so δ_ax is a length of its own.
(The octahedron, a cage λ/2 across, keeps its design speed.)
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np


def drag_n(speed_m_s: float, diameter_m: float, density_kg_m3: float,
           viscosity_pa_s: float) -> float:
    """Drag (N) on a sphere of ``diameter_m`` moving at ``speed_m_s`` through the fluid:
    Stokes with the Schiller-Naumann correction 1 + 0.15 Re^0.687."""
    re = density_kg_m3 * speed_m_s * diameter_m / viscosity_pa_s
    return 3.0 * math.pi * viscosity_pa_s * diameter_m * speed_m_s * (1.0 + 0.15 * re ** 0.687)


def drag_limited_speed_m_s(stiffness_n_m: float, lag_m: float, diameter_m: float,
                           density_kg_m3: float, viscosity_pa_s: float,
                           v_cap_m_s: float = 1.0) -> float:
    """The speed (m/s) at which the drag equals the trap's restoring force K·δ (bisection on
    the monotonic :func:`drag_n`), at most ``v_cap_m_s``."""
    force = stiffness_n_m * lag_m
    if force <= 0:
        return 0.0
    if drag_n(v_cap_m_s, diameter_m, density_kg_m3, viscosity_pa_s) <= force:
        return v_cap_m_s
    lo, hi = 0.0, v_cap_m_s
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if drag_n(mid, diameter_m, density_kg_m3, viscosity_pa_s) <= force:
            lo = mid
        else:
            hi = mid
    return lo


def stiffness_scale(source_pa_m: float, design_source_pa_m: float) -> float:
    """Factor on a trap stiffness designed for elements of ``design_source_pa_m`` when they
    have ``source_pa_m`` instead (Pa·m): the radiation force is quadratic in the field (Gor'kov
    U ∝ |p|², |∇p|²; the partial-wave force ∝ products of two beam coefficients), so K ∝ A²."""
    if not (math.isfinite(source_pa_m) and source_pa_m >= 0 and design_source_pa_m > 0):
        raise ValueError(
            f"stiffness_scale: source_pa_m = {source_pa_m!r}, design_source_pa_m = "
            f"{design_source_pa_m!r}: must be finite, ≥ 0 and > 0"
        )
    return (source_pa_m / design_source_pa_m) ** 2


@dataclass(frozen=True)
class SpeedLimit:
    """The carrying speed and what bounded it (m/s; ``by`` names the binding limit)."""

    speed_m_s: float
    drag_m_s: float
    step_m_s: float
    cap_m_s: float
    by: str


def speed_limit_m_s(stiffness_n_m: float, lag_m: float, diameter_m: float,
                    density_kg_m3: float, viscosity_pa_s: float, max_step_m: float,
                    update_period_s: float, cap_m_s: float) -> SpeedLimit:
    """The carrying speed (module docstring): min of the drag limit (K δ = F_drag(v)), the
    step limit max_step / T_update and the cap."""
    drag = drag_limited_speed_m_s(stiffness_n_m, lag_m, diameter_m, density_kg_m3,
                                  viscosity_pa_s)
    step = max_step_m / max(update_period_s, 1e-3)
    limits = {"drag": drag, "step": step, "cap": cap_m_s}
    by = min(limits, key=lambda k: limits[k])
    return SpeedLimit(limits[by], drag, step, cap_m_s, by)


@dataclass(frozen=True)
class GovernorConfig:
    """Bounds of the speed governor (module docstring; m, s, m/s)."""

    lateral_lag_m: float
    axial_lag_m: float
    raise_factor: float
    raise_below: float
    raise_every_s: float
    min_speed_m_s: float  # the floor of a cut
    rebase_after: int = 10  # states at the floor with the lag still too large → new zero
    smoothing: float = 0.5  # weight of the newest lag ratio

    def lag_ratio(self, lag_m: np.ndarray) -> float:
        """|lag| in units of the allowed ellipsoid (1 on its surface)."""
        e = np.asarray(lag_m, float)
        return math.hypot(math.hypot(e[0], e[1]) / self.lateral_lag_m, e[2] / self.axial_lag_m)

    def allowed_along(self, direction: np.ndarray) -> float:
        """The allowed lag (m) along a unit ``direction``: the ellipsoid's radius there."""
        return 1.0 / max(self.lag_ratio(direction), 1e-12)


@dataclass
class Governor:
    """Adapts a carry's speed to the lag the particle shows (module docstring)."""

    cfg: GovernorConfig
    max_speed_m_s: float
    reference_m: np.ndarray  # the lag's zero (zeros; re-based to a lag persisting at the floor)
    ratio: float | None = None  # smoothed lag / allowed
    raised_ns: int = 0
    raises: int = 0
    cuts: int = 0
    peak_ratio: float = 0.0
    at_floor: int = 0  # consecutive states at the floor with the lag too large
    rebases: int = 0
    loop_s: float | None = None  # smoothed loop latency: command → field + the state's age (s)
    # per state: (s since the first, speed m/s, lag ratio, lag m (3)); the last 600 (40 s)
    history: deque[tuple[float, ...]] = field(default_factory=lambda: deque(maxlen=600))
    t0_ns: int = 0

    def update(self, speed_m_s: float, rest_point_m: np.ndarray, particle_m: np.ndarray,
               now_ns: int, loop_s: float = 0.0) -> float:
        """The new speed (m/s) after one state: the particle at ``particle_m`` in the trap
        whose rest point is ``rest_point_m``; ``loop_s`` the loop's latency for it (s: the
        command's way to the field, t_trans p90, plus the state's age since its capture)."""
        if math.isfinite(loop_s) and loop_s >= 0:
            self.loop_s = loop_s if self.loop_s is None else 0.7 * self.loop_s + 0.3 * loop_s
        if not self.history:
            # the first state in a trap of this carry: the lag at the design speed shows from
            # here, so the first raise is a response time after it, not after the command
            self.t0_ns = self.raised_ns = now_ns
        raw = np.asarray(rest_point_m, float) - np.asarray(particle_m, float)
        lag = raw - self.reference_m
        r = self.cfg.lag_ratio(lag)
        w = self.cfg.smoothing
        self.ratio = r if self.ratio is None else w * r + (1 - w) * self.ratio
        self.peak_ratio = max(self.peak_ratio, self.ratio)
        speed_m_s = self._update(speed_m_s, raw, now_ns)
        self.history.append((round((now_ns - self.t0_ns) * 1e-9, 3), speed_m_s, r,
                             *(float(v) for v in lag)))
        return speed_m_s

    def response_s(self) -> float:
        """How long a speed change takes to show in the lag (s): the loop's latency (the new
        carrot reaches the field t_trans after the command, and is seen t_dip after that) plus
        ``raise_every_s``, the particle's share (its relaxation τ and a frame)."""
        return self.cfg.raise_every_s + (self.loop_s or 0.0)

    def _update(self, speed_m_s: float, raw: np.ndarray, now_ns: int) -> float:
        if self.ratio > 1.0 and speed_m_s <= self.cfg.min_speed_m_s * 1.0001:
            # cut to the floor and still too far: not drag (v τ is ~0 here) but where the
            # particle rests along the path; it becomes the lag's zero
            self.at_floor += 1
            if self.at_floor >= self.cfg.rebase_after:
                self.reference_m = raw.copy()
                self.ratio, self.at_floor = None, 0
                self.rebases += 1
            return speed_m_s
        self.at_floor = 0
        if self.ratio > 1.0:
            self.cuts += 1
            self.raised_ns = now_ns  # no raise until the cut has shown
            return max(self.cfg.min_speed_m_s, speed_m_s * max(0.6, 1.0 / self.ratio))
        if (self.ratio < self.cfg.raise_below and speed_m_s < self.max_speed_m_s
                and (now_ns - self.raised_ns) * 1e-9 >= self.response_s()):
            self.raised_ns = now_ns
            self.raises += 1
            return min(self.max_speed_m_s, speed_m_s * self.cfg.raise_factor)
        return speed_m_s


@dataclass
class Path:
    """A polyline (N ≥ 2 points, m) with arc-length parametrisation."""

    points: np.ndarray
    cum: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=float).reshape(-1, 3)
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length_m(self) -> float:
        return float(self.cum[-1])

    def _segment(self, s_m: float) -> tuple[int, float]:
        """(index of the segment holding arc length ``s_m``, s_m clamped to the path)."""
        s = min(max(s_m, 0.0), self.length_m)
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.cum) - 2))
        return i, s

    def at(self, s_m: float) -> np.ndarray:
        """The point at arc length ``s_m`` (clamped to the path)."""
        i, s = self._segment(s_m)
        span = self.cum[i + 1] - self.cum[i]
        t = 0.0 if span <= 0 else (s - self.cum[i]) / span
        return self.points[i] + t * (self.points[i + 1] - self.points[i])

    def project(self, p_m: np.ndarray) -> tuple[float, float]:
        """(arc length of the nearest point, distance to it) of ``p_m`` (m)."""
        p = np.asarray(p_m, dtype=float)
        best = (0.0, math.inf)
        for i in range(len(self.points) - 1):
            a, b = self.points[i], self.points[i + 1]
            ab = b - a
            ll = float(ab @ ab)
            t = 0.0 if ll == 0 else float(np.clip((p - a) @ ab / ll, 0.0, 1.0))
            d = float(np.linalg.norm(p - (a + t * ab)))
            if d < best[1]:
                best = (float(self.cum[i] + t * math.sqrt(ll)), d)
        return best

    def direction_at(self, s_m: float) -> np.ndarray:
        """The unit tangent of the segment at arc length ``s_m`` (zeros on a zero-length
        path)."""
        i, _ = self._segment(s_m)
        d = self.points[i + 1] - self.points[i]
        n = float(np.linalg.norm(d))
        return d / n if n > 0 else np.zeros(3)

    def remaining_from(self, s_m: float) -> np.ndarray:
        """The waypoints still ahead of arc length ``s_m`` (their index > the segment's)."""
        i = int(np.searchsorted(self.cum, s_m, side="right"))
        return self.points[max(i, 1):]


@dataclass(frozen=True)
class CarryConfig:
    """What the carrier needs from the controller config (m, s, m/s)."""

    max_step_m: float
    min_step_m: float
    replan_lag_m: float
    allowed_lag_m: float
    replan_slowdown: float
    max_replans: int
    arrive_m: float
    max_speed_m_s: float | None = None  # the configured and commanded cap


@dataclass
class Carrier:
    """One move in progress: path, speed, carrot (module docstring)."""

    path: Path
    speed_m_s: float
    cfg: CarryConfig
    started_ns: int
    s_cmd_m: float = 0.0  # arc length of the last trap point commanded
    t_cmd_ns: int = 0  # when it was commanded
    replans: int = 0
    max_off_path_m: float = 0.0
    governor: Governor | None = None  # beam traps: the speed follows the measured lag
    placed_s_m: dict[int, float] = field(default_factory=dict)  # trap id → its arc length
    end_fixes: int = 0  # re-aims at the target after the carrot reached it
    s_applied_m: float = 0.0  # arc length of the last applied trap of this carry
    applied_id: int = -1  # its id
    # the last trap of this carry on the array or on the wire: the next one follows it
    s_base_m: float = 0.0
    base_id: int = -1
    wire_end_ns: int = 0  # when the trap on the wire should commit (0: none on the wire)
    transfer_s: float | None = None  # smoothed time a hologram of this carry took to apply
    ceiling_scale: float = 1.0  # what the re-plans left of the governor's ceiling
    aim_z_m: float = field(init=False)  # z of the last point aimed at (the path's start first)
    # one step per applied hologram (m/s): from the latency estimate, then the measured transfer
    step_limit_m_s: float = math.inf

    def __post_init__(self) -> None:
        self.aim_z_m = float(self.path.points[0][2])
        self._set_ceiling()

    def _set_ceiling(self) -> None:
        """The governor's ceiling: one step per transfer, at most the cap, × what the re-plans
        left of it; the speed never above it."""
        if self.governor is None:
            return
        cap = math.inf if self.cfg.max_speed_m_s is None else self.cfg.max_speed_m_s
        self.governor.max_speed_m_s = self.ceiling_scale * min(self.step_limit_m_s, cap)
        self.speed_m_s = min(self.speed_m_s, self.governor.max_speed_m_s)

    def applied(self, trap_id: int, t_tx_start_ns: int, t_commit_ns: int) -> None:
        """A trap of this carry reached the array (its transfer began at ``t_tx_start_ns``,
        committed at ``t_commit_ns``). The carrot runs at most one step ahead of the last
        trap on the array or on the wire (:meth:`sending`), so no step the array makes is
        longer than ``max_step_m`` whatever the transfers take (the machine also commands the
        next step only once the last is on the wire, so the gateway drops none); and the
        governor's ceiling is one step per transfer, so its speed cannot wind
        up beyond what the array can follow. The transfer is the wire's part only: with the
        next step commanded once the last is on the wire (:meth:`sending`) the steps follow
        each other at that period; commanded once applied, the loop's turn-around makes the
        trap ~15 % slower than the ceiling (docs/results.md, "Holograms back to back")."""
        if trap_id not in self.placed_s_m or trap_id <= self.applied_id:
            return
        self.applied_id, self.s_applied_m = trap_id, self.placed_s_m[trap_id]
        self._base(trap_id)
        if trap_id >= self.base_id:
            self.wire_end_ns = 0  # nothing of this carry on the wire any more
        took = (t_commit_ns - t_tx_start_ns) * 1e-9
        if not 0.0 < took < 10.0:
            return
        self.transfer_s = took if self.transfer_s is None else 0.7 * self.transfer_s + 0.3 * took
        self.step_limit_m_s = self.cfg.max_step_m / self.transfer_s
        self._set_ceiling()

    def sending(self, trap_id: int, now_ns: int, transfer_s: float) -> None:
        """A trap of this carry is on the wire (the gateway's ``Sending``, heard at ``now_ns``):
        the array goes from it to whatever is sent next, so the next step may be one step
        beyond it, and it takes effect when this one commits, a transfer from now (the
        measured one of this carry, else ``transfer_s``): :meth:`next_point` advances the
        carrot to that time, not to now (commanded ~7 ms after the last, it would be a sliver
        of a step)."""
        if trap_id not in self.placed_s_m or trap_id <= self.base_id:
            return
        self._base(trap_id)
        took = self.transfer_s if self.transfer_s is not None else transfer_s
        self.wire_end_ns = now_ns + round(took * 1e9)

    def _base(self, trap_id: int) -> None:
        if trap_id in self.placed_s_m and trap_id > self.base_id:
            self.base_id, self.s_base_m = trap_id, self.placed_s_m[trap_id]

    def observe(self, trap_id: int, rest_point_m: np.ndarray, particle_m: np.ndarray,
                now_ns: int, loop_s: float = 0.0) -> None:
        """One state of the particle in the applied trap (id, its rest point; ``loop_s`` the
        loop's latency for it, :meth:`Governor.update`): the governor adapts the speed (no-op
        without one, or for a trap this carry did not place)."""
        g = self.governor
        if g is None or trap_id not in self.placed_s_m or self.at_end():
            return
        self.speed_m_s = g.update(self.speed_m_s, rest_point_m, particle_m, now_ns, loop_s)

    @property
    def target_m(self) -> np.ndarray:
        return self.path.points[-1]

    def at_end(self) -> bool:
        """The carrot has reached the target."""
        return self.s_cmd_m >= self.path.length_m - 1e-9

    def replan(self, particle_m: np.ndarray, now_ns: int) -> None:
        """A new path from the particle to the waypoints still ahead, slower."""
        s_p, _ = self.path.project(particle_m)
        ahead = self.path.remaining_from(s_p)
        self.path = Path(np.vstack([np.asarray(particle_m, float), ahead]))
        self.speed_m_s *= self.cfg.replan_slowdown
        self.ceiling_scale *= self.cfg.replan_slowdown  # what lagged once may again
        self._set_ceiling()
        self.placed_s_m.clear()  # arc lengths of the old path
        self.s_applied_m, self.applied_id = 0.0, -1  # the new path starts at the particle
        self.s_base_m, self.base_id, self.wire_end_ns = 0.0, -1, 0
        self.s_cmd_m, self.t_cmd_ns = 0.0, now_ns
        self.replans += 1

    def next_point(self, particle_m: np.ndarray, now_ns: int, latency_s: float
                   ) -> tuple[str, np.ndarray | None]:
        """("place", point) for the next trap, ("wait", None) when the carrot should stay,
        ("replan", None) after a re-plan (the caller then asks again), or ("give-up", None)
        when the particle is off the path and no re-plan is left."""
        s_p, off = self.path.project(particle_m)
        self.max_off_path_m = max(self.max_off_path_m, off)
        if off > self.cfg.replan_lag_m:
            if self.replans >= self.cfg.max_replans:
                return "give-up", None
            self.replan(particle_m, now_ns)
            return "replan", None
        # a step sent while the last is on the wire takes effect when that one commits
        t_ns = max(now_ns, self.wire_end_ns)
        latency_s += (t_ns - now_ns) * 1e-9
        dt = max(0.0, (t_ns - self.t_cmd_ns) * 1e-9)
        # the particle trails the carrot by up to one step plus the drag lag, and its state is
        # latency_s old; one step more than that is as far as the carrot may run ahead
        lead = 2 * self.cfg.max_step_m + self.cfg.allowed_lag_m + self.speed_m_s * latency_s
        s_new = min(self.s_cmd_m + self.speed_m_s * dt, s_p + lead,
                    self.s_cmd_m + self.cfg.max_step_m, self.s_base_m + self.cfg.max_step_m,
                    self.path.length_m)
        if s_new <= self.s_cmd_m:
            return "wait", None
        reach_end = s_new >= self.path.length_m - 1e-9
        if s_new - self.s_cmd_m < self.cfg.min_step_m and not reach_end:
            return "wait", None
        self.s_cmd_m, self.t_cmd_ns = s_new, t_ns
        return "place", self.path.at(s_new)
