"""Sliding-window statistics and Cristian clock-offset estimation of the timing service."""

from __future__ import annotations

import numpy as np
import pytest

from services.timing.stats import ClockOffsets, RollingStat


def test_rolling_stat_median_p90_and_window() -> None:
    s = RollingStat(window_s=10.0)
    assert s.summary(0.0) is None
    values = np.arange(1, 101) * 1e-3  # 1..100 ms
    for i, v in enumerate(values):
        s.add(float(v), now_s=i * 0.01)
    med, p90, n = s.summary(1.0)
    assert n == 100
    assert med == pytest.approx(np.median(values))
    assert p90 == pytest.approx(np.percentile(values, 90))
    # 10 s later all samples but those newer than the window have gone
    assert s.summary(1.0 + 10.0 - 0.5 + 0.001)[2] < 100
    assert s.summary(100.0) is None


def test_clock_offset_from_round_trips() -> None:
    """Remote clock ahead by 5 ms; probes with asymmetric delays: the smallest RTT wins and
    its estimate is within ±RTT/2 of the truth (Cristian's bound)."""
    true_offset = 5_000_000
    c = ClockOffsets()
    rng = np.random.default_rng(0)
    best_rtt = None
    for i in range(20):
        t0 = 1_000_000_000 + i * 10_000_000
        up, down = rng.integers(50_000, 2_000_000, size=2)  # ns
        remote = t0 + up + true_offset
        t1 = t0 + up + down
        c.add_probe("cam-pc", int(t0), int(remote), int(t1), now_s=float(i))
        rtt = up + down
        best_rtt = rtt if best_rtt is None else min(best_rtt, rtt)
    assert abs(c.offset_ns("cam-pc") - true_offset) <= best_rtt / 2
    assert c.offset_ns("unknown") == 0
    # a stamp from cam-pc converted to the local clock
    assert c.to_local("cam-pc", 10_000_000 + true_offset) == pytest.approx(
        10_000_000, abs=best_rtt / 2)


def test_negative_round_trip_is_ignored() -> None:
    c = ClockOffsets()
    c.add_probe("h", t0_ns=10, remote_ns=5, t1_ns=5, now_s=0.0)
    assert c.all_offsets() == {}
