"""``python -m tools.bench hologram --json FILE``: hologram synthesis and field evaluation speed.

1. Time per hologram (2500 elements) for every trap kind, median over repeats on one core,
   beside a straightforward numpy baseline doing the same job in the same run:
   - focus / vortex / twin: ``np.linalg.norm`` distances, the paper's Eq. 3 written literally
     (2π − mod(−2π d/λ, 2π)), ``np.arctan2`` / ``np.where`` on top;
   - octahedra: all 6 × 2500 distances with ``np.linalg.norm``, then the group's column;
   - ib: the same IBP iterations with a propagator matrix built by complex ``np.exp`` and
     ``np.sinc`` and BLAS ``@`` products.
   Goals: focus, octahedron, vortex, twin ≤ 0.1 ms; ib for 6 points ≤ 5 ms.
2. Field evaluations per second at random points in the workspace: complex pressure, and the
   Gor'kov force (which needs ∇p and ∇∇p), against a direct-summation baseline (complex
   ``np.exp``, ``np.sinc``, BLAS) and, for the force, against central differences of the
   baseline Gor'kov potential (∇p also by central differences).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.acoustics import PS, ArrayGeometry, Particle, gorkov_force, pressure, synthesize
from common.acoustics.gorkov import _coefficients
from common.acoustics.traps import (
    PAPER_OCTAHEDRON_DIAMETER_M,
    VERTEX_DIRECTIONS,
    octahedron_groups,
    tuned_octahedron,
)
from common.rig import load_rig

GOALS_MS = {
    "focus": 0.1,
    "octahedron": 0.1,
    "octahedron-paper": 0.1,
    "vortex": 0.1,
    "twin": 0.1,
    "ib": 5.0,
}


def median_time(fn: Callable[[], Any], repeats: int, min_s: float = 0.2) -> float:
    """Median wall time of one call (s), over ``repeats`` calls or at least ``min_s``."""
    fn()
    times: list[float] = []
    t_end = time.perf_counter() + min_s
    while len(times) < repeats or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 20 * repeats:
            break
    return statistics.median(times)


class Baseline:
    """Straightforward numpy implementations of the same jobs (the benchmark's reference)."""

    def __init__(self, geom: ArrayGeometry) -> None:
        self.g = geom
        self.c = geom.centres_m.copy()
        self.lam = geom.wavelength_m
        self.k = geom.wavenumber_rad_m
        self.groups = octahedron_groups(geom)

    def eq3(self, d: np.ndarray) -> np.ndarray:
        return 2 * np.pi - np.mod(-2 * np.pi * d / self.lam, 2 * np.pi)

    def focus(self, p: np.ndarray) -> np.ndarray:
        return self.eq3(np.linalg.norm(self.c - p, axis=1))

    def vortex(self, p: np.ndarray) -> np.ndarray:
        helix = np.arctan2(self.c[:, 1] - p[1], self.c[:, 0] - p[0])
        return np.mod(self.focus(p) + helix, 2 * np.pi)

    def twin(self, p: np.ndarray) -> np.ndarray:
        return np.mod(self.focus(p) + np.where(self.c[:, 0] > p[0], np.pi, 0.0), 2 * np.pi)

    def octahedron(self, p: np.ndarray, diameter: float, offsets: np.ndarray) -> np.ndarray:
        verts = p + 0.5 * diameter * VERTEX_DIRECTIONS
        d = np.linalg.norm(self.c[:, None, :] - verts[None, :, :], axis=2)  # (N, 6)
        d_own = d[np.arange(self.c.shape[0]), self.groups]
        return np.mod(self.eq3(d_own) + offsets[self.groups], 2 * np.pi)

    def matrix(self, pts: np.ndarray) -> np.ndarray:
        d = pts[:, None, :] - self.c[None, :, :]
        r = np.linalg.norm(d, axis=2)
        b = self.k * self.g.element_size_m / 2
        dirv = np.sinc(b * d[..., 0] / r / np.pi) * np.sinc(b * d[..., 1] / r / np.pi)
        return dirv * np.exp(-1j * self.k * r) / r

    def pressure(self, phases: np.ndarray, pts: np.ndarray) -> np.ndarray:
        out = np.empty(pts.shape[0], complex)
        q = self.g.source_pa_m * np.exp(1j * phases)
        for s in range(0, pts.shape[0], 16):
            out[s : s + 16] = self.matrix(pts[s : s + 16]) @ q
        return out

    def ib(self, foci: np.ndarray, nulls: np.ndarray, iterations: int) -> np.ndarray:
        h, hn = self.matrix(foci), self.matrix(nulls)
        b = hn.conj().T @ np.linalg.inv(hn @ hn.conj().T)
        amp = np.ones(foci.shape[0])
        q = np.exp(1j * np.angle(h.conj().T @ amp))
        w = np.ones_like(amp)
        for _ in range(iterations):
            p = h @ q
            rel = np.abs(p) / amp
            w = w * rel.mean() / rel
            v = h.conj().T @ (w * amp * p / np.abs(p))
            q = np.exp(1j * np.angle(v - b @ (hn @ v)))
        for _ in range(30):
            q = np.exp(1j * np.angle(q - b @ (hn @ q)))
        return np.angle(q)

    def gorkov_force(
        self, phases: np.ndarray, pts: np.ndarray, part: Particle, medium: Any
    ) -> np.ndarray:
        k1, k2 = _coefficients(self.g, part, medium)
        h = self.lam / 64

        def potential(x: np.ndarray) -> np.ndarray:
            p0 = self.pressure(phases, x)
            grad2 = np.zeros(x.shape[0])
            for a in range(3):
                e = np.zeros(3)
                e[a] = h
                dp = (self.pressure(phases, x + e) - self.pressure(phases, x - e)) / (2 * h)
                grad2 += np.abs(dp) ** 2
            return k1 * np.abs(p0) ** 2 - k2 * grad2

        f = np.zeros((pts.shape[0], 3))
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            f[:, a] = -(potential(pts + e) - potential(pts - e)) / (2 * h)
        return f


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.bench hologram", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--json", required=True, help="write results here")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--points", type=int, default=2000, help="field points for the throughput test")
    args = ap.parse_args(argv)
    rig = load_rig(args.rig)
    geom = ArrayGeometry.from_rig(rig)
    base = Baseline(geom)
    lo, hi = np.array(rig.workspace.min_m), np.array(rig.workspace.max_m)
    pos = 0.5 * (lo + hi)
    rng = np.random.default_rng(0)
    diameter, offsets = tuned_octahedron(pos[2])
    foci = pos + 0.5 * PAPER_OCTAHEDRON_DIAMETER_M * VERTEX_DIRECTIONS

    print(
        f"hologram synthesis, {geom.n_elements} elements, "
        f"trap at {np.round(pos * 1e3, 2).tolist()} mm"
    )
    print(
        f"{'kind':18s} {'this (ms)':>10s} {'baseline (ms)':>14s} {'speed-up':>9s} "
        f"{'goal (ms)':>10s}  ok"
    )
    baselines: dict[str, Callable[[], Any]] = {
        "focus": lambda: base.focus(pos),
        "octahedron": lambda: base.octahedron(pos, diameter, offsets),
        "octahedron-paper": lambda: base.octahedron(pos, PAPER_OCTAHEDRON_DIAMETER_M, np.zeros(6)),
        "vortex": lambda: base.vortex(pos),
        "twin": lambda: base.twin(pos),
        "ib": lambda: base.ib(foci, pos[None, :], 20),
    }
    rows: list[dict[str, Any]] = []
    for kind, goal in GOALS_MS.items():
        reps = 20 if kind == "ib" else args.repeats
        t_this = median_time(lambda kind=kind: synthesize(kind, geom, pos), reps)
        t_base = median_time(baselines[kind], reps)
        ok = t_this * 1e3 <= goal
        rows.append(
            {
                "kind": kind,
                "this_ms": t_this * 1e3,
                "baseline_ms": t_base * 1e3,
                "speedup": t_base / t_this,
                "goal_ms": goal,
                "meets_goal": ok,
            }
        )
        print(
            f"{kind:18s} {t_this * 1e3:10.4f} {t_base * 1e3:14.4f} {t_base / t_this:8.1f}x "
            f"{goal:10.2f}  {'yes' if ok else 'NO'}"
        )
    # consistency: the baseline computes the same holograms
    for kind in ("focus", "vortex", "twin", "octahedron"):
        a = np.exp(1j * synthesize(kind, geom, pos))
        b = np.exp(1j * baselines[kind]())
        if np.max(np.abs(a - b)) > 1e-5:
            raise AssertionError(f"baseline and library disagree for {kind}")

    pts = rng.uniform(lo, hi, (args.points, 3))
    phases = synthesize("octahedron", geom, pos)
    part = Particle(PS, 400e-6)
    t_p = median_time(lambda: pressure(geom, phases, pts), 3, 0.5)
    t_pb = median_time(lambda: base.pressure(phases, pts), 3, 0.5)
    n_f = max(20, args.points // 20)
    t_f = median_time(lambda: gorkov_force(geom, phases, pts[:n_f], part, rig.medium), 3, 0.5)
    t_fb = median_time(lambda: base.gorkov_force(phases, pts[:n_f], part, rig.medium), 1, 0.5)
    t_f1 = median_time(lambda: gorkov_force(geom, phases, pts[:1], part, rig.medium), 50, 0.3)
    f_err = np.max(
        np.abs(
            gorkov_force(geom, phases, pts[:5], part, rig.medium)
            - base.gorkov_force(phases, pts[:5], part, rig.medium)
        )
    )
    f_scale = np.max(np.abs(gorkov_force(geom, phases, pts[:5], part, rig.medium)))
    field = {
        "pressure_points_per_s": args.points / t_p,
        "pressure_points_per_s_baseline": args.points / t_pb,
        "force_points_per_s": n_f / t_f,
        "force_points_per_s_baseline": n_f / t_fb,
        "force_single_point_ms": t_f1 * 1e3,
        "force_rel_diff_vs_baseline": float(f_err / f_scale),
    }
    print(f"\nfield evaluations ({geom.n_elements} elements), points per second")
    print(f"{'quantity':28s} {'this':>12s} {'baseline':>12s} {'speed-up':>9s}")
    for label, key, speedup in (
        ("complex pressure", "pressure_points_per_s", t_pb / t_p),
        ("Gor'kov force (analytic)", "force_points_per_s", t_fb / t_f),
    ):
        print(f"{label:28s} {field[key]:12.0f} {field[key + '_baseline']:12.0f} {speedup:8.1f}x")
    print(
        f"force at one point: {t_f1 * 1e3:.3f} ms; |analytic − finite-difference baseline| "
        f"/ max|F| = {field['force_rel_diff_vs_baseline']:.1e}"
    )
    out = {
        "benchmark": "hologram",
        "cpu_count": os.cpu_count(),
        "elements": geom.n_elements,
        "position_m": pos.tolist(),
        "holograms": rows,
        "field": field,
        "all_goals_met": all(r["meets_goal"] for r in rows),
        "note": "medians over repeats; numpy ufuncs single-threaded; time per call, warm",
    }
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {args.json}")
    return 0 if math.isfinite(t_p) else 1
