"""One valid example of every catalogue message, for codec tests and tools' self-checks."""

from __future__ import annotations

import numpy as np

from common import messages as m


def trace(trigger_id: int = 7) -> m.Trace:
    return m.Trace(trigger_id=trigger_id, capture_ns=1_700_000_000_000_000_000).stamped(
        "capture", t_ns=1_700_000_000_000_000_000, host="sim")


def examples() -> list[object]:
    """One instance per catalogue class (the test asserts the list covers the catalogue)."""
    tr = trace()
    rng = np.random.default_rng(1)
    return [
        m.CameraFrame(camera="H", image=rng.integers(0, 255, (20, 30), dtype=np.uint8),
                      exposure_s=0.002, trace=tr, offset_u=1200, offset_v=940),
        m.Detection(camera="V", found=True, u=1223.5, v=1024.25, diameter_px=25.0,
                    confidence=0.93, roi=[1000, 900, 1400, 1200], mode="fast",
                    t_dip_ns=4_000_000, trace=tr),
        m.Preview(camera="H", jpeg=b"\xff\xd8\xff\xe0fakejpeg", width=612, height=512,
                  trigger_id=7),
        m.ParticleState(position_m=np.array([0.025, 0.025, 0.040]),
                        velocity_m_s=np.array([0.0, 0.0, -0.004]), covariance=np.eye(6) * 1e-10,
                        known_axes=[True, True, True], cameras="HV", t_ns=1, trace=tr),
        m.Prediction(position_m=np.array([0.025, 0.025, 0.0394]),
                     velocity_m_s=np.array([0.0, 0.0, -0.004]), covariance=np.eye(3) * 1e-10,
                     at_ns=2, horizon_s=0.15, trace=tr),
        m.TrapCommand(trap_id=3, kind="octahedron", position_m=np.array([0.025, 0.025, 0.04]),
                      params={"diameter_m": 0.0024}, trace=tr),
        m.Hologram(trap_id=3, kind="focus", position_m=np.array([0.025, 0.025, 0.04]),
                   levels=rng.integers(0, 256, (50, 50)).astype(np.uint16), bits=8,
                   enabled=True, trace=tr),
        m.ArrayState(trap_id=3, levels=np.zeros((50, 50), np.uint16), bits=8, enabled=False,
                     commit_ns=5, checksum=0xBEEF),
        m.Applied(trap_id=3, ok=True, enabled=True, t_tx_start_ns=10, t_commit_ns=20,
                  board_acks_ns={"0": 15, "1": 16}, frames=313, payload_bytes=2500, trace=tr),
        m.Sending(trap_id=3, t_tx_start_ns=10),
        m.TimingEstimate(
            t_dip=m.LatencyStat(median_s=0.06, p90_s=0.07, count=10, source="measured"),
            t_trans=m.LatencyStat(median_s=0.09, p90_s=0.09, count=0, source="default"),
            frame_to_field=m.LatencyStat(median_s=0.15, p90_s=0.16, count=3, source="measured"),
            defaults_used=True, window_s=30.0, clock_offsets_ns={"camera-pc": -1200}, t_ns=9),
        m.Calibration(rig="sim", model="jacobian", format_version=1, created="2026-12-13",
                      jacobian_px_per_m=np.ones((4, 3)), reference_xyz_m=np.array([0.025] * 3),
                      reference_uv_px=np.array([1328.1, 716.4, 854.2, 951.4])),
        m.Status(service="timing", instance="main", host="h", state="running", uptime_s=1.5,
                 version="0.1.0", counters={"in": 3}, details={"nested": [1, 2.5, "x", None]}),
        m.SimTruth(t_ns=1, sim_time_s=0.5, episode=1, present=True,
                   position_m=np.array([0.02, 0.02, 0.05]), velocity_m_s=np.zeros(3),
                   diameter_m=400e-6, material="PS"),
        m.HydrophoneReading(stage_m=np.array([0.01, 0.02, 0.03]), pressure_pa=1.2e5,
                            installed=True, t_ns=3),
        m.ControllerCommand(action="arm", material="positive"),
        m.ControllerState(state="armed", previous="idle", reason="operator armed (positive)"),
        m.Heartbeat(service="controller", seq=4, t_ns=99),
        m.ClockReply(host="h", t_ns=123),
        m.RoiRequest(camera="H", offset_u=1200, offset_v=940, width=256, height=160,
                     frame_rate_hz=0.0, seq=4, t_ns=1_700_000_000_000_000_000),
    ]
