"""python-can ``Bus`` from configuration, and the :class:`~common.can.transfer.Link` over it.

Interfaces: ``socketcan`` (Linux; bit rates are set with ``ip link``, ``fd`` is passed),
``pcan`` and ``kvaser`` (bit rates from the rig), ``virtual`` (in-process), and ``remote``
(python-can-remote: ``can.Bus(interface="remote", channel="ws://HOST:PORT/CHANNEL")``, the
simulated rig's bus; the server is ``python -m can_remote -i virtual -c CHANNEL -H 127.0.0.1
-p PORT``). Only ``virtual`` and ``remote`` are exercised by the tests; the hardware
interfaces are built from python-can's documented arguments.

Timestamps: :class:`BusLink` stamps every frame it sends with the wall clock at the moment it
hands it to the bus. Hardware adapters replace that with their own stamp; on a
python-can-remote bus ``bus.sender_timestamps`` (default on) asks the server's virtual bus to
keep it (python-can's ``preserve_timestamps``), so a receiver sees when the frame was queued
for the wire, like a socketcan or hardware-stamping adapter's TX time, not when the Python
server got round to relaying it (0.05 … 0.8 ms later on a 2-core machine, varying with load).
The FPGA emulator uses that stamp as the moment the frame entered the wire, and stamps each
ACK it sends with the moment the simulated wire delivered it (``send(frame, stamp_s=...)``),
like a hardware adapter's RX stamp.

Clock: on a python-can-remote bus with ``bus.rx_clock`` (default on) the link's clock
(:meth:`BusLink.now_ns`, which the sender's stamps and timeouts use) follows the bus's RX
stamps: a frame received at wall time w that reached the bus at r, while the caller had been
waiting since c, sets the clock to max(r, c) and keeps it that far behind the wall clock
(w − max(r, c)) until :meth:`BusLink.resync`. The delay between the wire delivering a frame and
``recv`` returning it is the emulated bus's own (the emulator's release, the Python server's
relay, the client's thread wake-up; 0.3 ms idle, several ms on a loaded 2-core machine); a
hardware adapter delivers at its RX stamp. So a reply the gateway sends (COMMIT after the last
report) is stamped with its own turnaround after the report reached the bus, and the
simulated wire schedule does not stretch with the host's load. Between bus events the clock
moves with the CPU time of the thread that drives the link (``time.thread_time``), not the
wall time: when the machine gives the gateway's thread to other processes for 50 ms in the
middle of a transfer (seen in a whole-rig trial on a loaded 2-core machine: one transfer
55 ms over the model), that is the emulation's host, not the gateway's work; a thread that
takes over from another starts from the other's clock (the wake-up costs 0.1 ms on an idle
machine and is not counted). The sender resyncs at the start of every transfer: a hologram's
first frame is stamped with the wall clock.

Timeouts are on the same clock: ``recv(timeout)`` ends at the moment ``timeout`` after the call
on the link's clock (bus time). It waits longer on the host's clock for the emulated bus to
deliver: 50 ms plus twice the longest delivery delay of the last second, at most
``bus.rx_grace_s`` (1 s); a frame that reached the bus after that moment is kept for the next
call: the timeout came first, as on a real bus. So a board's report that the emulation
delivers 30 ms late on a loaded machine is still in time if the wire delivered it in time
(without this the gateway sent a needless CHECK, ≈ 25 ms on the wire schedule). The delay can
be that long: the Python CAN server relays ~7000 frames/s on an idle 2-core machine (a classic
hologram's 318 frames in 40 ms, against 73 ms of wire), 2000-5000/s when both cores are busy.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import can

from common.can.frame import Frame
from common.can.transfer import LinkError
from common.clocks import mono_ns_of_wall_ns

INTERFACES = ("socketcan", "pcan", "kvaser", "virtual", "remote")
#: A bus stamp older than this is not taken as when the frame reached the wire (s): the
#: emulated bus trails its wire by up to a few seconds on an overloaded machine, never more.
STAMP_MAX_AGE_S = 10.0


@dataclass(frozen=True)
class BusConfig:
    """Which CAN interface to open (bit rates and FD come from the rig's ``can`` section)."""

    interface: str = "remote"
    channel: str = "acoustrap"  # socketcan: can0; pcan: PCAN_USBBUS1; kvaser: 0; remote: path
    host: str = "127.0.0.1"  # remote only: the python-can-remote server
    port: int = 54701  # remote only
    send_retries: int = 5  # a refused send (ENOBUFS, bus error) is retried this many times
    send_retry_wait_s: float = 0.002  # wait before each retry, s (doubles every time)
    sample_point_pct: float = 80.0  # pcan FD bit timing
    sender_timestamps: bool = True  # remote only: the server keeps the sender's frame stamps
    rx_clock: bool = True  # remote only: the link's clock follows received frames' bus stamps
    rx_grace_s: float = 1.0  # rx_clock: how far the emulated bus's delivery may trail its wire

    RULES: ClassVar[dict[str, Any]] = {
        "interface": INTERFACES,
        "port": (1, 65535),
        "send_retries": (0, 100),
        "send_retry_wait_s": (0.0, 1.0),
        "sample_point_pct": (50.0, 95.0),
        "rx_grace_s": (0.0, 10.0),
    }


def bus_kwargs(cfg: BusConfig, fd: bool, bitrate: int, data_bitrate: int) -> dict[str, Any]:
    """Arguments of ``can.Bus`` for ``cfg`` (separate so that they can be checked)."""
    if cfg.interface not in INTERFACES:
        raise ValueError(f"bus.interface = {cfg.interface!r}: must be one of {INTERFACES}")
    if cfg.interface == "remote":
        if not cfg.host:
            raise ValueError(f"bus.host = {cfg.host!r}: a remote bus needs the server's host")
        kw: dict[str, Any] = {
            "interface": "remote",
            "channel": f"ws://{cfg.host}:{cfg.port}/{cfg.channel}",
            "bitrate": bitrate,
        }
        if cfg.sender_timestamps:
            kw["preserve_timestamps"] = True
        if fd:
            kw.update(fd=True, data_bitrate=data_bitrate)
        return kw
    if cfg.interface == "virtual":
        return {"interface": "virtual", "channel": cfg.channel}
    if cfg.interface == "socketcan":
        return {"interface": "socketcan", "channel": cfg.channel, "fd": fd}
    if cfg.interface == "kvaser":
        kw = {"interface": "kvaser", "channel": int(cfg.channel), "bitrate": bitrate}
        if fd:
            kw.update(fd=True, data_bitrate=data_bitrate)
        return kw
    # pcan
    if fd:
        timing = can.BitTimingFd.from_sample_point(
            f_clock=80_000_000,
            nom_bitrate=bitrate,
            nom_sample_point=cfg.sample_point_pct,
            data_bitrate=data_bitrate,
            data_sample_point=cfg.sample_point_pct,
        )
        return {"interface": "pcan", "channel": cfg.channel, "timing": timing}
    return {"interface": "pcan", "channel": cfg.channel, "bitrate": bitrate}


def open_bus(cfg: BusConfig, fd: bool, bitrate: int, data_bitrate: int) -> can.BusABC:
    """Open the configured bus. For ``remote`` the websocket's TCP socket gets TCP_NODELAY:
    without it small frames wait for delayed ACKs and the link's latency jumps by ~40 ms."""
    bus = can.Bus(**bus_kwargs(cfg, fd, bitrate, data_bitrate))
    sock = getattr(bus, "socket", None)
    if cfg.interface == "remote" and isinstance(sock, socket.socket):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return bus


def to_message(frame: Frame) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=frame.extended,
        is_fd=frame.is_fd,
        bitrate_switch=frame.brs,
    )


def from_message(msg: can.Message) -> Frame:
    return Frame(
        msg.arbitration_id,
        bytes(msg.data),
        is_fd=bool(msg.is_fd),
        brs=bool(msg.is_fd and msg.bitrate_switch),
        extended=bool(msg.is_extended_id),
    )


class BusLink:
    """A :class:`~common.can.transfer.Link` over a python-can bus.

    A send the bus refuses (``CanOperationError``: ENOBUFS on a full socketcan queue, bus-off,
    a closed remote socket) is retried ``send_retries`` times with doubling waits, then raised
    as :class:`LinkError`; so is any failure to receive (the remote server gone: its
    websocket's ``WebsocketClosed``). Error frames and frames that are not data frames are
    counted and skipped by :meth:`recv`."""

    def __init__(self, bus: can.BusABC, cfg: BusConfig) -> None:
        self.bus = bus
        self.cfg = cfg
        self.send_retries_used = 0
        self._prepared: tuple[Frame, can.Message] | None = None
        self.error_frames = 0
        self.recv_errors = 0
        self._lag_ns = 0  # how far the link's clock is behind the monotonic clock
        self.last_stamp_s = 0.0  # the stamp (wall, s) the last frame sent went to the bus with
        self.rx_clock = cfg.interface == "remote" and cfg.sender_timestamps and cfg.rx_clock
        self.lag_max_ns = 0  # the largest delivery delay taken out of the clock so far
        self._held: tuple[Frame, float] | None = None  # came after a timeout: the next recv's
        self._corked: socket.socket | None = None  # inside batch(): the corked socket
        self._delays: deque[tuple[int, int]] = deque()  # (mono ns, delivery delay ns), 1 s
        self._ref: tuple[int, int, int] | None = None  # (mono ns, thread CPU ns, thread id)

    def now_ns(self) -> int:
        """The link's clock, ns: monotonic, minus the emulated bus's delivery delay of the
        last frame received since :meth:`resync` and the time the sending thread was kept
        off the CPU (see the module's docstring)."""
        self._tick()
        return time.monotonic_ns() - self._lag_ns

    def resync(self, since_ns: int | None = None) -> None:
        """A transfer starts: the link's clock goes to the monotonic clock, or (``since_ns``,
        monotonic: when the work arrived) to the later of its own reading and ``since_ns`` —
        a hologram that waited while the previous one was sent starts when that one ended
        on the bus, not when the emulation got round to telling the gateway."""
        self._tick()
        now = time.monotonic_ns()
        at = now if since_ns is None else max(now - self._lag_ns, min(since_ns, now))
        self._lag_ns = now - at  # (a frame kept back stays: it is still the next one)
        self._restart()

    def _restart(self) -> None:
        """The calling thread's time counts from now (after a wait, or a new thread)."""
        if self.rx_clock:
            self._ref = (time.monotonic_ns(), time.thread_time_ns(), threading.get_ident())

    def _tick(self) -> None:
        """Charge the calling thread's time since its last call to its CPU time: the wall
        time it spent off the CPU (other processes, other threads holding the GIL) does not
        move the link's clock. A thread that takes over from another (the gateway's CAN
        thread after the receiving thread's first burst) starts from the other's clock."""
        if not self.rx_clock:
            return
        mono, cpu, me = time.monotonic_ns(), time.thread_time_ns(), threading.get_ident()
        ref = self._ref
        if ref is not None and ref[2] == me:
            off_cpu = (mono - ref[0]) - (cpu - ref[1])
            if off_cpu > 0:
                self._lag_ns += off_cpu
        self._ref = (mono, cpu, me)

    def _set_clock(self, at_ns: int) -> None:
        """The link's clock reads ``at_ns`` now."""
        self._lag_ns = max(0, time.monotonic_ns() - at_ns)
        self.lag_max_ns = max(self.lag_max_ns, self._lag_ns)

    def grace_s(self) -> float:
        """How much longer than a timeout :meth:`recv` waits for the emulated bus (s)."""
        now = time.monotonic_ns()
        while self._delays and self._delays[0][0] < now - 1_000_000_000:
            self._delays.popleft()
        recent = max((d for _, d in self._delays), default=0) * 1e-9
        return min(self.cfg.rx_grace_s, 0.05 + 2.0 * recent)

    def _bus_time_ns(self, stamp_s: float) -> int:
        """A bus stamp (wall, s) on the monotonic clock; a stamp that cannot be the emulated
        bus's (in the future, or older than :data:`STAMP_MAX_AGE_S`) counts as arriving now."""
        at_ns = mono_ns_of_wall_ns(round(stamp_s * 1e9))
        mono = time.monotonic_ns()
        age_ns = mono - at_ns
        return at_ns if 0 <= age_ns < STAMP_MAX_AGE_S * 1e9 else mono - self._lag_ns

    def sleep(self, seconds: float) -> None:
        """Wait; frames of an open :meth:`batch` leave first (the queue drains meanwhile).
        With ``rx_clock`` the link's clock moves by ``seconds``, not by an oversleep."""
        self._tick()
        self._flush()
        t0 = time.monotonic_ns()
        time.sleep(max(0.0, seconds))
        if self.rx_clock:
            self._lag_ns += max(0, time.monotonic_ns() - t0 - round(max(0.0, seconds) * 1e9))
            self._restart()

    def _flush(self) -> None:
        """Send what an open batch holds back now, and go on batching."""
        sock, cork = self._corked, getattr(socket, "TCP_CORK", None)
        if sock is not None and cork is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, cork, 0)
                sock.setsockopt(socket.IPPROTO_TCP, cork, 1)

    def prepare(self, frame: Frame) -> None:
        """Convert ``frame`` now, ahead of its :meth:`send` (one frame is kept)."""
        self._prepared = (frame, to_message(frame))

    def send(self, frame: Frame, stamp_s: float | None = None) -> None:
        """Send ``frame``, stamped with the link's clock (on the wall clock's scale) as it is
        handed to the bus, or with ``stamp_s`` (wall, s) when given."""
        ready = self._prepared
        if ready is not None and ready[0] == frame:
            msg, self._prepared = ready[1], None
        else:
            msg = to_message(frame)
        self._tick()
        wait = self.cfg.send_retry_wait_s
        for attempt in range(self.cfg.send_retries + 1):
            try:
                msg.timestamp = (time.time() - self._lag_ns * 1e-9 if stamp_s is None
                                 else stamp_s)
                self.bus.send(msg)
                self.last_stamp_s = msg.timestamp
                return
            except (can.CanError, OSError) as exc:
                if attempt == self.cfg.send_retries:
                    raise LinkError(
                        f"send of frame {frame.arbitration_id:#05x} failed after "
                        f"{attempt} retries: {type(exc).__name__}: {exc}"
                    ) from exc
                self.send_retries_used += 1
                time.sleep(wait)
                wait *= 2

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Frames sent inside leave in one TCP write when it ends, or when the sender waits
        for a slot in the transmit queue (``TCP_CORK`` on the python-can-remote websocket; a
        no-op for other interfaces, whose drivers queue each frame for the controller at
        once). Each frame keeps the stamp of its own send. On a loaded machine the Python CAN
        server relays a batch without a thread wake-up per frame."""
        sock = getattr(self.bus, "socket", None)
        cork = getattr(socket, "TCP_CORK", None)
        if self.cfg.interface != "remote" or not isinstance(sock, socket.socket) or cork is None:
            yield
            return
        sock.setsockopt(socket.IPPROTO_TCP, cork, 1)
        self._corked = sock
        try:
            yield
        finally:
            self._corked = None
            with contextlib.suppress(OSError):  # a closed socket: the next send reports it
                sock.setsockopt(socket.IPPROTO_TCP, cork, 0)

    def recv(self, timeout_s: float) -> Frame | None:
        """The next data frame, or None after ``timeout_s``. With ``rx_clock`` the timeout is
        on the link's clock and the clock moves to when the frame reached the bus, or to when
        this call began if that is later (module docstring)."""
        if not self.rx_clock:
            got = self.recv_stamped(timeout_s)
            return None if got is None else got[0]
        called_ns = self.now_ns()
        due_ns = called_ns + max(0, round(timeout_s * 1e9))
        got = self.recv_stamped(max(0.0, timeout_s) + self.grace_s())
        self._restart()  # the wait itself is bus time: set from the frame's stamp below
        if got is None:
            self._set_clock(due_ns)
            return None
        at_ns = self._bus_time_ns(got[1])
        mono = time.monotonic_ns()
        self._delays.append((mono, max(0, mono - at_ns)))
        if at_ns > due_ns:  # reached the bus after the timeout's moment: the timeout first
            self._held = got
            self._set_clock(due_ns)
            return None
        self._set_clock(max(at_ns, called_ns))
        return got[0]

    def recv_stamped(self, timeout_s: float) -> tuple[Frame, float] | None:
        """The next data frame and its bus timestamp (python-can's ``Message.timestamp``:
        wall-clock seconds from the interface; for python-can-remote, when the sender queued it
        with ``sender_timestamps``, else when the server put it on its bus), or None after
        ``timeout_s``. A frame :meth:`recv` kept back comes first."""
        if self._held is not None:
            got, self._held = self._held, None
            return got
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            try:
                msg = self.bus.recv(max(0.0, remaining))
            except Exception as exc:  # CanError, OSError, python-can-remote's WebsocketClosed
                self.recv_errors += 1
                raise LinkError(f"receive failed: {type(exc).__name__}: {exc}") from exc
            if msg is None:
                return None
            if msg.is_error_frame or msg.is_remote_frame:
                self.error_frames += 1
                if remaining <= 0:
                    return None
                continue
            try:
                return from_message(msg), float(msg.timestamp)
            except ValueError:
                self.error_frames += 1

    def close(self) -> None:
        self.bus.shutdown()

    def close_quietly(self) -> None:
        """Close a link that has already failed (its bus may raise while shutting down)."""
        with contextlib.suppress(Exception):  # the bus is gone either way
            self.bus.shutdown()
