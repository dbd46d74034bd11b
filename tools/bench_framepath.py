"""``python -m tools.bench framepath --json FILE``: the CPU a frame pair costs on its way
from the twin's trigger to both detections, in one process (no Zenoh, no scheduler), so the
figure does not depend on what else runs on the machine.

Per trigger, both cameras' 2448 × 2050 frames (PS 520 µm held at the reference point, the
scenario ps520.toml's imaging), each step timed with the thread's CPU clock and the wall
clock:

- **the path now** (issue 15): ``CameraPair.shots`` (each frame rendered into the
  ``bytearray`` it is published from, V on the pair's worker thread), the msgpack parts
  around the pixels (``services/simulator/framewire.py``) copied into a Zenoh SHM buffer; the
  receiver's copy out of SHM (``bytes``, as ``ZBytes.to_bytes`` does), the zero-copy decoder
  (``services/camera/sources/framewire.py``) and the fast detector tracking;
- **the baseline, the path before** (commit b188823): both frames rendered one after the
  other into numpy buffers, ``common.messages.encode`` (``msgpack.packb``), the runtime's
  ``ShmPool.wrap`` (a copy of the payload into SHM), the receiver's copy, the catalogue's
  ``decode`` (msgpack copies the pixels again) and the same detector.

Printed: ms per frame pair (render + publish, both cameras) and per frame (receive +
decode + detect), median of ``--pairs`` triggers; CPU (``process_time``: every thread of
this process, so both render threads count) and wall. What is left out (both paths alike):
Zenoh's put and transport, the scheduler.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.rig import load_rig
from common.zsession import ShmPool
from services.camera.sources.framewire import decode_frame
from services.camera.vision.background import BackgroundModel
from services.camera.vision.fast import FastDetector
from services.camera.vision.feature import SizePrior
from services.simulator.cameras import CameraPair
from services.simulator.framewire import frame_parts
from services.simulator.render import ParticleView, Scene, render_frame
from services.simulator.scenario import SCENARIO_DIR, load_scenario

POOL_BYTES = 64 * 1024 * 1024


def _stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "n": len(a)}


def _frame_msg(cam: str, img: np.ndarray, trigger: int) -> m.CameraFrame:
    now = time.time_ns()
    trace = m.Trace(trigger_id=trigger, capture_ns=now,
                    stamps=[m.Stamp(stage="capture", host=m.HOST, t_ns=now)])
    return m.CameraFrame(camera=cam, image=img, exposure_s=0.002,
                         trace=trace.stamped("simulator"))


def run(pairs: int) -> dict[str, Any]:
    """Both paths over ``pairs`` triggers each; figures in ms."""
    import zenoh.shm as zshm

    rig = load_rig()
    sc = load_scenario(SCENARIO_DIR / "ps520.toml", rig, [])
    pair = CameraPair(rig, sc.imaging, sc.seed)
    rng = np.random.default_rng(1)
    pair.new_episode(rng)
    ref = tuple(float(x) for x in rig.calibration_prior.reference_xyz_m)
    scene = Scene(particle=ParticleView(ref, 520e-6), exposure_s=sc.imaging.exposure_s)
    provider = zshm.ShmProvider.default_backend(POOL_BYTES)
    policy = zshm.GarbageCollect(zshm.JustAlloc())
    pool = ShmPool(POOL_BYTES)
    prior = {c: SizePrior.from_rig(rig, c, 350e-6, 800e-6) for c in ("H", "V")}
    first = {s.camera: s.image.copy() for s in pair.shoot(scene, rng)}
    bgs = {c: BackgroundModel.from_single_frame(first[c], 1.3 * prior[c].max_px)
           for c in first}
    out: dict[str, Any] = {}
    buffers = {c: np.empty(cam.shape, np.uint8) for c, cam in pair.cameras.items()}
    for path in ("baseline", "now"):
        det = {c: FastDetector(prior[c]) for c in ("H", "V")}
        send_cpu, send_wall, recv_cpu, recv_wall = [], [], [], []
        for k in range(pairs + 2):  # two warm-up pairs (track start, buffers)
            t0, c0 = time.perf_counter(), time.process_time()
            payloads = []
            if path == "now":
                for shot in pair.shots(scene, rng, reuse=True):
                    prefix, suffix, enc = frame_parts(_frame_msg(shot.camera, shot.image, k))
                    a, b = len(prefix), len(prefix) + len(shot.raw)
                    buf = provider.alloc(b + len(suffix), policy)
                    buf[0:a] = prefix
                    buf[a:b] = shot.raw
                    buf[b:] = suffix
                    payloads.append((buf, enc))
            else:
                for cam_name, cam in pair.cameras.items():
                    img = render_frame(cam, scene, rng, out=buffers[cam_name])
                    payload, enc = m.encode(_frame_msg(cam_name, img, k))
                    payloads.append((pool.wrap(payload), enc))
            cpu_send = time.process_time() - c0
            wall_send = time.perf_counter() - t0
            cpu_recv, wall_recv = [], []
            for buf, enc in payloads:
                t1, c1 = time.perf_counter(), time.process_time()
                data = bytes(buf)  # the receiver's copy out of SHM (ZBytes.to_bytes)
                msg = (decode_frame(data, enc) if path == "now"
                       else m.decode(data, enc, m.CameraFrame))
                f = det[msg.camera].detect(msg.image, bgs[msg.camera], k / 15.0)
                if not f.found:
                    raise RuntimeError(f"{path}: camera {msg.camera} lost the particle")
                cpu_recv.append(time.process_time() - c1)
                wall_recv.append(time.perf_counter() - t1)
            if k >= 2:
                send_cpu.append(cpu_send)
                send_wall.append(wall_send)
                recv_cpu.extend(cpu_recv)
                recv_wall.extend(wall_recv)
        out[path] = {
            "render_publish_pair_cpu": _stats(send_cpu),
            "render_publish_pair_wall": _stats(send_wall),
            "receive_decode_detect_frame_cpu": _stats(recv_cpu),
            "receive_decode_detect_frame_wall": _stats(recv_wall),
        }
    pair.close()
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench framepath", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True, metavar="FILE")
    p.add_argument("--pairs", type=int, default=30, help="triggers per path")
    args = p.parse_args(argv)
    res = run(args.pairs)
    print(f"{'ms (median / p90)':<44}{'baseline (before)':>20}{'now':>20}")
    for key, label in (("render_publish_pair_wall", "render + into SHM, both frames, wall"),
                       ("render_publish_pair_cpu", "render + into SHM, both frames, CPU"),
                       ("receive_decode_detect_frame_wall", "receive + decode + detect, wall"),
                       ("receive_decode_detect_frame_cpu", "receive + decode + detect, CPU")):
        b, n = res["baseline"][key], res["now"][key]
        print(f"{label:<44}{b['median_ms']:>10.2f} / {b['p90_ms']:<7.2f}"
              f"{n['median_ms']:>10.2f} / {n['p90_ms']:<7.2f}")
    args.json.write_text(json.dumps(res, indent=2))
    print(f"wrote {args.json}")
    return 0
