"""A recorded multi-process run replays into a fresh system and yields the same detections
(and the same localised states).

Run 1: router + recorder + camera services H and V + locator; the test publishes full-size
CameraFrames of a falling particle rendered with the simulator's renderer and true optics,
one trigger after the previous one has been located, so every service processes every frame
and the trackers see the same sequence in both runs. Run 2: a fresh router + cameras +
locator; ``tools.replay`` puts only the recorded frames back (``--key .../simulator/*/frame``)
at half their original pace. Both runs' detections must agree to 1e-6 px for every trigger id
(and the locator's states to 1 nm); the detections stored in the recording must be the ones
run 1 published.

Frames come from the renderer rather than the simulator service: the service runs on its own
15 FPS clock, so which frames a camera processes (and so its tracker state) would differ
between a live run and its replay; here the sequence is the same by construction.
"""

from __future__ import annotations

import queue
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
N_TRIGGERS = 8
CAMS = ("H", "V")
CAMERA_SETS = ("--set", "background.blend_period_s=0.0", "--set", "preview.period_s=0.3")
# pairing waits (wall clock) for the second camera; long enough that a camera slowed by a
# loaded machine never makes a one-camera state in one run and a two-camera one in the other
LOCATOR_SETS = ("--set", "calibration_query_timeout_s=0.2", "--set", "pair_timeout_s=10.0")
PERIOD_NS = 200_000_000  # capture times 0.2 s apart


def render_run(n: int) -> list[dict[str, np.ndarray]]:
    """n triggers of full-size H and V frames of a 500 µm particle falling 0.4 mm per frame
    near the reference point."""
    true_cams = make_true_cameras(RIG)
    sims = {c: make_sim_camera(true_cams[c], RenderSettings(), seed=5 + k)
            for k, c in enumerate(CAMS)}
    rng = np.random.default_rng(11)
    out = []
    for i in range(n):
        xyz = (0.025, 0.0252 - 0.0001 * i, 0.042 - 0.0004 * i)
        scene = Scene(particle=ParticleView(xyz, 500e-6, (0.0, -0.0005, -0.002)))
        out.append({c: render_frame(sims[c], scene, rng).copy() for c in CAMS})
    return out


def by_trigger(q: queue.Queue, n: int, what: str) -> dict[int, object]:
    """The first n distinct trigger ids' messages from a queue of traced messages."""
    out: dict[int, object] = {}
    while len(out) < n:
        msg = get_queue(q, 30.0, f"{what} {len(out) + 1} of {n} (have {sorted(out)})")
        out[msg.trace.trigger_id] = msg
    return out


def start_loop(rig: RigProcesses) -> None:
    for cam in CAMS:
        rig.start("camera", "--camera", cam, *CAMERA_SETS, instance=cam)
    rig.start("locator", *LOCATOR_SETS)


def assert_nothing_dropped(rig: RigProcesses) -> None:
    for cam in CAMS:
        counters = rig.status("camera", cam).counters
        assert counters.get("dropped_stale", 0) == 0, (cam, counters)


def test_replayed_frames_give_the_same_detections(tmp_path: Path) -> None:
    frames = render_run(N_TRIGGERS)
    out = tmp_path / "run.mcap"
    frame_key = {c: K.topic("simulator", Topic.FRAME, c) for c in CAMS}
    det_key = {c: K.topic("camera", Topic.DETECTION, c) for c in CAMS}
    state_key = K.topic("locator", Topic.STATE)
    py = sys.executable

    # -- run 1: live ---------------------------------------------------------------------------
    live: dict[str, dict[int, m.Detection]] = {c: {} for c in CAMS}
    with RigProcesses() as rig:
        rec = rig.spawn("record", [py, "-m", "tools.record", "--connect", rig.endpoint,
                                   "--out", str(out)])
        rig.wait_alive("record", proc=rec)
        for c in CAMS:
            rig.wait_subscribers(frame_key[c])  # only the recorder subscribes so far
        dets = {c: rig.subscribe(det_key[c], m.Detection) for c in CAMS}
        states_q = rig.subscribe(state_key, m.ParticleState)
        start_loop(rig)
        t0 = time.time_ns()
        for i, pair in enumerate(frames):
            trigger, cap = i + 1, t0 + i * PERIOD_NS
            trace = m.Trace(trigger_id=trigger, capture_ns=cap).stamped("capture", t_ns=cap)
            for c in CAMS:
                payload, enc = m.encode(m.CameraFrame(camera=c, image=pair[c], exposure_s=0.002,
                                                      trace=trace.stamped("simulator")))
                # BLOCK: a 5 MB frame must not be dropped by a busy transmit queue
                rig.session.put(frame_key[c], payload, encoding=enc,
                                congestion_control=zenoh.CongestionControl.BLOCK)
            for c in CAMS:
                det = get_queue(dets[c], 30.0, f"live {c} detection of trigger {trigger}")
                assert det.trace.trigger_id == trigger
                live[c][trigger] = det
            time.sleep(0.15)
        live_states = by_trigger(states_q, N_TRIGGERS, "live locator state")
        assert_nothing_dropped(rig)
        deadline = time.monotonic() + 20
        while rig.status("record").counters.get("out", 0) < 5 * N_TRIGGERS:
            assert time.monotonic() < deadline, "recorder did not write frames and outputs"
            time.sleep(0.05)
        assert rec.stop(signal.SIGTERM) == 0, rec.log()
    for c in CAMS:
        assert sum(d.found for d in live[c].values()) >= N_TRIGGERS - 1, f"{c} lost the particle"

    samples, report = read_all(out)
    assert report.complete, report.describe()
    for c in CAMS:
        recorded_frames = [s for s in samples if s.key == frame_key[c]]
        assert len(recorded_frames) == N_TRIGGERS
        assert all(s.encoding == m.CameraFrame.ENCODING and len(s.payload) > 5_000_000
                   for s in recorded_frames)
        recorded = [m.decode(s.payload, s.encoding, m.Detection) for s in samples
                    if s.key == det_key[c]]
        assert {d.trace.trigger_id: (d.u, d.v) for d in recorded} == {
            t: (d.u, d.v) for t, d in live[c].items()}

    # -- run 2: a fresh system fed by the replay --------------------------------------------------
    with RigProcesses() as rig:
        dets = {c: rig.subscribe(det_key[c], m.Detection) for c in CAMS}
        states_q = rig.subscribe(state_key, m.ParticleState)
        start_loop(rig)
        rep = rig.spawn("replay", [py, "-m", "tools.replay", str(out), "--connect",
                                   rig.endpoint, "--key", K.topic("simulator", Topic.FRAME, "*"),
                                   "--wait-for", frame_key["H"], "--wait-for", frame_key["V"],
                                   "--speed", "0.5"])
        # half speed: twice the recorded gaps, so services slowed by a loaded machine still
        # take every frame (a camera's source keeps only the newest one)
        assert rep.popen.wait(90) == 0, rep.log()
        assert f"replayed {2 * N_TRIGGERS} samples" in rep.log()
        try:
            replayed = {c: by_trigger(dets[c], N_TRIGGERS, f"replayed {c} detection")
                        for c in CAMS}
            replayed_states = by_trigger(states_q, N_TRIGGERS, "replayed locator state")
        except TimeoutError as exc:
            counters = {c: rig.status("camera", c).counters for c in CAMS}
            raise AssertionError(f"{exc}; camera counters {counters}") from exc
        assert_nothing_dropped(rig)

    for c in CAMS:
        assert set(replayed[c]) == set(live[c])
        for trigger, a in live[c].items():
            b = replayed[c][trigger]
            assert a.found == b.found, (c, trigger)
            if a.found:
                assert abs(a.u - b.u) < 1e-6 and abs(a.v - b.v) < 1e-6, (c, trigger, a, b)
                assert a.roi == b.roi
                assert a.diameter_px == pytest.approx(b.diameter_px, abs=1e-9)
    assert set(replayed_states) == set(live_states)
    for trigger, a in live_states.items():
        b = replayed_states[trigger]
        assert a.cameras == b.cameras == "HV", (trigger, a.cameras, b.cameras)
        assert np.abs(a.position_m - b.position_m).max() < 1e-9, (trigger, a, b)
