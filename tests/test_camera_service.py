"""The camera service: frame sources, and the real process fed with frames over a router."""

from __future__ import annotations

import contextlib
import math
import queue
import time

import cv2
import numpy as np
import pytest

from common import messages as m
from common.keys import Keys, Topic
from common.rig import load_rig
from services.camera.sources.base import (
    EndOfStreamError,
    Frame,
    FrameError,
    SourceUnavailableError,
    check_frame,
    new_trace,
)
from services.camera.sources.files import FilesSource, FilesSourceConfig
from services.camera.sources.genicam import GenICamSource, GenICamSourceConfig
from services.camera.vision.testframes import falling_track, make_synthetic_camera
from services.simulator.render import RenderSettings, Scene, render_frame
from tests.harness import RigProcesses, get_queue, wait_for

RIG = load_rig()
W, H = RIG.camera.width, RIG.camera.height


# -- sources ----------------------------------------------------------------------------
def test_files_source_reads_checks_and_ends(tmp_path):
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"a{k}.png"), np.full((H, W), 100 + k, np.uint8))
    cv2.imwrite(str(tmp_path / "b_small.png"), np.zeros((10, 10), np.uint8))
    src = FilesSource("H", W, H, FilesSourceConfig(path=str(tmp_path), fps=0.0))
    src.connect()
    f0, f1 = src.read(), src.read()
    assert f0.image[0, 0] == 100 and f1.image[0, 0] == 101
    assert f1.trace.trigger_id == f0.trace.trigger_id + 1 and f1.capture_ns >= f0.capture_ns
    with pytest.raises(FrameError, match="shape"):
        src.read()
    with pytest.raises(EndOfStreamError):
        src.read()
    src.disconnect()


def test_files_source_reads_a_video_file(tmp_path):
    path = tmp_path / "rec.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (W, H),
                             isColor=False)
    assert writer.isOpened()
    for k in range(3):
        writer.write(np.full((H, W), 60 + 40 * k, np.uint8))
    writer.release()
    src = FilesSource("H", W, H, FilesSourceConfig(path=str(path), fps=0.0))
    src.connect()
    levels = [float(src.read().image.mean()) for _ in range(3)]
    assert levels == pytest.approx([60, 100, 140], abs=2)
    with pytest.raises(EndOfStreamError):
        src.read()
    src.disconnect()
    with pytest.raises(SourceUnavailableError, match="not found"):
        FilesSource("H", W, H, FilesSourceConfig(path=str(tmp_path / "nope"))).connect()


def test_async_read_gives_the_newest_frame_and_counts_drops(tmp_path):
    for k in range(6):
        cv2.imwrite(str(tmp_path / f"a{k}.png"), np.full((H, W), 10 * k, np.uint8))
    drops = []
    src = FilesSource("V", W, H, FilesSourceConfig(path=str(tmp_path), fps=0.0),
                      on_drop=lambda: drops.append(1))
    src.connect()
    first = src.async_read(timeout_s=5.0)
    time.sleep(1.0)  # the reader thread reads the rest meanwhile
    last = src.async_read(timeout_s=5.0)
    src.disconnect()
    assert first.image[0, 0] < last.image[0, 0] == 50
    assert drops


def test_check_frame_refuses_bad_timestamps():
    img = np.zeros((H, W), np.uint8)
    now = time.time_ns()
    check_frame(Frame(img, new_trace(1, now)), W, H, 0)
    with pytest.raises(FrameError, match="future"):
        check_frame(Frame(img, new_trace(1, now + 60 * 10**9)), W, H, 0)
    with pytest.raises(FrameError, match="older"):
        check_frame(Frame(img, new_trace(2, now - 10)), W, H, now)
    with pytest.raises(FrameError, match="uint8"):
        check_frame(Frame(img.astype(np.uint16), new_trace(3, now)), W, H, 0)


def test_genicam_source_says_what_is_missing(tmp_path):
    src = GenICamSource("H", W, H, GenICamSourceConfig(cti=str(tmp_path / "none.cti")))
    with pytest.raises(SourceUnavailableError, match=r"harvesters|cti"):
        src.connect()


# -- the service process ----------------------------------------------------------------
def frame_message(camera: str, image: np.ndarray, trigger: int) -> m.CameraFrame:
    now = time.time_ns()
    trace = m.Trace(trigger_id=trigger, capture_ns=now,
                    stamps=[m.Stamp(stage="capture", host=m.HOST, t_ns=now)])
    return m.CameraFrame(camera=camera, image=image, exposure_s=0.003, trace=trace)


@pytest.mark.integration
def test_camera_service_publishes_detections_with_t_dip():
    cam = make_synthetic_camera(RIG, "H", RenderSettings(snr=30.0), seed=12,
                                background_frames=1)
    frames = list(falling_track(cam, RIG, 6))
    empty = render_frame(cam.sim, Scene(), cam.rng)
    keys = Keys("sim")
    with RigProcesses() as rig:
        proc = rig.start("camera", "--camera", "H", "--set", "frame_timeout_s=0.4",
                         "--set", "preview.period_s=0.1", "--set", "roi.enabled=true",
                         instance="H")
        det_q = rig.subscribe(keys.topic("camera", Topic.DETECTION, "H"), m.Detection)
        prev_q = rig.subscribe(keys.topic("camera", Topic.PREVIEW, "H"), m.Preview)
        pub = rig.wait_subscribers(keys.topic("simulator", Topic.FRAME, "H"))

        def send(msg: m.CameraFrame) -> None:
            payload, enc = m.encode(msg)
            pub.put(payload, encoding=enc)

        # the first frame (empty) seeds the background model. It is sent again (triggers
        # 1, 2, ...) until its detection comes back: the camera publishes one detection per
        # frame, and this process's subscription may not have reached it when it processed
        # the first (beside two busy loops the only one was lost)
        first = None
        for trigger in range(1, 21):
            send(frame_message("H", empty, trigger))
            with contextlib.suppress(queue.Empty):
                first = det_q.get(timeout=1.0)
                break
        assert first is not None, "no detection of the empty frame within 20 s"
        assert not first.found and first.u is None and 1 <= first.trace.trigger_id <= trigger

        def detection_of(k: int) -> m.Detection:
            """The detection of trigger ``k`` (those of empty frames resent before it are
            passed over)."""
            while (det := get_queue(det_q, 20, f"detection of frame {k}")).trace.trigger_id < k:
                assert not det.found
            return det

        errs = []
        for k, (_, image, truth) in enumerate(frames, start=trigger + 1):
            send(frame_message("H", image, k))
            det = detection_of(k)
            assert det.trace.trigger_id == k and det.camera == "H"
            assert det.found, det
            errs.append(math.hypot(det.u - truth.u, det.v - truth.v))
            assert 0 < det.t_dip_ns < 2 * 10**9
            stamp = det.trace.stamp_of("camera")
            assert stamp is not None
            assert det.t_dip_ns == stamp.t_ns - det.trace.capture_ns
            time.sleep(1 / 15)
        assert max(errs) < 0.5
        preview = get_queue(prev_q, 10, "preview")
        assert preview.jpeg[:2] == b"\xff\xd8" and preview.width == W // 4

        # ROI tracking: while the locator tracks (its state arrives) and the detector holds
        # the particle, the service asks its camera for a window around the prediction;
        # window frames come out in full-sensor pixels
        roi_q = rig.subscribe(keys.topic("simulator", Topic.ROI, "H"), m.RoiRequest)
        state_pub = rig.wait_subscribers(keys.topic("locator", Topic.STATE))
        tracked = m.ParticleState(position_m=np.array([0.024, 0.026, 0.048]),
                                  velocity_m_s=np.zeros(3), covariance=np.eye(6) * 1e-10,
                                  trace=frame_message("H", empty, 1).trace)
        more = list(falling_track(cam, RIG, 14))[6:]
        req = None
        first_roi = k + 1
        for k, (_, image, truth) in enumerate(more, start=first_roi):
            payload, enc = m.encode(tracked)
            state_pub.put(payload, encoding=enc)
            if req is None:
                msg = frame_message("H", image, k)
            else:  # the camera honours the window: only its pixels, offsets in the frame
                win = image[req.offset_v : req.offset_v + req.height,
                            req.offset_u : req.offset_u + req.width]
                msg = frame_message("H", np.ascontiguousarray(win), k)
                msg.offset_u, msg.offset_v = req.offset_u, req.offset_v
            send(msg)
            det = detection_of(k)
            assert det.found and math.hypot(det.u - truth.u, det.v - truth.v) < 0.5, det
            if req is not None:
                assert req.offset_u <= det.u < req.offset_u + req.width
            while not roi_q.empty():  # the window follows the particle: the latest wins
                req = roi_q.get()
            time.sleep(1 / 15)
        assert req is not None and (req.width, req.height) == (256, 240), req
        assert rig.status("camera", "H").counters.get("window_frames", 0) >= 3

        # a frame that does not fit the sensor and an undecodable payload are refused and
        # counted
        bad = frame_message("H", np.zeros((100, 120), np.uint8), k + 1)
        bad.offset_u = W - 60
        send(bad)
        pub.put(b"\x93garbage", encoding=m.ENCODING_PREFIX + "CameraFrame/1")
        st = wait_for(lambda: (s := rig.status("camera", "H")).counters.get(
            "refused_frames", 0) >= 1 and s.counters.get("refused", 0) >= 1 and s,
            timeout=10, what="refused counters")
        assert st.state in ("running", "no frames")

        # no frames for longer than frame_timeout_s: reported; frames again: running
        wait_for(lambda: rig.status("camera", "H").state == "no frames", timeout=10,
                 what="state 'no frames'")
        send(frame_message("H", frames[-1][1], k + 2))
        assert get_queue(det_q, 20, "detection after the gap").trace.trigger_id == k + 2
        status = rig.status("camera", "H")
        assert status.state == "running" and status.details["connected"]
        assert status.counters["frames"] >= 8
        assert proc.stop() == 0


@pytest.mark.integration
def test_camera_service_on_the_simulators_frames():
    """The real simulator process renders, the camera service detects: detections agree
    with the simulator's truth projected through its true optics."""
    from services.simulator.optics import make_true_camera

    optics = make_true_camera(RIG, "V")
    keys = Keys("sim")
    with RigProcesses() as rig:
        rig.start("simulator", timeout=60)
        rig.start("camera", "--camera", "V", instance="V")
        det_q = rig.subscribe(keys.topic("camera", Topic.DETECTION, "V"), m.Detection)
        truth_q = rig.subscribe(keys.topic("simulator", Topic.TRUTH), m.SimTruth)
        get_queue(det_q, 20, "first detection (empty tank)")
        drop = keys.topic("simulator", "drop") + "?x=0.025;y=0.026;z=0.045"
        replies = list(rig.session.get(drop, timeout=5))
        assert replies and replies[0].ok is not None
        truths: dict[int, m.SimTruth] = {}
        errs: list[float] = []
        deadline = time.monotonic() + 20
        while len(errs) < 8 and time.monotonic() < deadline:
            det = get_queue(det_q, 10, "detection")
            while not truth_q.empty():
                t = truth_q.get()
                truths[t.trigger_id] = t
            t = truths.get(det.trace.trigger_id)
            if det.found and t is not None and t.present:
                (u, v), = optics.project(np.asarray(t.position_m))
                errs.append(math.hypot(det.u - u, det.v - v))
                assert det.t_dip_ns > 0
        assert len(errs) >= 8
        assert max(errs) < 0.3


@pytest.mark.integration
def test_camera_service_reports_a_missing_source_and_connects_when_it_appears(tmp_path):
    """A recording folder that does not exist yet: state 'reconnecting' with the error in
    the status; once it appears the service connects, detects, and reports the end."""
    cam = make_synthetic_camera(RIG, "V", RenderSettings(snr=30.0), seed=13,
                                background_frames=1)
    staging = tmp_path / "staging"
    staging.mkdir()
    cv2.imwrite(str(staging / "f0.png"), render_frame(cam.sim, Scene(), cam.rng))
    truths = []
    for k, (_, image, truth) in enumerate(falling_track(cam, RIG, 3), start=1):
        cv2.imwrite(str(staging / f"f{k}.png"), image)
        truths.append(truth)
    folder = tmp_path / "recording"
    keys = Keys("sim")
    with RigProcesses() as rig:
        rig.start("camera", "--camera", "V", "--set", "source=files",
                  "--set", f"files.path={folder}", "--set", "files.fps=5",
                  "--set", "reconnect_s=0.2", instance="V")
        det_q = rig.subscribe(keys.topic("camera", Topic.DETECTION, "V"), m.Detection)
        st = wait_for(lambda: (s := rig.status("camera", "V")).state == "reconnecting" and s,
                      timeout=10, what="state 'reconnecting'")
        assert st.counters.get("source_errors", 0) >= 1 and "not found" in st.last_error
        staging.rename(folder)  # appears at once, complete
        # trigger ids count the files in name order: f0 (empty) is 1, f1 is 2, ...; a frame
        # may be dropped (latest wins) while the first one seeds the background model
        seen = 0
        while seen < len(truths) + 1:
            det = get_queue(det_q, 20, "detection")
            seen = det.trace.trigger_id
            if seen == 1:
                assert not det.found
                continue
            truth = truths[seen - 2]
            assert det.found and math.hypot(det.u - truth.u, det.v - truth.v) < 0.5
        wait_for(lambda: rig.status("camera", "V").state == "end of recording", timeout=10,
                 what="state 'end of recording'")
