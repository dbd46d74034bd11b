"""``python -m tools.bench locator --json FILE``: localisation and prediction accuracy of the
locator on the simulated rig.

1. Calibration: ``--points`` reference points (the calibration tool's Halton design) are
   imaged through the simulator's true optics (``services/simulator/optics.py``: pinholes a
   finite distance away, slightly rotated, so neither model is exact) with ``--noise-px`` of
   detection noise; J (Eq. 1) and the projective model (normalised DLT) are fitted.
2. Localisation: ``--eval`` random points over the rig's workspace, localised from their
   true-optics image coordinates, without and with detection noise; error = Euclidean
   distance to the truth. Baseline: the paper's Eq. 5 prior J, uncalibrated for this rig.
3. Prediction: ``--trials`` particles (PS 520 µm) fall through the workspace under the
   simulator's dynamics (gravity, buoyancy, Schiller-Naumann drag, added mass, 1 kHz),
   seen at 15 FPS with detection noise; the locator core predicts each at capture + 150 ms
   (the paper's t_dip + t_trans) and the prediction is compared with the true position at
   that time. Kalman (this locator) against the paper's three-frame Eq. 4 (baseline), both
   on the projective calibration, both from the third frame on.

Goals (issue 7): J ≤ 30 µm RMS, projective ≤ 15 µm RMS (paper: < 100 µm), prediction
≤ 50 µm RMS at 150 ms.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.acoustics import PS, Particle
from common.calibration import (
    CameraModel,
    JacobianModel,
    ReferencePoint,
    calibrate_from_points,
    error_stats,
    reference_positions,
)
from common.rig import RigConfig, load_rig
from services.locator.core import Locator, LocatorConfig
from services.locator.tracking import TrackerConfig
from services.simulator.dynamics import Body, ParticleState, step
from services.simulator.optics import make_true_cameras

GOALS_UM = {"jacobian": 30.0, "projective": 15.0, "prediction": 50.0}


def true_uv(cams: dict[str, Any], xyz: np.ndarray) -> np.ndarray:
    """[uH, vH, uV, vV] (n, 4) px of points (n, 3) m through the true optics."""
    pts = np.atleast_2d(xyz)
    return np.concatenate([cams["H"].project(pts), cams["V"].project(pts)], axis=1)


def localisation(
    model: CameraModel, cams: dict[str, Any], xyz: np.ndarray, noise_px: float,
    rng: np.random.Generator,
) -> dict[str, dict[str, float]]:
    """Error statistics (µm) of ``model`` over points ``xyz``, noise-free and noisy."""
    uv = true_uv(cams, xyz)
    out = {}
    for label, sigma in (("model", 0.0), ("noisy", noise_px)):
        meas = uv + rng.normal(0.0, sigma, uv.shape) if sigma > 0 else uv
        t0 = time.perf_counter()
        est = np.array([model.localise(u) for u in meas])
        dt = (time.perf_counter() - t0) / len(meas)
        s = error_stats(est - xyz)
        out[label] = {"rms_um": s["rms"] * 1e6, "max_um": s["max"] * 1e6,
                      "us_per_point": dt * 1e6}
    return out


def fall(rig: RigConfig, rng: np.random.Generator, duration_s: float) -> tuple[np.ndarray, ...]:
    """One falling PS 520 µm particle from a random point near the workspace top: times (s)
    and positions (m) at 1 kHz."""
    body = Body(Particle(PS, 520e-6), rig.medium)
    lo, hi = np.array(rig.workspace.min_m), np.array(rig.workspace.max_m)
    start = lo + rng.uniform(0.15, 0.85, 3) * (hi - lo)
    start[2] = hi[2] - 0.002
    v0 = np.array([rng.normal(0, 0.002), rng.normal(0, 0.002), -0.004])
    state = ParticleState(start, v0)
    dt = 1e-3
    n = int(duration_s / dt) + 1
    ts = np.arange(n) * dt
    xs = np.empty((n, 3))
    for i in range(n):
        xs[i] = state.position_m
        state = step(state, body, rig.tank, dt)
    return ts, xs


def prediction(
    rig: RigConfig, cal: Any, cams: dict[str, Any], method: str, trials: int, noise_px: float,
    seed: int, horizon_s: float,
) -> dict[str, float]:
    """Prediction error (µm) at ``horizon_s`` of the locator core over falling particles."""
    rng = np.random.default_rng(seed)
    errs: list[float] = []
    spent, frames = 0.0, 0
    fps = rig.camera.fps
    for trial in range(trials):
        ts, xs = fall(rig, rng, 2.0 + horizon_s)
        loc = Locator(rig, LocatorConfig(
            model="projective", method=method,
            tracker=TrackerConfig(pixel_sigma_px=max(noise_px, 0.05)),
        ))
        loc.set_calibration(cal, "bench")
        loc.t_dip_s, loc.t_trans_s = 0.060, horizon_s - 0.060
        t0_ns = 10**18 + trial * 10**11
        k = 0
        while k / fps + horizon_s <= ts[-1]:
            t = k / fps
            i = round(t * 1e3)
            uv = true_uv(cams, xs[i])[0] + rng.normal(0.0, noise_px, 4)
            t_ns = t0_ns + round(t * 1e9)
            trace = m.Trace(trigger_id=k + 1, capture_ns=t_ns)
            c0 = time.perf_counter()
            outs = loc.on_detection(m.Detection(camera="H", found=True, u=float(uv[0]),
                                                v=float(uv[1]), trace=trace), t_ns)
            outs += loc.on_detection(m.Detection(camera="V", found=True, u=float(uv[2]),
                                                 v=float(uv[3]), trace=trace), t_ns)
            spent += time.perf_counter() - c0
            frames += 1
            for out in outs:
                if out.prediction is not None and k >= 2:
                    t_at = (out.prediction.at_ns - t0_ns) * 1e-9
                    truth = xs[round(t_at * 1e3)]
                    errs.append(float(np.linalg.norm(out.prediction.position_m - truth)))
            k += 1
    e = np.array(errs)
    return {
        "rms_um": float(np.sqrt(np.mean(e**2)) * 1e6),
        "max_um": float(e.max() * 1e6),
        "p90_um": float(np.percentile(e, 90) * 1e6),
        "n": len(errs),
        "ms_per_frame": spent / max(frames, 1) * 1e3,
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench locator", description=__doc__)
    p.add_argument("--json", required=True, help="write the results here")
    p.add_argument("--points", type=int, default=24, help="calibration reference points")
    p.add_argument("--eval", type=int, default=1000, help="evaluation points in the workspace")
    p.add_argument("--noise-px", type=float, default=0.3, help="detection noise σ per coordinate")
    p.add_argument("--trials", type=int, default=20, help="falling particles")
    p.add_argument("--horizon-s", type=float, default=0.150)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--calibration", help="also evaluate this calibration file (e.g. the output "
                   "of python -m tools.calibrate)")
    args = p.parse_args(argv)

    rig = load_rig()
    cams = make_true_cameras(rig)
    rng = np.random.default_rng(args.seed)
    ref_xyz = reference_positions(rig, args.points)
    ref_uv = true_uv(cams, ref_xyz) + rng.normal(0.0, args.noise_px, (args.points, 4))
    cal = calibrate_from_points(
        rig, [ReferencePoint(tuple(x), tuple(u)) for x, u in zip(ref_xyz, ref_uv)]
    )
    lo, hi = np.array(rig.workspace.min_m), np.array(rig.workspace.max_m)
    xyz = lo + rng.uniform(0.0, 1.0, (args.eval, 3)) * (hi - lo)
    models: dict[str, CameraModel] = {
        "prior J (Eq. 5, baseline)": JacobianModel.from_prior(rig),
        "jacobian (Eq. 1-2)": cal.model("jacobian"),
        "projective (DLT)": cal.model("projective"),
    }
    if args.calibration:
        from common.calibration import load_calibration

        filed = load_calibration(args.calibration, rig)
        for name in ("jacobian", "projective"):
            if (filed.jacobian if name == "jacobian" else filed.projective) is not None:
                models[f"file: {name}"] = filed.model(name)
    loc_results = {name: localisation(mod, cams, xyz, args.noise_px, rng)
                   for name, mod in models.items()}
    pred_results = {
        method: prediction(rig, cal, cams, method, args.trials, args.noise_px, args.seed + 1,
                           args.horizon_s)
        for method in ("kalman", "eq4")
    }

    print(f"localisation over the workspace ({args.eval} points, detection noise "
          f"{args.noise_px} px; calibration from {args.points} points)")
    print(f"{'model':28s} {'RMS µm':>9s} {'max µm':>9s} {'noisy RMS':>10s} {'noisy max':>10s}"
          f" {'µs/pt':>7s}")
    for name, r in loc_results.items():
        print(f"{name:28s} {r['model']['rms_um']:9.1f} {r['model']['max_um']:9.1f} "
              f"{r['noisy']['rms_um']:10.1f} {r['noisy']['max_um']:10.1f} "
              f"{r['noisy']['us_per_point']:7.1f}")
    print(f"\nprediction at {args.horizon_s * 1e3:.0f} ms, {args.trials} falling PS 520 µm "
          "particles, projective calibration")
    print(f"{'method':28s} {'RMS µm':>9s} {'p90 µm':>9s} {'max µm':>9s} {'n':>6s} {'ms/frame':>9s}")
    for name, r in pred_results.items():
        label = "kalman (locator)" if name == "kalman" else "eq4 (paper, baseline)"
        print(f"{label:28s} {r['rms_um']:9.1f} {r['p90_um']:9.1f} {r['max_um']:9.1f} "
              f"{r['n']:6d} {r['ms_per_frame']:9.2f}")
    J = cal.model("jacobian").jacobian_px_per_m * 1e-6
    prior = np.array(rig.calibration_prior.jacobian_px_per_m) * 1e-6
    if "file: jacobian" in models:
        J = models["file: jacobian"].jacobian_at(np.zeros(3)) * 1e-6
        print(f"\nJ of {args.calibration} (px/µm) beside the paper's Eq. 5:")
    else:
        print("\ncalibrated J (px/µm, ideal points) beside the paper's Eq. 5:")
    for a, b in zip(J, prior):
        print("  " + " ".join(f"{v:+.4f}" for v in a) + "   |  " + " ".join(f"{v:+.4f}" for v in b))
    goals = {
        "jacobian_rms_um": (loc_results["jacobian (Eq. 1-2)"]["noisy"]["rms_um"],
                            GOALS_UM["jacobian"]),
        "projective_rms_um": (loc_results["projective (DLT)"]["noisy"]["rms_um"],
                              GOALS_UM["projective"]),
        "prediction_rms_um": (pred_results["kalman"]["rms_um"], GOALS_UM["prediction"]),
    }
    print("\ngoals: " + ", ".join(f"{k} {v:.1f} ≤ {g:.0f}: {'met' if v <= g else 'MISSED'}"
                                  for k, (v, g) in goals.items()))
    result = {
        "benchmark": "locator",
        "settings": vars(args),
        "localisation": loc_results,
        "prediction": pred_results,
        "calibration": {
            "jacobian_px_per_um": J.tolist(),
            "paper_jacobian_px_per_um": prior.tolist(),
            "residuals_px": cal.residuals_px,
        },
        "goals": {k: {"value": v, "goal": g, "met": v <= g} for k, (v, g) in goals.items()},
    }
    Path(args.json).write_text(json.dumps(result, indent=2))
    return 0
