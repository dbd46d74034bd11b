"""What one FPGA board does with the protocol's frames (docs/can-protocol.md, "Board").

A board holds a front buffer (what its outputs drive) and a back buffer (what is being
received). BEGIN resets the back buffer; chunks of the board's own index range fill it; the
chunk that completes it makes the board report the back buffer's CRC-32 by itself, once,
with BEGIN's tag; CHECK makes it report the back buffer's CRC-32 and whether it is complete
at any time (after a retransmission, or when a report went missing); COMMIT swaps
the buffers, but only if the back buffer is complete and belongs to the committed sequence
number, so a partial hologram can never reach the outputs. The FPGA emulator runs one
:class:`Board` per tile; real boards implement the same state machine in their logic.
"""

from __future__ import annotations

import numpy as np

from common.can import protocol as p


class Board:
    """One board's state machine. :meth:`handle` takes a decoded record and returns the ACK
    the board sends in reply (or None)."""

    def __init__(self, tiling: p.Tiling, index: int) -> None:
        self.tiling = tiling
        self.tile = tiling.tile(index)
        self.index = index
        self.enabled = False
        self.front = b""
        self.front_bits = 8
        self.front_seq = 0
        self.committed_once = False
        self.swaps = 0  # buffer swaps so far (a commit may bring the same seq back: wraps)
        self._receiving = False
        self._back = bytearray()
        self._back_seq = 0
        self._back_bits = 8
        self._back_fd = False
        self._got = bytearray()
        self._missing = 0
        self._report_tag = 0  # BEGIN's tag, echoed by the report of the completed buffer
        self._reported = True  # the completed buffer has been reported since BEGIN
        self._first = 0
        self._size = p.CLASSIC_CHUNK_BYTES
        self._nbytes = 0
        self.ignored = 0  # frames that did not apply in the current state (counted, no reply)

    # -- helpers --------------------------------------------------------------------------
    def _ack(self, kind: p.AckKind, flags: int, seq: int, tag: int, data: bytes) -> p.Ack:
        if self.enabled:
            flags |= p.FLAG_ENABLED
        return p.Ack(self.index, kind, flags, seq, tag, p.crc32(data))

    @property
    def missing(self) -> int:
        """Chunks of the current back buffer not received yet."""
        return self._missing if self._receiving else 0

    def _buffer_ack(self, tag: int) -> p.Ack:
        if not self._receiving:
            return self._ack(p.AckKind.BUFFER, 0, self._back_seq, tag, b"")
        body = bytes(self._back[: self._nbytes])
        flags = p.FLAG_COMPLETE if self._missing == 0 else 0
        return self._ack(p.AckKind.BUFFER, flags, self._back_seq, tag, body)

    def back_complete(self) -> bool:
        return self._receiving and self.missing == 0

    def front_levels(self) -> np.ndarray:
        """The committed levels of this tile, (rows, cols) uint16; zeros before any commit."""
        t = self.tile
        shape = (t.y1 - t.y0, t.x1 - t.x0)
        if not self.committed_once:
            return np.zeros(shape, np.uint16)
        return p.unpack_levels(self.front, t.n_elements, self.front_bits).reshape(shape)

    # -- the state machine ------------------------------------------------------------------
    def handle(self, rec: p.Record) -> p.Ack | None:
        """Apply one frame; return the ACK to send, if the frame asks for one."""
        if isinstance(rec, p.Chunk):
            return self._on_chunk(rec)
        if isinstance(rec, p.Begin):
            return self._on_begin(rec)
        if isinstance(rec, p.Check):
            return self._buffer_ack(rec.tag)
        if isinstance(rec, p.Commit):
            return self._on_commit(rec)
        if isinstance(rec, p.Output):
            self.enabled = rec.enable
            return self._ack(p.AckKind.OUTPUT, 0, self.front_seq, rec.tag, self.front)
        self.ignored += 1  # ACKs of other boards
        return None

    def _on_begin(self, rec: p.Begin) -> p.Ack | None:
        if (
            rec.boards_x != self.tiling.boards_x
            or rec.boards_y != self.tiling.boards_y
            or not p.MIN_BITS <= rec.bits <= p.MAX_BITS
        ):
            self._receiving = False
            return self._ack(p.AckKind.REFUSED, p.FLAG_ERROR, rec.seq, 0, b"")
        layout = p.Layout(self.tiling, rec.bits, rec.fd)
        self._receiving = True
        self._back_seq, self._back_bits, self._back_fd = rec.seq, rec.bits, rec.fd
        self._first = layout.first_chunk(self.index)
        self._size = layout.chunk_bytes
        self._nbytes = layout.n_bytes(self.index)
        n = layout.n_chunks(self.index)
        self._got = bytearray(n)
        self._missing = n
        self._back = bytearray(n * self._size)
        self._report_tag, self._reported = rec.tag, False
        return None

    def _on_chunk(self, rec: p.Chunk) -> p.Ack | None:
        """Store a chunk of this board's range; the one that completes the back buffer for the
        first time since BEGIN is answered with the report (BUFFER, BEGIN's tag)."""
        k = rec.index - self._first
        if not self._receiving or rec.fd != self._back_fd or not 0 <= k < len(self._got):
            self.ignored += 1
            return None
        self._back[k * self._size : (k + 1) * self._size] = rec.data
        if not self._got[k]:
            self._got[k] = 1
            self._missing -= 1
        if self._missing == 0 and not self._reported:
            self._reported = True
            return self._buffer_ack(self._report_tag)
        return None

    def _on_commit(self, rec: p.Commit) -> p.Ack:
        if self.back_complete() and rec.seq == self._back_seq:
            self.front = bytes(self._back[: self._nbytes])
            self.front_bits, self.front_seq = self._back_bits, self._back_seq
            self.committed_once = True
            self.swaps += 1
            self.enabled = rec.enable
            self._receiving = False
            return self._ack(p.AckKind.COMMITTED, p.FLAG_COMPLETE, self.front_seq, rec.tag,
                             self.front)
        if self.committed_once and rec.seq == self.front_seq and not self._receiving:
            # a repeated COMMIT (the gateway missed an ACK): already done, say so again
            self.enabled = rec.enable
            return self._ack(p.AckKind.COMMITTED, p.FLAG_COMPLETE, self.front_seq, rec.tag,
                             self.front)
        return self._ack(p.AckKind.COMMITTED, p.FLAG_ERROR, self.front_seq, rec.tag, self.front)
