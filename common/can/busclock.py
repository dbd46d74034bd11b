"""The simulated bus: one frame on the wire at a time, the next chosen by CAN arbitration.

A frame is *offered* to the bus by a node (the gateway, a board) at the moment the node hands
it over (the gateway's stamp, a board's reply time). Each node sends its own frames in the
order it offered them (a socketcan queue is first in, first out); whenever the wire is free,
the first waiting frame of every node that has one by then competes and the lowest identifier
wins, as bitwise arbitration on a real bus does. The winner occupies the wire for its wire
time (:mod:`common.can.wiretime`, stuffing counted from its bits). If nothing is waiting the
wire idles until the next offer. So a board's report (identifier 0x080 + b) goes out right
after the frame on the wire, ahead of chunks the gateway queued earlier (0x100 + i,
0x400 + i), but the gateway's CHECK or COMMIT never overtakes its own chunks (if it did, a
board could answer CHECK before a retransmitted chunk changed its buffer), and a frame handed
to an idle wire starts at its offer.

Times are seconds on any monotonic clock; the caller decides when to ask (the emulator
process asks as real time passes, :class:`~common.can.simbus.SimulatedLink` on a virtual clock).
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Hashable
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
    """The wire's state and the frames waiting for it, per node."""

    def __init__(self, timing: BusTiming) -> None:
        self.timing = timing
        self.free_at = float("-inf")  # end of the frame on the wire
        self.busy_s = 0.0  # total wire time so far
        self.frames = 0
        self._queues: dict[Hashable, deque[tuple[float, int, Frame, Any]]] = {}
        self._order = itertools.count()

    def offer(self, t_s: float, frame: Frame, node: Hashable, origin: Any = None) -> None:
        """``node`` hands ``frame`` to the bus at ``t_s`` (it may be in the past: a frame
        relayed late still competes from its stamp, as long as the wire has not been given
        away meanwhile); ``origin`` comes back with its :class:`Transmission`."""
        q = self._queues.setdefault(node, deque())
        if q and t_s < q[-1][0]:
            t_s = q[-1][0]  # a node's frames keep their order
        q.append((t_s, next(self._order), frame, origin))

    def next_start(self) -> float | None:
        """When the next transmission starts (None: nothing waits)."""
        heads = [q[0][0] for q in self._queues.values() if q]
        return max(self.free_at, min(heads)) if heads else None

    def start_next(self) -> Transmission:
        """Put the arbitration winner on the wire at :meth:`next_start`: of every node's first
        waiting frame offered by then, the lowest identifier (ties: the earliest offered)."""
        start = self.next_start()
        if start is None:
            raise RuntimeError("start_next: no frame is waiting for the bus")
        ready = [q for q in self._queues.values() if q and q[0][0] <= start]
        q = min(ready, key=lambda q: (q[0][2].arbitration_id, q[0][1]))
        _, _, frame, origin = q.popleft()
        wire = frame_time_s(frame, self.timing)
        self.free_at = start + wire
        self.busy_s += wire
        self.frames += 1
        return Transmission(start, self.free_at, frame, origin)

    @property
    def waiting(self) -> int:
        """Frames offered and not yet on the wire."""
        return sum(len(q) for q in self._queues.values())
