"""The simulator service as a real process with a real router (tests/harness.py): both
cameras' frames on the common trigger, truth, the reset/drop/truth/hydrophone queryables, an
ArrayState from the FPGA side trapping the particle, refusals, clean exit."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from common import messages as m
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.quantise import quantise
from common.acoustics.traps import synthesize
from common.keys import Topic
from common.rig import load_rig
from services.simulator.client import SimulatorClient, SimulatorError
from tests.harness import RigProcesses, wait_for

pytestmark = pytest.mark.integration

FOCUS = np.array([0.025, 0.025, 0.040])


def drain(q, seconds: float) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            out.append(q.get(timeout=max(0.01, end - time.monotonic())))
        except Exception:
            break
    return out


def test_simulator_service_end_to_end() -> None:
    rig_cfg = load_rig()
    with RigProcesses() as rig:
        k = rig.keys
        frames = rig.subscribe(k.topic("simulator", Topic.FRAME, instance="*"), m.CameraFrame)
        truths = rig.subscribe(k.topic("simulator", Topic.TRUTH), m.SimTruth)
        proc = rig.start("simulator", "--set", "scenario=deploy/scenarios/pdms700.toml",
                         "--scenario-set", "streaming.enabled=false")
        sim = SimulatorClient(rig.session, k)

        t = sim.truth()
        assert not t.present and t.material == "PDMS" and t.diameter_m == pytest.approx(700e-6)

        # frames: both cameras, full size, one trigger id per pair, ~15 FPS
        got = drain(frames, 2.0)
        by_cam = {c: [f for f in got if f.camera == c] for c in ("H", "V")}
        for cam, fs in by_cam.items():
            # 30 expected in 2 s at 15 FPS; a loaded machine may skip late ones (counted)
            assert len(fs) >= 15, (cam, len(fs))
            assert fs[0].image.shape == (rig_cfg.camera.height, rig_cfg.camera.width)
            assert fs[0].image.dtype == np.uint8
            ids = [f.trace.trigger_id for f in fs]
            assert ids == sorted(ids) and min(ids) >= 1
            cap = fs[-1].trace.stamp_of("capture")
            assert cap is not None and cap.t_ns == fs[-1].trace.capture_ns
        ids_h = {f.trace.trigger_id for f in by_cam["H"]}
        common = ids_h & {f.trace.trigger_id for f in by_cam["V"]}
        assert len(common) >= 8
        pair = [f for f in got if f.trace.trigger_id == max(common)]
        assert pair[0].trace.capture_ns == pair[1].trace.capture_ns
        period = np.diff(sorted({f.trace.capture_ns for f in by_cam["H"]})) * 1e-9
        assert np.median(period) == pytest.approx(1.0 / rig_cfg.camera.fps, rel=0.02)

        # drop 5 mm above the focus; the array is off: it falls
        t = sim.drop(FOCUS + np.array([0.0, 0.0, 0.005]), [0.0, 0.0, 0.0])
        assert t.present and np.allclose(t.position_m, FOCUS + np.array([0.0, 0.0, 0.005]))
        wait_for(lambda: sim.truth().position_m[2] < FOCUS[2] + 0.004, 5.0, "particle falling")

        # the FPGA boards commit a focus at FOCUS: the particle is caught near it
        geom = ArrayGeometry.from_rig(rig_cfg)
        levels = quantise(synthesize("focus", geom, FOCUS), 8).reshape(geom.ny, geom.nx)
        sim.drop(FOCUS + np.array([0.0002, 0.0, 0.003]), [0.0, 0.0, -0.003])
        rig.wait_subscribers(k.topic("fpga", Topic.ARRAY))
        rig.put(k.topic("fpga", Topic.ARRAY), m.ArrayState(
            trap_id=7, levels=levels, bits=8, enabled=True, commit_ns=time.time_ns()))
        wait_for(lambda: sim.truth().array_trap_id == 7, 5.0, "hologram applied")
        time.sleep(2.0)
        t = sim.truth()
        assert t.array_enabled and t.present
        assert np.hypot(*(t.position_m - FOCUS)[:2]) < 50e-6
        assert abs(t.position_m[2] - FOCUS[2]) < 1.5e-3
        assert np.linalg.norm(t.velocity_m_s) < 1e-3

        # truth is also published, at the trigger rate, with the trigger id
        ts = drain(truths, 1.0)
        assert len(ts) >= 10 and ts[-1].trigger_id > ts[0].trigger_id
        assert ts[-1].real_time_factor > 0.5  # pace itself is measured by bench_simulator

        # refusals name the parameter; the service keeps running
        with pytest.raises(SimulatorError, match="give all or none"):
            sim._get("drop", {"x": "0.02"}, m.SimTruth)
        with pytest.raises(SimulatorError, match="parameter 'colour'"):
            sim._get("drop", {"colour": "red"}, m.SimTruth)
        with pytest.raises(SimulatorError, match="'position_m'"):
            sim.drop([0.025, 0.025, 0.5])
        with pytest.raises(SimulatorError, match="'seed'"):
            sim._get("reset", {"seed": "many"}, m.SimTruth)

        # hydrophone: moves and reads (or says which message it still lacks)
        if hasattr(m, "HydrophoneReading"):
            r = sim.hydrophone([0.025, 0.025, 0.040])
            assert r.pressure_pa > 0
        else:
            with pytest.raises(SimulatorError, match="HydrophoneReading"):
                sim.hydrophone([0.025, 0.025, 0.040])

        # reset: new episode, no particle
        t = sim.reset(seed=5)
        assert not t.present and t.episode == 1 and t.sim_time_s == 0.0

        st = rig.status("simulator")
        assert st.state == "running"
        assert st.counters["frames_published"] >= 40 and st.counters["queries_refused"] >= 4
        assert st.counters["holograms_applied"] == 1
        assert st.details["real_time_factor"] > 0.5

        assert proc.stop(signal.SIGTERM) == 0, proc.log()
