"""The Rerun bridge: in-process drawing checks, and a real router + ``tools.viz --save`` whose
``.rrd`` is read back with Rerun's own reader (``rerun.chunk.RrdReader``)."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from common import messages as m
from common.acoustics import ArrayGeometry, quantise, synthesize
from common.keys import Keys, Topic
from common.rig import load_rig
from tests.harness import RigProcesses
from tools.recording_rerun import BridgeConfig, RerunBridge, phase_image, slice_grids

RIG = load_rig()
K = Keys(RIG.name)
TRAP = np.array([0.025, 0.025, 0.040])


def _trace(trigger: int, capture_ns: int) -> m.Trace:
    return m.Trace(trigger_id=trigger, capture_ns=capture_ns).stamped("capture", t_ns=capture_ns)


def _jpeg(width: int, height: int) -> bytes:
    img = np.full((height, width), 90, np.uint8)
    cv2.circle(img, (width // 2, height // 2), 6, 20, -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _hologram(trap_id: int = 1) -> m.Hologram:
    geom = ArrayGeometry.from_rig(RIG)
    levels = quantise(synthesize("focus", geom, TRAP), 8).reshape(geom.ny, geom.nx)
    return m.Hologram(trap_id=trap_id, kind="focus", position_m=TRAP, levels=levels, bits=8,
                      enabled=True)


def loop_messages(n: int, t0_ns: int) -> list[tuple[str, object]]:
    """(key, message) of a short run: previews, detections, states, predictions, truth, a
    trap, a hologram, a timing estimate, an applied report and a controller state."""
    period = int(1e9 / RIG.camera.fps)
    horizon = 0.150
    out: list[tuple[str, object]] = []
    pw, ph = RIG.camera.width // 4, RIG.camera.height // 4
    for i in range(n):
        cap = t0_ns + i * period
        tr = _trace(i + 1, cap)
        pos = TRAP + np.array([0.0, 0.0, 0.002 - 0.0001 * i])
        for cam, (u, v) in (("H", (1328.1, 716.4 + 6.3 * i)), ("V", (854.2, 951.4))):
            out.append((K.topic("camera", Topic.PREVIEW, cam),
                        m.Preview(camera=cam, jpeg=_jpeg(pw, ph), width=pw, height=ph,
                                  trigger_id=i + 1)))
            out.append((K.topic("camera", Topic.DETECTION, cam),
                        m.Detection(camera=cam, found=True, u=u, v=v, diameter_px=30.0,
                                    confidence=0.9, roi=[int(u) - 100, int(v) - 100,
                                                         int(u) + 100, int(v) + 100],
                                    mode="fast", t_dip_ns=20_000_000, trace=tr)))
        out.append((K.topic("simulator", Topic.TRUTH),
                    m.SimTruth(t_ns=cap, sim_time_s=i * period / 1e9, episode=1, present=True,
                               position_m=pos + 1e-5, velocity_m_s=np.zeros(3),
                               diameter_m=5e-4, material="PS", trigger_id=i + 1)))
        out.append((K.topic("locator", Topic.STATE),
                    m.ParticleState(position_m=pos, velocity_m_s=np.array([0, 0, -0.0015]),
                                    covariance=np.eye(6) * 1e-10, t_ns=cap, trace=tr)))
        out.append((K.topic("locator", Topic.PREDICTION),
                    m.Prediction(position_m=pos - np.array([0, 0, 2e-4]), velocity_m_s=np.zeros(3),
                                 covariance=np.eye(3) * 1e-10, at_ns=cap + int(horizon * 1e9),
                                 horizon_s=horizon, trace=tr)))
    tr = _trace(3, t0_ns + 3 * period)
    stat = m.LatencyStat(median_s=0.06, p90_s=0.07, count=10, source="measured")
    out += [
        (K.topic("controller", Topic.TRAP),
         m.TrapCommand(trap_id=1, kind="focus", position_m=TRAP, trace=tr)),
        (K.topic("hologram", Topic.PHASES), _hologram()),
        (K.topic("gateway", Topic.APPLIED),
         m.Applied(trap_id=1, ok=True, enabled=True, t_tx_start_ns=t0_ns + 10**8,
                   t_commit_ns=t0_ns + 10**8 + 84_000_000, frames=313, payload_bytes=2500,
                   trace=tr)),
        (K.topic("timing", Topic.ESTIMATE),
         m.TimingEstimate(t_dip=stat, t_trans=stat, frame_to_field=stat, defaults_used=False,
                          window_s=10.0)),
        (K.topic("controller", Topic.STATE),
         m.ControllerState(state="placing", previous="detecting", reason="3 detections")),
    ]
    return out


def entities(path: Path) -> dict[str, int]:
    """Entity path -> rows logged, read back with Rerun's own RRD reader."""
    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def column(path: Path, entity: str, suffix: str) -> list:
    """Every value of the component column ending ``suffix`` logged on ``entity``."""
    values: list = []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path != entity:
            continue
        batch: pa.RecordBatch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith(suffix):
                values += batch.column(name).to_pylist()
    return values


def test_phase_image_is_cyclic_and_slices_pass_through_the_trap() -> None:
    levels = np.array([[0, 64, 128, 192, 255]], np.uint16)
    img = phase_image(levels, 8)
    assert img.shape == (1, 5, 3)
    # hue map: level 0 and level 255 (≈ 2π) look alike; level 128 (π) differs
    assert np.abs(img[0, 0].astype(int) - img[0, 4]).max() < 30
    assert np.abs(img[0, 0].astype(int) - img[0, 2]).max() > 100
    xoy, xoz, ext_xy, ext_xz = slice_grids(TRAP, BridgeConfig(slice_points=9))
    assert np.allclose(xoy[:, 2], TRAP[2]) and np.allclose(xoz[:, 1], TRAP[1])
    assert TRAP[0] in xoy[:, 0] and TRAP[1] in xoy[:, 1]  # odd n: the centre is on the grid
    assert ext_xy == pytest.approx((0.010, 0.040, 0.010, 0.040))
    assert ext_xz[2:] == pytest.approx((0.005, 0.060))
    assert xoz[0, 2] > xoz[-1, 2]  # image row 0 is the far (top) side


def test_bridge_in_process_writes_expected_entities_and_values(tmp_path: Path) -> None:
    out = tmp_path / "b.rrd"
    rec = rr.RecordingStream("acoustrap-test", recording_id="in-process")
    cfg = BridgeConfig(slice_points=33, slice_period_s=0.0)
    bridge = RerunBridge(RIG, rec, cfg)
    rec.set_sinks(rr.FileSink(str(out)), default_blueprint=bridge.blueprint())
    bridge.log_static_scene()
    t0 = time.time_ns()
    for key, msg in loop_messages(6, t0):
        assert bridge.handle(key, msg)
    assert not bridge.handle("x", m.Heartbeat(service="c", seq=1, t_ns=1))
    assert bridge.log_field_slices() and not bridge.slices_due()
    rec.flush()
    rec.disconnect()
    rows = entities(out)
    r = K.root
    assert rows[f"/{r}/camera/H/preview"] == 6
    assert rows[f"/{r}/camera/V/detection"] == 6
    # the detection is drawn in preview pixels: full-frame u, v scaled by preview/full size
    pts = column(out, f"/{r}/camera/H/detection", "Points2D:positions")
    sx = (RIG.camera.width // 4) / RIG.camera.width
    sy = (RIG.camera.height // 4) / RIG.camera.height
    assert pts[0][0] == pytest.approx([1328.1 * sx, 716.4 * sy], rel=1e-5)
    # measured vs truth: 1e-5 m on each axis -> √3 · 10 µm
    dev = column(out, f"/{r}/locator/state/deviation_um/measured_vs_truth", "Scalars:scalars")
    assert len(dev) == 6 and dev[0][0] == pytest.approx(math.sqrt(3) * 10, rel=1e-6)
    # prediction at capture + 150 ms is compared with the state captured then (trigger 3 ->
    # the state of trigger 3 + 150 ms / 66.7 ms ≈ 2.25 frames later, within half a frame)
    dvm = column(out, f"/{r}/locator/state/deviation_um/predicted_vs_measured", "Scalars:scalars")
    assert len(dvm) >= 3
    # focus at the trap: the XOY slice's brightest pixel is at the trap (grid centre)
    xoy = column(out, f"/{r}/hologram/phases/field/xoy", "Image:buffer")
    img = np.asarray(xoy[0], np.uint8).reshape(33, 33, 3).astype(int).sum(axis=2)
    iy, ix = np.unravel_index(np.argmax(img), img.shape)
    assert abs(iy - 16) <= 1 and abs(ix - 16) <= 1
    for sub in ("scene/array", "scene/tank", "scene/workspace", "locator/state/track",
                "locator/prediction", "controller/trap", "simulator/truth/track",
                "hologram/phases/image", "hologram/phases/field/xoz", "gateway/applied/wire_ms",
                "timing/estimate/t_dip_ms/median", "controller/state/events"):
        assert f"/{r}/{sub}" in rows, sub


@pytest.mark.integration
def test_viz_process_saves_the_expected_entities(tmp_path: Path) -> None:
    out = tmp_path / "live.rrd"
    msgs = loop_messages(5, time.time_ns())
    with RigProcesses() as rig:
        viz = rig.spawn("viz", [sys.executable, "-m", "tools.viz", "--save", str(out),
                                "--connect", rig.endpoint, "--set", "slice_period_s=0.0",
                                "--set", "slice_points=24", "--set", "status_period_s=0.2"])
        try:
            rig.wait_alive("viz")
            rig.wait_subscribers(K.topic("hologram", Topic.PHASES))
            for key, msg in msgs:
                rig.put(key, msg)
                time.sleep(0.005)
            deadline = time.monotonic() + 20
            while True:
                st = rig.status("viz")
                c = st.counters
                # every message drawn, except previews replaced by newer ones (counted)
                handled = c.get("out", 0) + sum(c.get(f"dropped_stale.preview_{x}", 0)
                                                for x in "HV")
                if handled >= len(msgs) and c.get("field_slices", 0) >= 1:
                    break
                assert time.monotonic() < deadline, st
                time.sleep(0.1)
            bad = m.encode(m.Heartbeat(service="x", seq=1, t_ns=1))[0]
            rig.put_raw(K.topic("locator", Topic.STATE), bad, m.Heartbeat.ENCODING)
            while rig.status("viz").counters.get("refused", 0) < 1:
                assert time.monotonic() < deadline, "bad message not refused"
                time.sleep(0.05)
            time.sleep(1.0)  # let status polls (every 0.2 s) see it
        finally:
            rc = viz.stop()  # SIGTERM: the bridge flushes its recording and exits 0
        log = viz.log()
    assert rc == 0, log
    assert out.is_file() and "recording flushed" in log
    rows = entities(out)
    r = K.root
    for cam in "HV":
        assert rows.get(f"/{r}/camera/{cam}/preview", 0) >= 1  # previews may be dropped...
        assert rows[f"/{r}/camera/{cam}/detection"] == 5  # ...detections are not
    for sub in ("scene/array", "scene/workspace", "locator/state", "locator/state/track",
                "locator/prediction", "controller/trap", "simulator/truth",
                "hologram/phases/image", "hologram/phases/field/xoy",
                "hologram/phases/field/xoz", "gateway/applied/wire_ms",
                "timing/estimate/frame_to_field_ms/p90", "controller/state/events",
                "locator/state/deviation_um/measured_vs_truth"):
        assert f"/{r}/{sub}" in rows, (sub, sorted(rows))
    # the services' status is polled: the router's and the bridge's own counters appear,
    # including the refused wrong-type message
    assert any(p.startswith(f"/{r}/router/main/status/") for p in rows), sorted(rows)
    assert f"/{r}/viz/main/status/refused" in rows, [p for p in rows if "status" in p]
