"""``python -m services.fpga_emulator``: the FPGA boards of the simulated rig.

Connects to the CAN bus (python-can-remote for the simulated rig: ``bus.interface = "remote"``,
``bus.port``, ``bus.channel``), runs every board of the rig's tiling
(:class:`common.can.emulator.EmulatorCore`) behind a simulated wire that delivers each frame
when a real bus at the rig's bit rates would have, answers with ACKs on the same wire, and
publishes the applied array (``ArrayState`` on ``acoustrap/<rig>/fpga/array``) for the
simulator at the moment of every commit or output switch. Each ACK leaves stamped with the
moment the simulated wire delivered it (as a hardware adapter's RX stamp), so the gateway's
link can tell the emulation's own delivery delay from its own turnaround
(:mod:`common.can.bus`): the wire schedule follows from the senders' stamps and
arbitration, not from how busy the host is. Faults from the ``faults`` section
(dropped / corrupted frames, slow / dead boards) are injected on the simulated wire.

The trap id in ``ArrayState`` comes from the hologram messages the emulator also listens to:
CAN carries an 8-bit sequence number only, so the emulator matches the committed levels'
CRC-32 to the hologram that had them (0 when none matches, e.g. a hologram it never saw).
"""

from __future__ import annotations

import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, ClassVar

from common import messages as m
from common.can import protocol as p
from common.can.bus import STAMP_MAX_AGE_S, BusConfig, BusLink, open_bus
from common.can.emulator import ArrayEvent, EmulatorCore, Transmit, levels_checksum
from common.can.faults import FaultConfig, FaultInjector
from common.can.transfer import LinkError
from common.can.wiretime import BusTiming
from common.clocks import mono_of_wall_s, wall_minus_mono_ns, wall_of_mono_s
from common.keys import Topic
from common.rig import ConfigError
from common.runtime import Service
from services.fpga_emulator.timerslack import tighten_timer_slack


@dataclass(frozen=True)
class EmulatorConfig:
    """Options of the FPGA emulator."""

    bus: BusConfig = field(default_factory=BusConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    brs: bool = True  # FD ACKs use the bit-rate switch (only with rig.can.fd)
    idle_poll_s: float = 0.05  # longest wait for a frame when nothing is scheduled
    # The boards' own watchdog (their firmware's, docs/safety.md): a board that hears no
    # frame at all for board_timeout_s switches its outputs off (buffers kept); 0: never.
    # The gateway's keep-alive (watchdog.keepalive_s) is well inside it.
    board_timeout_s: float = 600.0

    RULES: ClassVar[dict[str, tuple[float, float]]] = {"idle_poll_s": (0.001, 1.0),
                                                        "board_timeout_s": (0.0, 86400.0)}


class FpgaEmulator(Service):
    """Emulated FPGA boards on the CAN bus."""

    NAME = "fpga_emulator"
    CONFIG = EmulatorConfig

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        # The CAN thread reacts to single frames: hand the GIL over within 0.5 ms rather
        # than CPython's default 5 ms, or a Zenoh callback can hold it up for a whole slice.
        sys.setswitchinterval(5e-4)
        try:  # refuse a bad tiling or fault list before anything starts
            FaultInjector(self.cfg.faults, p.Tiling.from_rig(self.rig).n_boards)
        except ValueError as exc:
            raise ConfigError(f"fpga_emulator: {exc}") from exc

    def setup(self) -> None:
        rig, c = self.rig, self.cfg
        self.tiling = p.Tiling.from_rig(rig)
        self.fmt = p.FrameFormat(fd=rig.can.fd, brs=c.brs)
        timing = BusTiming(rig.can.nominal_bitrate, rig.can.data_bitrate if rig.can.fd else None)
        self.core = EmulatorCore(self.tiling, timing, self.fmt, c.faults)
        self.array_pub = self.publisher("fpga", Topic.ARRAY)
        self._trap_ids: OrderedDict[int, int] = OrderedDict()
        self._trap_lock = threading.Lock()
        self.subscribe(self.keys.topic("hologram", Topic.PHASES), m.Hologram, self.on_hologram)
        self.link: BusLink | None = self._connect()  # before liveliness: "alive" = on the bus
        self.last_state: dict[str, Any] = {}
        self.arrivals: dict[int, int] = {}
        self.last_rx = time.monotonic()  # the last frame from the bus (the boards' watchdog)
        self.spawn_thread(self.serve, "can-emulator")

    def on_hologram(self, holo: m.Hologram) -> None:
        """Remember which trap id had which levels (for ArrayState.trap_id)."""
        with self._trap_lock:
            self._trap_ids[levels_checksum(holo.levels)] = holo.trap_id
            while len(self._trap_ids) > 256:
                self._trap_ids.popitem(last=False)

    def _connect(self) -> BusLink | None:
        rig = self.rig
        try:
            bus = open_bus(self.cfg.bus, rig.can.fd, rig.can.nominal_bitrate, rig.can.data_bitrate)
        except Exception as exc:
            self.state = "no bus"
            self.error(f"cannot open CAN bus {self.cfg.bus.interface}:{self.cfg.bus.channel}: "
                       f"{type(exc).__name__}: {exc}", counter="bus_open_errors")
            return None
        self.state = "running"
        return BusLink(bus, self.cfg.bus)

    def serve(self) -> None:
        """Receive frames, run the boards at wire time, send their ACKs, publish commits."""
        if not tighten_timer_slack():  # frames are released at wire time: wake up on time
            self.log.info("timer slack unchanged: frame release may be up to 50 µs later")
        while not self.stop_event.is_set():
            if self.link is None:
                self._board_watchdog(time.monotonic())  # no bus: the boards hear nothing
                self.link = self._connect()
                if self.link is None:
                    self.stop_event.wait(0.5)
                    continue
            nxt = self.core.next_time()
            now = time.monotonic()
            wait = self.cfg.idle_poll_s if nxt is None else min(self.cfg.idle_poll_s, nxt - now)
            try:
                got = self.link.recv_stamped(max(0.0, wait))
                now = time.monotonic()
                if got is not None:
                    frame, stamp = got
                    self.last_rx = now
                    self.count("frames_rx")
                    if frame.arbitration_id in (p.ID_BEGIN, p.ID_COMMIT):
                        self.arrivals[frame.arbitration_id] = time.time_ns()
                    self.core.receive(frame, self.arrival(stamp, now))
                for out in self.core.advance(now):
                    if isinstance(out, Transmit):  # stamped when the wire delivered it
                        self.link.send(out.frame, stamp_s=wall_of_mono_s(out.t_s))
                        self.count("acks_tx")
                    else:
                        self.publish_state(out)
                self._board_watchdog(now)
            except LinkError as exc:
                self.error(f"CAN bus failed: {exc}", counter="bus_errors")
                self.link.close_quietly()
                self.link = None
            except Exception as exc:  # keep emulating: count, log, go on
                self.log.exception("emulator loop failed")
                self.error(f"emulator loop failed: {type(exc).__name__}: {exc}",
                           counter="loop_errors")

    def _board_watchdog(self, now: float) -> None:
        """Every board that heard nothing for board_timeout_s switches its outputs off."""
        limit = self.cfg.board_timeout_s
        on = [b for b in self.core.live if b.enabled]
        if limit <= 0 or not on or now - self.last_rx < limit:
            return
        for b in on:
            b.enabled = False
        self.count("board_timeouts")
        self.error(f"boards {[b.index for b in on]}: no frame for {now - self.last_rx:.1f} s "
                   f"(board_timeout_s {limit:g}): outputs off", counter="board_watchdog")
        self.publish_state(self.core.state_event(now, "timeout", len(on)))

    @staticmethod
    def arrival(stamp_s: float, now_mono: float) -> float:
        """When a frame reached the bus, on the monotonic clock: the bus timestamp (the CAN
        server's, wall clock) when it is plausible, else the moment we read it. Using the
        bus's stamp keeps the emulator's own scheduling delays out of the wire timing."""
        at = mono_of_wall_s(stamp_s)
        age = time.monotonic() - at
        return at if 0.0 <= age < STAMP_MAX_AGE_S else now_mono

    def publish_state(self, ev: ArrayEvent) -> None:
        """ArrayState for the simulator; commit time converted to the wall clock."""
        commit_ns = round(ev.t_s * 1e9) + wall_minus_mono_ns()
        checksum = levels_checksum(ev.levels)
        with self._trap_lock:
            trap_id = self._trap_ids.get(checksum, 0)
        if not ev.consistent:
            self.error(f"boards disagree after {ev.kind} of seq {ev.seq}", counter="inconsistent")
        self.array_pub.put(m.ArrayState(trap_id=trap_id, levels=ev.levels, bits=ev.bits,
                                        enabled=ev.enabled, commit_ns=commit_ns,
                                        checksum=checksum))
        self.count("commits" if ev.kind == "commit" else "output_switches")
        self.last_state = {"kind": ev.kind, "seq": ev.seq, "trap_id": trap_id,
                           "enabled": ev.enabled, "commit_ns": commit_ns}

    def details(self) -> Any:
        c = self.core.counters
        inj = self.core.faults
        return {
            "tiling": [self.tiling.boards_x, self.tiling.boards_y],
            "fd": self.fmt.fd,
            "wire": {"frames": self.core.clock.frames, "busy_s": self.core.clock.busy_s},
            "boards": {"rx": c.rx, "malformed": c.malformed, "acks": c.acks, "commits": c.commits},
            "faults": {"dropped": inj.dropped, "corrupted": inj.corrupted,
                       "slow": sorted(inj.slow), "dead": sorted(inj.dead)},
            "last_state": self.last_state,
            "late_max_s": c.late_max_s,
            "wire_idle_in_transfer_s": {"last": c.wire_idle_last_s, "max": c.wire_idle_max_s},
            "arrival_ns": {"begin": self.arrivals.get(p.ID_BEGIN, 0),
                           "commit": self.arrivals.get(p.ID_COMMIT, 0)},
        }

    def teardown(self) -> None:
        for t in self._threads:
            t.join(timeout=2.0)
        if self.link is not None:
            self.link.close()


if __name__ == "__main__":
    sys.exit(FpgaEmulator.main())
