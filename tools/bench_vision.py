"""``python -m tools.bench vision --json FILE``: speed and accuracy of the particle detectors
on full-resolution (2448 × 2050) frames rendered by the simulator's camera H.

Speed (ms per frame, one OpenCV thread, median and p90 over the frames):
- paper: the paper's pipeline (Fig. 7) on full frames: the baseline;
- fast-acquire: the fast detector without a prior (coarse full-frame search), track reset
  before every frame;
- fast-track: the fast detector following a falling particle (search region).

Accuracy (sub-pixel error vs the true projection, RMS and max, px): a falling particle
(500 µm, 12 mm/s, 3 ms exposure) at several SNR, then at SNR 20 among debris and bubbles;
false detections on frames with distractors only. Both detectors, same frames.

Rendering (the simulator's cameras, ``services/simulator/render.py``): ms per full frame
for an empty scene, a moving particle, a particle among distractors, and the needle, against
a straightforward baseline measured in the same run (fresh Gaussian noise for every pixel and
float compositing of the whole frame).

Goals (issue 6): tracking ≤ 1 ms and acquisition ≤ 5 ms per frame on one core; tracking
≥ 30 × faster than paper mode; ≤ 0.1 px RMS at SNR 20; no false detection on frames with
distractors only. Rendering (issue 4): ≤ 8 ms per full frame.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.rig import load_rig
from services.camera.vision.fast import FastDetector
from services.camera.vision.feature import SizePrior
from services.camera.vision.paper import PaperDetector
from services.camera.vision.testframes import (
    distractor_frames,
    falling_track,
    make_synthetic_camera,
    random_particle_frames,
)
from services.simulator.render import (
    NeedleView,
    ParticleView,
    RenderSettings,
    Scene,
    make_sim_camera,
    random_distractors,
    render_frame,
)

GOALS = {
    "track_ms": 1.0,
    "acquire_ms": 5.0,
    "speedup_track_vs_paper": 30.0,
    "rms_px_snr20": 0.1,
    "false_detections": 0,
    "render_ms": 8.0,
}
DISTRACTORS = {"debris_count": 12, "bubble_count": 5}


def _ms(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "min_ms": float(np.min(a)), "n": len(a)}


def _err_stats(errs: list[float], misses: int) -> dict[str, Any]:
    a = np.asarray(errs) if errs else np.asarray([math.nan])
    return {"rms_px": float(np.sqrt(np.mean(a**2))), "max_px": float(np.max(a)),
            "n": len(errs), "misses": misses}


def speed(rig, n: int) -> dict[str, Any]:
    """Timing of the three detector modes on the same kind of frames."""
    cam = make_synthetic_camera(rig, "H", RenderSettings(snr=20.0), seed=11)
    prior = SizePrior.from_rig(rig, "H")
    paper, fast = PaperDetector(prior), FastDetector(prior)
    t_paper, t_acq, t_track = [], [], []
    frames = list(random_particle_frames(cam, rig, n))
    # each mode in its own loop, as the service runs one mode (no cache flush by the other)
    for frame, _ in frames:
        t0 = time.perf_counter()
        paper.detect(frame, cam.background)
        t_paper.append(time.perf_counter() - t0)
    for frame, _ in frames:
        fast.reset()
        t0 = time.perf_counter()
        fast.detect(frame, cam.background)
        t_acq.append(time.perf_counter() - t0)
    fast.reset()
    for t, frame, _ in falling_track(cam, rig, 4 * n):
        t0 = time.perf_counter()
        f = fast.detect(frame, cam.background, t)
        dt = time.perf_counter() - t0
        if f.mode == "fast-track":
            t_track.append(dt)
    return {"paper": _ms(t_paper), "fast-acquire": _ms(t_acq), "fast-track": _ms(t_track)}


def accuracy(rig, snr: float, n: int, distractors: bool) -> dict[str, Any]:
    """Errors of both detectors on one falling track."""
    settings = RenderSettings(snr=snr, **(DISTRACTORS if distractors else {}))
    cam = make_synthetic_camera(rig, "H", settings, seed=int(snr) if math.isfinite(snr) else 1)
    prior = SizePrior.from_rig(rig, "H")
    paper, fast = PaperDetector(prior), FastDetector(prior)
    out: dict[str, Any] = {}
    errs: dict[str, list[float]] = {"paper": [], "fast": []}
    misses = {"paper": 0, "fast": 0}
    for t, frame, truth in falling_track(cam, rig, n, distractors=distractors):
        for name, f in (("fast", fast.detect(frame, cam.background, t)),
                        ("paper", paper.detect(frame, cam.background))):
            if f.found:
                errs[name].append(math.hypot(f.u - truth.u, f.v - truth.v))
            else:
                misses[name] += 1
    for name in errs:
        out[name] = _err_stats(errs[name], misses[name])
    return out


def false_detections(rig, n: int) -> dict[str, int]:
    """Detections on frames with distractors only (each one is false)."""
    cam = make_synthetic_camera(rig, "H", RenderSettings(snr=20.0, **DISTRACTORS), seed=21)
    prior = SizePrior.from_rig(rig, "H")
    paper, fast = PaperDetector(prior), FastDetector(prior)
    counts = {"paper": 0, "fast": 0, "frames": 0}
    for frame in distractor_frames(cam, rig, n):
        counts["frames"] += 1
        counts["fast"] += int(fast.detect(frame, cam.background).found)
        counts["paper"] += int(paper.detect(frame, cam.background).found)
    return counts


def render_speed(rig, n: int) -> dict[str, Any]:
    """ms per full frame of the renderer for four scenes, and of the naive baseline."""
    from services.simulator.optics import make_true_camera

    settings = RenderSettings(snr=20.0, **DISTRACTORS)
    sim = make_sim_camera(make_true_camera(rig, "H"), settings, seed=3)
    rng = np.random.default_rng(0)
    particle = ParticleView((0.025, 0.026, 0.041), 500e-6, (0.0005, 0.0, -0.015))
    scenes = {
        "empty": Scene(),
        "particle": Scene(particle=particle, exposure_s=0.003),
        "particle + distractors": Scene(particle=particle, exposure_s=0.003,
                                        distractors=random_distractors(rig, settings, rng)),
        "needle": Scene(needle=NeedleView((0.022, 0.024, 0.038))),
    }
    out_buf = np.empty(sim.shape, dtype=np.uint8)
    result: dict[str, Any] = {}
    for name, scene in scenes.items():
        render_frame(sim, scene, rng, out=out_buf)  # warm-up (needle cache, page faults)
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            render_frame(sim, scene, rng, out=out_buf)
            times.append(time.perf_counter() - t0)
        result[name] = _ms(times)
    # baseline: what a direct implementation does per frame: the same shadow rendered
    # without noise, then fresh Gaussian noise for every pixel and float compositing
    clean_cam = make_sim_camera(make_true_camera(rig, "H"), replace(settings, snr=math.inf),
                                seed=3)
    sigma = np.float32(settings.background_dn / settings.snr)
    times = []
    for _ in range(max(3, n // 3)):
        t0 = time.perf_counter()
        clean = render_frame(clean_cam, scenes["particle"], rng).astype(np.float32)
        noisy = clean + rng.standard_normal(clean.shape, dtype=np.float32) * sigma
        np.clip(noisy, 0, 255, out=noisy)
        noisy.astype(np.uint8)
        times.append(time.perf_counter() - t0)
    result["baseline: per-pixel noise + float frame"] = _ms(times)
    return result


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench vision", description=__doc__)
    p.add_argument("--json", required=True, type=Path, metavar="FILE")
    p.add_argument("--frames", type=int, default=12, help="frames per measurement")
    p.add_argument("--threads", type=int, default=1, help="OpenCV threads (goal: one core)")
    args = p.parse_args(argv)
    if args.frames < 3:
        p.error(f"--frames {args.frames}: need at least 3")
    cv2.setNumThreads(args.threads)
    rig = load_rig()
    n = args.frames
    result: dict[str, Any] = {"frame": [rig.camera.width, rig.camera.height],
                              "threads": args.threads, "goals": GOALS}
    result["speed"] = speed(rig, n)
    result["accuracy"] = {}
    for snr in (math.inf, 40.0, 20.0, 10.0):
        result["accuracy"][f"snr {snr:g}"] = accuracy(rig, snr, n, distractors=False)
    result["accuracy"]["snr 20 + distractors"] = accuracy(rig, 20.0, n, distractors=True)
    result["false_detections"] = false_detections(rig, n)
    result["render"] = render_speed(rig, 3 * n)

    sp = result["speed"]
    speedup = sp["paper"]["median_ms"] / sp["fast-track"]["median_ms"]
    result["speedup_track_vs_paper"] = speedup
    result["speedup_acquire_vs_paper"] = sp["paper"]["median_ms"] / sp["fast-acquire"]["median_ms"]
    fd = result["false_detections"]
    checks = {
        "track_ms": sp["fast-track"]["median_ms"] <= GOALS["track_ms"],
        "acquire_ms": sp["fast-acquire"]["median_ms"] <= GOALS["acquire_ms"],
        "speedup_track_vs_paper": speedup >= GOALS["speedup_track_vs_paper"],
        "rms_px_snr20": result["accuracy"]["snr 20"]["fast"]["rms_px"] <= GOALS["rms_px_snr20"],
        "false_detections": fd["fast"] == 0,
        "render_ms": max(r["median_ms"] for k, r in result["render"].items()
                         if not k.startswith("baseline")) <= GOALS["render_ms"],
    }
    result["goals_met"] = checks

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    result["load_average_1min"] = load
    print(f"vision benchmark: {rig.camera.width} x {rig.camera.height} mono8, "
          f"{args.threads} OpenCV thread(s), {n} frames per row, load average {load:.1f} "
          f"on {os.cpu_count()} cores (timings are medians; min = cost without contention)")
    print(f"{'speed':28s} {'median ms':>10s} {'p90 ms':>8s} {'min ms':>8s} {'n':>4s}")
    for name, s in sp.items():
        print(f"  {name:26s} {s['median_ms']:10.2f} {s['p90_ms']:8.2f} {s['min_ms']:8.2f}"
              f" {s['n']:4d}")
    print(f"  tracking speed-up vs paper: {speedup:.0f}x; acquisition: "
          f"{result['speedup_acquire_vs_paper']:.0f}x")
    print(f"{'accuracy (px)':28s} {'fast rms':>9s} {'max':>6s} {'miss':>5s}"
          f" {'paper rms':>10s} {'max':>7s} {'miss':>5s}")
    for name, r in result["accuracy"].items():
        f, q = r["fast"], r["paper"]
        print(f"  {name:26s} {f['rms_px']:9.3f} {f['max_px']:6.3f} {f['misses']:5d}"
              f" {q['rms_px']:10.3f} {q['max_px']:7.1f} {q['misses']:5d}")
    print(f"  false detections on {fd['frames']} distractor-only frames: fast {fd['fast']}, "
          f"paper {fd['paper']}")
    print(f"{'render (camera H, SNR 20)':40s} {'median ms':>10s} {'p90 ms':>8s} {'min ms':>8s}")
    for name, r in result["render"].items():
        print(f"  {name:38s} {r['median_ms']:10.2f} {r['p90_ms']:8.2f} {r['min_ms']:8.2f}")
    print("goals: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in checks.items()))
    args.json.write_text(json.dumps(result, indent=1))
    return 0
