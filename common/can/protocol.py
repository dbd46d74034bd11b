"""The acoustrap CAN protocol: identifiers, payload layouts, tiling, bit-packing, checksums.

The specification is ``docs/can-protocol.md``; ``common/can/acoustrap.dbc`` describes the same
frames for cantools and bus tools (generated from this module by :mod:`common.can.dbc`).

In short: the array of ``nx × ny`` elements is tiled over ``boards_x × boards_y`` FPGA boards.
Each board's phase levels (row-major inside its tile, ``bits`` bits each, packed MSB first) form
its *stream*; the streams, each padded to whole chunks, are cut into chunk frames whose
identifier is the chunk's index (``CHUNK_CLASSIC_BASE + i`` with 8 data bytes, or
``CHUNK_FD_BASE + i`` with 64 in CAN FD). A board takes the chunks of its own index range into
its back buffer. One hologram is: BEGIN (broadcast) → chunks → CHECK (broadcast) → one ACK per
board with the CRC-32 of its back buffer → COMMIT (broadcast, every board swaps front and back
buffer on the same frame) → one ACK per board with the CRC-32 of its front buffer. CHECK,
COMMIT and OUTPUT carry a request tag that the ACKs echo, so a late answer to an earlier
request is never taken for the answer to the current one.

Control frames and ACKs end with a CRC-8 of their other bytes so that a damaged control frame
is ignored rather than obeyed; chunks are protected end to end by the CRC-32 in the ACK.
Multi-byte fields are little-endian.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from common.can.frame import Frame

# ---------------------------------------------------------------------------------------
# identifiers (11-bit; lower wins arbitration)

ID_OUTPUT = 0x010  # broadcast: switch the drive outputs on/off without changing buffers
ID_BEGIN = 0x011  # broadcast: a new hologram starts; reset the back buffers
ID_CHECK = 0x012  # broadcast: every board reports its back buffer (ACK kind BUFFER)
ID_COMMIT = 0x013  # broadcast: swap buffers on every board at once (ACK kind COMMITTED)
ACK_BASE = 0x080  # board b acknowledges with ACK_BASE + b
CHUNK_CLASSIC_BASE = 0x100  # chunk i (8 data bytes) is CHUNK_CLASSIC_BASE + i
CHUNK_CLASSIC_COUNT = 0x300  # 0x100..0x3FF: up to 768 classic chunks (6144 bytes)
CHUNK_FD_BASE = 0x400  # chunk i (64 data bytes, CAN FD) is CHUNK_FD_BASE + i
CHUNK_FD_COUNT = 0x100  # 0x400..0x4FF: up to 256 FD chunks (16384 bytes)

MAX_BOARDS = 64
CLASSIC_CHUNK_BYTES = 8
FD_CHUNK_BYTES = 64
MIN_BITS, MAX_BITS = 4, 8  # phase depth the boards accept; 8 is the default

BEGIN_LEN, CHECK_LEN, COMMIT_LEN, OUTPUT_LEN, ACK_LEN = 7, 3, 4, 3, 8


class AckKind(IntEnum):
    """What an ACK answers (high nibble of its first byte)."""

    BUFFER = 1  # answer to CHECK: the back buffer
    COMMITTED = 2  # answer to COMMIT: the front buffer after the swap (or why not)
    OUTPUT = 3  # answer to OUTPUT: the output state
    REFUSED = 4  # answer to a BEGIN the board cannot follow (tiling or depth mismatch)


FLAG_COMPLETE = 0x1  # every chunk of the back buffer received (BUFFER) / swap done (COMMITTED)
FLAG_ENABLED = 0x2  # the drive outputs are on
FLAG_ERROR = 0x4  # the request was refused (see docs/can-protocol.md)


class ProtocolError(ValueError):
    """A frame that does not follow the protocol (unknown id, bad length, bad CRC-8, bad field);
    the message names the frame and the field."""


# ---------------------------------------------------------------------------------------
# checksums


def _crc8_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_CRC8 = _crc8_table()


def crc8(data: bytes) -> int:
    """CRC-8 (polynomial 0x07, init 0, no reflection: CRC-8/SMBUS). Detects every error burst
    of up to 8 bits, so any damage confined to one byte."""
    crc = 0
    for b in data:
        crc = _CRC8[crc ^ b]
    return crc


def crc32(data: bytes) -> int:
    """CRC-32 (IEEE 802.3, as zlib) of a board's buffer, carried in its ACK."""
    return zlib.crc32(data) & 0xFFFFFFFF


def _sealed(body: bytes) -> bytes:
    return body + bytes([crc8(body)])


def _unseal(frame: Frame, name: str, length: int) -> bytes:
    data = frame.data
    if len(data) != length:
        raise ProtocolError(
            f"{name} frame {frame.arbitration_id:#05x}: length {len(data)}, expected {length}"
        )
    if crc8(data[:-1]) != data[-1]:
        raise ProtocolError(f"{name} frame {frame.arbitration_id:#05x}: CRC-8 mismatch")
    return data[:-1]


# ---------------------------------------------------------------------------------------
# tiling and layout


@dataclass(frozen=True)
class Tile:
    """Board ``index``'s rectangle of elements: columns x0..x1-1, rows y0..y1-1."""

    index: int
    x0: int
    x1: int
    y0: int
    y1: int

    @property
    def n_elements(self) -> int:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


@dataclass(frozen=True)
class Tiling:
    """The array of ``nx × ny`` elements split into ``boards_x × boards_y`` boards.

    Board (bx, by) has index ``by * boards_x + bx`` (row-major like the elements) and covers
    columns ⌊bx·nx/boards_x⌋ .. ⌊(bx+1)·nx/boards_x⌋ − 1 (rows likewise), so uneven splits
    differ by at most one column or row."""

    nx: int
    ny: int
    boards_x: int
    boards_y: int

    def __post_init__(self) -> None:
        for name in ("nx", "ny", "boards_x", "boards_y"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"tiling {name} = {v!r}: must be a positive integer")
        if self.boards_x > self.nx or self.boards_y > self.ny:
            raise ValueError(
                f"tiling boards_x × boards_y = {self.boards_x} × {self.boards_y}: more boards than "
                f"columns × rows {self.nx} × {self.ny}"
            )
        if self.n_boards > MAX_BOARDS:
            raise ValueError(
                f"tiling boards_x × boards_y = {self.boards_x} × {self.boards_y} = {self.n_boards}"
                f" boards: the protocol addresses at most {MAX_BOARDS}"
            )

    @classmethod
    def from_rig(cls, rig: object) -> Tiling:
        """The tiling of a :class:`common.rig.RigConfig` (array.nx/ny, can.boards_x/y)."""
        return cls(rig.array.nx, rig.array.ny, rig.can.boards_x, rig.can.boards_y)  # type: ignore[attr-defined]

    @property
    def n_boards(self) -> int:
        return self.boards_x * self.boards_y

    def tile(self, index: int) -> Tile:
        """Board ``index``'s tile."""
        if not 0 <= index < self.n_boards:
            raise ValueError(f"board index = {index!r}: must lie in 0..{self.n_boards - 1}")
        by, bx = divmod(index, self.boards_x)
        return Tile(
            index,
            bx * self.nx // self.boards_x,
            (bx + 1) * self.nx // self.boards_x,
            by * self.ny // self.boards_y,
            (by + 1) * self.ny // self.boards_y,
        )

    def tiles(self) -> list[Tile]:
        return [self.tile(i) for i in range(self.n_boards)]


def stream_bytes(n_elements: int, bits: int) -> int:
    """Bytes of a board stream: ⌈n · bits / 8⌉."""
    return (n_elements * bits + 7) // 8


@dataclass(frozen=True)
class Layout:
    """Where every board's stream sits in the chunk sequence for one phase depth and format.

    ``chunk_bytes`` is 8 (classic) or 64 (FD); board b owns chunks
    ``first_chunk[b] .. first_chunk[b] + n_chunks[b] − 1``."""

    tiling: Tiling
    bits: int
    fd: bool

    def __post_init__(self) -> None:
        check_bits(self.bits)
        capacity = CHUNK_FD_COUNT if self.fd else CHUNK_CLASSIC_COUNT
        if self.total_chunks > capacity:
            raise ValueError(
                f"layout: {self.total_chunks} chunks of {self.chunk_bytes} bytes needed for "
                f"{self.tiling.nx}×{self.tiling.ny} elements at {self.bits} bits, but the "
                f"{'FD' if self.fd else 'classic'} chunk id range holds {capacity}"
            )

    @property
    def chunk_bytes(self) -> int:
        return FD_CHUNK_BYTES if self.fd else CLASSIC_CHUNK_BYTES

    def n_bytes(self, board: int) -> int:
        return stream_bytes(self.tiling.tile(board).n_elements, self.bits)

    def n_chunks(self, board: int) -> int:
        return math.ceil(self.n_bytes(board) / self.chunk_bytes)

    def first_chunk(self, board: int) -> int:
        return sum(self.n_chunks(b) for b in range(board))

    @property
    def total_chunks(self) -> int:
        return sum(self.n_chunks(b) for b in range(self.tiling.n_boards))

    @property
    def payload_bytes(self) -> int:
        """Bytes of phase data over all boards (without chunk padding)."""
        return sum(self.n_bytes(b) for b in range(self.tiling.n_boards))

    def chunk_id(self, chunk: int) -> int:
        return (CHUNK_FD_BASE if self.fd else CHUNK_CLASSIC_BASE) + chunk


def check_bits(bits: int) -> int:
    """Refuse a phase depth the boards do not take."""
    if isinstance(bits, bool) or not isinstance(bits, int) or not MIN_BITS <= bits <= MAX_BITS:
        raise ValueError(
            f"bits = {bits!r}: phase depth must be an integer in {MIN_BITS}..{MAX_BITS}"
        )
    return bits


# ---------------------------------------------------------------------------------------
# bit packing


def pack_levels(levels: np.ndarray, bits: int) -> bytes:
    """Pack levels (any shape, row-major) with ``bits`` bits each, MSB first, zero-padded to a
    whole byte. Levels must lie in 0 .. 2**bits − 1."""
    flat = np.asarray(levels).reshape(-1)
    if flat.size and (int(flat.min()) < 0 or int(flat.max()) >= 1 << bits):
        raise ValueError(
            f"levels: values {int(flat.min())}..{int(flat.max())} do not fit {bits} bits"
        )
    if bits == 8:
        return flat.astype(np.uint8).tobytes()
    shifts = np.arange(bits - 1, -1, -1, dtype=np.uint16)
    bitmat = ((flat.astype(np.uint16)[:, None] >> shifts) & 1).astype(np.uint8)
    return np.packbits(bitmat.reshape(-1)).tobytes()


def unpack_levels(data: bytes, n: int, bits: int) -> np.ndarray:
    """Inverse of :func:`pack_levels`: the first ``n`` levels (uint16)."""
    if len(data) < stream_bytes(n, bits):
        raise ValueError(f"stream of {len(data)} bytes holds fewer than {n} levels of {bits} bits")
    raw = np.frombuffer(bytes(data), dtype=np.uint8)
    if bits == 8:
        return raw[:n].astype(np.uint16)
    bitmat = np.unpackbits(raw)[: n * bits].reshape(n, bits).astype(np.uint16)
    weights = (1 << np.arange(bits - 1, -1, -1)).astype(np.uint16)
    return bitmat @ weights


def board_stream(levels: np.ndarray, tile: Tile, bits: int) -> bytes:
    """The packed stream of one board: its tile of ``levels[iy, ix]`` row-major."""
    return pack_levels(levels[tile.y0 : tile.y1, tile.x0 : tile.x1], bits)


# ---------------------------------------------------------------------------------------
# frame records


@dataclass(frozen=True)
class Begin:
    seq: int
    bits: int
    fd: bool
    boards_x: int
    boards_y: int
    tag: int  # request tag: each board's report of its complete back buffer echoes it


@dataclass(frozen=True)
class Check:
    seq: int
    tag: int  # request tag, echoed by every board's ACK: tells a fresh answer from a stale one


@dataclass(frozen=True)
class Commit:
    seq: int
    enable: bool
    tag: int


@dataclass(frozen=True)
class Output:
    enable: bool
    tag: int


@dataclass(frozen=True)
class Chunk:
    index: int
    data: bytes
    fd: bool


@dataclass(frozen=True)
class Ack:
    board: int
    kind: AckKind
    flags: int
    seq: int
    tag: int  # the tag of the request answered (0 for REFUSED, which answers a BEGIN)
    crc: int

    @property
    def complete(self) -> bool:
        return bool(self.flags & FLAG_COMPLETE)

    @property
    def enabled(self) -> bool:
        return bool(self.flags & FLAG_ENABLED)

    @property
    def error(self) -> bool:
        return bool(self.flags & FLAG_ERROR)


Record = Begin | Check | Commit | Output | Chunk | Ack


@dataclass(frozen=True)
class FrameFormat:
    """How frames go on this bus: CAN FD (64-byte chunks; ``brs`` for the data bit rate) or
    classic (8-byte chunks)."""

    fd: bool = False
    brs: bool = True

    def frame(self, arbitration_id: int, data: bytes) -> Frame:
        """A frame in this format; in FD, control frames and ACKs are FD frames too (padded
        lengths are not needed: all their lengths are valid FD lengths)."""
        if self.fd:
            return Frame(arbitration_id, data, is_fd=True, brs=self.brs)
        return Frame(arbitration_id, data)


def _seq(seq: int) -> int:
    if not 0 <= seq <= 255:
        raise ValueError(f"seq = {seq!r}: must lie in 0..255")
    return seq


def _tag(tag: int) -> int:
    if not 0 <= tag <= 255:
        raise ValueError(f"tag = {tag!r}: must lie in 0..255")
    return tag


def begin_frame(fmt: FrameFormat, seq: int, bits: int, tiling: Tiling, tag: int) -> Frame:
    """BEGIN: seq, bits, flags (bit0: FD chunks), boards_x, boards_y, tag, CRC-8."""
    flags = 1 if fmt.fd else 0
    body = bytes([_seq(seq), check_bits(bits), flags, tiling.boards_x, tiling.boards_y,
                  _tag(tag)])
    return fmt.frame(ID_BEGIN, _sealed(body))


def check_frame(fmt: FrameFormat, seq: int, tag: int) -> Frame:
    """CHECK: seq, tag, CRC-8."""
    return fmt.frame(ID_CHECK, _sealed(bytes([_seq(seq), _tag(tag)])))


def commit_frame(fmt: FrameFormat, seq: int, enable: bool, tag: int) -> Frame:
    """COMMIT: seq, enable (0/1), tag, CRC-8."""
    return fmt.frame(ID_COMMIT, _sealed(bytes([_seq(seq), 1 if enable else 0, _tag(tag)])))


def output_frame(fmt: FrameFormat, enable: bool, tag: int) -> Frame:
    """OUTPUT: enable (0/1), tag, CRC-8."""
    return fmt.frame(ID_OUTPUT, _sealed(bytes([1 if enable else 0, _tag(tag)])))


def ack_frame(fmt: FrameFormat, ack: Ack) -> Frame:
    """ACK of board b (id ACK_BASE + b): kind<<4 | flags, seq, tag, CRC-32 (LE), CRC-8."""
    body = bytes([(int(ack.kind) << 4) | (ack.flags & 0xF), _seq(ack.seq), _tag(ack.tag)])
    body += ack.crc.to_bytes(4, "little")
    return fmt.frame(ACK_BASE + ack.board, _sealed(body))


def chunk_frames(layout: Layout, fmt: FrameFormat, board: int, stream: bytes) -> list[Frame]:
    """The chunk frames carrying one board's ``stream`` (last one zero-padded to full length)."""
    size = layout.chunk_bytes
    first = layout.first_chunk(board)
    n = layout.n_chunks(board)
    if len(stream) != layout.n_bytes(board):
        raise ValueError(
            f"board {board} stream has {len(stream)} bytes, layout says {layout.n_bytes(board)}"
        )
    padded = stream + bytes(n * size - len(stream))
    return [
        fmt.frame(layout.chunk_id(first + k), padded[k * size : (k + 1) * size])
        for k in range(n)
    ]


def decode_frame(frame: Frame) -> Record:
    """Parse any protocol frame; raises :class:`ProtocolError` naming what is wrong."""
    fid = frame.arbitration_id
    if frame.extended:
        raise ProtocolError(f"frame {fid:#x}: extended identifiers are not part of the protocol")
    if CHUNK_CLASSIC_BASE <= fid < CHUNK_CLASSIC_BASE + CHUNK_CLASSIC_COUNT:
        if len(frame.data) != CLASSIC_CHUNK_BYTES:
            raise ProtocolError(f"chunk frame {fid:#05x}: length {len(frame.data)}, expected 8")
        return Chunk(fid - CHUNK_CLASSIC_BASE, bytes(frame.data), fd=False)
    if CHUNK_FD_BASE <= fid < CHUNK_FD_BASE + CHUNK_FD_COUNT:
        if len(frame.data) != FD_CHUNK_BYTES:
            raise ProtocolError(f"FD chunk frame {fid:#05x}: length {len(frame.data)}, expected 64")
        return Chunk(fid - CHUNK_FD_BASE, bytes(frame.data), fd=True)
    if ACK_BASE <= fid < ACK_BASE + MAX_BOARDS:
        b = _unseal(frame, "ACK", ACK_LEN)
        try:
            kind = AckKind(b[0] >> 4)
        except ValueError:
            raise ProtocolError(f"ACK frame {fid:#05x}: kind = {b[0] >> 4}: unknown") from None
        return Ack(fid - ACK_BASE, kind, b[0] & 0xF, b[1], b[2], int.from_bytes(b[3:7], "little"))
    if fid == ID_BEGIN:
        b = _unseal(frame, "BEGIN", BEGIN_LEN)
        if b[2] & ~1:
            raise ProtocolError(f"BEGIN frame: flags = {b[2]:#x}: unknown bits")
        return Begin(b[0], b[1], bool(b[2] & 1), b[3], b[4], b[5])
    if fid == ID_CHECK:
        b = _unseal(frame, "CHECK", CHECK_LEN)
        return Check(b[0], b[1])
    if fid == ID_COMMIT:
        b = _unseal(frame, "COMMIT", COMMIT_LEN)
        if b[1] > 1:
            raise ProtocolError(f"COMMIT frame: enable = {b[1]}: must be 0 or 1")
        return Commit(b[0], bool(b[1]), b[2])
    if fid == ID_OUTPUT:
        b = _unseal(frame, "OUTPUT", OUTPUT_LEN)
        if b[0] > 1:
            raise ProtocolError(f"OUTPUT frame: enable = {b[0]}: must be 0 or 1")
        return Output(bool(b[0]), b[1])
    raise ProtocolError(f"frame {fid:#05x}: identifier not used by the protocol")


class HologramFrames:
    """The chunk frames of one hologram, per board, with the CRC-32 each board's ACK must
    report. Board frames are packed when first asked for, so the first board's
    chunks can be on the wire while the others are still being packed.

    ``levels`` is the whole array (ny, nx)."""

    def __init__(self, layout: Layout, fmt: FrameFormat, seq: int, levels: np.ndarray) -> None:
        tiling = layout.tiling
        if levels.shape != (tiling.ny, tiling.nx):
            raise ValueError(f"levels shape = {levels.shape}: expected ({tiling.ny}, {tiling.nx})")
        self.layout, self.fmt, self.seq, self.levels = layout, fmt, seq, levels
        self._chunks: dict[int, list[Frame]] = {}
        self._crcs: dict[int, int] = {}

    def chunks(self, board: int) -> list[Frame]:
        """Board ``board``'s chunk frames."""
        if board not in self._chunks:
            stream = board_stream(self.levels, self.layout.tiling.tile(board), self.layout.bits)
            self._crcs[board] = crc32(stream)
            self._chunks[board] = chunk_frames(self.layout, self.fmt, board, stream)
        return self._chunks[board]

    def crc(self, board: int) -> int:
        """The CRC-32 of board ``board``'s stream."""
        self.chunks(board)
        return self._crcs[board]
