"""Track and predict the particle in {C_T}: a Kalman filter on pixel measurements, and the
paper's three-frame predictor (Eq. 4) as the selectable baseline.

The Kalman filter's state is [p, v, b]: position, velocity (m, m/s) and the rest offset b
(m) of a held particle from its trap. Its process model is continuous-time and linear:

- free particle: constant velocity driven by white acceleration noise of spectral density
  ``accel_psd`` (m²/s³), ṗ = v, v̇ = w; b is kept (ḃ = w_b);
- held particle (a trap is applied and the track is within ``hold_radius_m`` of it): a
  critically damped pull toward where the particle rests, v̇ = −ω² (p − p_trap − b) − 2 ζ ω v
  + w, so the known trap position is an input of the process model. b is where the particle
  actually rests relative to the trap (PS ~0.2 mm off, PDMS ~2 mm above: acoustic streaming,
  Table I); its prior is N(0, ``hold_offset_sigma_m``²) and the filter learns it from the
  measurements while held.

Both are discretised exactly (F = exp(A Δt), Q by Van Loan's method), so any frame interval
works. Measurements are the image coordinates of whichever cameras saw the particle (2 or 4
rows of [uH, vH, uV, vV]); the update linearises the calibration model at the prediction
(an EKF; exact for the Jacobian model of Eq. 1). One camera therefore still improves the two
axes it sees, and the covariance says which axis it could not. An innovation beyond the
χ² gate is rejected as an outlier and counted; after ``max_rejections`` rejections in a row
the track restarts from the new measurement.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.linalg import expm
from scipy.special import chdtri

from common.calibration import CameraModel, solve_rows


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of the Kalman tracker (SI units). ``RULES`` are checked on load
    (``common.rig.build_config``), so a bad value is refused naming the field."""

    RULES: ClassVar[dict[str, Any]] = {
        "pixel_sigma_px": (1e-6, 1e3),
        "accel_psd_m2_s3": (0.0, 1e3),
        "init_velocity_sigma_m_s": (1e-6, 10.0),
        "prior_sigma_m": (1e-6, 1.0),
        "gate_probability": (0.5, 1.0 - 1e-12),
        "max_rejections": (1, 10**6),
        "gate_after_updates": (0, 10**6),
        "max_gap_s": (1e-3, 3600.0),
        "hold_radius_m": (0.0, 1.0),
        "hold_natural_hz": (0.0, 1e3),
        "hold_damping_ratio": (0.0, 100.0),
        "hold_offset_sigma_m": (1e-6, 0.1),
        "hold_offset_psd_m2_s": (0.0, 1.0),
        "hold_accel_psd_m2_s3": (0.0, 1e3),
    }

    pixel_sigma_px: float = 1.0  # detection noise per image coordinate, px
    accel_psd_m2_s3: float = 1e-7  # white-acceleration spectral density (free model)
    init_velocity_sigma_m_s: float = 0.05  # prior on velocity when a track starts
    prior_sigma_m: float = 0.02  # prior on a position axis no camera has seen yet
    gate_probability: float = 0.9999  # χ² gate on the innovation (per its dimension)
    max_rejections: int = 3  # rejections in a row that restart the track
    # A young track's velocity comes from one or two frames and may still include the
    # release transient: its first updates are not gated (pair consistency still is).
    gate_after_updates: int = 3
    max_gap_s: float = 0.5  # no accepted measurement for longer: restart
    hold_radius_m: float = 0.003  # within this of an applied trap the particle counts as held
    hold_natural_hz: float = 2.0  # ω / 2π of the trap pull in the held process model
    hold_damping_ratio: float = 1.0  # ζ of the trap pull
    hold_offset_sigma_m: float = 0.003  # prior σ of the rest offset b from the trap
    hold_offset_psd_m2_s: float = 1e-8  # random walk of b, m²/s
    # The trap's pull is a rough model (stiffness, streaming): more process noise while held.
    hold_accel_psd_m2_s3: float = 1e-5


@functools.lru_cache(maxsize=128)
def _transition(
    dt_s: float, accel_psd: float, pull_omega: float, damping: float, offset_psd: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation (F, Q), 9 × 9 over [p', v, b] with p' = p − p_trap, of
    ẋ = A x + L w over ``dt_s`` (Van Loan).

    Cached (read-only arrays): frames come at a fixed trigger period, so the track's step
    repeats the same dt and the 18 × 18 matrix exponential (~0.1-0.2 ms) is computed once
    per period, not per camera pair.

    A = [[0, I, 0], [−ω² I, −2ζω I, ω² I], [0, 0, 0]] (ω = 0: constant velocity, b kept);
    w: white acceleration q I on v and random walk q_b I on b.
    """
    I3 = np.eye(3)
    if pull_omega == 0.0:
        # Constant velocity: the closed form of the same integrals (no matrix exponential).
        F = np.eye(9)
        F[:3, 3:6] = dt_s * I3
        Q = np.zeros((9, 9))
        Q[:3, :3] = accel_psd * dt_s**3 / 3.0 * I3
        Q[:3, 3:6] = Q[3:6, :3] = accel_psd * dt_s**2 / 2.0 * I3
        Q[3:6, 3:6] = accel_psd * dt_s * I3
        Q[6:, 6:] = offset_psd * dt_s * I3
        return _frozen(F), _frozen(Q)
    A = np.zeros((9, 9))
    A[:3, 3:6] = I3
    A[3:6, :3] = -(pull_omega**2) * I3
    A[3:6, 3:6] = -2.0 * damping * pull_omega * I3
    A[3:6, 6:] = pull_omega**2 * I3
    LQL = np.zeros((9, 9))
    LQL[3:6, 3:6] = accel_psd * I3
    LQL[6:, 6:] = offset_psd * I3
    M = np.zeros((18, 18))
    M[:9, :9] = -A
    M[:9, 9:] = LQL
    M[9:, 9:] = A.T
    E = expm(M * dt_s)
    F = E[9:, 9:].T
    Q = F @ E[:9, 9:]
    return _frozen(np.ascontiguousarray(F)), _frozen(0.5 * (Q + Q.T))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass
class Estimate:
    """A state estimate at ``t_ns``: x = [p, v] (m, m/s), or [p, v, b] for the Kalman
    tracker (b: rest offset from the trap, m), and its covariance. ``P[:6, :6]`` is the
    covariance of [p, v] that messages carry."""

    t_ns: int
    x: np.ndarray
    P: np.ndarray
    held: bool = False

    @property
    def position_m(self) -> np.ndarray:
        return self.x[:3]

    @property
    def velocity_m_s(self) -> np.ndarray:
        return self.x[3:6]


@dataclass(frozen=True)
class UpdateResult:
    """What one measurement did: ``outcome`` is "started", "accepted" or "rejected";
    ``d2`` is the innovation's squared Mahalanobis distance (0 when a track started)."""

    outcome: str
    d2: float
    estimate: Estimate | None


class KalmanTracker:
    """Constant-velocity Kalman filter with the trap as a known input (see module doc)."""

    method = "kalman"

    def __init__(
        self,
        config: TrackerConfig,
        prior_xyz_m: np.ndarray,
        box_m: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """``box_m`` = (low, high) corners (m) the particle's centre cannot leave (the tank
        less the particle's radius): a prediction is stopped at its walls, as the particle
        is, instead of being extrapolated through the array while only camera V sees it."""
        self.config = config
        self.prior_xyz_m = np.asarray(prior_xyz_m, dtype=np.float64)
        self.box_m = None if box_m is None else (np.asarray(box_m[0]), np.asarray(box_m[1]))
        self.trap_m: np.ndarray | None = None
        self.estimate: Estimate | None = None
        self.rejections_in_row = 0
        self.updates = 0  # accepted updates since the track started

    # --- process model ------------------------------------------------------------------

    def set_trap(self, position_m: np.ndarray | None) -> None:
        """The trap the array is driving now (None: array off or no trap yet)."""
        self.trap_m = None if position_m is None else np.asarray(position_m, dtype=np.float64)

    def is_held(self, x: np.ndarray) -> bool:
        """Held when a trap is applied and the position lies within ``hold_radius_m`` of it."""
        if self.trap_m is None:
            return False
        return bool(np.linalg.norm(x[:3] - self.trap_m) <= self.config.hold_radius_m)

    def propagate(self, est: Estimate, t_ns: int) -> Estimate:
        """The estimate moved to ``t_ns`` by the process model (free or held)."""
        dt = (t_ns - est.t_ns) * 1e-9
        if dt <= 0.0:
            return Estimate(est.t_ns, est.x.copy(), est.P.copy(), est.held)
        held = self.is_held(est.x)
        cfg = self.config
        omega = 2.0 * math.pi * cfg.hold_natural_hz if held else 0.0
        q = cfg.hold_accel_psd_m2_s3 if held else cfg.accel_psd_m2_s3
        F, Q = _transition(dt, q, omega, cfg.hold_damping_ratio, cfg.hold_offset_psd_m2_s)
        shift = np.zeros(9)
        if held and self.trap_m is not None:
            shift[:3] = self.trap_m  # the model is linear in p − p_trap
        x = shift + F @ (est.x - shift)
        if self.box_m is not None:
            lo, hi = self.box_m
            below, above = x[:3] < lo, x[:3] > hi
            x[:3] = np.clip(x[:3], lo, hi)
            # At a wall the particle stops moving into it (the simulator's wall rule too).
            x[3:6][(below & (x[3:6] < 0)) | (above & (x[3:6] > 0))] = 0.0
        P = F @ est.P @ F.T + Q
        return Estimate(t_ns, x, 0.5 * (P + P.T), held)

    @property
    def hold_offset_m(self) -> np.ndarray:
        """The learnt rest offset b from the trap (m); zero without a track."""
        return np.zeros(3) if self.estimate is None else self.estimate.x[6:].copy()

    def predict(self, t_ns: int) -> Estimate | None:
        """The track's state at ``t_ns`` (a future time for a prediction); None without track."""
        return None if self.estimate is None else self.propagate(self.estimate, t_ns)

    # --- measurement --------------------------------------------------------------------

    def _start(
        self, t_ns: int, model: CameraModel, uv: np.ndarray, rows: Sequence[int]
    ) -> Estimate:
        """A new track from one measurement: least squares about the prior position, with the
        prior's information on the axes the cameras do not see."""
        cfg = self.config
        prior, sigma = self.prior_xyz_m, cfg.prior_sigma_m
        b = np.zeros(3) if self.estimate is None else self.estimate.x[6:].copy()
        if self.trap_m is not None and len(list(rows)) < 4:
            # one camera while a trap is applied: a held particle sits near it, so the axis
            # the camera does not see starts at the trap (plus the rest offset learnt so
            # far), not at the calibration's reference point
            prior, sigma = self.trap_m + b, cfg.hold_offset_sigma_m
        x0 = solve_rows(model, uv, rows, prior)
        Jr = model.jacobian_at(x0)[list(rows)]
        info = Jr.T @ Jr / cfg.pixel_sigma_px**2 + np.eye(3) / sigma**2
        P = np.zeros((9, 9))
        P[:3, :3] = np.linalg.inv(info)
        P[3:6, 3:6] = np.eye(3) * cfg.init_velocity_sigma_m_s**2
        P[6:, 6:] = np.eye(3) * cfg.hold_offset_sigma_m**2
        x = np.concatenate([x0, np.zeros(3), b])
        return Estimate(t_ns, x, P, self.is_held(x))

    def gate(self, dim: int) -> float:
        """The χ² threshold of an innovation of ``dim`` rows."""
        # chi2.ppf(p, dim) as the inverse survival function: scipy.stats costs 1.3 s to import
        return float(chdtri(dim, 1.0 - self.config.gate_probability))

    def innovation(
        self, t_ns: int, model: CameraModel, uv: np.ndarray, rows: Sequence[int]
    ) -> tuple[Estimate, np.ndarray, np.ndarray, np.ndarray, float] | None:
        """(prediction, innovation y, H, S, d²) of a measurement against the track, or None."""
        if self.estimate is None:
            return None
        pred = self.propagate(self.estimate, t_ns)
        idx = list(rows)
        y = np.asarray(uv, dtype=np.float64)[idx] - model.project(pred.x[:3])[idx]
        H = np.zeros((len(idx), 9))
        H[:, :3] = model.jacobian_at(pred.x[:3])[idx]
        R = np.eye(len(idx)) * self.config.pixel_sigma_px**2
        S = H @ pred.P @ H.T + R
        d2 = float(y @ np.linalg.solve(S, y))
        return pred, y, H, S, d2

    def update(
        self, t_ns: int, model: CameraModel, uv_px: np.ndarray, rows: Sequence[int]
    ) -> UpdateResult:
        """Fuse the image coordinates ``uv_px[rows]`` (px) captured at ``t_ns``."""
        uv = np.asarray(uv_px, dtype=np.float64)
        cfg = self.config
        if self.estimate is not None:
            gap = (t_ns - self.estimate.t_ns) * 1e-9
            if gap > cfg.max_gap_s or gap < 0.0:  # a long gap, or time went backwards
                self.estimate = None
        found = self.innovation(t_ns, model, uv, rows)
        if found is None:
            self.estimate = self._start(t_ns, model, uv, rows)
            self.rejections_in_row = 0
            self.updates = 0
            return UpdateResult("started", 0.0, self.estimate)
        pred, y, H, S, d2 = found
        if self.updates >= cfg.gate_after_updates and d2 > self.gate(len(list(rows))):
            self.rejections_in_row += 1
            if self.rejections_in_row >= cfg.max_rejections:
                self.estimate = self._start(t_ns, model, uv, rows)
                self.rejections_in_row = 0
                self.updates = 0
                return UpdateResult("started", d2, self.estimate)
            return UpdateResult("rejected", d2, None)
        R = np.eye(len(y)) * cfg.pixel_sigma_px**2
        K = pred.P @ H.T @ np.linalg.inv(S)
        x = pred.x + K @ y
        IKH = np.eye(9) - K @ H
        P = IKH @ pred.P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric positive
        self.estimate = Estimate(t_ns, x, 0.5 * (P + P.T), self.is_held(x))
        self.rejections_in_row = 0
        self.updates += 1
        return UpdateResult("accepted", d2, self.estimate)

    def reset(self) -> None:
        """Forget the track (a new particle, or the operator asked)."""
        self.estimate = None
        self.rejections_in_row = 0
        self.updates = 0


class ThreeFramePredictor:
    """The paper's Eq. 4: C_pred = C3 + (C3 − C1) / (t3 − t1) × (t_dip + t_trans).

    C1..C3 are the last three two-camera localisations (Eq. 2); their covariance is
    ``position_sigma_m``² I each, propagated linearly. Frames with one camera only are not used
    (the paper needs both views). Frames further apart than ``max_gap_s`` restart the history.
    """

    method = "eq4"

    def __init__(self, position_sigma_m: float, max_gap_s: float = 0.5) -> None:
        self.position_sigma_m = float(position_sigma_m)
        self.max_gap_s = float(max_gap_s)
        self.history: deque[tuple[int, np.ndarray]] = deque(maxlen=3)

    def add(self, t_ns: int, xyz_m: np.ndarray) -> None:
        """Record one localisation (m) at capture time ``t_ns``."""
        if self.history and (t_ns - self.history[-1][0]) * 1e-9 > self.max_gap_s:
            self.history.clear()
        if self.history and t_ns <= self.history[-1][0]:
            return
        self.history.append((int(t_ns), np.asarray(xyz_m, dtype=np.float64).copy()))

    @property
    def ready(self) -> bool:
        """True once three frames are in hand (the controller's "3 consecutive detections")."""
        return len(self.history) == 3

    def velocity(self) -> np.ndarray:
        """(C3 − C1) / (t3 − t1), m/s; zero before two frames."""
        if len(self.history) < 2:
            return np.zeros(3)
        (t1, c1), (t3, c3) = self.history[0], self.history[-1]
        return (c3 - c1) / ((t3 - t1) * 1e-9)

    def predict(self, t_ns: int) -> Estimate | None:
        """Eq. 4 at ``t_ns`` (horizon = t_ns − t3); None before three frames."""
        if not self.ready:
            return None
        (t1, c1), (t3, c3) = self.history[0], self.history[-1]
        a = (t_ns - t3) / (t3 - t1)
        x = np.concatenate([c3 + a * (c3 - c1), self.velocity()])
        s2 = self.position_sigma_m**2
        span = (t3 - t1) * 1e-9
        P = np.zeros((6, 6))
        P[:3, :3] = ((1.0 + a) ** 2 + a**2) * s2 * np.eye(3)
        P[3:, 3:] = 2.0 * s2 / span**2 * np.eye(3)
        P[:3, 3:] = P[3:, :3] = ((1.0 + a) + a) * s2 / span * np.eye(3)
        return Estimate(int(t_ns), x, P)
