"""The simulated bus: one frame on the wire at a time, the next chosen by CAN arbitration.

A frame is *offered* to the bus at the moment its sender hands it over (the gateway's stamp,
a board's reply time). Whenever the wire is free, the frames offered by then compete and the
lowest identifier wins, as bitwise arbitration on a real bus does; the winner occupies the
wire for its wire time (:mod:`common.can.wiretime`, stuffing counted from its bits). If nothing
is waiting the wire idles until the next offer. So a board's report (identifier 0x080 + b)
goes out right after the frame on the wire, ahead of chunks the gateway queued earlier
(0x100 + i, 0x400 + i), and a gateway frame handed to an idle wire starts at its stamp.

Times are seconds on any monotonic clock; the caller decides when to ask (the emulator
process asks as real time passes, :class:`~common.can.simbus.SimulatedLink` on a virtual clock).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

from common.can.frame import Frame
from common.can.wiretime import BusTiming, frame_time_s


@dataclass(frozen=True)
class Transmission:
    """A frame that won the bus: on the wire from ``start_s`` to ``end_s``."""

    start_s: float
    end_s: float
    frame: Frame
    origin: Any  # what the caller offered it with (who sent it)


class BusClock:
    """The wire's state and the frames waiting for it."""

    def __init__(self, timing: BusTiming) -> None:
        self.timing = timing
        self.free_at = float("-inf")  # end of the frame on the wire
        self.busy_s = 0.0  # total wire time so far
        self.frames = 0
        self._waiting: list[tuple[float, int, Frame, Any]] = []  # (offered at, order, ...)
        self._order = itertools.count()

    def offer(self, t_s: float, frame: Frame, origin: Any = None) -> None:
        """``frame`` is handed to the bus at ``t_s`` (it may be in the past: a frame relayed
        late still competes from its stamp, as long as the wire has not been given away)."""
        self._waiting.append((t_s, next(self._order), frame, origin))

    def next_start(self) -> float | None:
        """When the next transmission starts (None: nothing waits)."""
        if not self._waiting:
            return None
        return max(self.free_at, min(w[0] for w in self._waiting))

    def start_next(self) -> Transmission:
        """Put the arbitration winner on the wire at :meth:`next_start`: of the frames
        offered by then, the lowest identifier (ties: the earliest offered)."""
        start = self.next_start()
        if start is None:
            raise RuntimeError("start_next: no frame is waiting for the bus")
        ready = [w for w in self._waiting if w[0] <= start]
        win = min(ready, key=lambda w: (w[2].arbitration_id, w[1]))
        self._waiting.remove(win)
        wire = frame_time_s(win[2], self.timing)
        self.free_at = start + wire
        self.busy_s += wire
        self.frames += 1
        return Transmission(start, self.free_at, win[2], win[3])

    @property
    def waiting(self) -> int:
        """Frames offered and not yet on the wire."""
        return len(self._waiting)
