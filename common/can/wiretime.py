"""Wire time of CAN frames: exact bit counts of concrete frames, stuffing included.

The one wire-time model of the project (ARCHITECTURE §6). The FPGA emulator uses it to release
each frame when the wire would have delivered it, the gateway to bound how long an
acknowledgement may take, and the benchmark as the reference its measurements are held to.

Classic CAN (ISO 11898-1, base format, data frame)::

    SOF 1 | ID 11 | RTR 1 | IDE 1 | r0 1 | DLC 4 | DATA 8n | CRC 15 | CRC-del 1 | ACK 1 |
    ACK-del 1 | EOF 7 | IFS 3                                      = 47 + 8n bits unstuffed

Bit stuffing (a complementary bit after five equal bits) covers SOF..CRC, i.e. 34 + 8n bits
(54 + 8n with a 29-bit identifier). The worst case adds ⌊(34 + 8n − 1) / 4⌋ bits: an 8-byte
frame is 111 bits unstuffed and at most 135 bits (3-bit intermission counted in both). For a
concrete frame the CRC-15 (polynomial 0x4599) is computed from its bits and the stuff bits are
counted exactly.

CAN FD (ISO 11898-1:2015)::

    nominal phase: SOF | ID 11 | RRS | IDE | FDF | res | BRS
    data phase:    ESI | DLC 4 | DATA 8n | FSB | stuff count 4 | CRC 17 or 21 (+ fixed stuff
                   bits after every 4th bit of stuff count + CRC) | CRC-del
    nominal phase: ACK | ACK-del | EOF 7 | IFS 3

Dynamic stuffing covers SOF..DATA; the stuff count field holds the number of dynamic stuff bits
modulo 8, Gray-coded, with an even parity bit. CRC-17 (n ≤ 16) or CRC-21 (n > 16) covers SOF..DATA
including the dynamic stuff bits, then the stuff count; its register starts at 1 followed by
zeros. The CRC field then has fixed stuff bits: 6 with CRC-17, 7 with CRC-21. Where a dynamic
stuff bit would fall right after the last data bit, the first fixed stuff bit takes its place
(it is not inserted twice).

Bit-rate switch: the rate changes at the sample point of BRS and changes back at the sample
point of the CRC delimiter. The tail of BRS after its sample point and the head of the CRC
delimiter before its sample point add up to exactly one data-rate bit plus one nominal bit
whatever the sample point is (same sample point on both switches), so the model counts BRS as
a nominal bit and the CRC delimiter as a data bit: that total is exact.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from common.can.frame import Frame, fd_dlc

CRC15_POLY = 0x4599  # x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1
CRC17_POLY = 0x1685B  # CAN FD, data length ≤ 16 bytes
CRC21_POLY = 0x102899  # CAN FD, data length > 16 bytes

#: Bits after the CRC field that every frame carries: CRC delimiter, ACK slot, ACK delimiter,
#: 7-bit end of frame, 3-bit intermission.
_CLASSIC_TAIL_BITS = 1 + 1 + 1 + 7 + 3
#: Nominal-rate bits after an FD frame's CRC delimiter (ACK, ACK-del, EOF, IFS).
_FD_NOMINAL_TAIL_BITS = 1 + 1 + 7 + 3

_GRAY3 = (0b000, 0b001, 0b011, 0b010, 0b110, 0b111, 0b101, 0b100)


@dataclass(frozen=True)
class BusTiming:
    """Bit rates of a bus, bit/s. ``data_bitrate`` is used only by FD frames with BRS."""

    nominal_bitrate: int
    data_bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.nominal_bitrate <= 0:
            raise ValueError(f"nominal_bitrate = {self.nominal_bitrate!r}: must be > 0 bit/s")
        if self.data_bitrate is not None and self.data_bitrate < self.nominal_bitrate:
            raise ValueError(
                f"data_bitrate = {self.data_bitrate!r}: must be ≥ nominal_bitrate "
                f"{self.nominal_bitrate!r} bit/s"
            )


@dataclass(frozen=True)
class FrameBits:
    """Bit count of one frame on the wire, split by phase.

    ``nominal`` and ``data`` are the bits sent at the nominal and at the data bit rate (``data``
    is 0 for classic frames and FD frames without BRS); ``stuff`` is how many of them are
    (dynamic) stuff bits; ``fixed_stuff`` the FD CRC field's fixed stuff bits (also included in
    ``data`` or ``nominal``).
    """

    nominal: int
    data: int
    stuff: int
    fixed_stuff: int = 0

    @property
    def total(self) -> int:
        """All bits of the frame including the 3-bit intermission."""
        return self.nominal + self.data

    def seconds(self, timing: BusTiming) -> float:
        """Time on the wire, s."""
        t = self.nominal / timing.nominal_bitrate
        if self.data:
            if timing.data_bitrate is None:
                raise ValueError("frame uses bit-rate switch but the bus has no data_bitrate")
            t += self.data / timing.data_bitrate
        return t


# ---------------------------------------------------------------------------------------
# bit-level helpers


def bits_of(value: int, width: int) -> list[int]:
    """``value`` as ``width`` bits, most significant first."""
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def bytes_to_bits(data: bytes) -> list[int]:
    """Bytes as bits, each byte most significant bit first (CAN's transmit order)."""
    out: list[int] = []
    for b in data:
        out.extend(bits_of(b, 8))
    return out


def crc_bits(bits: Iterable[int], poly: int, width: int, init: int = 0) -> int:
    """CRC of a bit sequence by polynomial division, MSB first, no reflection, no final XOR
    (the way CAN computes its CRC-15/17/21)."""
    mask = (1 << width) - 1
    top = 1 << (width - 1)
    crc = init & mask
    for b in bits:
        feedback = (1 if crc & top else 0) ^ b
        crc = (crc << 1) & mask
        if feedback:
            crc ^= poly
    return crc


def count_stuff_bits(bits: list[int]) -> int:
    """Number of stuff bits CAN inserts into ``bits``: after five equal bits a complementary bit
    follows, and that stuff bit counts as the first bit of the next run."""
    stuff = 0
    run_bit = -1
    run_len = 0
    for b in bits:
        if b == run_bit:
            run_len += 1
        else:
            run_bit, run_len = b, 1
        if run_len == 5:
            stuff += 1
            run_bit, run_len = 1 - b, 1
    return stuff


def stuff_positions(bits: list[int]) -> list[int]:
    """Indices i of the unstuffed bits after which a stuff bit is inserted (see
    :func:`count_stuff_bits`)."""
    out: list[int] = []
    run_bit = -1
    run_len = 0
    for i, b in enumerate(bits):
        if b == run_bit:
            run_len += 1
        else:
            run_bit, run_len = b, 1
        if run_len == 5:
            out.append(i)
            run_bit, run_len = 1 - b, 1
    return out


def insert_stuff_bits(bits: list[int]) -> list[int]:
    """``bits`` with its stuff bits inserted (what the wire carries)."""
    out: list[int] = []
    run_bit = -1
    run_len = 0
    for b in bits:
        out.append(b)
        if b == run_bit:
            run_len += 1
        else:
            run_bit, run_len = b, 1
        if run_len == 5:
            out.append(1 - b)
            run_bit, run_len = 1 - b, 1
    return out


# ---------------------------------------------------------------------------------------
# classic frames


def _classic_header(frame: Frame) -> list[int]:
    """SOF .. DLC of a classic data frame."""
    n = len(frame.data)
    if frame.extended:
        ident = frame.arbitration_id
        # SOF, base id, SRR, IDE, extension, RTR, r1, r0, DLC
        return [0, *bits_of(ident >> 18, 11), 1, 1, *bits_of(ident & 0x3FFFF, 18), 0, 0, 0,
                *bits_of(n, 4)]
    return [0, *bits_of(frame.arbitration_id, 11), 0, 0, 0, *bits_of(n, 4)]


def classic_stuffed_region(frame: Frame) -> list[int]:
    """SOF .. CRC-15 of a classic frame, unstuffed: the bits bit stuffing applies to."""
    bits = _classic_header(frame) + bytes_to_bits(frame.data)
    return bits + bits_of(crc_bits(bits, CRC15_POLY, 15), 15)


def classic_unstuffed_bits(n_bytes: int, extended: bool = False) -> int:
    """Bits of a classic data frame without stuffing, intermission included (47 + 8n)."""
    _check_classic_length(n_bytes)
    return (67 if extended else 47) + 8 * n_bytes


def classic_worst_case_bits(n_bytes: int, extended: bool = False) -> int:
    """Upper bound of a classic data frame's bits with the most stuffing its length allows:
    unstuffed + ⌊(stuffable − 1) / 4⌋, stuffable = 34 + 8n (54 + 8n extended)."""
    stuffable = (54 if extended else 34) + 8 * n_bytes
    return classic_unstuffed_bits(n_bytes, extended) + (stuffable - 1) // 4


def _check_classic_length(n_bytes: int) -> None:
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic frame length = {n_bytes!r}: must lie in 0..8 bytes")


# ---------------------------------------------------------------------------------------
# FD frames


def _fd_arbitration(frame: Frame) -> list[int]:
    """SOF .. BRS of an FD frame (the nominal-rate part)."""
    brs = 1 if frame.brs else 0
    if frame.extended:
        ident = frame.arbitration_id
        # SOF, base id, SRR, IDE, extension, RRS, FDF, res, BRS
        return [0, *bits_of(ident >> 18, 11), 1, 1, *bits_of(ident & 0x3FFFF, 18), 0, 1, 0, brs]
    return [0, *bits_of(frame.arbitration_id, 11), 0, 0, 1, 0, brs]


def _fd_dynamic_region(frame: Frame) -> list[int]:
    """SOF .. DATA of an FD frame, unstuffed: the bits dynamic stuffing applies to."""
    return [*_fd_arbitration(frame), 0, *bits_of(fd_dlc(len(frame.data)), 4),
            *bytes_to_bits(frame.data)]


def fd_stuff_count_field(dynamic_stuff: int) -> list[int]:
    """The 4-bit stuff count field: Gray code of (count mod 8) and an even parity bit."""
    gray = bits_of(_GRAY3[dynamic_stuff % 8], 3)
    return [*gray, sum(gray) % 2]


def fd_crc(frame: Frame) -> tuple[int, int]:
    """(CRC value, CRC width) of an FD frame: CRC-17 or CRC-21 over SOF..DATA including the
    dynamic stuff bits, then the stuff count field; the register starts at 1 then zeros."""
    region = _fd_dynamic_region(frame)
    stuffed, dynamic = _fd_stuff(region)
    width, poly = (17, CRC17_POLY) if len(frame.data) <= 16 else (21, CRC21_POLY)
    crc = crc_bits(stuffed + fd_stuff_count_field(dynamic), poly, width, init=1 << (width - 1))
    return crc, width


def _fd_stuff(region: list[int]) -> tuple[list[int], int]:
    """Dynamic stuffing of SOF..DATA; a stuff bit due right after the last data bit is left to
    the fixed stuff bit that follows. Returns (stuffed bits, dynamic stuff count)."""
    stuffed = insert_stuff_bits(region)
    dynamic = len(stuffed) - len(region)
    positions = stuff_positions(region)
    if positions and positions[-1] == len(region) - 1:
        stuffed.pop()
        dynamic -= 1
    return stuffed, dynamic


def _fd_fixed_stuff(crc_width: int) -> int:
    """Fixed stuff bits of the FD CRC field: one before the stuff count and one after every
    4th bit of stuff count + CRC (6 with CRC-17, 7 with CRC-21)."""
    return 1 + (4 + crc_width - 1) // 4


# ---------------------------------------------------------------------------------------
# public model


def frame_bits(frame: Frame) -> FrameBits:
    """Exact bit count of ``frame`` on the wire (stuffing computed from its bits).

    Byte-table implementation of :func:`frame_bits_reference` (same result, a few times
    faster: the emulator computes it for every frame)."""
    n = len(frame.data)
    if not frame.is_fd:
        header = _classic_header(frame)
        crc = _crc15_fast(header, frame.data)
        state, stuff, _ = _stuff_walk(_START, header)
        state, k, _ = _stuff_bytes(state, frame.data)
        stuff += k
        _, k, _ = _stuff_walk(state, bits_of(crc, 15))
        stuff += k
        region = len(header) + 8 * n + 15
        return FrameBits(nominal=region + stuff + _CLASSIC_TAIL_BITS, data=0, stuff=stuff)
    arb = _fd_arbitration(frame)
    # stuff bits inserted after bit i < BRS index are nominal; from BRS on, data phase
    state, nominal_stuff, _ = _stuff_walk(_START, arb[:-1])
    state, k, last = _stuff_walk(state, [arb[-1], 0, *bits_of(fd_dlc(n), 4)])
    data_stuff = k
    if n:
        state, k, last = _stuff_bytes(state, frame.data)
        data_stuff += k
    if last:  # a stuff bit due after the last data bit is the first fixed stuff bit
        data_stuff -= 1
    width = 17 if n <= 16 else 21
    fixed = _fd_fixed_stuff(width)
    nominal = len(arb) + nominal_stuff + _FD_NOMINAL_TAIL_BITS
    data = 1 + 4 + 8 * n + data_stuff + fixed + 4 + width + 1  # ESI, DLC, data, CRC field, del
    stuff = nominal_stuff + data_stuff
    if frame.brs:
        return FrameBits(nominal=nominal, data=data, stuff=stuff, fixed_stuff=fixed)
    return FrameBits(nominal=nominal + data, data=0, stuff=stuff, fixed_stuff=fixed)


def frame_bits_reference(frame: Frame) -> FrameBits:
    """:func:`frame_bits` bit by bit, straight from the frame layout (the specification the
    fast version is tested against)."""
    if not frame.is_fd:
        region = classic_stuffed_region(frame)
        stuff = count_stuff_bits(region)
        return FrameBits(nominal=len(region) + stuff + _CLASSIC_TAIL_BITS, data=0, stuff=stuff)
    arb = _fd_arbitration(frame)
    region = _fd_dynamic_region(frame)
    positions = stuff_positions(region)
    if positions and positions[-1] == len(region) - 1:
        positions.pop()
    brs_index = len(arb) - 1
    nominal_stuff = sum(1 for pos in positions if pos < brs_index)
    data_stuff = len(positions) - nominal_stuff
    width = 17 if len(frame.data) <= 16 else 21
    fixed = _fd_fixed_stuff(width)
    nominal = len(arb) + nominal_stuff + _FD_NOMINAL_TAIL_BITS
    data = (len(region) - len(arb)) + data_stuff + fixed + 4 + width + 1  # + CRC delimiter
    if frame.brs:
        return FrameBits(nominal=nominal, data=data, stuff=len(positions), fixed_stuff=fixed)
    return FrameBits(nominal=nominal + data, data=0, stuff=len(positions), fixed_stuff=fixed)


# -- byte tables for frame_bits -----------------------------------------------------------------
# Stuffing state: 0 = nothing sent yet, 1 + 4·bit + (run − 1) = the last `run` bits were `bit`.
_START = 0


def _step(state: int, b: int) -> tuple[int, bool]:
    """One bit through the stuffing automaton: (next state, stuff bit inserted after it)."""
    if state and (state - 1) // 4 == b:
        run = (state - 1) % 4 + 2
    else:
        run = 1
    if run == 5:
        return 1 + 4 * (1 - b), True  # the stuff bit (complement) starts a run of 1
    return 1 + 4 * b + (run - 1), False


_STEP = [_step(state, b) for state in range(9) for b in (0, 1)]


def _stuff_walk(state: int, bits: list[int]) -> tuple[int, int, bool]:
    """Bits through the automaton: (state, stuff bits inserted, one inserted after the last)."""
    count, last = 0, False
    step = _STEP
    for b in bits:
        state, last = step[2 * state + b]
        count += last
    return state, count, last


def _build_stuff_table() -> list[tuple[int, int, bool]]:
    return [_stuff_walk(state, bits_of(byte, 8)) for state in range(9) for byte in range(256)]


_STUFF_TABLE = _build_stuff_table()


def _stuff_bytes(state: int, data: bytes) -> tuple[int, int, bool]:
    count, last = 0, False
    for byte in data:
        state, k, last = _STUFF_TABLE[state * 256 + byte]
        count += k
    return state, count, last


def _build_crc_table(poly: int, width: int) -> list[int]:
    mask = (1 << width) - 1
    out = []
    for i in range(256):
        crc = i << (width - 8)
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & mask if crc & (1 << (width - 1)) else (crc << 1) & mask
        out.append(crc)
    return out


_CRC15_TABLE = _build_crc_table(CRC15_POLY, 15)


def _crc15_fast(head: list[int], data: bytes) -> int:
    """CRC-15 of ``head`` bits then ``data`` bytes: bit by bit for the head, a byte table
    after (the bytes need not be byte-aligned in the frame: CRC is a running division)."""
    width = 15
    crc = crc_bits(head, CRC15_POLY, width, 0)
    mask = (1 << width) - 1
    table = _CRC15_TABLE
    shift = width - 8
    for byte in data:
        crc = ((crc << 8) & mask) ^ table[((crc >> shift) ^ byte) & 0xFF]
    return crc


def frame_time_s(frame: Frame, timing: BusTiming) -> float:
    """Time ``frame`` occupies the bus, s (intermission included)."""
    return frame_bits(frame).seconds(timing)


def frames_time_s(frames: Iterable[Frame], timing: BusTiming) -> float:
    """Back-to-back wire time of a frame sequence, s."""
    return sum(frame_time_s(f, timing) for f in frames)


def bulk_classic_time_range_s(n_bytes: int, bitrate: int) -> tuple[float, float]:
    """(no stuffing, worst-case stuffing) time to carry ``n_bytes`` of payload in classic 8-byte
    frames with 11-bit identifiers at ``bitrate`` bit/s, s. 2500 bytes at 500 kbit/s: 69-84 ms."""
    if n_bytes < 0:
        raise ValueError(f"n_bytes = {n_bytes!r}: must be ≥ 0")
    full, rest = divmod(n_bytes, 8)
    lo = full * classic_unstuffed_bits(8) + (classic_unstuffed_bits(rest) if rest else 0)
    hi = full * classic_worst_case_bits(8) + (classic_worst_case_bits(rest) if rest else 0)
    return lo / bitrate, hi / bitrate



def frame_time_bounds_s(frame: Frame, timing: BusTiming) -> tuple[float, float]:
    """(no stuffing, worst-case stuffing) wire time of a frame of ``frame``'s format and length,
    s: the bound the gateway uses to decide how long an acknowledgement may take."""
    n = len(frame.data)
    if not frame.is_fd:
        lo = classic_unstuffed_bits(n, frame.extended)
        hi = classic_worst_case_bits(n, frame.extended)
        return lo / timing.nominal_bitrate, hi / timing.nominal_bitrate
    arb = len(_fd_arbitration(frame))
    width = 17 if n <= 16 else 21
    nominal0 = arb + _FD_NOMINAL_TAIL_BITS
    data0 = 1 + 4 + 8 * n + _fd_fixed_stuff(width) + 4 + width + 1
    worst_nominal = (arb - 1) // 4  # stuff bits inserted before BRS
    worst_data = (arb + 1 + 4 + 8 * n - 1) // 4 - worst_nominal
    if frame.brs:
        lo_b = FrameBits(nominal=nominal0, data=data0, stuff=0)
        hi_b = FrameBits(nominal=nominal0 + worst_nominal, data=data0 + worst_data, stuff=0)
    else:
        lo_b = FrameBits(nominal=nominal0 + data0, data=0, stuff=0)
        hi_b = FrameBits(nominal=nominal0 + data0 + worst_nominal + worst_data, data=0, stuff=0)
    return lo_b.seconds(timing), hi_b.seconds(timing)
