"""The wire-time model against hand-counted frames (ARCHITECTURE §6, common/can/wiretime.py).

Every expected number below was counted by hand from the frame layout written next to it; the
CRC-15 of a concrete frame is checked against an independent GF(2) long division written here.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.can import wiretime as w
from common.can.frame import Frame

NOMINAL_500K = w.BusTiming(500_000, 2_000_000)


def gf2_crc(bits: list[int], poly_with_top: int, width: int) -> int:
    """CRC as (M(x) · x^width) mod P(x) over GF(2), with M the message bits as an integer."""
    m = 0
    for b in bits:
        m = (m << 1) | b
    m <<= width
    top = poly_with_top.bit_length() - 1
    while m.bit_length() - 1 >= top:
        m ^= poly_with_top << (m.bit_length() - 1 - top)
    return m


def test_crc_check_values_of_the_catalogue() -> None:
    # reveng catalogue check values over ASCII "123456789", init 0
    msg = w.bytes_to_bits(b"123456789")
    assert w.crc_bits(msg, w.CRC15_POLY, 15) == 0x059E  # CRC-15/CAN
    assert w.crc_bits(msg, w.CRC17_POLY, 17) == 0x04F03  # CRC-17/CAN-FD
    assert w.crc_bits(msg, w.CRC21_POLY, 21) == 0x0ED841  # CRC-21/CAN-FD


def test_classic_bounds_of_an_8_byte_frame() -> None:
    # SOF 1 + ID 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 64 + CRC 15 + del 1 + ACK 1
    # + del 1 + EOF 7 + IFS 3 = 111; stuffable SOF..CRC = 98 bits, worst ⌊97 / 4⌋ = 24 → 135
    assert w.classic_unstuffed_bits(8) == 111
    assert w.classic_worst_case_bits(8) == 135
    # 0 bytes: 47 unstuffed, stuffable 34 → ⌊33 / 4⌋ = 8 → 55
    assert w.classic_unstuffed_bits(0) == 47
    assert w.classic_worst_case_bits(0) == 55
    # 29-bit identifier: + SRR + IDE(recessive) + 18 id bits + r1 = 20 more → 131 for 8 bytes
    assert w.classic_unstuffed_bits(8, extended=True) == 131


def test_2500_bytes_at_500_kbit_take_69_to_84_ms() -> None:
    # 312 full frames + one 4-byte frame: 312 · 111 + 79 = 34 711 bits → 69.42 ms;
    # worst 312 · 135 + (79 + ⌊65 / 4⌋ = 16) = 42 215 bits → 84.43 ms
    lo, hi = w.bulk_classic_time_range_s(2500, 500_000)
    assert lo == pytest.approx(34_711 / 500_000)
    assert hi == pytest.approx(42_215 / 500_000)
    assert 0.069 < lo < 0.070 and 0.084 < hi < 0.085


def test_all_zero_frame_hand_counted() -> None:
    # id 0x000, DLC 0: SOF..DLC are 19 zeros and the CRC-15 of an all-zero message is 0, so
    # SOF..CRC is 34 zeros. A stuff bit (1) follows every 5 zeros and breaks the run: after
    # zeros 5, 10, 15, 20, 25, 30 → 6 stuff bits. 47 + 6 = 53 bits.
    f = Frame(0x000, b"")
    assert w.classic_stuffed_region(f) == [0] * 34
    bits = w.frame_bits(f)
    assert (bits.stuff, bits.total) == (6, 53)
    assert w.frame_time_s(f, NOMINAL_500K) == pytest.approx(53 / 500_000)


def test_frame_0x7ef_ff_hand_counted() -> None:
    # SOF 0 | id 11111101111 | RTR 0 IDE 0 r0 0 | DLC 0001 | data 11111111 | CRC-15
    # idx 1-5 five 1s → stuff; idx 12-16 (RTR, IDE, r0, DLC 0 0) five 0s → stuff;
    # idx 18-22 (DLC's last 1 and four data 1s) → stuff; the rest of the data (4 ones after
    # the stuff 0) and the CRC 010100101001000 have no run of 5 → 3 stuff bits.
    # 47 + 8 + 3 = 58 bits.
    f = Frame(0x7EF, b"\xff")
    region = w.classic_stuffed_region(f)
    header = [0, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1] + [1] * 8
    assert region[:-15] == header
    assert w.bits_of(gf2_crc(header, 0xC599, 15), 15) == region[-15:]  # x^15 + 0x4599
    assert region[-15:] == [0, 1, 0, 1, 0, 0, 1, 0, 1, 0, 0, 1, 0, 0, 0]
    assert w.stuff_positions(region) == [5, 16, 22]
    assert w.frame_bits(f).total == 58


def test_frame_0x123_aa55_hand_counted() -> None:
    # SOF 0 | id 00100100011 | 0 0 0 | DLC 0010 | 10101010 01010101 | CRC 100000010011001
    # runs of 5: idx 12-16 (RTR IDE r0 and DLC 0 0) → stuff; CRC starts with 1 then six 0s
    # (idx 36-41, the last data bit is 1) → stuff after idx 40 → 2 stuff bits; 47 + 16 + 2 = 65
    f = Frame(0x123, b"\xaa\x55")
    region = w.classic_stuffed_region(f)
    assert w.bits_of(gf2_crc(region[:-15], 0xC599, 15), 15) == region[-15:]
    assert w.stuff_positions(region) == [16, 40]
    assert w.frame_bits(f).total == 65


def test_fd_empty_frame_hand_counted() -> None:
    # SOF 0 | id 0 ×11 | RRS 0 | IDE 0 | FDF 1 | res 0 | BRS 1 || ESI 0 | DLC 0000
    # 14 zeros: stuff after zeros 5 and 10 (both before BRS: nominal); ESI + DLC are 5 zeros
    # ending the dynamic region → that stuff bit is the first fixed stuff bit instead.
    # nominal: 17 + 2 stuff + ACK, ACK-del, EOF 7, IFS 3 (12) = 31
    # data: ESI 1 + DLC 4 + 6 fixed stuff + stuff count 4 + CRC-17 + CRC-del 1 = 33
    f = Frame(0x000, b"", is_fd=True, brs=True)
    bits = w.frame_bits(f)
    assert (bits.nominal, bits.data, bits.stuff, bits.fixed_stuff) == (31, 33, 2, 6)
    assert w.frame_time_s(f, NOMINAL_500K) == pytest.approx(31 / 500_000 + 33 / 2_000_000)


def test_fd_64_byte_frame_hand_counted() -> None:
    # id 0x400 = 10000000000: SOF 0, 1, then 10 id zeros + RRS + IDE = 12 zeros → stuff after
    # the 5th and the 10th (nominal, 2); FDF 1 res 0 BRS 1 ESI 0 DLC 1111 then 0x55 × 64
    # alternates, no further stuffing. nominal 17 + 2 + 12 = 31;
    # data 1 + 4 + 512 + 7 fixed (CRC-21) + 4 + 21 + 1 = 550 → 62 µs + 275 µs
    f = Frame(0x400, b"\x55" * 64, is_fd=True, brs=True)
    bits = w.frame_bits(f)
    assert (bits.nominal, bits.data, bits.stuff, bits.fixed_stuff) == (31, 550, 2, 7)
    assert w.frame_time_s(f, NOMINAL_500K) == pytest.approx(31 / 500_000 + 550 / 2_000_000)
    # without BRS the same bits all go at the nominal rate
    slow = Frame(0x400, b"\x55" * 64, is_fd=True, brs=False)
    assert w.frame_time_s(slow, NOMINAL_500K) == pytest.approx(581 / 500_000)


def test_fd_stuff_count_field_gray_and_parity() -> None:
    # Gray code of count mod 8, then even parity over those three bits
    table = {0: [0, 0, 0, 0], 1: [0, 0, 1, 1], 2: [0, 1, 1, 0], 3: [0, 1, 0, 1],
             4: [1, 1, 0, 0], 5: [1, 1, 1, 1], 6: [1, 0, 1, 0], 7: [1, 0, 0, 1], 9: [0, 0, 1, 1]}
    for count, field in table.items():
        assert w.fd_stuff_count_field(count) == field


def test_fd_crc_width_follows_length() -> None:
    assert w.fd_crc(Frame(0x10, bytes(16), is_fd=True, brs=True))[1] == 17
    assert w.fd_crc(Frame(0x10, bytes(20), is_fd=True, brs=True))[1] == 21


@settings(max_examples=200, deadline=None)
@given(ident=st.integers(0, 0x7FF), data=st.binary(min_size=0, max_size=8))
def test_classic_count_matches_inserted_stream_and_bounds(ident: int, data: bytes) -> None:
    f = Frame(ident, data)
    region = w.classic_stuffed_region(f)
    stuffed = w.insert_stuff_bits(region)
    # no six equal bits survive stuffing, and the count is what was inserted
    s = "".join(map(str, stuffed))
    assert "000000" not in s and "111111" not in s
    bits = w.frame_bits(f)
    assert len(stuffed) - len(region) == bits.stuff
    assert w.classic_unstuffed_bits(len(data)) <= bits.total <= w.classic_worst_case_bits(len(data))
    lo, hi = w.frame_time_bounds_s(f, NOMINAL_500K)
    assert lo <= w.frame_time_s(f, NOMINAL_500K) <= hi


@settings(max_examples=100, deadline=None)
@given(ident=st.integers(0, 0x7FF), n=st.sampled_from([0, 3, 8, 12, 16, 20, 32, 48, 64]),
       seed=st.integers(0, 2**32 - 1), brs=st.booleans())
def test_fd_frames_lie_within_bounds(ident: int, n: int, seed: int, brs: bool) -> None:
    import random

    data = random.Random(seed).randbytes(n)
    f = Frame(ident, data, is_fd=True, brs=brs)
    lo, hi = w.frame_time_bounds_s(f, NOMINAL_500K)
    assert lo <= w.frame_time_s(f, NOMINAL_500K) <= hi + 1e-12


def test_bad_frames_are_refused_with_the_field() -> None:
    with pytest.raises(ValueError, match="data length = 9"):
        Frame(0x10, bytes(9))
    with pytest.raises(ValueError, match="arbitration_id = 0x800"):
        Frame(0x800, b"")
    with pytest.raises(ValueError, match="not a valid CAN FD length"):
        Frame(0x10, bytes(13), is_fd=True)
    with pytest.raises(ValueError, match="brs"):
        Frame(0x10, b"", brs=True)
    with pytest.raises(ValueError, match="data_bitrate"):
        w.BusTiming(500_000, 100_000)


@settings(max_examples=300, deadline=None)
@given(ident=st.integers(0, 0x7FF), fd=st.booleans(), brs=st.booleans(), ext=st.booleans(),
       n=st.sampled_from([0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64]),
       fill=st.sampled_from(["zeros", "ones", "random"]), seed=st.integers(0, 2**32 - 1))
def test_byte_table_count_equals_the_bit_by_bit_reference(
    ident: int, fd: bool, brs: bool, ext: bool, n: int, fill: str, seed: int
) -> None:
    import random

    n = n if fd else min(n, 8)
    data = {"zeros": bytes(n), "ones": b"\xff" * n, "random": random.Random(seed).randbytes(n)}
    f = Frame(ident, data[fill], is_fd=fd, brs=fd and brs, extended=ext)
    assert w.frame_bits(f) == w.frame_bits_reference(f)


def test_timer_slack_is_tightened_for_the_calling_thread() -> None:
    """prctl(PR_SET_TIMERSLACK) on Linux; the value is readable back with PR_GET_TIMERSLACK."""
    import ctypes
    import sys
    import threading

    from services.fpga_emulator.timerslack import tighten_timer_slack

    if not sys.platform.startswith("linux"):
        assert tighten_timer_slack() is False
        return
    got: list[int] = []

    def probe() -> None:
        assert tighten_timer_slack(2000)
        got.append(ctypes.CDLL(None).prctl(30, 0, 0, 0, 0))  # PR_GET_TIMERSLACK

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    assert got == [2000]
    with pytest.raises(ValueError, match="slack_ns = 0"):
        tighten_timer_slack(0)


def test_bus_clock_arbitrates_between_nodes_and_keeps_each_nodes_order() -> None:
    """One frame at a time; when the wire frees, the lowest identifier among every node's
    first waiting frame wins (bitwise arbitration), whatever the order of the offers; a
    node's own frames never overtake each other (its CHECK stays behind its chunks); an idle
    wire starts a frame at the moment it is offered."""
    from common.can.busclock import BusClock

    timing = w.BusTiming(500_000)
    clock = BusClock(timing)
    chunk_a, chunk_b = Frame(0x100, bytes(8)), Frame(0x101, bytes(8))
    check, ack = Frame(0x012, bytes(3)), Frame(0x082, bytes(8))
    t_chunk = w.frame_time_s(chunk_a, timing)
    for f in (chunk_a, chunk_b, check):
        clock.offer(0.0, f, "gateway")
    first = clock.start_next()
    assert (first.frame, first.start_s, first.end_s) == (chunk_a, 0.0, t_chunk)
    clock.offer(first.end_s / 2, ack, 2, "board 2")  # offered while chunk_a is on the wire
    order = [clock.start_next() for _ in range(3)]
    # the board's ACK beats the gateway's waiting chunk; the gateway's CHECK (a lower
    # identifier than both) still follows the gateway's own chunk
    assert [t.frame for t in order] == [ack, chunk_b, check]
    assert order[0].origin == "board 2" and order[0].start_s == t_chunk
    assert order[1].start_s == order[0].end_s and order[2].start_s == order[1].end_s
    assert clock.next_start() is None and clock.waiting == 0
    clock.offer(1.0, chunk_a, "gateway")  # the wire idled meanwhile: starts at its offer
    assert clock.start_next().start_s == 1.0
    assert clock.frames == 5
    with pytest.raises(RuntimeError, match="no frame is waiting"):
        clock.start_next()
