"""``python -m services.controller``: the trapping controller service (paper, Fig. 9).

Wires :class:`~services.controller.machine.TrappingMachine` to Zenoh on the shared runtime:

- in: ``locator/state`` (ParticleState), ``locator/prediction`` (Prediction),
  ``timing/estimate`` (TimingEstimate), ``gateway/applied`` (Applied), ``gateway/sending``
  (Sending: a carry's next step once the last is on the wire), ``controller/command``
  (ControllerCommand, the operator), and the liveliness tokens of the configured dependencies
  (locator, hologram, gateway);
- out: ``controller/trap`` (TrapCommand, its trace stamped "controller" for the timing
  service's t_trans), ``controller/state`` (ControllerState on every transition, on every
  refused command and every ``state_period_s``), ``controller/heartbeat`` (Heartbeat at
  ``heartbeat_hz`` for the gateway's watchdog).

An operator command can also come as a query on ``controller/command`` (payload: the
ControllerCommand; ``tools.ctl`` does this): the reply is the ControllerState after it, or an
error reply whose text is the controller's reason for refusing it.

Status details carry the state, the reason for the last transition, the trap, the
dependencies, what is degraded (since when) and the last refusal (also the status's
last_error).

Restart: before anything else the controller asks the gateway's status what the boards hold
(``details.committed``) and what the controller last said (``details.controller``) and takes
over a held trap as it is (``TrappingMachine.resume``; docs/safety.md).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import replace
from typing import Any

from common import messages as m
from common.calibration import CalibrationError, source_amplitude_pa_m
from common.keys import Keys, Topic
from common.rig import ConfigError
from common.runtime import Service
from common.zsession import get_replies
from services.controller.carry import stiffness_scale
from services.controller.config import ControllerConfig
from services.controller.machine import Output, TrappingMachine


class ControllerService(Service):
    """The trapping controller."""

    NAME = "controller"
    CONFIG = ControllerConfig
    TICK_S = 0.02  # time-outs, heartbeat and periodic state run on this tick

    def _at_measured_amplitude(self, cfg: ControllerConfig) -> ControllerConfig:
        """The carrying speed's design stiffnesses are for the rig file's source_pa_m; with
        the array amplitude the hydrophone calibration measured they scale as A² (carry.py)."""
        try:
            amp, where = source_amplitude_pa_m(self.rig)
        except CalibrationError as exc:
            raise ConfigError(f"rig field 'calibration_file': {exc}") from exc
        self.log.info("array amplitude %.2f Pa·m: %s", amp, where)
        scale = stiffness_scale(amp, self.rig.array.source_pa_m)
        return replace(cfg, move_stiffness_octahedron_n_m=cfg.move_stiffness_octahedron_n_m * scale,
                       move_stiffness_focus_n_m=cfg.move_stiffness_focus_n_m * scale)

    def setup(self) -> None:
        # Trap ids start from the wall clock (µs) so that a restarted controller never reuses
        # an id the gateway or the locator still remember.
        self.cfg = self._at_measured_amplitude(self.cfg)
        self.machine = TrappingMachine(self.rig, self.cfg, first_trap_id=time.time_ns() // 1000)
        self.lock = threading.Lock()
        self.seq = 0
        self.next_beat = 0.0
        self.next_state = 0.0
        k = self.keys
        self.pub_trap = self.publisher("controller", Topic.TRAP)
        self.pub_state = self.publisher("controller", Topic.STATE)
        self.pub_beat = self.publisher("controller", Topic.HEARTBEAT)
        self.subscribe(k.topic("locator", Topic.STATE), m.ParticleState,
                       lambda msg: self._feed(self.machine.particle, msg))
        self.subscribe(k.topic("locator", Topic.PREDICTION), m.Prediction,
                       lambda msg: self._feed(self.machine.prediction, msg))
        self.subscribe(k.topic("gateway", Topic.APPLIED), m.Applied,
                       lambda msg: self._feed(self.machine.applied_event, msg))
        self.subscribe(k.topic("gateway", Topic.SENDING), m.Sending,
                       lambda msg: self._feed(self.machine.sending_event, msg))
        self.subscribe(k.topic("timing", Topic.ESTIMATE), m.TimingEstimate, self._on_timing)
        self.subscribe(k.topic("controller", Topic.COMMAND), m.ControllerCommand,
                       lambda msg: self._feed(self.machine.command, msg))
        self.command_key = k.topic("controller", Topic.COMMAND)
        self.queryable(self.command_key, self._on_command_query)
        if self.cfg.resume_on_start and self.cfg.resume_query_timeout_s > 0:
            self._resume()
        for name in self.cfg.dependency_list():
            self.watch_liveliness(k.alive(name), self._on_alive)
        self.state = self.machine.state

    def _resume(self) -> None:
        """Ask the gateway what the array holds and take it over (module docstring)."""
        key = self.keys.status("gateway")
        details: dict[str, Any] | None = None
        for reply in get_replies(self.session, key, self.cfg.resume_query_timeout_s):
            if reply.ok is None:
                continue
            try:
                st = m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.Status)
            except m.MessageError as exc:
                self.error(f"gateway status refused: {exc}", counter="refused")
                continue
            details = st.details if isinstance(st.details, dict) else None
            break
        if details is None:
            self.log.info("resume: no gateway status within %.1f s: starting idle",
                          self.cfg.resume_query_timeout_s)
            return
        try:
            with self.lock:
                self._send(self.machine.resume(details.get("committed"),
                                               details.get("controller"), time.time_ns()))
        except (KeyError, TypeError, ValueError) as exc:
            self.error(f"resume: gateway status not usable: {type(exc).__name__}: {exc}",
                       counter="resume_errors")
        self.log.info("resume: %s (%s)", self.machine.state, self.machine.reason)

    # -- inputs ---------------------------------------------------------------------------
    def _on_timing(self, est: m.TimingEstimate) -> None:
        with self.lock:
            self.machine.timing(est)

    def _on_command_query(self, query: Any) -> None:
        """A command sent as a query: reply with the resulting state, or the refusal."""
        self.count("in")
        payload = query.payload
        try:
            cmd = m.decode(payload.to_bytes() if payload is not None else b"", query.encoding,
                           m.ControllerCommand)
        except m.MessageError as exc:
            self.error(f"refused command query: {exc}", counter="refused")
            query.reply_err(f"command refused: {exc}".encode())
            return
        with self.lock:
            out = self.machine.command(cmd, time.time_ns())
            self._send(out)
            state = self.machine.snapshot(time.time_ns())
        if out.refused:
            query.reply_err(out.refused.encode())
        else:
            self.reply(query, state, key=self.command_key)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            _, service, _ = Keys.parse_alive(key)
        except ValueError as exc:
            self.error(f"liveliness: {exc}")
            return
        self.log.info("dependency %s %s", service, "alive" if alive else "gone")
        self._feed(lambda s, now: self.machine.dependency(s, alive, now), service)

    def _feed(self, method: Any, msg: Any) -> None:
        """Run one machine input under the lock and send what it produced."""
        with self.lock:
            out = method(msg, time.time_ns())
            self._send(out)

    def _send(self, out: Output) -> None:
        self.state = self.machine.state  # first: a status query after a published state agrees
        for cmd in out.traps:
            self.pub_trap.put(cmd)
            self.count(f"traps.{cmd.kind}")
        for st in out.states:
            self.pub_state.put(st)
            if st.state != st.previous:
                self.log.info("%s → %s: %s", st.previous, st.state, st.reason)
        for note in out.notes:
            self.log.info("%s", note)
        if out.refused:
            self.error(out.refused, counter="refused_commands")
        self.state = self.machine.state

    # -- periodic work --------------------------------------------------------------------
    def tick(self) -> None:
        now = time.monotonic()
        with self.lock:
            self._send(self.machine.tick(time.time_ns()))
            beat = self.machine.heartbeat_enabled
            if now >= self.next_state:
                self.next_state = now + self.cfg.state_period_s
                self.pub_state.put(self.machine.snapshot(time.time_ns()))
        if now >= self.next_beat:
            self.next_beat = now + 1.0 / self.cfg.heartbeat_hz
            if beat:
                self.seq += 1
                self.pub_beat.put(m.Heartbeat(service=self.NAME, seq=self.seq,
                                              t_ns=time.time_ns()))
            else:
                self.count("heartbeats_withheld")

    def teardown(self) -> None:
        # Leave the array off when the controller stops (best effort: the session still works).
        with self.lock:
            if self.machine.state != "idle":
                self._send(self.machine.command(m.ControllerCommand(action="disarm"),
                                                time.time_ns()))

    def details(self) -> Any:
        machine = getattr(self, "machine", None)
        if machine is None:
            return None
        with self.lock:
            return machine.details()


def main(argv: list[str] | None = None) -> int:
    """Entry point (``python -m services.controller``)."""
    return ControllerService.main(argv)


if __name__ == "__main__":
    sys.exit(main())
