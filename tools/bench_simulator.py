"""``python -m tools.bench simulator --json FILE``: does the digital twin keep pace with the
wall clock on this machine, at full resolution with both cameras and consumers?

Parts, all measured in this run:

1. physics step (in-process, PDMS 700 µm held in a single focus, 2500 elements): the
   simulator's cached field expansion (``services/simulator/field.py``) against the
   straightforward baseline, the shared ``gorkov_force`` (analytic Hessian) at every step;
2. rendering (in-process): both cameras' full frames (2448 × 2050) with the particle in view,
   ms per frame;
3. the service as a process (router + simulator + consumers of both cameras' frames): a
   PDMS particle dropped into a focus published as an ``ArrayState``, run for ``--duration``
   seconds; real-time factor (simulated / wall time), lag, frames published / lost / late,
   render, publish and physics-step time, and what the consumers received. The baseline run
   is the same service with the cameras off (physics only). Consumers are the camera
   services when they exist (``services/camera/__main__.py``), otherwise frame sinks that
   decode every frame (``--sink`` mode of this module, one process per camera).

Goal (issue 4): real-time factor ≥ 1.0 with the camera consumers running.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import gorkov_force
from common.acoustics.quantise import quantise
from common.acoustics.traps import synthesize
from common.keys import Keys, Topic
from common.rig import load_rig
from services.simulator.cameras import CameraPair
from services.simulator.dynamics import ParticleState, step
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

REPO = Path(__file__).resolve().parent.parent
FOCUS = np.array([0.025, 0.025, 0.040])
GOAL_RTF = 1.0


def _stats_us(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e6
    return {"median_us": float(np.median(a)), "p90_us": float(np.percentile(a, 90)), "n": len(a)}


def bench_physics(n_steps: int) -> dict[str, Any]:
    """µs per physics step: cached expansion vs the shared analytic force at every step."""
    rig = load_rig()
    sc = load_scenario(SCENARIO_DIR / "pdms700.toml", rig, ["streaming.enabled=false"])
    tw = Twin(rig, sc)
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS))
    tw.drop(FOCUS + np.array([0.0002, 0.0, 0.002]), np.zeros(3))
    tw.step(2000)  # settle into the trap (anchors made while falling are not timed)

    def timed(fn: Any, n: int) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
        return out

    anchors0 = tw.field.anchors
    cached = timed(lambda: tw.step(1), n_steps)
    held_anchors = tw.field.anchors - anchors0
    # baseline: the same integrator with the shared gorkov_force evaluated at every step
    state = tw.state.copy() if tw.state is not None else ParticleState(FOCUS, np.zeros(3))
    amp = tw.field.amplitude_pa_m

    def env(x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f = gorkov_force(tw.geom, tw.field.phases, x[None], tw.particle, rig.medium, amp)[0]
        return f, np.zeros(3)

    holder = [state]

    def base_step() -> None:
        holder[0] = step(holder[0], tw.body, rig.tank, tw.dt_s, env)

    baseline = timed(base_step, max(50, n_steps // 10))
    # a falling particle (anchors renewed every 50 µm)
    tw.apply_phases(synthesize("focus", tw.geom, FOCUS + np.array([0.0, 0.0, -0.015])))
    tw.drop(FOCUS + np.array([0.0, 0.0, 0.01]), np.array([0.0, 0.0, -0.006]))
    anchors1 = tw.field.anchors
    falling = timed(lambda: tw.step(1), n_steps)
    fall_anchors = tw.field.anchors - anchors1
    c, b, f = _stats_us(cached), _stats_us(baseline), _stats_us(falling)
    return {
        "dt_s": tw.dt_s,
        "cached_held": c,
        "cached_falling": {**f, "mean_us": float(np.mean(falling) * 1e6)},
        "baseline_shared_force": b,
        "speedup_held": b["median_us"] / c["median_us"],
        "anchors_held": held_anchors,
        "anchors_falling": fall_anchors,
        "cpu_fraction_at_dt": float(np.mean(falling)) / tw.dt_s,
    }


def bench_render(n_frames: int) -> dict[str, Any]:
    """ms per full frame (both cameras), particle in view."""
    rig = load_rig()
    sc = load_scenario(SCENARIO_DIR / "pdms700.toml", rig)
    tw = Twin(rig, sc)
    pair = CameraPair(rig, sc.imaging, sc.seed)
    rng = np.random.default_rng(0)
    times = []
    for i in range(n_frames):
        tw.drop(FOCUS + np.array([0.0, 0.0, 0.0002 * i]), np.array([0.0, 0.0, -0.005]))
        scene = pair.scene(tw)
        t0 = time.perf_counter()
        shots = pair.shoot(scene, rng)
        times.append((time.perf_counter() - t0) / len(shots))
    a = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "frames": 2 * n_frames, "shape": [rig.camera.height, rig.camera.width]}


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time (s) of process ``pid`` from /proc (None where there is none)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _camera_service_exists() -> bool:
    return (REPO / "services" / "camera" / "__main__.py").is_file()


def bench_service(duration_s: float, cameras: bool, consumers: str) -> dict[str, Any]:
    """Run router + simulator (+ consumers) for ``duration_s`` and collect the figures."""
    from services.simulator.client import SimulatorClient
    from tests.harness import RigProcesses

    rig_cfg = load_rig()
    out: dict[str, Any] = {"cameras": cameras, "consumers": consumers if cameras else "none",
                           "load_average_1min_start": os.getloadavg()[0]}
    with RigProcesses() as rig:
        k = rig.keys
        truths: list[m.SimTruth] = []
        lock = threading.Lock()

        def on_truth(sample: Any) -> None:
            msg = m.decode(sample.payload.to_bytes(), sample.encoding, m.SimTruth)
            with lock:
                truths.append(msg)

        sub = rig.session.declare_subscriber(k.topic("simulator", Topic.TRUTH), on_truth)
        sink_files: dict[str, Path] = {}
        consumer_pids: list[int] = []
        if cameras and consumers == "camera":
            for cam in ("H", "V"):
                cp = rig.start("camera", "--camera", cam, "--config",
                               "deploy/config/camera.toml", instance=cam)
                consumer_pids.append(cp.pid)
        elif cameras and consumers == "sink":
            for cam in ("H", "V"):
                path = rig.tmp / f"sink-{cam}.json"
                sink_files[cam] = path
                sp = rig.spawn(f"sink-{cam}", [sys.executable, "-m", "tools.bench_simulator",
                                               "--sink", cam, "--connect", rig.endpoint,
                                               "--out", str(path)])
                consumer_pids.append(sp.pid)
        proc = rig.start(
            "simulator",
            "--set", "scenario=deploy/scenarios/pdms700.toml",
            "--set", f"cameras={'true' if cameras else 'false'}",
            "--scenario-set", "streaming.enabled=false",
        )
        sim = SimulatorClient(rig.session, k)
        if sink_files:
            time.sleep(1.0)  # let the sinks' subscriptions propagate
        geom = ArrayGeometry.from_rig(rig_cfg)
        levels = quantise(synthesize("focus", geom, FOCUS), 8).reshape(geom.ny, geom.nx)
        rig.wait_subscribers(k.topic("fpga", Topic.ARRAY))
        rig.put(k.topic("fpga", Topic.ARRAY), m.ArrayState(
            trap_id=1, levels=levels, bits=8, enabled=True, commit_ns=time.time_ns()))
        sim.drop(FOCUS + np.array([0.0, 0.0, 0.004]), np.zeros(3))
        st0 = rig.status("simulator")
        cpu0 = cpu_seconds(proc.pid)
        ccpu0 = [cpu_seconds(pid) for pid in consumer_pids]
        t0 = time.monotonic()
        time.sleep(duration_s)
        st1 = rig.status("simulator")
        wall = time.monotonic() - t0
        cpu1 = cpu_seconds(proc.pid)
        ccpu1 = [cpu_seconds(pid) for pid in consumer_pids]
        truth = sim.truth()
        sub.undeclare()
        d0, d1 = st0.details or {}, st1.details or {}
        c0, c1 = st0.counters, st1.counters
        sim_dt = float(d1.get("sim_time_s", 0.0)) - float(d0.get("sim_time_s", 0.0))
        triggers = int(d1.get("trigger_id", 0)) - int(d0.get("trigger_id", 0))
        out.update({
            "duration_s": wall,
            "real_time_factor": sim_dt / wall,
            "real_time_factor_reported": d1.get("real_time_factor"),
            "lag_s": d1.get("lag_s"),
            "triggers": triggers,
            "frames_published": int(c1.get("frames_published", 0) - c0.get("frames_published", 0)),
            "frames_dropped_scenario": int(
                c1.get("frames_dropped", 0) - c0.get("frames_dropped", 0)),
            "frames_late": int(c1.get("frames_late", 0) - c0.get("frames_late", 0)),
            "frames_expected": 2 * triggers if cameras else 0,
            "physics_step_us": d1.get("physics_step_us"),
            "render_ms_per_frame": d1.get("render_ms_per_frame"),
            "publish_ms_per_frame": d1.get("publish_ms_per_frame"),
            "particle_held_offset_m": (truth.position_m - FOCUS).tolist(),
            "load_average_1min_end": os.getloadavg()[0],
            "consumers_cpu_per_s": [
                None if a is None or b is None else (b - a) / wall
                for a, b in zip(ccpu0, ccpu1, strict=True)
            ],
            # CPU-seconds the simulator got per wall second (what the scheduler granted)
            "simulator_cpu_per_s": None if cpu0 is None or cpu1 is None else (cpu1 - cpu0) / wall,
            # CPU-seconds per second its work needs: steps/s × CPU per step + frames/s × CPU
            # per frame (thread CPU time, independent of the machine's load); < 1: one core
            "simulator_cpu_needed_per_s": (
                d1["physics_step_cpu_us"]["mean"] * 1e-6 / float(d1.get("dt_s", 1e-3))
                + (2 * rig_cfg.camera.fps * d1["frame_cpu_ms"]["mean"] * 1e-3 if cameras else 0)
            ),
            "cpu_count": os.cpu_count(),
        })
        received: dict[str, Any] = {}
        if consumers == "camera" and cameras:
            for cam in ("H", "V"):
                try:
                    received[cam] = rig.status("camera", cam).counters
                except TimeoutError:
                    received[cam] = "no status"
        for cam, path in sink_files.items():
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and not path.exists():
                time.sleep(0.1)
            received[cam] = json.loads(path.read_text()) if path.exists() else "no report"
        out["consumers_received"] = received
        out["exit_code"] = proc.stop(signal.SIGTERM)
    return out


def run_sink(camera: str, endpoint: str, out_path: Path) -> int:
    """Frame sink: decode every frame of ``camera`` (as a camera service must), and write
    how many arrived and how late (receive time − capture time) to ``out_path`` each second."""
    from common.zsession import open_session

    keys = Keys(load_rig().name)
    session = open_session(connect=[endpoint], listen=["tcp/127.0.0.1:0"])
    stop = threading.Event()
    lock = threading.Lock()
    got = {"frames": 0, "latency_s": []}

    def on(sample: Any) -> None:
        f = m.decode(sample.payload.to_bytes(), sample.encoding, m.CameraFrame)
        lat = (time.time_ns() - f.trace.capture_ns) * 1e-9
        with lock:
            got["frames"] += 1
            got["latency_s"].append(lat)

    sub = session.declare_subscriber(keys.topic("simulator", Topic.FRAME, camera), on)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    def report() -> None:
        with lock:
            lat = np.asarray(got["latency_s"]) if got["latency_s"] else np.zeros(1)
            data = {"frames": got["frames"], "latency_median_ms": float(np.median(lat) * 1e3),
                    "latency_p90_ms": float(np.percentile(lat, 90) * 1e3)}
        out_path.write_text(json.dumps(data))

    while not stop.wait(1.0):
        report()
    report()
    sub.undeclare()
    session.close()
    return 0


def print_table(res: dict[str, Any]) -> None:
    ph, rd = res["physics"], res["render"]
    print("simulator benchmark")
    print(f"  physics step (dt {ph['dt_s'] * 1e3:.1f} ms), µs      median     p90")
    print(f"    cached, particle held          {ph['cached_held']['median_us']:8.1f} "
          f"{ph['cached_held']['p90_us']:8.1f}")
    print(f"    cached, particle falling       {ph['cached_falling']['median_us']:8.1f} "
          f"{ph['cached_falling']['p90_us']:8.1f}  (mean {ph['cached_falling']['mean_us']:.1f},"
          f" {ph['anchors_falling']} anchors)")
    print(f"    baseline: shared gorkov_force  {ph['baseline_shared_force']['median_us']:8.1f} "
          f"{ph['baseline_shared_force']['p90_us']:8.1f}  (speed-up {ph['speedup_held']:.1f}×)")
    print(f"  render, ms per full frame        {rd['median_ms']:8.2f} {rd['p90_ms']:8.2f}")
    for name in ("service_physics_only", "service_cameras"):
        s = res[name]
        print(f"  service {name[8:]:<14} RTF {s['real_time_factor']:.3f} over "
              f"{s['duration_s']:.1f} s, lag {s['lag_s']} s, consumers {s['consumers']}, "
              f"load average {s['load_average_1min_start']:.1f}→{s['load_average_1min_end']:.1f}"
              f" on {s['cpu_count']} CPUs")
        print(f"    simulator CPU: needs {s['simulator_cpu_needed_per_s']:.2f} CPU-s/s, "
              f"got {s['simulator_cpu_per_s']:.2f}; consumers got "
              f"{[round(c, 2) for c in s['consumers_cpu_per_s'] if c is not None]} CPU-s/s")
        if s["cameras"]:
            print(f"    frames published {s['frames_published']} of {s['frames_expected']} "
                  f"(lost by scenario {s['frames_dropped_scenario']}, late {s['frames_late']}); "
                  f"render {s['render_ms_per_frame']['mean']:.2f} ms, publish "
                  f"{s['publish_ms_per_frame']['mean']:.2f} ms per frame")
            print(f"    consumers received {s['consumers_received']}")
        print(f"    physics step in service {s['physics_step_us']}")
    ok = res["service_cameras"]["real_time_factor"] >= GOAL_RTF * 0.995
    print(f"  goal RTF ≥ {GOAL_RTF} with cameras and consumers: {'met' if ok else 'NOT met'}")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench simulator", description=__doc__)
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per service run")
    p.add_argument("--steps", type=int, default=2000, help="physics steps timed in-process")
    p.add_argument("--frames", type=int, default=10, help="frame pairs rendered in-process")
    p.add_argument("--consumers", choices=("auto", "camera", "sink"), default="auto")
    p.add_argument("--sink", metavar="CAMERA", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sink:
        return run_sink(args.sink, args.connect, args.out)
    consumers = args.consumers
    if consumers == "auto":
        consumers = "camera" if _camera_service_exists() else "sink"
    res: dict[str, Any] = {
        "physics": bench_physics(args.steps),
        "render": bench_render(args.frames),
        "service_physics_only": bench_service(args.duration, cameras=False, consumers="none"),
        "service_cameras": bench_service(args.duration, cameras=True, consumers=consumers),
        "goal_rtf": GOAL_RTF,
    }
    res["goal_met"] = res["service_cameras"]["real_time_factor"] >= GOAL_RTF * 0.995
    print_table(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
