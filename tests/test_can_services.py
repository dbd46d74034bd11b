"""Gateway and FPGA emulator as real processes: real router, real python-can-remote server."""

from __future__ import annotations

import itertools
import queue
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from common import messages as m
from common.keys import Topic
from tests.harness import RigProcesses, get_queue, wait_for

pytestmark = pytest.mark.integration

POS = np.array([0.025, 0.025, 0.04])


def hologram(trap_id: int, levels: np.ndarray, bits: int = 8, enabled: bool = True) -> m.Hologram:
    return m.Hologram(trap_id=trap_id, kind="focus", position_m=POS, levels=levels, bits=bits,
                      enabled=enabled, trace=m.Trace(trigger_id=trap_id, capture_ns=time.time_ns()))


def model_cycle_s(levels: np.ndarray, bits: int) -> float:
    """Start → last commit ACK of ``levels`` on the wire-time model (the paper's rig)."""
    from common.can import protocol as p
    from common.can.simbus import model_transfer_s
    from common.can.wiretime import BusTiming

    return model_transfer_s(p.Tiling(50, 50, 2, 2), p.FrameFormat(fd=False), BusTiming(500_000),
                            levels, bits)[1]


class CanRig:
    """Router, CAN server, emulator and gateway, with queues on applied and array state."""

    def __init__(self, rig: RigProcesses, port: str) -> None:
        self.rig, self.port = rig, port
        self.applied = rig.subscribe(rig.keys.topic("gateway", Topic.APPLIED), m.Applied)
        self.sending = rig.subscribe(rig.keys.topic("gateway", Topic.SENDING), m.Sending)
        self.array = rig.subscribe(rig.keys.topic("fpga", Topic.ARRAY), m.ArrayState)
        self.key = rig.keys.topic("hologram", Topic.PHASES)
        rig.wait_subscribers(self.key)

    def send(self, holo: m.Hologram) -> tuple[m.Applied, m.ArrayState | None]:
        """Publish ``holo``; its Applied and (when committed) its ArrayState, skipping reports
        of anything else (e.g. a watchdog switch-off while an emulator restarts)."""
        self.rig.put(self.key, holo)
        applied = self.next(self.applied, lambda a: a.trap_id == holo.trap_id, "Applied")
        if not applied.ok:
            return applied, None
        # matched by content: the trap id is the emulator's guess from the holograms it heard,
        # 0 when its Zenoh callback had not seen this one yet (a loaded machine)
        state = self.next(self.array, lambda s: np.array_equal(s.levels, holo.levels)
                          and s.enabled == holo.enabled, "ArrayState")
        return applied, state

    @staticmethod
    def next(q: queue.Queue, match, what: str, timeout: float = 20.0):
        deadline = time.monotonic() + timeout
        while True:
            item = get_queue(q, max(0.01, deadline - time.monotonic()), what)
            if match(item):
                return item

    def warm_up(self) -> None:
        """Send until the emulator's hologram subscription is matched (it names the trap id
        of the state it publishes from the holograms it has heard). Each warm-up hologram has
        its own levels, so that its ArrayState is told by content from a late one of the
        hologram before (with equal levels the queue could stay one state behind, and no
        trap id ever matched: a CI run)."""
        for k, trap_id in enumerate(range(10_000, 10_050)):
            _, state = self.send(hologram(trap_id, np.full((50, 50), k + 1, np.uint16)))
            if state is not None and state.trap_id == trap_id:
                return
        raise TimeoutError("the emulator never named a trap id")

    def drain(self) -> None:
        for q in (self.applied, self.array, self.sending):
            while True:
                try:
                    q.get_nowait()
                except queue.Empty:
                    break


@pytest.fixture(scope="module")
def can_rig() -> Iterator[CanRig]:
    with RigProcesses() as rig:
        _, url = rig.start_can_server()
        port = url.rsplit(":", 1)[1].strip("/")
        rig.start("fpga_emulator", "--set", f"bus.port={port}", "--set", "faults.drop_rate=0.0")
        rig.start("gateway", "--set", f"bus.port={port}", "--set", "watchdog.timeout_s=4",
                  "--set", "watchdog.action=off")
        can_rig = CanRig(rig, port)
        can_rig.warm_up()
        yield can_rig


def test_hologram_arrives_bit_exact(can_rig: CanRig) -> None:
    rng = np.random.default_rng(11)
    named = 0
    # payload: 4 boards × ⌈625 · bits / 8⌉ bytes = 2500, 1252, 1876
    for trap_id, bits, payload in ((1, 8, 2500), (2, 4, 1252), (3, 6, 1876)):
        levels = rng.integers(0, 1 << bits, (50, 50)).astype(np.uint16)
        applied, state = can_rig.send(hologram(trap_id, levels, bits))
        assert applied.ok, applied.error
        assert applied.trap_id == trap_id and applied.payload_bytes == payload
        assert state is not None and state.trap_id in (trap_id, 0) and state.bits == bits
        assert state.enabled and np.array_equal(state.levels, levels)
        named += state.trap_id == trap_id
        assert applied.t_tx_start_ns <= applied.t_commit_ns
        assert {f"commit/{b}" for b in range(4)} <= set(applied.board_acks_ns)
        stages = [s.stage for s in applied.trace.stamps]
        assert stages[-3:] == ["gateway", "can_tx", "commit"]
        # the emulated bus is never faster than the wire: first frame → last commit ACK is
        # at least the model's (the same frames on the in-process wire, an infinitely fast
        # host); the link's clock takes the emulation's delivery delays out, never more
        model = model_cycle_s(levels, bits)
        took = (applied.t_commit_ns - applied.t_tx_start_ns) * 1e-9
        assert took >= model - 50e-6, (took, model)
    assert named >= 1
    status = can_rig.rig.status("gateway")
    assert status.counters["applied"] >= 3 and status.state == "running"


def test_a_hologram_sent_on_the_sending_report_follows_the_last_and_is_not_dropped(
        can_rig: CanRig) -> None:
    """``Sending`` comes once a hologram's transfer is on the bus: one sent then waits in the
    free slot and goes on the wire after the first commits (a carry's next step, commanded
    while the last is on the wire); neither is dropped and the boards end with the second."""
    rig = can_rig.rig
    can_rig.drain()
    dropped = rig.status("gateway").counters.get("dropped_stale.phases", 0)
    rng = np.random.default_rng(12)
    first = hologram(301, rng.integers(0, 256, (50, 50)).astype(np.uint16))
    second = hologram(302, rng.integers(0, 256, (50, 50)).astype(np.uint16))
    rig.put(can_rig.key, first)
    on_wire = can_rig.next(can_rig.sending, lambda s: s.trap_id == 301, "Sending 301")
    rig.put(can_rig.key, second)
    a1 = can_rig.next(can_rig.applied, lambda a: a.trap_id == 301, "Applied 301")
    a2 = can_rig.next(can_rig.applied, lambda a: a.trap_id == 302, "Applied 302")
    s2 = can_rig.next(can_rig.sending, lambda s: s.trap_id == 302, "Sending 302")
    assert a1.ok and a2.ok, (a1.error, a2.error)
    assert on_wire.t_tx_start_ns < a1.t_commit_ns  # reported while the first was on the wire
    assert a2.t_tx_start_ns >= a1.t_commit_ns  # one after the other
    assert a1.t_commit_ns <= s2.t_tx_start_ns < a2.t_commit_ns
    can_rig.next(can_rig.array, lambda st: np.array_equal(st.levels, second.levels),
                 "ArrayState of 302")
    counters = rig.status("gateway").counters
    assert counters.get("dropped_stale.phases", 0) == dropped
    assert counters["sending"] >= 2


def test_malformed_holograms_are_refused_and_counted(can_rig: CanRig) -> None:
    rig = can_rig.rig
    before = rig.status("gateway").counters.get("refused", 0)
    rig.put_raw(can_rig.key, b"\x93not msgpack", m.Hologram.ENCODING)
    rig.put(can_rig.key, hologram(90, np.zeros((40, 50), np.uint16)))  # wrong shape
    rig.put(can_rig.key, hologram(91, np.zeros((50, 50), np.uint16), bits=12))  # too deep
    rig.put(can_rig.key, hologram(92, np.full((50, 50), 16, np.uint16), bits=4))  # > 4 bits
    wait_for(lambda: rig.status("gateway").counters.get("refused", 0) >= before + 4,
             what="four refusals")
    status = rig.status("gateway")
    assert status.counters["refused"] == before + 4
    assert "bits = 4" in status.last_error or "levels" in status.last_error
    # still serving
    levels = np.full((50, 50), 200, np.uint16)
    applied, state = can_rig.send(hologram(93, levels))
    assert applied.ok and np.array_equal(state.levels, levels)


def test_faulty_bus_never_commits_a_partial_or_corrupted_hologram(can_rig: CanRig) -> None:
    rig = can_rig.rig
    emu = next(p for p in rig.procs if p.name.startswith("fpga_emulator"))
    emu.stop()
    rig.start("fpga_emulator", "--set", f"bus.port={can_rig.port}", "--set",
              "faults.drop_rate=0.004", "--set", "faults.corrupt_rate=0.004", "--set",
              "faults.seed=5", "--set", "faults.slow_boards=\"2\"", "--set",
              "faults.slow_delay_s=0.01")
    can_rig.drain()
    rng = np.random.default_rng(5)
    sent: dict[int, np.ndarray] = {}
    outcomes = []
    for trap_id in range(100, 106):
        levels = rng.integers(0, 256, (50, 50)).astype(np.uint16)
        sent[trap_id] = levels
        rig.put(can_rig.key, hologram(trap_id, levels))
        outcomes.append(get_queue(can_rig.applied, 15, "Applied"))
    time.sleep(0.3)
    states = []
    while True:
        try:
            states.append(can_rig.array.get_nowait())
        except queue.Empty:
            break
    for state in states:
        if state.enabled:  # every applied state is one whole hologram that was sent
            assert state.trap_id in sent, state.trap_id
            assert np.array_equal(state.levels, sent[state.trap_id])
    assert any(a.ok for a in outcomes), [a.error for a in outcomes]
    assert all(a.ok or "not committed" in a.error or "COMMIT" in a.error for a in outcomes)
    assert sum(a.retries for a in outcomes) > 0  # the faults were met and recovered from
    details = rig.status("fpga_emulator").details
    assert details["faults"]["dropped"] + details["faults"]["corrupted"] > 0


def test_dead_board_is_reported_and_the_gateway_keeps_serving(can_rig: CanRig) -> None:
    rig = can_rig.rig
    emu = [p for p in rig.procs if p.name.startswith("fpga_emulator")][-1]
    emu.stop()
    rig.start("fpga_emulator", "--set", f"bus.port={can_rig.port}", "--set",
              "faults.dead_boards=\"1\"")
    can_rig.drain()
    applied, _ = can_rig.send(hologram(200, np.ones((50, 50), np.uint16)))
    assert not applied.ok and "board 1: no ACK" in applied.error
    status = rig.status("gateway")
    assert status.state == "running" and "board 1: no ACK" in status.last_error
    assert status.counters["transfer_failed"] >= 1


def test_watchdog_switches_the_array_off(can_rig: CanRig) -> None:
    rig = can_rig.rig
    emu = [p for p in rig.procs if p.name.startswith("fpga_emulator")][-1]
    emu.stop()
    rig.start("fpga_emulator", "--set", f"bus.port={can_rig.port}")
    can_rig.drain()
    can_rig.warm_up()
    applied, state = can_rig.send(hologram(300, np.full((50, 50), 9, np.uint16)))
    assert applied.ok and state.enabled
    # 4 s without holograms or heartbeats
    off = can_rig.next(can_rig.array, lambda s: not s.enabled, "ArrayState after the watchdog")
    assert not off.enabled and np.array_equal(off.levels, state.levels)
    assert rig.status("gateway").counters["watchdog_trips"] >= 1


def test_watchdog_hold_keeps_the_array_on(can_rig: CanRig) -> None:
    rig = can_rig.rig
    [p for p in rig.procs if p.name.startswith("gateway")][-1].stop()
    rig.start("gateway", "--set", f"bus.port={can_rig.port}", "--set", "watchdog.timeout_s=0.5",
              "--set", "watchdog.action=hold")
    can_rig.drain()
    applied, state = can_rig.send(hologram(400, np.full((50, 50), 3, np.uint16)))
    assert applied.ok and state.enabled
    wait_for(lambda: rig.status("gateway").counters.get("watchdog_trips", 0) >= 1, timeout=20,
             what="a watchdog trip")
    status = rig.status("gateway")
    assert "holding the last hologram" in status.last_error
    assert status.details["watchdog"]["tripped"]
    time.sleep(0.3)
    assert not any(not s.enabled for s in can_rig.array.queue)  # no switch-off was sent


def test_services_exit_cleanly_on_sigterm(can_rig: CanRig) -> None:
    rig = can_rig.rig
    for name in ("gateway", "fpga_emulator"):
        proc = [p for p in rig.procs if p.name.startswith(name)][-1]
        assert proc.stop() == 0, proc.log()[-2000:]


def test_remote_link_keeps_the_senders_stamps_and_batches() -> None:
    """Through the real CAN server: a frame carries the moment its sender handed it to the bus
    (not the relay's), and frames sent in a batch leave together, in order, when it closes."""
    from common.can.bus import BusConfig, BusLink, open_bus
    from common.can.frame import Frame

    with RigProcesses() as rig:
        _, url = rig.start_can_server()
        cfg = BusConfig(interface="remote", port=int(url.rsplit(":", 1)[1].strip("/")))
        tx = BusLink(open_bus(cfg, True, 500_000, 2_000_000), cfg)
        rx = BusLink(open_bus(cfg, True, 500_000, 2_000_000), cfg)
        try:
            frames = [Frame(0x400 + i, bytes([i]) * 64, is_fd=True, brs=True) for i in range(5)]
            t0 = time.time()
            with tx.batch():
                for f in frames[:3]:
                    tx.send(f)
                t_batched = time.time()
                # a stamp is the wall clock at its send less the link's lag, which grows by the
                # time this thread is kept off the CPU (common/can/bus.py), as the host's thread
                # CPU clock accounts it: beside two busy loops 16 and 34 µs of it put a stamp
                # before t0 or before the previous frame's
                lag_s = tx._lag_ns * 1e-9
                assert rx.recv_stamped(0.1) is None  # held back while the batch is open
            for f in frames[3:]:
                tx.send(f)
            got = [rx.recv_stamped(5.0) for _ in frames]
            assert [g[0] for g in got if g is not None] == frames
            stamps = [g[1] for g in got if g is not None]
            # the batched frames reached the server ≥ 0.1 s after they were sent: their stamps
            # are still the sender's (before t_batched, not ≥ 0.1 s after it), in order to
            # within the lag's accounting (1 ms)
            eps = 1e-3
            assert all(t0 - lag_s - eps <= st <= t_batched for st in stamps[:3]), (t0, stamps)
            assert all(b >= a - eps for a, b in itertools.pairwise(stamps)), stamps
            assert all(st <= time.time() for st in stamps[3:])
        finally:
            tx.close()
            rx.close()


def test_the_links_clock_follows_the_bus_stamps_of_what_it_receives() -> None:
    """With ``bus.rx_clock`` a link's clock, after a frame arrives, is the frame's bus stamp
    (when it reached the wire), not the moment the relay handed it over; never earlier than
    the moment the receiver began to wait; what the receiver sends next carries that clock;
    ``resync`` returns it to the wall clock. Without ``rx_clock`` it is the host's clock."""
    from common.can.bus import BusConfig, BusLink, open_bus
    from common.can.frame import Frame

    with RigProcesses() as rig:
        _, url = rig.start_can_server()
        port = int(url.rsplit(":", 1)[1].strip("/"))
        cfg = BusConfig(interface="remote", port=port)
        links = [BusLink(open_bus(cfg, False, 500_000, 0), cfg) for _ in range(3)]
        # the host's link has rx_clock off in its own config (the link reads it from there:
        # given the others' config it followed its RX stamps too, and a preemption of this
        # thread beside two busy loops moved its clock 6.6 ms off the host's)
        host_cfg = BusConfig(interface="remote", port=port, rx_clock=False)
        host = BusLink(open_bus(host_cfg, False, 500_000, 0), host_cfg)
        emu, gw, watcher = links
        try:
            frame = Frame(0x081, bytes(8))
            t_wait = time.time()
            # reached the wire 2 ms after the receivers began to wait, handed over 50 ms later
            late = threading.Timer(0.05, lambda: emu.send(frame, stamp_s=t_wait + 0.002))
            late.start()
            assert gw.recv(5.0) == frame
            late.join()
            assert host.recv(5.0) == frame
            lag_s = (time.monotonic_ns() - gw.now_ns()) * 1e-9
            assert lag_s >= 0.045, lag_s  # the clock stayed at the frame's stamp
            assert abs(host.now_ns() - time.monotonic_ns()) < 5_000_000
            before = time.time()
            gw.send(Frame(0x013, bytes(4)))  # the reply is stamped on the link's clock
            got = watcher.recv_stamped(5.0)
            assert got is not None and got[1] <= before - 0.045 and got[1] >= t_wait
            # a frame stamped before the wait began: the clock goes to the wait's start
            waited = gw.now_ns()
            emu.send(frame, stamp_s=time.time() - 0.2)
            assert gw.recv(5.0) == frame
            assert gw.now_ns() >= waited and gw.lag_max_ns >= 45_000_000
            gw.resync()
            assert abs(gw.now_ns() - time.monotonic_ns()) < 5_000_000
        finally:
            for link in (*links, host):
                link.close()


def test_a_dead_bus_gives_a_failed_applied_and_the_gateway_reopens_it() -> None:
    """The CAN server goes away: the transfer under way fails after the bounded send retries
    (also when it fails in the first burst, sent from the receiving thread) and is reported
    with the bus error; the status says so and the gateway stays up; when the server is back
    the gateway (and the emulator) reopen the bus and holograms are committed again."""
    with RigProcesses() as rig:
        server, url = rig.start_can_server()
        port = url.rsplit(":", 1)[1].strip("/")
        rig.start("fpga_emulator", "--set", f"bus.port={port}")
        rig.start("gateway", "--set", f"bus.port={port}", "--set", "watchdog.enabled=false",
                  "--set", "bus.send_retry_wait_s=0.001")
        can_rig = CanRig(rig, port)
        levels = np.full((50, 50), 7, np.uint16)
        applied, state = can_rig.send(hologram(1, levels))
        assert applied.ok and state is not None
        server.stop()
        applied, _ = can_rig.send(hologram(2, levels))
        assert not applied.ok and "bus error" in applied.error, applied.error
        wait_for(lambda: rig.status("gateway").state == "no bus", 10, "gateway: no bus")
        st = rig.status("gateway")
        # the transfer's bus error, or (once the CAN thread retried) the failed reopening
        assert ("bus error" in st.last_error or "cannot open CAN bus" in st.last_error), st
        assert st.counters.get("transfer_failed", 0) >= 1
        assert st.counters.get("bus_reopens", 0) == 1
        # the gateway stays up; one liveliness query can come back empty while the emulator
        # drops its bus (seen on a loaded machine, also before issue 15): ask until it answers
        wait_for(lambda: ("gateway", "main") in rig.alive(), 10, "gateway alive")
        rig.spawn("can_remote", [sys.executable, "-m", "can_remote", "-i", "virtual", "-c",
                                 "acoustrap", "-H", "127.0.0.1", "-p", port])
        wait_for(lambda: rig.status("gateway").state == "running"
                 and rig.status("fpga_emulator").state == "running", 20, "bus reopened")
        applied, state = can_rig.send(hologram(3, levels + 1))
        assert applied.ok and state is not None and state.enabled, applied.error
