"""tools.calibrate through the real loop (multi-process): foci via hologram → gateway → CAN →
FPGA emulator → simulator, hydrophone scans on the simulator's queryable, needle tips detected
in the rendered frames; a short run of 13 points."""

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
            # A short run to stay fast: 10 + 3 points, one 4 × 4 × 4 local fit per point.
            cal, logs = run_calibration(RIG, backend, n_points=10, holdout=3,
                                        scan=ScanConfig(fine_points_per_axis=4, fine_passes=1))
        finally:
            backend.close()
        assert all(lg.scan_ok and lg.uv_px is not None for lg in logs)
        # Loose bounds for so short a run (the full 24 + 6 run: ~18 µm and ~20 µm).
        assert cal.holdout_m["jacobian"]["rms"] < 60e-6, cal.summary()
        assert cal.holdout_m["projective"]["rms"] < 80e-6, cal.summary()
