"""Iterative multi-point phase-only hologram solver (iterative backpropagation with nulls).

Iterative backpropagation (IBP, Marzo & Drinkwater, PNAS 2019, the paper's ref. [12]): with
H (M, N) the propagator from elements to the M target points (:func:`transfer_matrix`),

1. start from the phase of the conjugate backpropagation of unit targets, q = A e^{i arg(Hᴴ 1)};
2. forward: p = H q;
3. keep each target's phase, set its amplitude to w_j a_j, where the weights w_j are updated
   as in weighted Gerchberg-Saxton (w_j ← w_j · mean(|p|/a) / (|p_j|/a_j)) to even out the
   foci relative to the requested amplitudes a_j;
4. backward: q' = Hᴴ t; project q' onto the null space of the null points' rows,
   q' ← q' − H_nᴴ (H_n H_nᴴ)⁻¹ H_n q', so the nulls are exact before the phase-only step;
5. phase-only constraint q = A e^{i arg q'}; repeat from 2 until the iteration count or the
   time budget is spent;
6. the phase-only step spoils the nulls, so they are polished at the end by alternating
   projections between {H_n q = 0} and {|q_i| = A} (a few tens of cheap steps, until the
   nulls are below 1 % of the mean focus or the time budget is spent; the iterations of
   steps 2-5 stop at 70 % of the budget to leave room for this).

The returned :class:`SolveInfo` says how deep the nulls are.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from common.acoustics.field import transfer_matrix
from common.acoustics.geometry import ArrayGeometry

_POLISH_STEPS = 30
_ITERATE_SHARE = 0.7  # share of the time budget for the IBP iterations; the rest polishes nulls


@dataclass(frozen=True)
class SolveInfo:
    """Outcome of one solve: iterations done, wall time (s), |p| at foci and nulls (Pa)."""

    iterations: int
    elapsed_s: float
    focus_pa: np.ndarray
    null_pa: np.ndarray


def _as_points(name: str, pts: np.ndarray | list, allow_empty: bool) -> np.ndarray:
    a = np.asarray(pts, dtype=float)
    if a.size == 0 and allow_empty:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(
            f"{name}: shape {a.shape}: expected a non-empty list of [x, y, z] in metres"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite coordinates")
    return a


def iterative_backpropagation(
    geom: ArrayGeometry,
    foci_m: np.ndarray,
    amplitudes: np.ndarray | None = None,
    nulls_m: np.ndarray | None = None,
    iterations: int = 30,
    time_budget_s: float = 4e-3,
) -> tuple[np.ndarray, SolveInfo]:
    """Phases (N,) rad that put relative amplitudes ``amplitudes`` at ``foci_m`` (F, 3) m and
    (approximately) zero pressure at ``nulls_m`` (Z, 3) m, within ``iterations`` and
    ``time_budget_s`` (whichever ends first; at least one iteration runs). The budget covers
    the whole call, propagator set-up included, give or take one step (~0.1 ms)."""
    t0 = time.perf_counter()
    foci = _as_points("foci_m", foci_m, allow_empty=False)
    nulls = _as_points("nulls_m", [] if nulls_m is None else nulls_m, allow_empty=True)
    if amplitudes is None:
        amp = np.ones(foci.shape[0])
    else:
        amp = np.asarray(amplitudes, dtype=float)
        if amp.shape != (foci.shape[0],) or not np.all(np.isfinite(amp)) or np.any(amp <= 0):
            raise ValueError(
                f"amplitudes: {amplitudes!r}: expected {foci.shape[0]} positive numbers"
            )
    if (
        isinstance(iterations, bool)
        or not isinstance(iterations, int)
        or not 1 <= iterations <= 10_000
    ):
        raise ValueError(f"iterations = {iterations!r}: must be an integer in [1, 10000]")
    if not (math.isfinite(time_budget_s) and time_budget_s > 0):
        raise ValueError(f"time_budget_s = {time_budget_s!r}: must be > 0")

    h = transfer_matrix(geom, foci)
    hh = np.ascontiguousarray(h.conj().T)
    n_null = nulls.shape[0]
    hn = transfer_matrix(geom, nulls) if n_null else np.zeros((0, geom.n_elements), complex)
    # B = H_nᴴ (H_n H_nᴴ)⁻¹: q − B (H_n q) is the nearest point with zero pressure at the nulls.
    b = (
        np.ascontiguousarray(hn.conj().T @ np.linalg.inv(hn @ hn.conj().T))
        if n_null
        else np.zeros((geom.n_elements, 0), complex)
    )

    # Small matrix-vector products by einsum: no BLAS threads competing for the 2 cores.
    def fwd(mat: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("mn,n->m", mat, v)

    def project_nulls(v: np.ndarray) -> np.ndarray:
        return v - np.einsum("nz,z->n", b, fwd(hn, v)) if n_null else v

    def unit(v: np.ndarray) -> np.ndarray:
        return v / (np.abs(v) + 1e-300)

    q = unit(project_nulls(np.einsum("nm,m->n", hh, amp.astype(complex))))
    weights = np.ones_like(amp)
    done = 0
    while done < iterations:
        p = fwd(h, q)
        mag = np.abs(p) + 1e-300
        rel = mag / amp
        weights = weights * (np.mean(rel) / rel)
        q = unit(project_nulls(np.einsum("nm,m->n", hh, weights * amp * p / mag)))
        done += 1
        if time.perf_counter() - t0 >= _ITERATE_SHARE * time_budget_s:
            break
    # Polish the nulls by alternating projections between {H_n q = 0} and {|q_i| = 1}
    # (each step costs ~N·Z; stops at 1 % of the mean focus or at the time budget).
    for _ in range(_POLISH_STEPS if n_null else 0):
        if np.max(np.abs(fwd(hn, q))) <= 0.01 * np.mean(np.abs(fwd(h, q))):
            break
        q = unit(project_nulls(q))
        if time.perf_counter() - t0 >= time_budget_s:
            break
    phases = np.mod(np.angle(q), 2.0 * math.pi)
    a = geom.source_pa_m
    info = SolveInfo(
        iterations=done,
        elapsed_s=time.perf_counter() - t0,
        focus_pa=np.abs(fwd(h, q)) * a,
        null_pa=np.abs(fwd(hn, q)) * a,
    )
    return phases, info
