"""Fault injection for the FPGA emulator (and the in-process simulated bus).

Faults act on the simulated wire, so every receiver sees the same thing (as on a real CAN bus,
whose error signalling makes a frame reach all nodes or none):

- ``drop_rate``: a frame is lost (it still took its wire time);
- ``corrupt_rate``: one data byte is XORed with a random non-zero value, modelling damage the
  bus CRC did not catch (the protocol's CRC-8 / CRC-32 must);
- ``slow_boards`` answer ``slow_delay_s`` late; ``dead_boards`` never receive or answer.

Rates are per frame and apply to the gateway's frames and to the boards' ACKs alike.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import ClassVar

from common.can.frame import Frame
from common.rig import ConfigError


def parse_board_list(text: str, field: str, n_boards: int) -> frozenset[int]:
    """``"1,3"`` → {1, 3}; each entry must be a board index < ``n_boards`` (else
    :class:`~common.rig.ConfigError` naming the field)."""
    out: set[int] = set()
    for part in (s.strip() for s in text.split(",")):
        if not part:
            continue
        try:
            b = int(part)
        except ValueError:
            raise ConfigError(f"{field} = {text!r}: {part!r} is not a board index") from None
        if not 0 <= b < n_boards:
            raise ConfigError(f"{field} = {text!r}: board {b} outside 0..{n_boards - 1}")
        out.add(b)
    return frozenset(out)


@dataclass(frozen=True)
class FaultConfig:
    """What goes wrong on the emulated bus (all off by default)."""

    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    slow_boards: str = ""  # comma-separated board indices, e.g. "1,3"
    slow_delay_s: float = 0.0
    dead_boards: str = ""
    seed: int = 0

    RULES: ClassVar[dict[str, tuple[float, float]]] = {
        "drop_rate": (0.0, 1.0),
        "corrupt_rate": (0.0, 1.0),
        "slow_delay_s": (0.0, 60.0),
        "seed": (0, 2**63 - 1),
    }

    def __post_init__(self) -> None:
        for name in ("drop_rate", "corrupt_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"faults.{name} = {v!r}: must lie in [0, 1]")
        if self.slow_delay_s < 0:
            raise ConfigError(f"faults.slow_delay_s = {self.slow_delay_s!r}: must be ≥ 0 s")


class FaultInjector:
    """Applies a :class:`FaultConfig` frame by frame with its own seeded random generator."""

    def __init__(self, config: FaultConfig, n_boards: int) -> None:
        self.config = config
        self.rng = random.Random(config.seed)
        self.slow = parse_board_list(config.slow_boards, "faults.slow_boards", n_boards)
        self.dead = parse_board_list(config.dead_boards, "faults.dead_boards", n_boards)
        self.dropped = 0
        self.corrupted = 0

    def on_wire(self, frame: Frame) -> Frame | None:
        """The frame as the receivers get it: None when lost, or with one damaged byte."""
        c = self.config
        if c.drop_rate and self.rng.random() < c.drop_rate:
            self.dropped += 1
            return None
        if c.corrupt_rate and frame.data and self.rng.random() < c.corrupt_rate:
            self.corrupted += 1
            data = bytearray(frame.data)
            data[self.rng.randrange(len(data))] ^= self.rng.randrange(1, 256)
            return Frame(frame.arbitration_id, bytes(data), frame.is_fd, frame.brs, frame.extended)
        return frame

    def reply_delay_s(self, board: int) -> float:
        return self.config.slow_delay_s if board in self.slow else 0.0
