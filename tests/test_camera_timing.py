"""Cameras as the hardware times them (the GC2450 model of ``common.rig.CameraConfig``), the
simulated cameras' ROI, and the camera service's ROI tracking parts.

The manual's figures (Allied Vision Prosilica GC Technical Manual; docs/timing.md):
full frame 2448 × 2050 at 15 fps; readout time = overhead + Height × line time (the form of
the manual's "frame rate vs. height" formulas, e.g. GC650: 1 / (19.94 µs × H + 1224.13 µs));
StreamBytesPerSecond 124 MB/s; transfer after the readout ("consecutive steps").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import messages as m
from common.rig import ConfigError, Roi, load_rig
from services.camera.roi import FrameCanvas, RoiConfig, RoiTracker, lead_periods
from services.camera.sources.genicam import apply_roi
from services.camera.vision.background import BackgroundModel
from services.camera.vision.feature import Feature
from services.simulator.cameras import CameraPair, SensorTimeline
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

RIG = load_rig(overrides=["camera.timed=true"])  # deploy/rig/paper.toml: the GC2450, timed
GC = RIG.camera
FULL_W, FULL_H = 2448, 2050


def wire_bytes(width: int, rows: int, packet: int = 1500, per_packet: int = 36 + 38) -> int:
    """GVSP over Ethernet: ceil(payload / (packet − 36)) data packets + leader + trailer,
    each with 36 B of IP/UDP/GVSP headers inside and 38 B of Ethernet framing outside."""
    payload = width * rows
    return payload + (math.ceil(payload / (packet - 36)) + 2) * per_packet


def test_full_frame_rate_and_delivery_match_the_manual() -> None:
    # the manual: 15 fps at full resolution (2448 × 2050) → readout 1/15 s
    assert (GC.width, GC.height) == (FULL_W, FULL_H)
    assert GC.max_fps(FULL_W, FULL_H) == pytest.approx(15.0, rel=1e-3)
    assert GC.readout_s(FULL_H) == pytest.approx(1 / 15, rel=1e-3)
    # 5.0 MB of Mono8 at StreamBytesPerSecond = 124 MB/s, with packet headers
    transfer = wire_bytes(FULL_W, FULL_H) / 124e6
    assert GC.transfer_s(FULL_W, FULL_H) == pytest.approx(transfer, rel=1e-9)
    assert 0.040 < transfer < 0.045
    # delivery = half the exposure (capture is mid-exposure) + readout + transfer
    exposure = 0.002
    t = SensorTimeline(GC).schedule(10**12, exposure, None)
    delivered_s = (t.delivered_ns - 10**12) * 1e-9
    assert delivered_s == pytest.approx(exposure / 2 + 1 / 15 + transfer, abs=2e-6)
    assert (t.exposure_start_ns, t.exposure_end_ns) == (10**12 - 10**6, 10**12 + 10**6)
    assert t.exposure_end_ns < t.readout_end_ns < t.transfer_end_ns and not t.lost


def test_roi_height_sets_the_frame_rate_width_does_not() -> None:
    # readout = overhead + rows × line time; the same line time at every height
    for rows in (2050, 1024, 480, 160, 16):
        assert GC.readout_s(rows) == pytest.approx(GC.readout_overhead_s + rows * GC.line_time_s)
    assert GC.max_fps(256, 160) == pytest.approx(1 / (1.224e-3 + 160 * 31.923e-6), rel=1e-3)
    assert 150 < GC.max_fps(256, 160) < 165
    assert GC.readout_s(160) == GC.readout_s(160)  # width never enters the readout
    assert GC.max_fps(2448, 160) == pytest.approx(GC.max_fps(256, 160), rel=0.01)
    # a long exposure, or a slow link, caps the rate instead
    assert GC.max_fps(256, 160, exposure_s=0.02) == pytest.approx(50.0)
    slow = load_rig(overrides=["camera.timed=true", "camera.stream_bytes_per_s=2e6",
                               "camera.fps=0.3"]).camera
    assert slow.max_fps(256, 160) == pytest.approx(1 / slow.transfer_s(256, 160))


def test_pipeline_sustains_15_fps_and_loses_frames_when_overtriggered() -> None:
    tl = SensorTimeline(GC)
    period = round(1e9 / 15)
    got = [tl.schedule(k * period + 10**12, 0.002, None) for k in range(20)]
    assert not any(t.lost for t in got)
    gaps = np.diff([t.delivered_ns for t in got]) * 1e-9
    assert gaps == pytest.approx(1 / 15, abs=2e-6)
    # twice the sensor's rate: the readouts queue up (the link, 42.5 ms a frame, keeps up
    # with the 66.7 ms readout, so the buffer never fills): frames only come later and later
    tl = SensorTimeline(GC)
    fast = [tl.schedule(k * period // 2 + 10**12, 0.002, None) for k in range(10)]
    assert not any(t.lost for t in fast)
    lateness = [(t.delivered_ns - k * period // 2 - 10**12) * 1e-9 for k, t in enumerate(fast)]
    assert lateness[-1] > lateness[0] + 0.25  # the sensor falls behind the trigger
    # a slow link fills the frame buffer: frames are lost
    slow = load_rig(overrides=["camera.timed=true", "camera.stream_bytes_per_s=20e6",
                               "camera.fps=3"]).camera
    tl = SensorTimeline(slow)
    out = [tl.schedule(k * period + 10**12, 0.002, None) for k in range(10)]
    assert any(t.lost for t in out) and tl.lost == sum(t.lost for t in out)


def test_roi_frames_come_sooner_and_untimed_cameras_deliver_at_once() -> None:
    roi = Roi(1000, 900, 256, 160)
    t = SensorTimeline(GC).schedule(10**12, 0.002, roi)
    expected = 0.001 + GC.readout_overhead_s + 160 * GC.line_time_s + wire_bytes(256, 160) / 124e6
    assert (t.delivered_ns - 10**12) * 1e-9 == pytest.approx(expected, abs=2e-6)
    assert (t.delivered_ns - 10**12) * 1e-9 < 0.010
    untimed = load_rig(overrides=["camera.timed=false"]).camera
    t = SensorTimeline(untimed).schedule(10**12, 0.002, None)
    assert t.delivered_ns == 10**12


def test_rig_refuses_a_frame_rate_the_sensor_cannot_give() -> None:
    with pytest.raises(ConfigError, match=r"camera\.fps"):
        load_rig(overrides=["camera.timed=true", "camera.fps=20"])
    assert load_rig(overrides=["camera.fps=20"]).camera.fps == 20.0  # untimed: any rate
    with pytest.raises(ConfigError, match=r"camera\.line_time_s"):
        load_rig(overrides=["camera.line_time_s=-1e-6"])


def test_clamp_roi_on_the_step_and_inside_the_sensor() -> None:
    assert GC.clamp_roi(1001, 901, 257, 161) == Roi(1000, 900, 256, 160)
    assert GC.clamp_roi(-50, 3000, 256, 160) == Roi(0, FULL_H - 160, 256, 160)
    assert GC.clamp_roi(2400, 0, 256, 160) == Roi(FULL_W - 256, 0, 256, 160)
    assert GC.clamp_roi(0, 0, 5000, 5000) is None  # the whole sensor


def test_camera_pair_renders_only_the_roi_and_triggers_at_its_rate() -> None:
    small = load_rig(overrides=["camera.width=640", "camera.height=512", "camera.fps=15",
                                "calibration_prior.reference_uv_h_px=[320.0, 256.0]",
                                "calibration_prior.reference_uv_v_px=[320.0, 256.0]"])
    sc = load_scenario(SCENARIO_DIR / "example.toml", small, ["imaging.debris=3"])
    tw = Twin(small, sc)
    pair = CameraPair(small, sc.imaging, sc.seed)
    pair.new_episode(tw.rng["imaging"])
    tw.drop(np.array([0.025, 0.025, 0.040]), np.zeros(3))
    scene = pair.scene(tw)
    full = pair.shoot(scene, np.random.default_rng(5))
    assert pair.period_s() == pytest.approx(1 / 15)
    for cam, (u0, v0) in (("H", (200, 150)), ("V", (300, 100))):
        pair.request_roi(m.RoiRequest(camera=cam, offset_u=u0, offset_v=v0, width=128,
                                      height=96))
    pair.apply_requests()
    rois = pair.shoot(scene, np.random.default_rng(5))
    for f, w in zip(full, rois, strict=True):
        r = pair.rois[w.camera]
        assert w.roi == r and w.image.shape == (96, 128)
        # exactly the crop of the full frame (same noise draw)
        assert np.array_equal(w.image, f.image[r.v0 : r.v0 + 96, r.u0 : r.u0 + 128])
    # both cameras fire together at the ROI's rate; a cap on one slows both
    assert pair.period_s() == pytest.approx(small.camera.min_period_s(128, 96, 0.002))
    pair.request_roi(m.RoiRequest(camera="V", offset_u=300, offset_v=100, width=128,
                                  height=96, frame_rate_hz=40.0))
    pair.apply_requests()
    assert pair.period_s() == pytest.approx(1 / 40)
    # one camera back on full frames: both at the full-frame rate
    pair.request_roi(m.RoiRequest(camera="H"))
    pair.apply_requests()
    assert pair.rois["H"] is None and pair.period_s() == pytest.approx(1 / 15)


def found(u: float, v: float) -> Feature:
    return Feature(found=True, u=u, v=v, diameter_px=30.0, confidence=0.9,
                   roi=(0, 0, 10, 10), mode="fast-track")


def test_roi_tracker_acquires_follows_and_falls_back() -> None:
    cfg = RoiConfig(enabled=True, width=256, height=160, acquire_frames=3, lost_frames=2,
                    recentre_fraction=0.4, locator_timeout_s=0.5)
    tr = RoiTracker(cfg, GC)
    now = 10**12
    # no locator track yet: full frames whatever the detector finds
    for _ in range(4):
        assert tr.update(found(1200, 1000), (1200, 1000), now) is None
    tr.locator_ns = now
    assert tr.update(found(1200, 1000), (1200, 1000), now) is not None  # 5 found in a row
    w = tr.window
    assert w is not None and (w.width, w.height) == (256, 160)
    assert abs(w.centre()[0] - 1200) <= 2 and abs(w.centre()[1] - 1000) <= 2
    # small moves keep the window; a prediction 0.4 half-heights off centre re-centres it
    assert tr.update(found(1210, 1020), (1210, 1020), now) == w
    moved = tr.update(found(1210, 1040), (1210, 1040), now)
    assert moved != w and abs(moved.centre()[1] - 1040) <= 2
    # one miss keeps the window, two fall back to full frames
    assert tr.update(Feature.miss((0, 0, 1, 1), "fast-track", "x"), None, now) == moved
    assert tr.update(Feature.miss((0, 0, 1, 1), "fast-track", "x"), None, now) is None
    # the locator stops tracking: full frames
    for _ in range(3):
        tr.update(found(1200, 1000), (1200, 1000), now)
    assert tr.window is not None
    assert tr.update(found(1200, 1000), (1200, 1000), now + 10**9) is None


def test_canvas_puts_a_window_at_its_sensor_position_and_restores() -> None:
    rng = np.random.default_rng(1)
    bg_img = rng.uniform(150, 200, (120, 160)).astype(np.float32)
    bg = BackgroundModel(bg_img, noise_dn=2.0)
    canvas = FrameCanvas()
    canvas.refresh(bg)
    win = np.zeros((20, 30), np.uint8)
    img = canvas.paste(win, 40, 50)
    assert img.shape == (120, 160) and not img[50:70, 40:70].any()
    assert np.array_equal(img[:50], np.rint(bg_img[:50]).astype(np.uint8))
    img = canvas.paste(win, 0, 0)  # the previous window is background again
    assert np.array_equal(img[50:70, 40:70], np.rint(bg_img[50:70, 40:70]).astype(np.uint8))


class Node:
    def __init__(self, value: float, maximum: float | None = None) -> None:
        self.value, self.max = value, maximum


class FakeNodeMap:
    """A GenICam node map that refuses what a camera refuses: an ROI outside the sensor, and a
    size change while acquiring."""

    def __init__(self, w: int, h: int) -> None:
        object.__setattr__(self, "log", [])
        object.__setattr__(self, "acquiring", True)
        for name, v in (("Width", w), ("Height", h), ("OffsetX", 0), ("OffsetY", 0)):
            object.__setattr__(self, name, self._node(name, v))
        self.AcquisitionFrameRate = Node(15.0, 160.0)
        self.sensor = (w, h)

    def _node(self, name: str, value: int) -> Node:
        fake = self

        class Checked(Node):
            def __setattr__(self, key: str, val: object) -> None:
                if key == "value" and hasattr(self, "value"):
                    fake.check(name, int(val))
                    fake.log.append((name, int(val)))
                object.__setattr__(self, key, val)

        return Checked(value)

    def check(self, name: str, val: int) -> None:
        w, h = self.sensor
        cur = {n: int(getattr(self, n).value) for n in ("Width", "Height", "OffsetX", "OffsetY")}
        cur[name] = val
        if name in ("Width", "Height") and self.acquiring:
            raise RuntimeError(f"{name} is locked while acquiring")
        if cur["OffsetX"] + cur["Width"] > w or cur["OffsetY"] + cur["Height"] > h:
            raise ValueError(f"{name} = {val}: outside the sensor")


def test_genicam_roi_sets_the_standard_features_in_a_valid_order() -> None:
    nodes = FakeNodeMap(FULL_W, FULL_H)

    def restart(fn) -> None:
        nodes.acquiring = False
        try:
            fn()
        finally:
            nodes.acquiring = True

    offsets = apply_roi(nodes, Roi(2000, 1800, 256, 160), 0.0, FULL_W, FULL_H, restart)
    assert offsets == (2000, 1800)
    assert (nodes.Width.value, nodes.Height.value) == (256, 160)
    assert nodes.AcquisitionFrameRate.value == 160.0  # as fast as the camera allows
    # moving the window: offsets only, while acquiring
    n = len(nodes.log)
    assert apply_roi(nodes, Roi(100, 40, 256, 160), 60.0, FULL_W, FULL_H, restart) == (100, 40)
    assert {name for name, _ in nodes.log[n:]} == {"OffsetX", "OffsetY"}
    assert nodes.AcquisitionFrameRate.value == 60.0
    # back to the full sensor from a window at the far corner
    apply_roi(nodes, Roi(2192, 1890, 256, 160), 0.0, FULL_W, FULL_H, restart)
    assert apply_roi(nodes, None, 0.0, FULL_W, FULL_H, restart) == (0, 0)
    assert (nodes.Width.value, nodes.Height.value) == (FULL_W, FULL_H)


def test_delivery_queue_releases_each_frame_at_its_time_earliest_first() -> None:
    from services.simulator.cameras import DeliveryQueue

    q = DeliveryQueue()
    clock = [1000]
    q.put(1300, "late")
    q.put(1100, "early")
    assert q.take(lambda: clock[0], 0.01) == (False, 0, None)  # nothing due yet
    clock[0] = 1200
    assert q.take(lambda: clock[0], 0.01) == (True, 1100, "early")
    assert q.take(lambda: clock[0], 0.01)[0] is False
    clock[0] = 5000
    assert q.take(lambda: clock[0], 0.01) == (True, 1300, "late")
    q.close()
    assert q.take(lambda: clock[0], 1.0) == (False, 0, None)


def test_a_window_is_centred_on_the_first_frame_the_request_can_reach() -> None:
    """A window frame processed 15 ms after capture at 30 fps: the next trigger, one period
    ahead (lead_frames); a full GC2450 frame processed 112 ms after its capture at 15 fps:
    two periods ahead, the trigger at 66.7 ms is gone."""
    assert lead_periods(0.015, 1 / 30, 1.0) == 1.0
    assert lead_periods(0.112, 1 / 15, 1.0) == 2.0
    assert lead_periods(0.065, 1 / 15, 1.0) == 2.0  # the request would miss 66.7 ms
    assert lead_periods(0.112, 1 / 15, 3.0) == 3.0
    assert lead_periods(math.nan, 1 / 15, 1.0) == 1.0
