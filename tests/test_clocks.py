"""The wall/monotonic offset is read as one pair: a pause between the reads (a lost GIL, a
preempted thread) does not shift it."""

from __future__ import annotations

import time

import pytest

from common import clocks


class PausingClocks:
    """Monotonic and wall clocks 1000 s apart that advance 1 µs per read, with ``pause_ns``
    inserted before the wall reading of the first ``paused`` brackets."""

    OFFSET_NS = 1_000_000_000_000

    def __init__(self, pause_ns: int, paused: int) -> None:
        self.t = 5_000_000_000
        self.pause_ns, self.paused, self.walls = pause_ns, paused, 0

    def monotonic_ns(self) -> int:
        self.t += 1_000
        return self.t

    def time_ns(self) -> int:
        if self.walls < self.paused:
            self.t += self.pause_ns
        self.walls += 1
        self.t += 1_000
        return self.t + self.OFFSET_NS


@pytest.mark.parametrize("paused", [0, 1, 3, clocks.TRIES])
def test_a_pause_between_the_reads_does_not_shift_the_offset(monkeypatch, paused) -> None:
    fake = PausingClocks(pause_ns=3_000_000, paused=paused)
    monkeypatch.setattr(clocks.time, "monotonic_ns", fake.monotonic_ns)
    monkeypatch.setattr(clocks.time, "time_ns", fake.time_ns)
    got = clocks.wall_minus_mono_ns()
    if paused < clocks.TRIES:  # a tight bracket was found: exact to the 1-µs read step
        assert abs(got - PausingClocks.OFFSET_NS) <= 1_000
    else:  # every bracket paused: wrong by at most half the pause, never by all of it
        assert abs(got - PausingClocks.OFFSET_NS) <= 1_500_000 + 1_000


def test_conversions_round_trip_and_agree_with_the_clocks() -> None:
    wall = time.time()
    mono = clocks.mono_of_wall_s(wall)
    assert abs(mono - time.monotonic()) < 0.05
    assert abs(clocks.wall_of_mono_s(mono) - wall) < 1e-5
    ns = time.time_ns()
    assert abs(clocks.mono_ns_of_wall_ns(ns) - time.monotonic_ns()) < 50_000_000
