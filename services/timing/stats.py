"""Sliding-window latency statistics and clock-offset estimation for the timing service."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np


class RollingStat:
    """Median, 90th percentile and count of the samples (s) seen in the last ``window_s``
    seconds (at most ``max_samples`` of them). Thread-safe."""

    def __init__(self, window_s: float, max_samples: int = 10_000) -> None:
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque(maxlen=max_samples)
        self._lock = threading.Lock()

    def add(self, value_s: float, now_s: float) -> None:
        with self._lock:
            self._samples.append((now_s, value_s))

    def summary(self, now_s: float) -> tuple[float, float, int] | None:
        """(median, p90, count) over the window, or None when it holds no sample."""
        with self._lock:
            while self._samples and self._samples[0][0] < now_s - self.window_s:
                self._samples.popleft()
            if not self._samples:
                return None
            values = np.fromiter((v for _, v in self._samples), float, len(self._samples))
        return float(np.median(values)), float(np.percentile(values, 90)), int(values.size)


@dataclass
class _Probe:
    offset_ns: int
    rtt_ns: int
    at_s: float


class ClockOffsets:
    """Offsets of other hosts' wall clocks relative to this host's, from round-trip probes.

    For a probe sent at local t0, answered with remote time tr, received at local t1, the
    offset estimate is tr − (t0 + t1)/2 with an uncertainty of ±RTT/2 (Cristian's method).
    Per host the estimate with the smallest RTT within the window wins, which discards
    probes delayed by scheduling or queueing.
    """

    def __init__(self, window_s: float = 60.0) -> None:
        self.window_s = window_s
        self._probes: dict[str, list[_Probe]] = {}
        self._lock = threading.Lock()

    def add_probe(self, host: str, t0_ns: int, remote_ns: int, t1_ns: int, now_s: float) -> None:
        rtt = t1_ns - t0_ns
        if rtt < 0:
            return
        offset = remote_ns - (t0_ns + t1_ns) // 2
        with self._lock:
            probes = [p for p in self._probes.get(host, []) if p.at_s >= now_s - self.window_s]
            probes.append(_Probe(offset, rtt, now_s))
            self._probes[host] = probes[-64:]

    def offset_ns(self, host: str) -> int:
        """Best offset estimate for ``host`` (0 for this host or an unknown one)."""
        with self._lock:
            probes = self._probes.get(host)
            if not probes:
                return 0
            return min(probes, key=lambda p: p.rtt_ns).offset_ns

    def all_offsets(self) -> dict[str, int]:
        with self._lock:
            hosts = list(self._probes)
        return {h: self.offset_ns(h) for h in hosts}

    def to_local(self, host: str, t_ns: int) -> int:
        """Convert a wall-clock time stamped on ``host`` to this host's clock."""
        return t_ns - self.offset_ns(host)
