"""Trap placement strategies: where to put the trap, given the locator's prediction.

Both work on the same inputs: a :class:`~common.messages.Prediction` (position and velocity
at ``at_ns`` = capture + t_dip + t_trans, the paper's Eq. 4 horizon or the locator's Kalman
equivalent), the latest latency estimate and the wall clock. Every target is clamped into
the rig's workspace by :func:`clamp_to_workspace` and the clamp is reported.

- ``paper``: the paper's strategy (Section IV.C, Fig. 9): the trap at the predicted
  position, re-placed with every new prediction until the particle is inside the trapping
  zone. With the prediction made for the *median* latency, the field comes up late half of
  the time, and every re-placement restarts the CAN transfer (≈ 70-90 ms for one POH).
- ``intercept``: one trap on the particle's predicted straight path, at the point the
  particle reaches ``intercept_lead_s`` after the field is up with 90 % probability
  (now + p90 of t_trans, from the TimingEstimate; the default lead 0 puts the particle at
  the trap centre when the field is up, a little above it when the field comes earlier:
  a positive lead makes a PS particle cross the octahedron's upper vertex, a high-pressure
  point that pushes it aside, and lost 11 of 40 PS drops in trials against 0 of 40). The
  trap then stays put (no re-sends that queue behind a CAN transfer); it is re-planned only
  when the predicted path misses it by more than ``replan_fraction`` × the zone radius,
  judged only once the trap is applied. While that point is outside the workspace (a
  particle still above it) no trap is placed: a clamped trap would sit off the path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import messages as m
from common.rig import RigConfig
from services.controller.config import ControllerConfig


@dataclass(frozen=True)
class Latency:
    """The t_trans statistics a strategy uses (s): median and 90th percentile."""

    t_trans_median_s: float
    t_trans_p90_s: float

    @staticmethod
    def of(estimate: m.TimingEstimate | None, rig: RigConfig) -> Latency:
        """From a TimingEstimate, or the rig's defaults before the first one arrives."""
        if estimate is None:
            d = rig.timing.t_trans_default_s
            return Latency(d, d)
        return Latency(estimate.t_trans.median_s, estimate.t_trans.p90_s)


@dataclass(frozen=True)
class Decision:
    """A strategy's answer to one prediction.

    ``action``: "place" (command a trap at ``position_m``), "keep" (leave the trap where it
    is) or "miss" (the particle cannot reach this trap and no re-plan is left).
    ``requested_m`` is the target before clamping; ``clamped`` says whether they differ."""

    action: str
    position_m: np.ndarray | None = None
    requested_m: np.ndarray | None = None
    clamped: bool = False
    note: str = ""


def clamp_to_workspace(rig: RigConfig, position_m: np.ndarray) -> tuple[np.ndarray, bool]:
    """The point clamped into ``rig.workspace`` (m) and whether clamping changed it."""
    lo = np.asarray(rig.workspace.min_m, dtype=float)
    hi = np.asarray(rig.workspace.max_m, dtype=float)
    p = np.asarray(position_m, dtype=float)
    out = np.clip(p, lo, hi)
    return out, bool(np.any(out != p))


def _place(rig: RigConfig, target: np.ndarray, note: str) -> Decision:
    pos, clamped = clamp_to_workspace(rig, target)
    if clamped:
        note += f"; clamped into the workspace from {np.round(target * 1e3, 3).tolist()} mm"
    return Decision("place", pos, np.asarray(target, dtype=float), clamped, note)


def extrapolate(pred: m.Prediction, t_ns: int) -> np.ndarray:
    """Constant-velocity position of the prediction at wall time ``t_ns`` (m)."""
    return pred.position_m + pred.velocity_m_s * ((t_ns - pred.at_ns) * 1e-9)


def closest_approach_m(start_m: np.ndarray, velocity_m_s: np.ndarray, point_m: np.ndarray) -> float:
    """Smallest distance (m) between ``point_m`` and the ray start + v·τ, τ ≥ 0."""
    rel = point_m - start_m
    vv = float(velocity_m_s @ velocity_m_s)
    tau = max(0.0, float(rel @ velocity_m_s) / vv) if vv > 0 else 0.0
    return float(np.linalg.norm(rel - velocity_m_s * tau))


def servo_target(
    trap_m: np.ndarray, particle_m: np.ndarray, cfg: ControllerConfig
) -> np.ndarray | None:
    """The hold servo's next trap position (m), or None inside the dead band.

    The error is e = p − (T + s e_z): the particle p against the trap centre T shifted by the
    expected gravity sag s (``servo_sag_m``, negative: below; 0 with rest compensation, where
    T is the commanded rest point). Beyond ``servo_deadband_m`` the
    trap moves by ``servo_gain`` × e, so a particle drifting out of a weak well is followed
    and re-centred (a proportional loop; with the loop's ≈ 0.2 s latency a gain ≤ 0.5 at
    ≤ 10 moves/s stays well damped)."""
    sag = np.array([0.0, 0.0, cfg.expected_sag_m()])
    e = np.asarray(particle_m, float) - (np.asarray(trap_m, float) + sag)
    if float(np.linalg.norm(e)) <= cfg.servo_deadband_m:
        return None
    return np.asarray(trap_m, float) + cfg.servo_gain * e


class Strategy:
    """Base: one placement attempt at a time; :meth:`reset` starts a new attempt."""

    name = "base"
    # Decide again only once the last placed trap is applied (a re-plan needs the field the
    # particle actually felt); the paper's strategy re-places on every prediction.
    waits_for_applied = False

    def __init__(self, rig: RigConfig, cfg: ControllerConfig) -> None:
        self.rig, self.cfg = rig, cfg
        self.current_m: np.ndarray | None = None  # where the last "place" put the trap
        self.replans = 0

    def reset(self) -> None:
        """Forget the previous attempt's trap."""
        self.current_m, self.replans = None, 0

    def decide(
        self, pred: m.Prediction, latency: Latency, now_ns: int, zone_radius_m: float
    ) -> Decision:
        decision = self._decide(pred, latency, now_ns, zone_radius_m)
        if decision.action == "place":
            self.current_m = decision.position_m
        return decision

    def _decide(
        self, pred: m.Prediction, latency: Latency, now_ns: int, zone_radius_m: float
    ) -> Decision:  # pragma: no cover - interface
        raise NotImplementedError


class PaperStrategy(Strategy):
    """The paper's: the trap at the predicted position (Eq. 4 horizon), re-placed each time."""

    name = "paper"

    def _decide(
        self, pred: m.Prediction, latency: Latency, now_ns: int, zone_radius_m: float
    ) -> Decision:
        target, _ = clamp_to_workspace(self.rig, pred.position_m)
        if (
            self.current_m is not None
            and float(np.linalg.norm(target - self.current_m)) < self.cfg.replace_min_move_m
        ):
            return Decision("keep", note="prediction within replace_min_move_m of the trap")
        return _place(self.rig, pred.position_m, f"predicted position {pred.horizon_s:.3f} s ahead")


class InterceptStrategy(Strategy):
    """A fixed trap ahead on the predicted path, with margin for the latency's spread."""

    name = "intercept"
    waits_for_applied = True

    def _plan(self, pred: m.Prediction, latency: Latency, now_ns: int, why: str) -> Decision:
        ahead_s = latency.t_trans_p90_s + self.cfg.intercept_lead_s
        target = extrapolate(pred, now_ns + round(ahead_s * 1e9))
        if not self.rig.in_workspace(target.tolist()):
            # Not there yet (e.g. still above the workspace): a clamped trap would sit off the
            # path; wait until the intercept point itself is inside.
            return Decision("keep", note=f"{why}: intercept point {np.round(target * 1e3, 3)}"
                                         " mm outside the workspace, waiting")
        return _place(self.rig, target, f"{why}: intercept {ahead_s:.3f} s ahead (p90 t_trans "
                                        f"{latency.t_trans_p90_s:.3f} s + lead)")

    def _decide(
        self, pred: m.Prediction, latency: Latency, now_ns: int, zone_radius_m: float
    ) -> Decision:
        if self.current_m is None:
            return self._plan(pred, latency, now_ns, "first placement")
        miss = closest_approach_m(extrapolate(pred, now_ns), pred.velocity_m_s, self.current_m)
        if miss <= self.cfg.replan_fraction * zone_radius_m:
            return Decision("keep", note=f"path passes {miss * 1e3:.3f} mm from the trap")
        if self.replans >= self.cfg.max_replans:
            return Decision("miss", note=f"path misses the trap by {miss * 1e3:.3f} mm and "
                                         f"{self.replans} re-plans are used up")
        self.replans += 1
        return self._plan(pred, latency, now_ns, f"re-plan {self.replans} (miss "
                                                 f"{miss * 1e3:.3f} mm)")


STRATEGY_CLASSES: dict[str, type[Strategy]] = {
    PaperStrategy.name: PaperStrategy,
    InterceptStrategy.name: InterceptStrategy,
}


def make_strategy(name: str, rig: RigConfig, cfg: ControllerConfig) -> Strategy:
    """The strategy called ``name``; ValueError naming the choices otherwise."""
    try:
        return STRATEGY_CLASSES[name](rig, cfg)
    except KeyError:
        raise ValueError(
            f"strategy {name!r}: must be one of {', '.join(STRATEGY_CLASSES)}"
        ) from None
