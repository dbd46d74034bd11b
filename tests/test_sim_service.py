"""The simulator service as a real process with a real router (tests/harness.py): both
cameras' frames on the common trigger, truth, the reset/drop/truth/hydrophone queryables, an
ArrayState from the FPGA side trapping the particle, refusals, clean exit."""

from __future__ import annotations

import queue
import signal
import time
from collections.abc import Callable

import numpy as np
import pytest

from common import messages as m
from common.acoustics.field import pressure
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.plan import planned_trap
from common.acoustics.quantise import dequantise, quantise
from common.acoustics.traps import drive_params, synthesize
from common.keys import Topic
from common.rig import load_rig
from services.simulator.client import SimulatorClient, SimulatorError
from services.simulator.service import SimulatorConfig
from tests.harness import RigProcesses, wait_for

pytestmark = pytest.mark.integration

FOCUS = np.array([0.025, 0.025, 0.040])


def drain(q, seconds: float, enough: Callable[[list], bool] | None = None) -> list:
    """Messages from ``q`` for ``seconds`` (or until ``enough(messages)``)."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end and not (enough and enough(out)):
        try:
            out.append(q.get(timeout=max(0.01, end - time.monotonic())))
        except queue.Empty:
            break
    return out


def pairs_of(frames: list) -> int:
    """How many trigger ids have both cameras' frames."""
    ids = {c: {f.trace.trigger_id for f in frames if f.camera == c} for c in ("H", "V")}
    return len(ids["H"] & ids["V"])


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

        # frames: both cameras, full size, one trigger id per pair, on the 15 FPS trigger
        # (a loaded machine may skip late triggers: those are counted, pace is the bench's job)
        got = drain(frames, 20.0, lambda fs: pairs_of(fs) >= 15)
        by_cam = {c: [f for f in got if f.camera == c] for c in ("H", "V")}
        for cam, fs in by_cam.items():
            assert len(fs) >= 15, (cam, len(fs))
            assert fs[0].image.shape == (rig_cfg.camera.height, rig_cfg.camera.width)
            assert fs[0].image.dtype == np.uint8
            ids = [f.trace.trigger_id for f in fs]
            assert ids == sorted(ids) and min(ids) >= 1
            cap = fs[-1].trace.stamp_of("capture")
            assert cap is not None and cap.t_ns == fs[-1].trace.capture_ns
        common = {f.trace.trigger_id for f in by_cam["H"]} & {
            f.trace.trigger_id for f in by_cam["V"]}
        assert len(common) >= 15
        pair = [f for f in got if f.trace.trigger_id == max(common)]
        assert pair[0].trace.capture_ns == pair[1].trace.capture_ns
        # consecutive triggers are 1/fps apart in capture time (a re-alignment of the clock
        # after a long stall, counted as resyncs, is the only exception)
        caps = {f.trace.trigger_id: f.trace.capture_ns for f in by_cam["H"]}
        steps = [(caps[i + 1] - caps[i]) * 1e-9 for i in caps if i + 1 in caps]
        on_grid = [abs(s - 1.0 / rig_cfg.camera.fps) < 1e-6 for s in steps]
        assert len(steps) >= 5 and np.mean(on_grid) >= 0.8

        # drop 5 mm above the focus; the array is off: it falls
        t = sim.drop(FOCUS + np.array([0.0, 0.0, 0.005]), [0.0, 0.0, 0.0])
        assert t.present and np.allclose(t.position_m, FOCUS + np.array([0.0, 0.0, 0.005]))
        wait_for(lambda: sim.truth().position_m[2] < FOCUS[2] + 0.004, 5.0, "particle falling")

        # the FPGA boards commit a focus at FOCUS driven as the controller plans it for PDMS
        # (partial-wave default: a 53 kPa focal pressure, common.acoustics.plan): the particle
        # is caught above it (1.6 mm for PDMS 700 µm at z = 40 mm, docs/acoustics.md §9.9)
        geom = ArrayGeometry.from_rig(rig_cfg)
        kind, prm = planned_trap("negative", rig_cfg.array.force_model)
        levels = quantise(synthesize(kind, geom, FOCUS, drive_params(
            kind, geom, FOCUS, prm, geom.source_pa_m)), 8).reshape(geom.ny, geom.nx)
        rest_z = FOCUS[2] + (1.6e-3 if prm else 0.0)
        rig.wait_subscribers(k.topic("fpga", Topic.ARRAY))
        rig.put(k.topic("fpga", Topic.ARRAY), m.ArrayState(
            trap_id=7, levels=levels, bits=8, enabled=True, commit_ns=time.time_ns()))
        wait_for(lambda: sim.truth().array_trap_id == 7, 10.0, "hologram applied")

        def held() -> m.SimTruth | None:
            t = sim.truth()
            ok = (t.sim_time_s > 1.0 and np.hypot(*(t.position_m - FOCUS)[:2]) < 50e-6
                  and abs(t.position_m[2] - rest_z) < 1.0e-3
                  and np.linalg.norm(t.velocity_m_s) < 1e-3)
            return t if ok else None

        sim.reset()  # episode clock from 0, the hologram stays applied
        sim.drop(FOCUS + np.array([0.0002, 0.0, 0.003]), [0.0, 0.0, -0.003])
        t = wait_for(held, 20.0, "particle held near the focus")
        assert t.array_enabled and t.present and t.array_trap_id == 7

        # truth is also published, at the trigger rate, with the trigger id
        ts = drain(truths, 10.0, lambda ts: len(ts) >= 10)
        assert len(ts) >= 10 and ts[-1].trigger_id > ts[0].trigger_id
        assert ts[-1].real_time_factor > 0.0  # pace itself is measured by bench_simulator

        # refusals name the parameter; the service keeps running
        with pytest.raises(SimulatorError, match="give all or none"):
            sim._get("drop", {"x": "0.02"}, m.SimTruth)
        with pytest.raises(SimulatorError, match="parameter 'colour'"):
            sim._get("drop", {"colour": "red"}, m.SimTruth)
        with pytest.raises(SimulatorError, match="'position_m'"):
            sim.drop([0.025, 0.025, 0.5])
        with pytest.raises(SimulatorError, match="'seed'"):
            sim._get("reset", {"seed": "many"}, m.SimTruth)

        # hydrophone: installs, moves and reads the focus (the stage is slightly misaligned,
        # so near the focus, not at its peak); far to the side it reads much less; removable
        focal = abs(pressure(geom, dequantise(levels.ravel(), 8), FOCUS[None],
                             geom.source_pa_m)[0])
        r = sim.hydrophone(FOCUS)
        assert r.installed and np.allclose(r.stage_m, FOCUS)
        assert 0.2 * focal < r.pressure_pa < 1.1 * focal
        assert sim.hydrophone(FOCUS + np.array([0.004, 0.0, 0.0])).pressure_pa < 0.5 * r.pressure_pa
        assert not sim.hydrophone(remove=True).installed
        with pytest.raises(SimulatorError, match="'stage_m'"):
            sim.hydrophone([0.025, 0.025, 0.3])

        # reset: new episode, no particle
        t = sim.reset(seed=5)
        assert not t.present and t.episode == 2 and t.sim_time_s == 0.0

        st = rig.status("simulator")
        assert st.state == "running"
        assert st.counters["frames_published"] >= 30 and st.counters["queries_refused"] >= 4
        assert st.counters["holograms_applied"] == 1
        # simulated over wall time over the last ≥ 2 s: above 1 only while the physics catches
        # up a lag, which is at most resync_s (then the clock is re-aligned), so on a loaded
        # machine at most 1 + resync_s / 2 s; the pace itself is bench_simulator's to measure
        bound = 1.0 + SimulatorConfig().resync_s / 2.0
        assert 0.0 < st.details["real_time_factor"] <= bound + 1e-3

        assert proc.stop(signal.SIGTERM) == 0, proc.log()
