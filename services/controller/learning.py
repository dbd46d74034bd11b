"""Learning where an unknown particle rests: the bounded integrator step and its follow check.

The controller (``machine.TrappingMachine._learn``, config ``rest_learning``) moves the trap
centre c so that the held particle rests on the target t: it rests at c + b for a b it is not
told (gravity sag, the trap's shape, streaming), so with the learned offset o the centre is
c = t − o, and each update is o ← o + g e with e the measured mean rest error.

**Why it converges without overshoot.** If b does not change over the step and the particle
has *finished* moving after the previous update, e_{n+1} = (1 − g) e_n: monotonic for g ≤ 1.
The step is clamped (≤ ``max_step``: inside the trap's linear range) and the offset too
(≤ ``max_offset``; the machine re-bases the target when the centre is clamped into the
workspace), so nothing can wind up.

**The follow check.** "Finished moving" is the catch: after the centre moves by Δc the
particle relaxes to its new rest point with the trap's time constant τ = 3πμd / K (Stokes
drag over stiffness: 40 ms for PS 400 µm in the octahedron at 40 Pa·m, ~0.1 s at 0.7 ×
the amplitude, more through the locator's filter). A sample taken while it still creeps
toward the new point measures part of the error that the last step already corrected, and
integrating it again overshoots (a fixed settle time fails for τ ≳ the settle time; tested
with τ = 0.4 and 1.5 s). So after a correction the next one waits until the particle has
followed it: the mean rest point has moved along Δc by at least (1 − ``follow_tolerance``)
|Δc| from where it was (the remaining creep is then ≤ tol |Δc|, and the overshoot it can
cause ≤ g · tol · |Δc|: 7 % of the step for g = 0.7, tol = 0.1), or ``follow_timeout_s`` has
passed (the rest point does not move rigidly with the trap: b changed with the position), or
(the machine's ``learn_follow_stopped``) the particle has stopped short: its creep since the
trap settled shows the decay done (:func:`relaxation_rest`'s end point within the dead band of
where it rests), so it has followed as far as it will, and waiting for the timeout would only
leave the error uncorrected (over an imperfect array PDMS 700 µm moved 0.29 mm for a 0.41-mm
step and rested 0.24 mm under its target for the 3 s of the hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LearnStep:
    """One update's result: the new offset (m), whether it was clamped to the bound."""

    offset_m: np.ndarray
    clamped: bool


def learn_step(offset_m: np.ndarray, error_m: np.ndarray, gain: float, max_step_m: float,
               max_offset_m: float) -> LearnStep:
    """o + g e, the change at most ``max_step_m`` long, the offset at most ``max_offset_m``."""
    step = gain * np.asarray(error_m, dtype=float)
    norm = float(np.linalg.norm(step))
    if norm > max_step_m:
        step *= max_step_m / norm
    offset = np.asarray(offset_m, dtype=float) + step
    size = float(np.linalg.norm(offset))
    clamped = size > max_offset_m
    if clamped:
        offset *= max_offset_m / size
    return LearnStep(offset, clamped)


@dataclass(frozen=True)
class Follow:
    """What the particle must do after a correction before the next one (module docstring):
    the centre moved by ``centre_step_m`` at ``since_ns``, so it should come to rest at
    ``expected_m`` (where it rested, or was expected to, plus the step: a rigid b), in the
    trap ``trap_id`` (any other trap, e.g. a carry's, voids the check)."""

    expected_m: np.ndarray
    centre_step_m: np.ndarray
    since_ns: int
    trap_id: int = 0

    def remaining_m(self, rest_m: np.ndarray) -> float:
        """How far short of ``expected_m`` along the step the particle rests (m)."""
        size = float(np.linalg.norm(self.centre_step_m))
        if size == 0.0:
            return 0.0
        return float(np.dot(self.expected_m - np.asarray(rest_m, dtype=float),
                            self.centre_step_m)) / size

    def followed(self, rest_m: np.ndarray, now_ns: int, tolerance: float,
                 timeout_s: float, floor_m: float = 0.0) -> str:
        """"arrived" when the particle, resting at ``rest_m``, is within ``tolerance`` × the
        step (but never less than ``floor_m``: what the mean rest point resolves) of where it
        should rest; "timeout" when it has not after ``timeout_s``; "" else. Without the floor
        a last small step (70 µm: 7 µm at tolerance 0.1, below the locator's noise) would wait
        for the timeout; the creep left below the floor can add at most gain × floor to the
        next correction."""
        size = float(np.linalg.norm(self.centre_step_m))
        if self.remaining_m(rest_m) <= max(tolerance * size, floor_m):
            return "arrived"
        if (now_ns - self.since_ns) * 1e-9 >= timeout_s:
            return "timeout"
        return ""

    def after(self, how: str, rest_m: np.ndarray, centre_step_m: np.ndarray,
              now_ns: int, trap_id: int) -> Follow:
        """The check for the next correction, from where the particle rests plus the creep
        this one may still leave along its step (it arrived short of where it was expected:
        the mean rest point still lags its true rest point by that much). Arrived beyond it
        (a rest point that moves more than the centre, e.g. 1.1 × under a beam trap), timed
        out or stopped short (not rigidly), the base is where it rests: measured from the
        expected point instead, a next step in the opposite direction would wait for the
        timeout."""
        rest = np.asarray(rest_m, dtype=float)
        base = rest
        size = float(np.linalg.norm(self.centre_step_m))
        if how == "arrived" and size > 0.0:
            base = rest + max(self.remaining_m(rest), 0.0) * self.centre_step_m / size
        return Follow(base + centre_step_m, np.asarray(centre_step_m, dtype=float), now_ns,
                      trap_id)


#: Relaxation times tried by :func:`relaxation_rest` (s): 0.05-5 s, log-spaced. The overdamped
#: particle's τ = 3πμd / K spans PS 400 µm in the octahedron (~0.04 s) to PDMS 400-500 µm
#: 10 mm off the axis under the focus (K_z ≈ 9-11 µN/m: 0.4-0.5 s, ≈ 1 s through the
#: locator's filter).
RELAX_TAUS_S = np.geomspace(0.05, 5.0, 48)
RELAX_MIN_SAMPLES = 6


def relaxation_rest(t_s: np.ndarray, pos_m: np.ndarray,
                    taus_s: np.ndarray = RELAX_TAUS_S) -> tuple[np.ndarray, float] | None:
    """Where a particle creeping toward its rest point will stop (m, (3,)) and the relaxation
    time (s), from its positions ``pos_m`` (n, 3) at times ``t_s`` (n,) since its trap last
    changed; None if there is too little to tell.

    Why: after a correction the particle follows its trap with τ = 3πμd / K (Stokes drag over
    the trap's stiffness; its inertia, ρ d² / 18μ ≈ 15 ms, is negligible), and where K is
    weak the creep is slower than the rest speed, so the mean of "at rest" states is a point it
    has not reached yet: correcting that error again makes it overshoot (PDMS 500 µm 10 mm off
    the axis: 0.5-1 mm/s of creep, 0.1-0.19 mm under its target after 3 s). The overdamped
    particle in a harmonic well approaches p∞ as p(t) = p∞ + B e^{−(t − t_n)/τ}. For each τ of
    a log grid the six numbers p∞, B are a linear least-squares fit; the τ of the least
    residual wins. None when there are fewer than :data:`RELAX_MIN_SAMPLES` states or the
    best τ exceeds the states' time span: the decay has not been seen, and a slow approach
    cannot be told from a drift (then the caller keeps its plain mean)."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_m, dtype=float)
    n = t.shape[0]
    if n < RELAX_MIN_SAMPLES or p.shape != (n, 3):
        return None
    span = float(t[-1] - t[0])
    if not span > 0.0:
        return None
    best: tuple[float, np.ndarray, float] | None = None
    for tau in taus_s:
        # e^{−(t − t_n)/τ}: 1 at the last state, growing back in time (capped: far back the
        # term is the start of the approach, which the fit then need not follow exactly)
        basis = np.column_stack([np.ones(n), np.exp(np.minimum((t[-1] - t) / tau, 50.0))])
        coef, *_ = np.linalg.lstsq(basis, p, rcond=None)
        resid = float(np.sum((basis @ coef - p) ** 2))
        if best is None or resid < best[0]:
            best = (resid, coef[0], float(tau))
    assert best is not None
    _, rest, tau = best
    if tau > span:
        return None
    return rest, tau


def zone_offset(position_m: np.ndarray, expected_m: np.ndarray, below_m: float,
                above_m: float) -> np.ndarray:
    """The particle's offset (m) from the nearest point of the vertical segment from
    ``below_m`` below to ``above_m`` above ``expected_m`` (where it should rest): the zone is
    the ball of the zone radius about that segment (a capsule). With (0, 0) it is the plain
    offset from ``expected_m``.

    Why a segment: an unknown particle rests on the trap's vertical at a height it is not told
    (gravity against the trap's axial force: 1-3.5 mm above a beam trap's focus), so until
    the offset is learned the zone must admit any height in the window, and not more
    laterally than the trap's own well."""
    off = np.asarray(position_m, dtype=float) - np.asarray(expected_m, dtype=float)
    off[2] -= min(max(float(off[2]), -below_m), above_m)
    return off
