"""Multi-process: router + controller as real processes, with the test as the locator
stand-in (ParticleStates, Predictions) and stand-in processes holding the liveliness tokens
of hologram and gateway, one of which is killed mid-trial."""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest

from common import messages as m
from common.keys import Topic
from common.rig import load_config, load_rig
from services.controller.config import ControllerConfig
from tests.harness import RigProcesses, get_queue, wait_for

pytestmark = pytest.mark.integration

FRAME_NS = 66_666_667

# A process that only holds a liveliness token (a service stand-in that can be killed).
TOKEN_HOLDER = """
import sys, threading
from common.keys import Keys
from common.zsession import open_session
session = open_session(connect=[sys.argv[1]], listen=["tcp/127.0.0.1:0"])
token = session.liveliness().declare_token(Keys(sys.argv[2]).alive(sys.argv[3]))
threading.Event().wait()
"""


def wait_state(q, state: str, timeout: float = 10.0) -> m.ControllerState:
    """The next ControllerState whose state is ``state`` (others skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        st = get_queue(q, max(0.01, deadline - time.monotonic()), f"controller state {state}")
        if st.state == state:
            return st


def wait_trap(q, kind: str | None = None, timeout: float = 10.0) -> m.TrapCommand:
    deadline = time.monotonic() + timeout
    while True:
        cmd = get_queue(q, max(0.01, deadline - time.monotonic()), "trap command")
        if kind is None or cmd.kind == kind:
            return cmd


def feed(rig: RigProcesses, tid: int, pos: np.ndarray, vel: np.ndarray) -> None:
    """One trigger's ParticleState and Prediction, as the locator publishes them."""
    k = rig.keys
    cap = time.time_ns() - 60_000_000
    tr = m.Trace(trigger_id=tid, capture_ns=cap).stamped("capture", t_ns=cap).stamped("locator")
    rig.put(k.topic("locator", Topic.STATE), m.ParticleState(
        position_m=pos, velocity_m_s=vel, covariance=np.eye(6) * 1e-10, cameras="HV",
        t_ns=cap, trace=tr))
    rig.put(k.topic("locator", Topic.PREDICTION), m.Prediction(
        position_m=pos + vel * 0.15, velocity_m_s=vel, covariance=np.eye(3) * 1e-10,
        at_ns=cap + 150_000_000, horizon_s=0.15, trace=tr))


def holder(rig: RigProcesses, service: str):
    proc = rig.spawn(f"token-{service}", [sys.executable, "-c", TOKEN_HOLDER, rig.endpoint,
                                          rig.rig_name, service])
    rig.wait_alive(service, proc=proc)
    return proc


def test_controller_arms_acquires_places_and_survives_a_dead_dependency() -> None:
    with RigProcesses() as rig:
        k = rig.keys
        states = rig.subscribe(k.topic("controller", Topic.STATE), m.ControllerState)
        traps = rig.subscribe(k.topic("controller", Topic.TRAP), m.TrapCommand)
        beats = rig.subscribe(k.topic("controller", Topic.HEARTBEAT), m.Heartbeat)
        locator_token = rig.session.liveliness().declare_token(k.alive("locator"))
        hologram = holder(rig, "hologram")
        gateway = holder(rig, "gateway")
        ctl = rig.start("controller", "--config", "deploy/config/controller.toml",
                  "--set", "strategy=paper", "--set", "lost_after_s=30",
                  "--set", "placing_timeout_s=60", "--set", "heartbeat_hz=20")
        wait_for(lambda: all(rig.status("controller").details["dependencies"].values()),
                 what="controller sees its three dependencies")
        first = get_queue(beats, what="heartbeat")
        second = get_queue(beats, what="second heartbeat")
        assert second.seq > first.seq and first.service == "controller"

        cmd_key = k.topic("controller", Topic.COMMAND)
        rig.wait_subscribers(cmd_key)
        rig.wait_subscribers(k.topic("locator", Topic.STATE))
        rig.wait_subscribers(k.topic("locator", Topic.PREDICTION))
        rig.put(cmd_key, m.ControllerCommand(action="arm", material="positive"))
        st = wait_state(states, "armed")
        assert st.material == "positive" and st.strategy == "paper"

        # A nonsense command: refused, with the reason on controller/state and in status.
        rig.put(cmd_key, m.ControllerCommand(action="arm", material="negative"))
        refused = wait_for(lambda: rig.status("controller").last_error, what="refusal")
        assert "already armed" in refused

        vel = np.array([0.0, 0.0, -0.004])
        pos = np.array([0.025, 0.025, 0.045])
        feed(rig, 11, pos, vel)
        wait_state(states, "acquiring")
        feed(rig, 12, pos + vel / 15, vel)
        feed(rig, 13, pos + 2 * vel / 15, vel)
        st = wait_state(states, "placing")
        assert st.attempts == 1
        cmd = wait_trap(traps)
        model = load_rig().array.force_model
        assert cmd.kind == ControllerConfig().trap_kind("positive", model)
        assert load_rig().in_workspace(cmd.position_m.tolist())
        # the particle should rest on the predicted point; the shipped config learns where it
        # rests, starting from the planned trap's rest-height prior above the trap's centre
        shipped = load_config(ControllerConfig, "deploy/config/controller.toml")
        prior = np.array([0.0, 0.0, shipped.rest_prior_m("positive", model)])
        np.testing.assert_allclose(cmd.position_m, pos + 2 * vel / 15 + vel * 0.15 - prior,
                                   atol=1e-12)
        assert cmd.trace.trigger_id == 13
        assert [s.stage for s in cmd.trace.stamps] == ["capture", "locator", "controller"]

        # A prediction far outside the workspace: the trap is clamped into it.
        feed(rig, 14, np.array([0.0, 0.025, 0.045]), vel)
        cmd = wait_trap(traps)
        assert cmd.position_m[0] == pytest.approx(0.008)  # workspace.min_m[0] of paper.toml
        assert rig.status("controller").details["clamped_targets"] >= 1

        # The gateway process dies: fault; with the off path broken, the heartbeat stops.
        gateway.stop(signal.SIGKILL)
        st = wait_state(states, "fault")
        assert "gateway gone" in st.reason
        status = rig.status("controller")
        assert status.state == "fault" and status.details["heartbeat"] is False
        seen = wait_for(lambda: rig.status("controller").counters.get("heartbeats_withheld"),
                        what="heartbeats withheld")
        assert seen >= 1

        # It comes back: the array is switched off and the controller is armed again.
        gateway = holder(rig, "gateway")
        st = wait_state(states, "armed")
        assert "recovered" in st.reason
        assert wait_trap(traps, "off").kind == "off"

        # The locator disappears mid-trial: fault, and the array is commanded off at once.
        for tid in (20, 21, 22):
            feed(rig, tid, pos, vel)
        wait_state(states, "placing")
        locator_token.undeclare()
        st = wait_state(states, "fault")
        assert "locator gone" in st.reason
        assert wait_trap(traps, "off").kind == "off"
        locator_token = rig.session.liveliness().declare_token(k.alive("locator"))
        wait_state(states, "armed")

        rig.put(cmd_key, m.ControllerCommand(action="disarm"))
        wait_state(states, "idle")
        assert ctl.stop() == 0, ctl.log()
        hologram.stop()
