"""Hologram service: command → hologram (in-process) and the real process behind a router."""

from __future__ import annotations

import math
import queue
import signal

import numpy as np
import pytest

from common import messages as m
from common.acoustics import ArrayGeometry, dequantise, pressure, synthesize
from common.keys import Topic
from common.rig import load_rig
from services.hologram.core import CommandRefusedError, HologramBuilder
from tests.harness import RigProcesses, get_queue, wait_for

RIG = load_rig()
CENTRE = np.array([0.023, 0.025, 0.0375])


def command(trap_id: int, kind: str, pos: np.ndarray = CENTRE, **params: float) -> m.TrapCommand:
    return m.TrapCommand(
        trap_id=trap_id,
        kind=kind,
        position_m=np.asarray(pos, dtype=float),
        params=params,
        trace=m.Trace(trigger_id=trap_id, capture_ns=1_000).stamped("controller"),
    )


KINDS = ["focus", "octahedron", "octahedron-paper", "vortex", "twin", "ib"]


@pytest.mark.parametrize("kind", KINDS)
def test_builder_quantises_the_synthesised_phases(kind: str) -> None:
    builder = HologramBuilder(RIG)
    holo = builder.build(command(7, kind))
    assert holo.enabled and holo.bits == RIG.array.phase_bits and holo.trap_id == 7
    assert holo.levels.shape == (RIG.array.ny, RIG.array.nx) and holo.levels.dtype == np.uint16
    assert [s.stage for s in holo.trace.stamps] == ["controller", "hologram"]
    if kind != "ib":  # ib is iterative with a time budget: not bit-exact run to run
        expected = synthesize(kind, ArrayGeometry.from_rig(RIG), CENTRE)
        err = np.angle(np.exp(1j * (dequantise(holo.levels.ravel(), holo.bits) - expected)))
        assert np.max(np.abs(err)) <= math.pi / 2**holo.bits + 1e-9


def test_a_command_may_ask_for_a_coarser_depth() -> None:
    """``phase_bits``: the hologram at that depth (the levels fit it, ``bits`` says it), the
    drive level kept (the levelled quantiser); deeper than the service's, or not a whole
    number, is refused with the field and the value."""
    builder = HologramBuilder(RIG)
    holo = builder.build(command(11, "focus", level=0.3, phase_bits=5))
    assert holo.bits == 5 and int(holo.levels.max()) < 32
    geom = ArrayGeometry.from_rig(RIG)
    p5 = abs(pressure(geom, dequantise(holo.levels.ravel(), 5), CENTRE[None, :],
                      RIG.array.source_pa_m)[0])
    full = abs(pressure(geom, synthesize("focus", geom, CENTRE), CENTRE[None, :],
                        RIG.array.source_pa_m)[0])
    assert p5 / full == pytest.approx(0.3, rel=0.03)
    assert builder.build(command(12, "focus")).bits == RIG.array.phase_bits  # back to its own
    for bad in (9, 0, 4.5):
        with pytest.raises(CommandRefusedError, match=rf"'phase_bits' = {bad!r}: must be a whole"):
            builder.build(command(13, "focus", phase_bits=bad))


def test_builder_off_and_refusals() -> None:
    builder = HologramBuilder(RIG, bits=6)
    off = builder.build(command(3, "off", np.array([0.0, 0.0, 0.0])))
    assert not off.enabled and off.bits == 6 and not off.levels.any()
    with pytest.raises(CommandRefusedError, match=r"field 'position_m' = \[0.023, 0.025, 0.06\]"):
        builder.build(command(4, "focus", np.array([0.023, 0.025, 0.060])))
    with pytest.raises(CommandRefusedError, match="unknown parameter 'bogus'"):
        builder.build(command(5, "focus", bogus=1.0))
    with pytest.raises(CommandRefusedError, match=r"'axis' = 2\.0"):
        builder.build(command(6, "twin", axis=2.0))
    with pytest.raises(CommandRefusedError, match=r"'charge' = 1\.5"):
        builder.build(command(7, "vortex", charge=1.5))
    with pytest.raises(CommandRefusedError, match=r"'diameter_m' = 0\.5"):
        builder.build(command(8, "octahedron", diameter_m=0.5))
    twin_y = builder.build(command(9, "twin", axis=1.0))
    assert twin_y.enabled


@pytest.mark.integration
def test_service_publishes_refuses_and_keeps_running() -> None:
    with RigProcesses() as rig:
        k = rig.keys
        holos = rig.subscribe(k.topic("hologram", Topic.PHASES), m.Hologram)
        # one rest table at start-up instead of four (this test sends no rest_material): the
        # tables are most of the start-up, >20 s on a loaded 2-core machine for all four
        proc = rig.start("hologram", "--set", 'rest_kinds=["focus","focus"]',
                         "--set", 'rest_materials=["PDMS","PDMS"]', timeout=60.0)
        cmd_key = k.topic("controller", Topic.TRAP)
        rig.wait_subscribers(cmd_key)

        rig.put(cmd_key, command(1, "focus"))
        h = get_queue(holos, 10.0, "hologram for trap 1")
        assert h.trap_id == 1 and h.enabled and h.levels.shape == (50, 50)
        assert h.trace.stamp_of("hologram") is not None

        # Outside the workspace and bad parameters: refused, counted, nothing published.
        # (one at a time: latest wins, a second command sent at once may replace the first)
        rig.put(cmd_key, command(2, "octahedron", np.array([0.001, 0.025, 0.040])))
        wait_for(lambda: rig.status("hologram").counters.get("refused", 0) >= 1, what="refusal")
        rig.put(cmd_key, command(3, "vortex", charge=0.5))
        st = wait_for(
            lambda: (s := rig.status("hologram")).counters.get("refused", 0) >= 2 and s,
            what="2 refused commands in status",
        )
        assert "charge" in st.last_error
        with pytest.raises(queue.Empty):
            holos.get(timeout=0.5)
        assert "position_m" in proc.log() and "outside the workspace" in proc.log()

        # Still running: the next good command is served; off disables the array.
        rig.put(cmd_key, command(4, "octahedron"))
        assert get_queue(holos, 10.0, "hologram for trap 4").trap_id == 4
        rig.put(cmd_key, command(5, "off", np.zeros(3)))
        h = get_queue(holos, 10.0, "off hologram")
        assert h.trap_id == 5 and not h.enabled
        st = rig.status("hologram")
        assert st.state == "running" and st.details["last"]["trap_id"] == 5
        # the rig's own calibration (format 1) measured no amplitude: the rig file's is used
        assert st.details["source_pa_m"] == RIG.array.source_pa_m
        assert "not measured" in st.details["amplitude_from"]
        assert proc.stop(signal.SIGTERM) == 0


@pytest.mark.parametrize("scale", [0.7, 1.3])
def test_rest_tables_use_the_measured_array_amplitude(tmp_path, scale: float) -> None:
    """The true array of deploy/scenarios/imperfect_*.toml (σ_φ 15°, σ_A 10 %, 2 % dead) at
    0.7 and 1.3 × the rig file's amplitude. The PS rest offset in the octahedron scales as
    1/A² (Gor'kov: the trap's force ∝ A², the weight is fixed), so a rest table computed with
    the rig file's amplitude leaves PS 520 resting off the target (0.16 mm low at 0.7), and
    one computed with the amplitude the calibration measures (A · s · |mean g e^{iδ}|:
    tests/test_calibration.py) puts it on the target in the twin's true field."""
    from dataclasses import replace

    from common.acoustics.rest import RestCompensator
    from common.calibration import ArrayAmplitude, load_calibration, source_amplitude_pa_m
    from services.simulator.scenario import scenario_from_dict
    from services.simulator.twin import Twin

    # Gor'kov-specific (the octahedron's rest tables under that model; the rig's default is the
    # partial-wave force since issue 16)
    rig = replace(RIG, array=replace(RIG.array, force_model="gorkov"))
    sc = scenario_from_dict({"array": {"amplitude_scale": scale, "phase_error_deg": 15.0,
                                       "amplitude_error": 0.1, "dead_fraction": 0.02,
                                       "error_seed": 17},
                             "particle": {"material": "PS", "diameter_m": 520e-6}}, rig)
    a0 = rig.array.source_pa_m
    truth = a0 * scale * Twin(rig, sc).field.errors.coherent_gain()
    cal_path = tmp_path / "cal.json"
    replace(load_calibration(rig.calibration_file), array=ArrayAmplitude(
        truth, 0.002 * truth, a0, 0.01, 30)).save(cal_path)
    measured, where = source_amplitude_pa_m(replace(rig, calibration_file=str(cal_path)))
    assert measured == pytest.approx(truth) and "measured" in where
    assert source_amplitude_pa_m(rig)[1].endswith("(not measured)")
    errors = {}
    for name, amp in (("rig file", None), ("measured", measured)):
        builder = HologramBuilder(rig, source_pa_m=amp)
        # 3 depths (the workspace's ends and centre) instead of 7: the same table at CENTRE
        builder.rest = RestCompensator(rig, builder.geom, samples=3)
        holo = builder.build(m.TrapCommand(trap_id=1, kind="octahedron", position_m=CENTRE,
                                           params={"rest_material": "PS"}))
        tw = Twin(rig, sc)
        tw.apply_levels(holo.levels, holo.bits, True, 1)
        tw.drop(CENTRE, np.zeros(3))
        tw.step(3000)
        assert tw.truth().present
        errors[name] = float(np.linalg.norm(tw.truth().position_m - CENTRE))
    assert errors["measured"] < 30e-6, errors
    assert errors["rig file"] > 2 * errors["measured"], errors


@pytest.mark.integration
def test_a_service_whose_set_up_fails_exits_with_the_error(tmp_path) -> None:
    """A bad calibration file is found in ``setup()``, after the session is open: the process
    prints the field and the value and exits (code 2) instead of hanging with its session
    open and its liveliness never declared (it kept a trial run waiting for minutes)."""
    missing = tmp_path / "no-such-calibration.json"
    with RigProcesses() as rig:
        proc = rig.start("hologram", "--rig-set", f"calibration_file={missing}", wait=False)
        code = proc.popen.wait(timeout=30.0)
        assert code == 2
        assert "calibration_file" in proc.log() and str(missing) in proc.log()
