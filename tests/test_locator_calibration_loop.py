"""tools.calibrate through the real loop (multi-process): foci via hologram → gateway → CAN →
FPGA emulator → simulator, hydrophone scans on the simulator's queryable, needle tips detected
in the rendered frames; about 40 s (15 points)."""

from __future__ import annotations

import pytest

from common import messages as m
from common.rig import load_rig
from tests.harness import RigProcesses

pytestmark = pytest.mark.integration

RIG = load_rig()


def test_calibration_through_the_real_loop(tmp_path) -> None:
    """tools.calibrate's loop backend: foci through hologram → gateway → CAN → FPGA emulator
    → simulator, hydrophone scans over Zenoh, needle tips from the rendered frames."""
    if not hasattr(m, "HydrophoneReading"):
        pytest.skip("common.messages has no HydrophoneReading yet (simulator hydrophone query)")
    from tools.calibrate import LoopBackend, ScanConfig, run_calibration

    with RigProcesses() as rig:
        _, url = rig.start_can_server()
        port = url.rsplit(":", 1)[1].strip("/")
        rig.start("fpga_emulator", "--set", f"bus.port={port}", "--set", "faults.drop_rate=0.0")
        rig.start("gateway", "--set", f"bus.port={port}")
        rig.start("hologram")
        rig.start("simulator", "--scenario-set", "streaming.enabled=false")
        backend = LoopBackend(RIG, [rig.endpoint], timeout_s=10.0, frames=1)
        try:
            cal, logs = run_calibration(RIG, backend, n_points=12, holdout=3,
                                        scan=ScanConfig(fine_points_per_axis=4))
        finally:
            backend.close()
        assert all(lg.uv_px is not None for lg in logs)
        # 12 points are few for two 11-parameter DLTs: loose bounds (24 points: ~17 µm).
        assert cal.holdout_m["projective"]["rms"] < 50e-6, cal.summary()
        assert cal.holdout_m["jacobian"]["rms"] < 50e-6, cal.summary()
