"""The wall clock against the monotonic clock, read as one pair.

CAN stamps and message stamps are wall-clock (``time.time``) seconds; schedules run on the
monotonic clock. Converting one into the other needs the offset ``wall - monotonic`` at one
instant. Reading the two clocks in two statements does not give that: on a loaded machine the
thread can lose the GIL (or the CPU) between the reads for up to a switch interval (5 ms), and
the offset is then wrong by that pause — a frame would seem to have reached the bus before it
was sent, a wire time shorter than the bits on it. :func:`wall_minus_mono_ns` brackets the wall
reading between two monotonic ones and retries until the bracket is tight, so the offset is
right to half the bracket (a microsecond or two) whatever the load.
"""

from __future__ import annotations

import time

TIGHT_NS = 20_000  # a bracket this short (20 µs) is taken at once
TRIES = 8  # else the tightest of this many


def wall_minus_mono_ns() -> int:
    """``time.time_ns() - time.monotonic_ns()`` at one instant (ns), to half the tightest
    bracket of :data:`TRIES` readings (module docstring)."""
    best_gap, best = None, 0
    for _ in range(TRIES):
        m0 = time.monotonic_ns()
        wall = time.time_ns()
        m1 = time.monotonic_ns()
        gap = m1 - m0
        if best_gap is None or gap < best_gap:
            best_gap, best = gap, wall - (m0 + m1) // 2
        if gap <= TIGHT_NS:
            break
    return best


def mono_ns_of_wall_ns(wall_ns: int) -> int:
    """A wall-clock moment (ns) on the monotonic clock (ns)."""
    return wall_ns - wall_minus_mono_ns()


def mono_of_wall_s(wall_s: float) -> float:
    """A wall-clock moment (s) on the monotonic clock (s)."""
    return wall_s - wall_minus_mono_ns() * 1e-9


def wall_of_mono_s(mono_s: float) -> float:
    """A monotonic moment (s) on the wall clock (s)."""
    return mono_s + wall_minus_mono_ns() * 1e-9
