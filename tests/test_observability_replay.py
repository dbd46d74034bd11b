"""A recorded multi-process run replays into a fresh system and yields the same detections.

Run 1: router + recorder + camera service H; the test publishes full-size CameraFrames of a
falling particle rendered with the simulator's renderer and true optics (one frame after the
previous detection, so the camera processes every frame and its tracker sees the same
sequence in both runs). Run 2: a fresh router + camera service H; ``tools.replay`` puts only
the recorded frames back (``--key .../simulator/*/frame``) at their original pace. The two
runs' detections must agree to 1e-6 px for every trigger id, and the detections stored in the
recording must be the ones run 1 published.

Frames come from the renderer rather than the simulator service: the service runs on its own
15 FPS clock, so which frames a camera processes (and so its tracker state) would differ
between a live run and its replay; here the sequence is the same by construction.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import messages as m
from common.keys import Keys, Topic
from common.rig import load_rig
from services.simulator.optics import make_true_cameras
from services.simulator.render import (
    ParticleView,
    RenderSettings,
    Scene,
    make_sim_camera,
    render_frame,
)
from tests.harness import RigProcesses, get_queue
from tools.recording_mcap import read_all

pytestmark = pytest.mark.integration

RIG = load_rig()
K = Keys(RIG.name)
N_FRAMES = 10
CAMERA_FLAGS = ("--camera", "H", "--set", "background.blend_period_s=0.0",
                "--set", "preview.period_s=0.3")


def render_run(n: int) -> list[np.ndarray]:
    """n full-size H frames of a 500 µm particle falling 0.4 mm per frame near the reference."""
    cam = make_sim_camera(make_true_cameras(RIG)["H"], RenderSettings(), seed=5)
    rng = np.random.default_rng(11)
    frames = []
    for i in range(n):
        xyz = (0.025, 0.0252 - 0.0001 * i, 0.042 - 0.0004 * i)
        scene = Scene(particle=ParticleView(xyz, 500e-6, (0.0, -0.0015, -0.006)))
        frames.append(render_frame(cam, scene, rng).copy())
    return frames


def detections_by_trigger(q, n: int, what: str) -> dict[int, m.Detection]:
    out: dict[int, m.Detection] = {}
    while len(out) < n:
        got = sorted(out)
        det = get_queue(q, 30.0, f"{what}: detection {len(out) + 1} of {n} (have {got})")
        out[det.trace.trigger_id] = det
    return out


def test_replayed_frames_give_the_same_detections(tmp_path: Path) -> None:
    frames = render_run(N_FRAMES)
    out = tmp_path / "run.mcap"
    frame_key = K.topic("simulator", Topic.FRAME, "H")
    det_key = K.topic("camera", Topic.DETECTION, "H")
    py = sys.executable

    # -- run 1: live ---------------------------------------------------------------------------
    with RigProcesses() as rig:
        rec = rig.spawn("record", [py, "-m", "tools.record", "--connect", rig.endpoint,
                                   "--out", str(out)])
        rig.wait_alive("record", proc=rec)
        rig.wait_subscribers(frame_key)  # only the recorder subscribes so far
        dets = rig.subscribe(det_key, m.Detection)
        rig.start("camera", *CAMERA_FLAGS, instance="H")
        live: dict[int, m.Detection] = {}
        t0 = time.time_ns()
        for i, img in enumerate(frames):
            trigger = i + 1
            cap = t0 + i * 200_000_000
            trace = m.Trace(trigger_id=trigger, capture_ns=cap).stamped("capture", t_ns=cap)
            payload, enc = m.encode(m.CameraFrame(camera="H", image=img, exposure_s=0.002,
                                                  trace=trace.stamped("simulator")))
            # BLOCK: a 5 MB frame must not be dropped by a busy transmit queue
            rig.session.put(frame_key, payload, encoding=enc,
                            congestion_control=zenoh.CongestionControl.BLOCK)
            det = get_queue(dets, 30.0, f"live detection of trigger {trigger}")
            assert det.trace.trigger_id == trigger
            live[trigger] = det
            time.sleep(0.15)
        cam_status = rig.status("camera", "H")
        assert cam_status.counters.get("dropped_stale", 0) == 0, cam_status.counters
        deadline = time.monotonic() + 20
        while rig.status("record").counters.get("out", 0) < 2 * N_FRAMES:
            assert time.monotonic() < deadline, "recorder did not write frames and detections"
            time.sleep(0.05)
        assert rec.stop(signal.SIGTERM) == 0, rec.log()
    assert sum(d.found for d in live.values()) >= N_FRAMES - 1, "the camera lost the particle"

    samples, report = read_all(out)
    assert report.complete, report.describe()
    recorded_frames = [s for s in samples if s.key == frame_key]
    assert len(recorded_frames) == N_FRAMES
    assert all(s.encoding == m.CameraFrame.ENCODING and len(s.payload) > 5_000_000
               for s in recorded_frames)
    recorded_dets = [m.decode(s.payload, s.encoding, m.Detection) for s in samples
                     if s.key == det_key]
    assert {d.trace.trigger_id: (d.u, d.v) for d in recorded_dets} == {
        t: (d.u, d.v) for t, d in live.items()}

    # -- run 2: a fresh system fed by the replay --------------------------------------------------
    with RigProcesses() as rig:
        dets = rig.subscribe(det_key, m.Detection)
        rig.start("camera", *CAMERA_FLAGS, instance="H")
        rep = rig.spawn("replay", [py, "-m", "tools.replay", str(out), "--connect",
                                   rig.endpoint, "--key", K.topic("simulator", Topic.FRAME, "*"),
                                   "--wait-for", frame_key, "--speed", "0.5"])
        # half speed: twice the recorded gaps, so a camera slowed by a loaded machine still
        # takes every frame (its source keeps only the newest one)
        assert rep.popen.wait(60) == 0, rep.log()
        assert "replayed 10 samples" in rep.log()
        try:
            replayed = detections_by_trigger(dets, N_FRAMES, "replay")
        except TimeoutError as exc:
            counters = rig.status("camera", "H").counters
            raise AssertionError(f"{exc}; camera counters {counters}") from exc
        cam_status = rig.status("camera", "H")
        assert cam_status.counters.get("dropped_stale", 0) == 0, cam_status.counters

    assert set(replayed) == set(live)
    for trigger, a in live.items():
        b = replayed[trigger]
        assert a.found == b.found, trigger
        if a.found:
            assert abs(a.u - b.u) < 1e-6 and abs(a.v - b.v) < 1e-6, (trigger, a, b)
            assert a.roi == b.roi and a.diameter_px == pytest.approx(b.diameter_px, abs=1e-9)
