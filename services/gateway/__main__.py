"""``python -m services.gateway``: holograms → CAN → every FPGA board committed.

Subscribes to ``acoustrap/<rig>/hologram/phases`` (``Hologram``), sends each through the
configured python-can bus with :class:`common.can.transfer.Sender` (BEGIN, chunks, CHECK,
per-board ACK with CRC-32, COMMIT, per-board confirmation; docs/can-protocol.md) and publishes
``Applied`` on ``acoustrap/<rig>/gateway/applied`` with the stamps of the start of
transmission, every board's ACKs and the commit (trace stages ``gateway``, ``can_tx`` and
``commit``; the timing service takes t_trans from ``commit``), and ``Sending`` on
``acoustrap/<rig>/gateway/sending`` as soon as a hologram's BEGIN and first chunks are on the
bus: the slot below is then free, so a hologram sent after that report is the next on the wire
(a carry commands its next step on it and overlaps its turn-around with this transfer).

Latest wins: a hologram that arrives while another is being sent waits in a one-place slot; a
newer one replaces it (counted ``dropped_stale``). The one being sent is finished and committed
unless ``sender.abort_superseded`` is set (see :mod:`common.can.transfer`).

When the sender is idle, the thread that received the hologram sends BEGIN and the first burst
itself (``start_on_receive``) and leaves the rest to the CAN thread: handing a hologram to a
sleeping thread costs 0.1 … 0.25 ms on a 2-core machine (its wake-up, then the GIL), and the
wire would wait for it; with the burst on the wire, the CAN thread wakes while it is busy.

Refused (counted ``refused``, never fatal): messages that do not decode, and holograms whose
shape is not the rig's (ny, nx), whose depth is outside 4..8 bits or whose levels exceed it.
Bus errors, ENOBUFS and boards that do not answer give a failed ``Applied`` and ``last_error``
in the status after bounded retries; the gateway keeps serving.

Watchdog (docs/safety.md): when neither a hologram nor a controller heartbeat arrives for
``watchdog.timeout_s``, a trap that holds a particle is kept: the last ControllerState the
gateway heard (``controller/state``) said confirming/holding/moving and the committed hologram
is on, so the boards go on driving it for at most ``watchdog.hold_max_s`` after the silence
began (the reason in the status's ``watchdog`` details, ``last_error`` and the log), then the
array is switched off. Nothing held: ``action = "off"`` switches every board's outputs off
(``"hold"`` keeps the last hologram). The operator's ``off`` and ``disarm`` switch the array
off at once: the controller's transition to idle (heard on ``controller/state``) is enough,
whether or not its off hologram can get here.

What the boards hold (``details.committed``: trap id, kind, position, on/off, since) and the
last ControllerState heard (``details.controller``) are in the status: a restarted controller
takes over from them. A restarted gateway learns the committed trap from the controller's
status (``details.applied``) once the controller says it holds one.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from common import messages as m
from common.can import protocol as p
from common.can.bus import BusConfig, BusLink, open_bus
from common.can.transfer import Sender, SenderConfig, TransferResult, finish
from common.can.wiretime import BusTiming
from common.clocks import mono_ns_of_wall_ns, wall_minus_mono_ns
from common.keys import Topic
from common.rig import ConfigError
from common.runtime import Service
from common.zsession import get_replies


@dataclass(frozen=True)
class WatchdogConfig:
    """What to do when the controller falls silent."""

    enabled: bool = True
    timeout_s: float = 2.0
    action: str = "hold"  # "hold" the last hologram, or switch the array "off"
    # A trap that holds a particle is kept this long after the controller fell silent, then
    # switched off (s; docs/safety.md: the transducers' heating limits continuous drive).
    hold_max_s: float = 600.0
    sync_query_timeout_s: float = 2.0  # asking the controller what is committed (restart)
    # While the boards drive a hologram and nothing was sent for keepalive_s, one CHECK
    # (changes nothing) keeps the boards' own watchdog (the emulator's board_timeout_s) from
    # switching them off; a gateway that is gone sends none, and the boards switch off.
    keepalive_s: float = 30.0

    RULES: ClassVar[dict[str, Any]] = {"timeout_s": (0.01, 3600.0), "action": ("hold", "off"),
                                       "hold_max_s": (0.0, 86400.0),
                                       "sync_query_timeout_s": (0.0, 60.0),
                                       "keepalive_s": (0.0, 3600.0)}


@dataclass(frozen=True)
class GatewayConfig:
    """Options of the gateway."""

    bus: BusConfig = field(default_factory=BusConfig)
    sender: SenderConfig = field(default_factory=SenderConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    brs: bool = True  # CAN FD frames switch to the data bit rate (only with rig.can.fd)
    start_on_receive: bool = True  # the receiving thread sends the first burst (idle sender)


_OFF = object()  # work item: the watchdog asks to switch the outputs off
HELD_STATES = ("confirming", "holding", "moving")  # the controller holds a particle
Started = Generator[None, None, TransferResult] | TransferResult  # a transfer begun, or over


def _arrival_mono_ns(item: Any) -> float:
    """When a work item arrived, on the monotonic clock (a switch-off: always due)."""
    if isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], int):
        return mono_ns_of_wall_ns(item[1])
    return float("-inf")


class _Work:
    """What the CAN thread does next, and whether the sender is in use.

    ``started``: a transfer a receiving thread began (always finished, never replaced);
    ``pending``: the newest hologram (or switch-off) waiting, replaced by a newer one;
    ``earlier``: the ones it replaced, kept (at most ``keep``) until the CAN thread takes
    one. On the emulated bus the gateway learns that the bus is free later than the bus was
    (the link's clock trails the wall clock, :mod:`common.can.bus`): the hologram to send
    then is the newest that had arrived by the link's clock, not one that arrived since, as
    on a real bus; the older ones are dropped (``on_drop``), the newer ones wait.
    ``busy``: a thread drives the sender (the CAN thread, or a receiving thread sending a
    first burst); whoever sets it drives the sender until it clears it or hands over."""

    def __init__(self, on_drop: Callable[[], None], keep: int = 8) -> None:
        self.cond = threading.Condition()
        self.started: tuple[Started, m.Hologram, int] | None = None
        self.pending: Any = None
        self.earlier: list[Any] = []
        self.busy = False
        self._on_drop = on_drop
        self._keep = keep

    def put(self, item: Any) -> None:
        with self.cond:
            if self.pending is not None:
                self.earlier.append(self.pending)
                if len(self.earlier) > self._keep:
                    del self.earlier[0]
                    self._on_drop()
            self.pending = item
            self.cond.notify()

    def claim_idle(self) -> bool:
        """Take the sender if nobody uses it and nothing waits; a pending item is then
        obsolete (a newer hologram is here) and dropped."""
        with self.cond:
            if self.busy or self.started is not None:
                return False
            for _ in range(len(self.earlier) + (self.pending is not None)):
                self._on_drop()
            self.pending, self.earlier = None, []
            self.busy = True
            return True

    def hand_over(self, started: tuple[Started, m.Hologram, int]) -> None:
        with self.cond:
            self.started = started
            self.cond.notify()

    def take(self, timeout: float, bus_now_ns: Callable[[], int] | None = None) -> Any:
        """The next item for the CAN thread (it then holds the sender), or None: the newest
        waiting one, or with ``bus_now_ns`` (the link's clock, monotonic ns) the newest that
        had arrived by then (the oldest if none had)."""
        with self.cond:
            if self.started is None and (self.pending is None or self.busy):
                self.cond.wait(timeout)
            if self.started is not None:
                item, self.started = ("started", self.started), None
                self.busy = True
                return item
            if self.pending is not None and not self.busy:
                items = [*self.earlier, self.pending]
                k = len(items) - 1
                if bus_now_ns is not None and k:
                    now = bus_now_ns()
                    due = [i for i, it in enumerate(items) if _arrival_mono_ns(it) <= now]
                    k = due[-1] if due else 0
                for _ in range(k):
                    self._on_drop()
                rest = items[k + 1:]
                self.pending, self.earlier = (rest[-1] if rest else None), rest[:-1]
                self.busy = True
                return items[k]
            return None

    def release(self) -> None:
        with self.cond:
            self.busy = False
            self.cond.notify()


class Gateway(Service):
    """Hologram → CAN gateway."""

    NAME = "gateway"
    CONFIG = GatewayConfig
    TICK_S = 0.05

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        # The CAN thread reacts to single frames: hand the GIL over within 0.5 ms rather
        # than CPython's default 5 ms, or a Zenoh callback can hold it up for a whole slice.
        sys.setswitchinterval(5e-4)
        try:  # refuse a tiling the protocol cannot address before anything starts
            p.Layout(p.Tiling.from_rig(self.rig), p.MAX_BITS, self.rig.can.fd)
        except ValueError as exc:
            raise ConfigError(f"gateway: rig can/array: {exc}") from exc

    def setup(self) -> None:
        rig = self.rig
        self.tiling = p.Tiling.from_rig(rig)
        self.fmt = p.FrameFormat(fd=rig.can.fd, brs=self.cfg.brs)
        self.timing = BusTiming(rig.can.nominal_bitrate,
                                rig.can.data_bitrate if rig.can.fd else None)
        self.link: BusLink | None = None
        self.sender: Sender | None = None
        self._bus_failed = False  # the last transfer met a bus error: reopen the link
        self._retired: Sender | None = None  # the sender of a failed link, until reopened
        self.applied_pub = self.publisher("gateway", Topic.APPLIED)
        self.sending_pub = self.publisher("gateway", Topic.SENDING)
        self.work = _Work(on_drop=lambda: self.count("dropped_stale.phases"))
        self._arrivals = 0
        self._arrival_lock = threading.Lock()
        self._committed_lock = threading.Lock()  # a commit and a restart's sync set `committed`
        self.last_activity = time.monotonic()
        self.watchdog_tripped = False
        self.watchdog_armed = False  # armed by the first hologram or heartbeat
        self.committed_any = False
        self.last_result: dict[str, Any] = {}
        # what the boards drive (None: unknown, e.g. just restarted) and the controller's
        # last word (ControllerState as a dict); the watchdog's hold of a held trap
        self.committed: dict[str, Any] | None = None
        self.controller_last: dict[str, Any] = {}
        self.wd_mode = ""  # "", "holding" (a held trap kept), "off", "hold", "idle"
        self.wd_reason = ""
        self.wd_hold_until = 0.0  # monotonic s
        self.wd_tripped_ns = 0  # wall clock: when the watchdog last tripped (status)
        self.wd_off_ns = 0  # and when it last decided to switch the array off
        self._next_sync = 0.0
        self._sync_thread: threading.Thread | None = None
        self.syncs = 0
        self.last_tx = time.monotonic()  # the last frame this gateway put on the bus
        self._connect()  # before liveliness: "alive" means on the bus (or retrying, see status)
        self.subscribe(self.keys.topic("hologram", Topic.PHASES), m.Hologram, self.on_hologram)
        self.subscribe(self.keys.topic("controller", Topic.HEARTBEAT), m.Heartbeat,
                       self.on_heartbeat)
        self.subscribe(self.keys.topic("controller", Topic.STATE), m.ControllerState,
                       self.on_controller_state)
        self.spawn_thread(self.worker, "can-sender")

    # -- inputs -------------------------------------------------------------------------------
    def check_hologram(self, holo: m.Hologram) -> str | None:
        """Why ``holo`` cannot be sent, or None."""
        shape = (self.tiling.ny, self.tiling.nx)
        if holo.levels.shape != shape:
            return f"field 'levels' shape = {holo.levels.shape}: expected {shape}"
        if not p.MIN_BITS <= holo.bits <= p.MAX_BITS:
            return f"field 'bits' = {holo.bits}: the boards take {p.MIN_BITS}..{p.MAX_BITS}"
        top = int(holo.levels.max()) if holo.levels.size else 0
        if top >= 1 << holo.bits:
            return f"field 'levels' max = {top}: does not fit bits = {holo.bits}"
        return None

    def on_hologram(self, holo: m.Hologram) -> None:
        why = self.check_hologram(holo)
        if why is not None:
            self.error(f"refused hologram trap {holo.trap_id}: {why}", counter="refused")
            return
        self._activity()
        self.count("holograms")
        rx_ns = time.time_ns()
        with self._arrival_lock:
            self._arrivals += 1
        if not (self.cfg.start_on_receive and holo.enabled and self.start(holo, rx_ns)):
            self.work.put((holo, rx_ns))

    def start(self, holo: m.Hologram, rx_ns: int) -> bool:
        """On the receiving thread: if the sender is idle and on a bus, send BEGIN and the
        first burst, then hand the transfer to the CAN thread. False: the CAN thread must
        take the hologram (busy, or the bus is being reopened)."""
        if not self.work.claim_idle():
            return False
        sender = self.sender  # read after the claim: the CAN thread drops it only while busy
        if sender is None:
            self.work.release()
            return False
        transfer = sender.transfer(np.asarray(holo.levels), holo.bits, True,
                                   self._superseded_check())
        started: Started = transfer
        try:
            next(transfer)
        except StopIteration as done:  # over at once (a bus error): the CAN thread reports it
            started = done.value
        except Exception as exc:  # a bug must neither stop the gateway nor keep the sender
            self.work.release()
            self.log.exception("starting a transfer failed")
            self.error(f"sending failed: {type(exc).__name__}: {exc}", counter="worker_errors")
            return True
        self.work.hand_over((started, holo, rx_ns))
        if not isinstance(started, TransferResult):
            self._announce(holo)
        return True

    def _announce(self, holo: m.Hologram) -> None:
        """``Sending``: ``holo``'s transfer is on the bus (its first burst handed over), so the
        slot is free for the next hologram (not with ``sender.abort_superseded``: the next one
        would stop this one, so nothing is announced). Published after the burst: the wire is
        busy with it meanwhile (``first_burst_s``), a put's ~0.1 ms does not delay it."""
        if self.cfg.sender.abort_superseded:  # a hologram sent now would cut this one short
            return
        self.count("sending")
        self.sending_pub.put(m.Sending(trap_id=holo.trap_id, t_tx_start_ns=time.time_ns()))

    def on_heartbeat(self, beat: m.Heartbeat) -> None:
        self._activity()
        self.count("heartbeats")

    def on_controller_state(self, st: m.ControllerState) -> None:
        """The controller's word: whether a particle is held (the watchdog's policy), and the
        operator's off / disarm (a transition to idle): the array off at once."""
        before = self.controller_last.get("state", "")
        self.controller_last = {
            "state": st.state, "previous": st.previous, "reason": st.reason,
            "material": st.material, "strategy": st.strategy, "trap_id": st.trap_id,
            "attempts": st.attempts, "t_ns": st.t_ns, "degraded": st.degraded,
            "target_m": None if st.target_m is None else st.target_m.tolist(),
            "rx_ns": time.time_ns(),
        }
        # a controller exists: the watchdog is armed even before its first heartbeat arrives
        # (a restarted gateway whose controller dies before one gets here)
        self.watchdog_armed = True
        into_idle = st.state == "idle" and st.previous != "idle" and before not in ("", "idle")
        if into_idle and self.committed is not None and self.committed.get("enabled"):
            self.log.warning("controller idle (%s): array off at once", st.reason)
            self.wd_mode, self.wd_reason = "idle", f"controller idle: {st.reason}"
            self.count("controller_off")
            self.work.put(_OFF)

    def _activity(self) -> None:
        self.last_activity = time.monotonic()
        self.watchdog_tripped = False
        self.watchdog_armed = True
        if self.wd_mode == "holding":
            self.log.info("watchdog: the controller is back: the held trap is its again")
        self.wd_mode = ""

    def particle_held(self) -> str:
        """Why the committed hologram holds a particle ("" when it does not): the controller
        last said confirming/holding/moving and the boards drive a trap."""
        c, last = self.committed, self.controller_last
        if last.get("state") not in HELD_STATES:
            return ""
        if c is None:  # restarted, not synced yet: the boards drive what the controller holds
            return (f"particle held in trap {last.get('trap_id')} (the controller last said "
                    f"{last['state']}; this gateway restarted since it was committed)")
        if not c.get("enabled"):
            return ""
        return (f"particle held in trap {c.get('trap_id')} ({c.get('kind')}; the controller "
                f"last said {last['state']} about trap {last.get('trap_id')})")

    def tick(self) -> None:
        """The watchdog; and after a restart, what the boards hold (from the controller)."""
        self._sync_committed()
        wd = self.cfg.watchdog
        if not wd.enabled or not self.watchdog_armed:
            return
        now = time.monotonic()
        silent = now - self.last_activity
        if self.watchdog_tripped:
            if self.wd_mode == "holding" and now >= self.wd_hold_until:
                self.wd_mode = "off"
                self.wd_reason = (f"held trap kept {wd.hold_max_s:.0f} s (hold_max_s) without "
                                  "a controller: array off")
                self.error(f"watchdog: {self.wd_reason}", counter="watchdog")
                self.count("watchdog_hold_expired")
                self.wd_off_ns = time.time_ns()
                self.work.put(_OFF)
            return
        if silent < wd.timeout_s:
            return
        self.watchdog_tripped = True
        self.wd_tripped_ns = time.time_ns()
        self.count("watchdog_trips")
        held = self.particle_held()
        if held and wd.hold_max_s > 0:
            self.wd_mode = "holding"
            self.wd_hold_until = now + wd.hold_max_s
            self.wd_reason = (f"no hologram or controller heartbeat for {silent:.2f} s; {held}:"
                              f" keeping it on for at most {wd.hold_max_s:.0f} s")
            self.count("watchdog_holds")
        elif wd.action == "off":
            self.wd_mode = "off"
            self.wd_reason = (f"no hologram or controller heartbeat for {silent:.2f} s: "
                              "array off (nothing held)")
        else:
            self.wd_mode = "hold"
            self.wd_reason = (f"no hologram or controller heartbeat for {silent:.2f} s: "
                              "holding the last hologram")
        self.error(f"watchdog: {self.wd_reason}", counter="watchdog")
        # off when this gateway committed something, or does not know (it restarted)
        if self.wd_mode == "off" and (self.committed_any or self.committed is None):
            self.wd_off_ns = time.time_ns()
            self.work.put(_OFF)

    def _sync_committed(self) -> None:
        """A restarted gateway does not know what the boards drive: once the controller says
        it holds a trap, ask its status (``details.applied``); retried every 2 s. The query
        runs on a thread of its own: a controller that is gone answers nothing, and the
        watchdog on this tick must not wait the query's timeout for it."""
        wd = self.cfg.watchdog
        last = self.controller_last
        if (self.committed is not None or last.get("state") not in (*HELD_STATES, "manual")
                or wd.sync_query_timeout_s <= 0 or time.monotonic() < self._next_sync
                or (self._sync_thread is not None and self._sync_thread.is_alive())):
            return
        self._next_sync = time.monotonic() + 2.0
        self._sync_thread = threading.Thread(target=self._query_committed, daemon=True,
                                             name="gateway-sync")
        self._sync_thread.start()

    def _query_committed(self) -> None:
        """The controller's ``details.applied`` as what the boards drive (see above)."""
        for reply in get_replies(self.session, self.keys.status("controller"),
                                 self.cfg.watchdog.sync_query_timeout_s):
            if reply.ok is None:
                continue
            try:
                st = m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.Status)
                applied = st.details["applied"] if isinstance(st.details, dict) else None
                if not isinstance(applied, dict):
                    return
                learned = {
                    "trap_id": int(applied["trap_id"]), "kind": str(applied["kind"]),
                    "position_m": [float(v) for v in applied["position_m"]],
                    "enabled": applied["kind"] != "off", "t_commit_ns": 0,
                    "source": "controller status (the gateway restarted)"}
                with self._committed_lock:  # a commit meanwhile knows better
                    if self.committed is not None:
                        return
                    self.committed = learned
                    self.committed_any = True
                    self.syncs += 1
                self.log.info("committed trap learned from the controller: %s", learned)
            except (m.MessageError, KeyError, TypeError, ValueError) as exc:
                self.error(f"controller status refused: {exc}", counter="refused")
            return

    # -- the sender thread ---------------------------------------------------------------------
    def _connect(self) -> bool:
        rig = self.rig
        try:
            bus = open_bus(self.cfg.bus, rig.can.fd, rig.can.nominal_bitrate, rig.can.data_bitrate)
        except Exception as exc:
            self.state = "no bus"
            self.error(f"cannot open CAN bus {self.cfg.bus.interface}:{self.cfg.bus.channel}: "
                       f"{type(exc).__name__}: {exc}", counter="bus_open_errors")
            return False
        self.link = BusLink(bus, self.cfg.bus)
        if self._retired is not None:  # reopened: sequence numbers and tags go on
            self._retired.relink(self.link)
            self.sender, self._retired = self._retired, None
        else:
            self.sender = Sender(self.link, self.tiling, self.fmt, self.timing, self.cfg.sender)
        self.state = "running"
        return True

    def worker(self) -> None:
        while not self.stop_event.is_set():
            if self.sender is None and not self._connect():
                self.stop_event.wait(0.5)
                continue
            link = self.link
            item = self.work.take(timeout=0.2, bus_now_ns=None if link is None else link.now_ns)
            if item is None:
                self._keepalive()
                continue
            try:
                if item is _OFF:
                    self.switch_off()
                elif isinstance(item, tuple) and item[0] == "started":
                    started, holo, rx_ns = item[1]
                    res = started if isinstance(started, TransferResult) else finish(started)
                    self.report(res, holo, rx_ns)
                else:
                    self.send(*item)
            except Exception as exc:  # keep serving: a bug must not stop the gateway
                self.log.exception("sending failed")
                self.error(f"sending failed: {type(exc).__name__}: {exc}", counter="worker_errors")
            finally:
                self._reopen_if_failed()
                self.work.release()

    def _keepalive(self) -> None:
        """On the CAN thread, with nothing to send: a CHECK when the boards drive a hologram
        and the bus has heard nothing from us for watchdog.keepalive_s."""
        every = self.cfg.watchdog.keepalive_s
        c, sender = self.committed, self.sender
        if (every <= 0 or sender is None or c is None or not c.get("enabled")
                or time.monotonic() - self.last_tx < every):
            return
        with self.work.cond:  # take the sender only if nobody uses it and nothing waits
            if self.work.busy or self.work.started is not None or self.work.pending is not None:
                return
            self.work.busy = True
        try:
            sender.keepalive()
            self.count("keepalives")
        except Exception as exc:  # a bus error: reopened like after a failed transfer
            self._bus_failed = True
            self.error(f"keep-alive failed: {type(exc).__name__}: {exc}", counter="bus_errors")
        finally:
            self.last_tx = time.monotonic()
            self._reopen_if_failed()
            self.work.release()

    def _reopen_if_failed(self) -> None:
        """After the bus refused to send (the CAN server or adapter went away), close the
        link; the CAN thread opens a new one (every 0.5 s until it works) before the next
        transfer, which starts again from BEGIN."""
        if not self._bus_failed or self.link is None:
            return
        self._bus_failed = False
        self._retired, self.sender = self.sender, None  # receiving threads now queue instead
        self.link.close_quietly()
        self.link = None
        self.count("bus_reopens")  # before the state: whoever sees "no bus" sees the count
        self.state = "no bus"
        self.log.warning("CAN bus failed: reopening it")

    def _superseded_check(self) -> Callable[[], bool]:
        with self._arrival_lock:
            mark = self._arrivals

        def superseded() -> bool:
            return self._arrivals != mark

        return superseded

    def send(self, holo: m.Hologram, rx_ns: int) -> None:
        """Send one hologram and publish what happened."""
        assert self.sender is not None
        superseded = self._superseded_check()
        if holo.enabled:  # it may have waited for the last transfer: it starts after that one
            since = mono_ns_of_wall_ns(rx_ns)  # arrival, monotonic
            transfer = self.sender.transfer(np.asarray(holo.levels), holo.bits, True, superseded,
                                            since)
            try:
                next(transfer)  # BEGIN and the first burst
            except StopIteration as done:  # over at once: a bus error
                res = done.value
            else:
                self._announce(holo)
                res = finish(transfer)
        else:
            res = self.sender.set_output(False)
        self.report(res, holo, rx_ns)

    def switch_off(self) -> None:
        assert self.sender is not None
        res = self.sender.set_output(False)
        self.report(res, None, time.time_ns())

    def report(self, res: TransferResult, holo: m.Hologram | None, rx_ns: int) -> None:
        """Publish ``Applied`` (stamps on the wall clock) and update counters and status."""
        offset = wall_minus_mono_ns()
        wall = {k: v + offset for k, v in res.commit_acks_ns.items()}
        acks = {f"commit/{b}": t for b, t in sorted(wall.items())}
        acks.update({f"buffer/{b}": t + offset for b, t in sorted(res.buffer_acks_ns.items())})
        t_start = res.t_start_ns + offset
        t_commit = res.t_commit_ns + offset if res.ok else 0
        trace = holo.trace if holo is not None else None
        if trace is not None:
            trace = trace.stamped("gateway", rx_ns).stamped("can_tx", t_start)
            if res.ok:
                trace = trace.stamped("commit", t_commit)
        if res.notes:
            self.log.info("seq %d: %d retries: %s", res.seq, res.retries, " | ".join(res.notes))
        self._bus_failed = self._bus_failed or res.bus_failed
        self.last_tx = time.monotonic()
        if res.ok:
            self.count("applied")
            with self._committed_lock:
                self.committed_any = self.committed_any or res.enabled
                if res.enabled and holo is not None:
                    self.committed = {"trap_id": holo.trap_id, "kind": holo.kind,
                                      "position_m": np.asarray(holo.position_m).tolist(),
                                      "enabled": True, "t_commit_ns": t_commit,
                                      "source": "commit"}
                elif not res.enabled:
                    self.committed = {**(self.committed or {"trap_id": 0, "kind": "off",
                                                            "position_m": [0.0, 0.0, 0.0]}),
                                      "enabled": False, "t_commit_ns": t_commit,
                                      "source": "output off"}
        elif res.superseded:
            self.count("superseded")
        else:
            self.error(res.error, counter="transfer_failed")
        if self.link is not None:
            with self._lock:
                self.counters["send_retries"] = self.link.send_retries_used
                self.counters["error_frames"] = self.link.error_frames
        self.applied_pub.put(m.Applied(
            trap_id=holo.trap_id if holo is not None else 0, ok=res.ok, enabled=res.enabled,
            t_tx_start_ns=t_start, t_commit_ns=t_commit, board_acks_ns=acks, frames=res.frames,
            payload_bytes=res.payload_bytes, retries=res.retries, error=res.error, trace=trace,
        ))
        self.last_result = {
            "trap_id": holo.trap_id if holo is not None else 0, "ok": res.ok, "seq": res.seq,
            "frames": res.frames, "retries": res.retries, "error": res.error,
            "rx_to_commit_s": (t_commit - rx_ns) * 1e-9 if res.ok else None,
        }

    def details(self) -> Any:
        s = self.sender
        return {
            "tiling": [self.tiling.boards_x, self.tiling.boards_y],
            "fd": self.fmt.fd,
            "bitrates": [self.timing.nominal_bitrate, self.timing.data_bitrate],
            "bus": f"{self.cfg.bus.interface}:{self.cfg.bus.channel}",
            "watchdog": {"action": self.cfg.watchdog.action, "tripped": self.watchdog_tripped,
                         "silent_s": time.monotonic() - self.last_activity,
                         "mode": self.wd_mode, "reason": self.wd_reason,
                         "hold_max_s": self.cfg.watchdog.hold_max_s,
                         "hold_left_s": max(0.0, self.wd_hold_until - time.monotonic())
                         if self.wd_mode == "holding" else None,
                         "held": self.particle_held(),
                         # wall-clock ns of the last trip and of the last off it decided
                         "tripped_ns": self.wd_tripped_ns, "off_ns": self.wd_off_ns},
            "committed": self.committed,
            "controller": self.controller_last,
            "syncs": self.syncs,
            "sender": None if s is None else {"frames": s.frames_sent, "bad_frames": s.bad_frames,
                                              "stray_frames": s.stray_frames, "seq": s.seq},
            "link": None if self.link is None else {
                "rx_clock": self.link.rx_clock, "lag_max_s": self.link.lag_max_ns * 1e-9},
            "last": self.last_result,
        }

    def teardown(self) -> None:
        for t in self._threads:
            t.join(timeout=3.0)
        if self.link is not None:
            self.link.close()


if __name__ == "__main__":
    sys.exit(Gateway.main())
