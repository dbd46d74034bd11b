"""The simulated bus clock: frames leave one after another at the wire's pace.

A frame handed to the bus at ``t`` is delivered at max(t, end of the previous frame) + its
wire time (:mod:`common.can.wiretime`, stuffing counted from its bits). One clock serves both
directions, first come first served: the emulated bus does not model arbitration by priority
(in this protocol only ACKs, sent after the gateway waits, share the bus with the gateway).
"""

from __future__ import annotations

from common.can.frame import Frame
from common.can.wiretime import BusTiming, frame_time_s


class BusClock:
    """Tracks when the wire becomes free; times in seconds on any monotonic clock."""

    def __init__(self, timing: BusTiming) -> None:
        self.timing = timing
        self.free_at = float("-inf")
        self.busy_s = 0.0  # total wire time so far
        self.frames = 0

    def deliver(self, t_s: float, frame: Frame) -> float:
        """Put ``frame`` on the wire at ``t_s`` (or when it frees up); return its delivery time."""
        wire = frame_time_s(frame, self.timing)
        end = max(t_s, self.free_at) + wire
        self.free_at = end
        self.busy_s += wire
        self.frames += 1
        return end
