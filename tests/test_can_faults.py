"""Under every injected fault no partial or corrupted hologram is ever committed.

Property test over random fault patterns on the in-process protocol objects (sender → simulated
wire with faults → emulated boards); the multi-process case is in test_can_services.py.
"""

from __future__ import annotations

import time

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.can import protocol as p
from common.can.bus import BusConfig, BusLink
from common.can.emulator import EmulatorCore
from common.can.faults import FaultConfig
from common.can.frame import Frame
from common.can.simbus import SimulatedLink
from common.can.transfer import Sender, SenderConfig
from common.can.wiretime import BusTiming

TIMING = BusTiming(500_000, 2_000_000)
TILING = p.Tiling(20, 12, 2, 2)  # small array: many transfers per second of test time


def rig(faults: FaultConfig, fd: bool = False, **sender: object):
    fmt = p.FrameFormat(fd=fd)
    core = EmulatorCore(TILING, TIMING, fmt, faults)
    link = SimulatedLink(core)
    return core, link, Sender(link, TILING, fmt, TIMING, SenderConfig(**sender))


faults_strategy = st.builds(
    FaultConfig,
    drop_rate=st.sampled_from([0.0, 0.01, 0.05, 0.2]),
    corrupt_rate=st.sampled_from([0.0, 0.01, 0.05, 0.2]),
    slow_boards=st.sampled_from(["", "1", "0,3"]),
    slow_delay_s=st.sampled_from([0.0, 0.005, 0.05]),
    dead_boards=st.sampled_from(["", "", "", "2"]),
    seed=st.integers(0, 2**31),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(faults=faults_strategy, fd=st.booleans(), bits=st.lists(st.integers(4, 8), min_size=1,
       max_size=4), seed=st.integers(0, 2**31))
def test_no_partial_or_corrupted_commit(faults: FaultConfig, fd: bool, bits: list[int],
                                        seed: int) -> None:
    _core, link, sender = rig(faults, fd=fd, max_retries=3)
    rng = np.random.default_rng(seed)
    sent: dict[int, np.ndarray] = {}
    results = []
    for b in bits:
        levels = rng.integers(0, 1 << b, (TILING.ny, TILING.nx)).astype(np.uint16)
        res = sender.apply(levels, b)
        sent[res.seq] = levels
        results.append((res, levels))
    link.settle()
    commits = [e for e in link.events if e.kind == "commit"]
    for ev in commits:
        # every state the boards ever switched to is one whole hologram that was sent, all
        # boards on the same sequence number and output state
        assert ev.consistent
        assert ev.seq in sent
        assert np.array_equal(ev.levels, sent[ev.seq])
    if faults.dead_boards:
        assert not commits
        assert all(not r.ok and "board 2: no ACK" in r.error for r, _ in results)
    for res, levels in results:
        if res.ok:  # a confirmed commit is what the boards drive right after it
            assert any(ev.seq == res.seq and np.array_equal(ev.levels, levels) for ev in commits)


def test_clean_bus_commits_every_hologram_without_retries() -> None:
    core, _link, sender = rig(FaultConfig())
    for bits in (8, 4, 6):
        levels = np.full((TILING.ny, TILING.nx), (1 << bits) - 1, np.uint16)
        res = sender.apply(levels, bits)
        assert res.ok and res.retries == 0
        assert np.array_equal(core.levels(), levels)
        assert sorted(res.commit_acks_ns) == [0, 1, 2, 3]


def test_dead_board_gives_a_clear_error_and_the_array_keeps_the_old_hologram() -> None:
    core, _link, sender = rig(FaultConfig(), max_retries=2)
    first = np.full((TILING.ny, TILING.nx), 7, np.uint16)
    assert sender.apply(first, 8).ok
    core.live = [b for b in core.boards if b.index != 1]  # board 1 dies now
    res = sender.apply(np.zeros_like(first), 8)
    assert not res.ok and res.retries == 2
    assert "after 2 retries" in res.error and "board 1: no ACK" in res.error
    assert all(np.array_equal(b.front_levels(), first[b.tile.y0:b.tile.y1, b.tile.x0:b.tile.x1])
               for b in core.boards)


def test_slow_board_within_margin_is_fine_beyond_it_fails_clearly() -> None:
    _, _, sender = rig(FaultConfig(slow_boards="3", slow_delay_s=0.005), ack_margin_s=0.02)
    levels = np.ones((TILING.ny, TILING.nx), np.uint16)
    res = sender.apply(levels, 8)
    assert res.ok and res.retries == 0
    # answers later than the deadline never count (they answer an earlier request)
    _, _, sender = rig(FaultConfig(slow_boards="3", slow_delay_s=0.03), ack_margin_s=0.02,
                       max_retries=2)
    res = sender.apply(levels, 8)
    assert not res.ok and res.retries == 2 and "board 3: no ACK" in res.error


def test_superseded_mid_transfer_is_never_committed_when_aborting() -> None:
    core, link, sender = rig(FaultConfig(), abort_superseded=True)
    old = np.full((TILING.ny, TILING.nx), 1, np.uint16)
    assert sender.apply(old, 8).ok
    calls = iter(range(10_000))
    res = sender.apply(np.full_like(old, 2), 8, superseded=lambda: next(calls) >= 5)
    link.settle()
    assert res.superseded and not res.ok
    assert np.array_equal(core.levels(), old)  # the boards still drive the previous one
    new = np.full_like(old, 3)
    assert sender.apply(new, 8).ok  # the next BEGIN discards the partial back buffers
    assert np.array_equal(core.levels(), new)


def test_superseded_is_finished_by_default() -> None:
    core, _, sender = rig(FaultConfig())
    levels = np.full((TILING.ny, TILING.nx), 5, np.uint16)
    res = sender.apply(levels, 8, superseded=lambda: True)
    assert res.ok and np.array_equal(core.levels(), levels)


def test_output_switch_off_and_on() -> None:
    core, _, sender = rig(FaultConfig())
    assert sender.apply(np.ones((TILING.ny, TILING.nx), np.uint16), 8).ok
    assert all(b.enabled for b in core.boards)
    assert sender.set_output(False).ok
    assert not any(b.enabled for b in core.boards)
    assert np.array_equal(core.levels(), np.ones((TILING.ny, TILING.nx)))  # buffers unchanged


def test_board_of_another_tiling_refuses() -> None:
    fmt = p.FrameFormat()
    core = EmulatorCore(p.Tiling(20, 12, 1, 2), TIMING, fmt)  # boards think 1 × 2
    link = SimulatedLink(core)
    sender = Sender(link, p.Tiling(20, 12, 2, 1), fmt, TIMING)  # gateway thinks 2 × 1
    res = sender.apply(np.zeros((12, 20), np.uint16), 8)
    assert not res.ok and "refused" in res.error


class FlakyBus:
    """A python-can-like bus whose first ``failures`` sends raise (ENOBUFS, bus-off ...), and
    whose receive queue starts with an error frame."""

    def __init__(self, failures: int, incoming: list) -> None:
        self.failures, self.sent, self.incoming = failures, [], list(incoming)

    def send(self, msg, timeout=None) -> None:
        if self.failures:
            self.failures -= 1
            raise can.CanOperationError("Transmit buffer full", error_code=105)
        self.sent.append(msg)

    def recv(self, timeout=None):
        return self.incoming.pop(0) if self.incoming else None

    def shutdown(self) -> None:
        pass


def test_refused_sends_are_retried_then_reported() -> None:
    cfg = BusConfig(send_retries=3, send_retry_wait_s=0.0)
    link = BusLink(FlakyBus(2, []), cfg)
    link.send(Frame(0x123, b"\x01"))  # two ENOBUFS, then through
    assert link.send_retries_used == 2 and len(link.bus.sent) == 1
    dead = BusLink(FlakyBus(100, []), cfg)
    sender = Sender(dead, TILING, p.FrameFormat(), TIMING, SenderConfig())
    res = sender.apply(np.zeros((TILING.ny, TILING.nx), np.uint16), 8)
    assert not res.ok and "bus error" in res.error and "after 3 retries" in res.error


def test_error_frames_are_counted_and_skipped() -> None:
    error = can.Message(is_error_frame=True)
    data = can.Message(arbitration_id=0x123, data=b"\x02", is_extended_id=False)
    link = BusLink(FlakyBus(0, [error, data]), BusConfig())
    assert link.recv(0.1) == Frame(0x123, b"\x02")
    assert link.error_frames == 1


def test_a_commit_that_brings_the_same_seq_back_is_still_a_new_state() -> None:
    """A restarted gateway starts again at seq 1, which the boards may already drive: the
    emulator must still see (and publish) the swap to the new levels."""
    core = EmulatorCore(TILING, TIMING, p.FrameFormat())
    link = SimulatedLink(core)
    first = np.full((TILING.ny, TILING.nx), 3, np.uint16)
    second = np.full((TILING.ny, TILING.nx), 9, np.uint16)
    assert Sender(link, TILING, p.FrameFormat(), TIMING).apply(first, 8).seq == 1
    res = Sender(link, TILING, p.FrameFormat(), TIMING).apply(second, 8)  # seq 1 again
    assert res.ok and res.seq == 1
    link.settle()
    commits = [e for e in link.events if e.kind == "commit"]
    assert len(commits) == 2 and np.array_equal(commits[-1].levels, second)


class LosesFirstReportLink(SimulatedLink):
    """A simulated link on which the gateway never hears board 1's first ACK."""

    def __init__(self, core: EmulatorCore) -> None:
        super().__init__(core)
        self.lost = 0
        self.sent_ids: list[int] = []

    def send(self, frame: Frame) -> None:
        self.sent_ids.append(frame.arbitration_id)
        super().send(frame)

    def recv(self, timeout_s: float) -> Frame | None:
        frame = super().recv(timeout_s)
        if frame is not None and frame.arbitration_id == p.ACK_BASE + 1 and not self.lost:
            self.lost += 1
            return None
        return frame


def test_a_lost_report_is_asked_for_with_check_and_the_hologram_commits() -> None:
    """Board 1's own report never reaches the gateway: after report_margin_s the gateway sends
    one CHECK, takes board 1's answer and commits, without a retry round."""
    fmt = p.FrameFormat()
    core = EmulatorCore(TILING, TIMING, fmt)
    link = LosesFirstReportLink(core)
    sender = Sender(link, TILING, fmt, TIMING, SenderConfig(report_margin_s=0.004))
    levels = np.full((TILING.ny, TILING.nx), 5, np.uint16)
    t0 = link.t_s
    res = sender.apply(levels, 8)
    assert res.ok and res.retries == 0 and link.lost == 1
    assert link.sent_ids.count(p.ID_CHECK) == 1
    assert set(res.buffer_acks_ns) == {0, 1, 2, 3}
    assert link.t_s - t0 >= 0.004  # it waited for the report before asking
    link.settle()
    assert np.array_equal([e for e in link.events if e.kind == "commit"][-1].levels, levels)


def test_the_link_reports_the_stamp_each_frame_went_to_the_bus_with() -> None:
    """A sender that measures a transfer from its first frame (tools.boardcheck) must start on
    the frame's own bus stamp, the link's clock that the board's answers are stamped on, not
    on the wall clock: with the sending thread kept off the CPU the two differ by that time
    (the loaded CI saw a transfer 26 % 'faster' than its wire)."""
    link = BusLink(FlakyBus(0, []), BusConfig(interface="remote"))
    link._lag_ns = 5_000_000  # the link's clock 5 ms behind: the thread was off the CPU
    before = time.time()
    link.send(Frame(0x123, b"\x01"))
    after = time.time()
    sent = link.bus.sent[-1]
    assert link.last_stamp_s == sent.timestamp
    # the stamp is the wall clock at the send less the link's lag (which a preemption of this
    # thread before the send may have grown: compare with the lag it had, not with 5 ms)
    lag_s = link._lag_ns * 1e-9
    assert lag_s >= 5e-3
    assert before - 1e-6 <= sent.timestamp + lag_s <= after + 1e-6
    link.send(Frame(0x124, b"\x02"), stamp_s=1234.5)
    assert link.last_stamp_s == 1234.5
