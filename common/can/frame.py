"""A CAN frame as the protocol code sees it, independent of python-can.

The protocol, the board logic and the wire-time model work on :class:`Frame` so that they can
be tested and benchmarked in-process without a bus; :mod:`common.can.bus` converts to and from
``can.Message`` at the edge.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Data lengths a CAN FD frame can carry (ISO 11898-1:2015, DLC 0..15).
FD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_dlc(length: int) -> int:
    """DLC code (0..15) of an FD frame carrying exactly ``length`` bytes."""
    try:
        return FD_LENGTHS.index(length)
    except ValueError:
        raise ValueError(
            f"frame length {length!r} is not a valid CAN FD length {FD_LENGTHS}"
        ) from None


def fd_padded_length(length: int) -> int:
    """Smallest valid FD data length holding ``length`` bytes."""
    for n in FD_LENGTHS:
        if n >= length:
            return n
    raise ValueError(f"frame length {length!r} exceeds 64 bytes")


@dataclass(frozen=True, slots=True)
class Frame:
    """One data frame: 11-bit (or 29-bit when ``extended``) identifier and payload.

    ``is_fd`` selects the CAN FD format; ``brs`` (FD only) switches to the data bit rate for the
    data phase.
    """

    arbitration_id: int
    data: bytes
    is_fd: bool = False
    brs: bool = False
    extended: bool = False

    def __post_init__(self) -> None:
        limit = 0x1FFFFFFF if self.extended else 0x7FF
        if not 0 <= self.arbitration_id <= limit:
            raise ValueError(
                f"frame arbitration_id = {self.arbitration_id:#x}: outside 0..{limit:#x}"
            )
        n = len(self.data)
        if self.is_fd:
            fd_dlc(n)
        elif n > 8:
            raise ValueError(f"frame data length = {n}: a classic frame carries at most 8 bytes")
        if self.brs and not self.is_fd:
            raise ValueError("frame brs = True: bit-rate switch needs an FD frame")
