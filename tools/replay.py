"""``python -m tools.replay FILE [--speed X] [--connect EP]``: put a recording back on Zenoh.

Every recorded sample goes back on its own key with its own encoding and payload bytes, at its
original pace (the gaps between receive times, divided by ``--speed``; ``--speed 0`` plays as
fast as the link takes it). With ``--key``/``--exclude`` only part of a recording is replayed:
e.g. ``--key 'acoustrap/sim/simulator/*/frame'`` pushes a run's camera frames through fresh
camera services and locator while leaving out the old detections. ``--wait-for KEY`` holds
playback until a subscriber matches KEY (so the first frames are not lost while a fresh system
connects). ``--info`` lists the recording's keys and counts without a Zenoh session.

A truncated or corrupt file is replayed up to its last good sample; then the tool says at which
byte it stopped and why, and exits 1. Publication uses congestion control BLOCK: a replay
reproduces what was recorded and does not drop samples at the transport.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from common.rig import ConfigError
from common.runtime import Service
from common.zsession import ZenohConfigError
from tools.recording_mcap import RecordedSample, RecordingError, RecordingReader


@dataclass
class PlaybackStats:
    """What a playback did: samples and bytes put, samples filtered out, worst lateness (s)."""

    samples: int = 0
    payload_bytes: int = 0
    skipped: int = 0
    max_late_s: float = 0.0
    wall_s: float = 0.0


class KeyFilter:
    """Keeps a key when it matches one of ``include`` (all keys when empty) and none of
    ``exclude`` (Zenoh key-expression semantics: ``*`` one chunk, ``**`` any)."""

    def __init__(self, include: list[str] | None = None, exclude: list[str] | None = None) -> None:
        self.include = [self._expr(e, "--key") for e in include or []]
        self.exclude = [self._expr(e, "--exclude") for e in exclude or []]
        self._cache: dict[str, bool] = {}

    @staticmethod
    def _expr(text: str, flag: str) -> zenoh.KeyExpr:
        try:
            return zenoh.KeyExpr(text)
        except Exception as exc:
            raise RecordingError(f"{flag} = {text!r}: not a key expression: {exc}") from exc

    def __call__(self, key: str) -> bool:
        hit = self._cache.get(key)
        if hit is None:
            k = zenoh.KeyExpr(key)
            hit = (not self.include or any(e.includes(k) for e in self.include)) and not any(
                e.includes(k) for e in self.exclude
            )
            self._cache[key] = hit
        return hit


def play(
    samples: Iterable[RecordedSample],
    put: Callable[[RecordedSample], None],
    *,
    speed: float = 1.0,
    keep: Callable[[str], bool] = lambda _key: True,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    on_progress: Callable[[PlaybackStats], None] | None = None,
) -> PlaybackStats:
    """Put ``samples`` in order, each when its recorded receive time is due.

    Sample j is due ``(log_time_j − log_time_first) / speed`` seconds (wall clock) after the
    first kept one; ``speed = 0`` puts them back to back. A sample that is already late is
    put at once and the lateness is recorded (``max_late_s``); the schedule does not slide, so
    the replay keeps the recording's total duration. ``stop`` ends playback early.
    """
    if not speed >= 0:
        raise ValueError(f"speed = {speed!r}: must be >= 0 (0 = as fast as possible)")
    stop = stop or threading.Event()
    stats = PlaybackStats()
    t_first_ns: int | None = None
    t_start = clock()
    for s in samples:
        if stop.is_set():
            break
        if not keep(s.key):
            stats.skipped += 1
            continue
        if t_first_ns is None:
            t_first_ns = s.log_time_ns
            t_start = clock()
        if speed > 0:
            due = t_start + (s.log_time_ns - t_first_ns) / 1e9 / speed
            wait = due - clock()
            if wait > 0:
                if stop.wait(wait):
                    break
            else:
                stats.max_late_s = max(stats.max_late_s, -wait)
        put(s)
        stats.samples += 1
        stats.payload_bytes += len(s.payload)
        if on_progress is not None:
            on_progress(stats)
    stats.wall_s = clock() - t_start
    return stats


def describe_recording(path: str) -> tuple[str, bool]:
    """A per-key table of a recording (count, bytes, encoding) and whether it is complete."""
    reader = RecordingReader(path)
    counts: Counter[str] = Counter()
    sizes: Counter[str] = Counter()
    first = last = None
    for s in reader:
        counts[s.key] += 1
        sizes[s.key] += len(s.payload)
        first = s.log_time_ns if first is None else first
        last = s.log_time_ns
    rep = reader.report
    lines = [f"{'key':60s} {'samples':>8s} {'MB':>9s}  encoding"]
    for key in sorted(counts):
        lines.append(f"{key:60s} {counts[key]:8d} {sizes[key] / 1e6:9.3f}  {rep.channels[key]}")
    span = 0.0 if first is None else (last - first) / 1e9
    lines.append(f"{sum(counts.values())} samples over {span:.3f} s")
    lines.append(rep.describe())
    return "\n".join(lines), rep.complete


class Replayer(Service):
    """Puts a recording back on its keys with its original timing and encodings."""

    NAME = "replay"
    TICK_S = None

    def build_parser(self) -> argparse.ArgumentParser:
        p = super().build_parser()
        p.prog = "python -m tools.replay"
        return p

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("file", help="MCAP recording (tools.record)")
        parser.add_argument("--speed", type=float, default=1.0,
                            help="playback speed factor (0: as fast as possible)")
        parser.add_argument("--key", action="append", default=[],
                            help="replay only keys matching this expression (repeatable)")
        parser.add_argument("--exclude", action="append", default=[],
                            help="do not replay keys matching this expression (repeatable)")
        parser.add_argument("--wait-for", action="append", default=[], metavar="KEY",
                            help="wait until a subscriber matches KEY before playing")
        parser.add_argument("--wait-timeout", type=float, default=20.0,
                            help="longest wait for --wait-for subscribers, s")
        parser.add_argument("--progress-s", type=float, default=2.0,
                            help="period of the progress line, s")
        parser.add_argument("--info", action="store_true",
                            help="list keys and counts, do not replay")

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        a = self.args
        if not a.speed >= 0:
            raise RecordingError(f"--speed = {a.speed!r}: must be >= 0 (0 = as fast as possible)")
        if not a.wait_timeout >= 0:
            raise RecordingError(f"--wait-timeout = {a.wait_timeout!r}: must be >= 0 (s)")
        self.reader = RecordingReader(a.file)
        self.keep = KeyFilter(a.key, a.exclude)
        self.stats = PlaybackStats()
        self.finished_ok = True
        self._publishers: dict[str, Any] = {}
        self._last_progress = time.monotonic()

    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._publishers[key] = pub
        return pub

    def _put(self, s: RecordedSample) -> None:
        self._publisher(s.key).put(s.payload, encoding=s.encoding)
        self.count("out")

    def _progress(self, stats: PlaybackStats) -> None:
        now = time.monotonic()
        if now - self._last_progress >= self.args.progress_s:
            self._last_progress = now
            self.log.info("replayed %d samples, %.1f MB, worst lateness %.3f s",
                          stats.samples, stats.payload_bytes / 1e6, stats.max_late_s)

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.args.wait_timeout
        for key in self.args.wait_for:
            pub = self._publisher(key)
            while not pub.matching_status.matching:
                if time.monotonic() > deadline or self.stop_event.is_set():
                    self.log.warning("no subscriber on %s after %.1f s: playing anyway", key,
                                     self.args.wait_timeout)
                    break
                time.sleep(0.02)

    def _play(self) -> None:
        try:
            self._wait_for_subscribers()
            self.state = "playing"
            self.stats = play(self.reader, self._put, speed=self.args.speed, keep=self.keep,
                              stop=self.stop_event, on_progress=self._progress)
            rep = self.reader.report
            stopped_by_user = self.stop_event.is_set()
            self.log.info("replayed %d samples (%.1f MB, %d filtered out) in %.2f s, "
                          "worst lateness %.3f s", self.stats.samples,
                          self.stats.payload_bytes / 1e6, self.stats.skipped,
                          self.stats.wall_s, self.stats.max_late_s)
            if not stopped_by_user and not rep.complete:
                self.finished_ok = False
                print(f"replay: {rep.describe()}", file=sys.stderr)
        except Exception as exc:
            self.finished_ok = False
            self.log.exception("replay failed")
            print(f"replay: {type(exc).__name__}: {exc}", file=sys.stderr)
        finally:
            self.state = "done"
            self.stop_event.set()

    def setup(self) -> None:
        self.spawn_thread(self._play, "replay")

    def details(self) -> Any:
        return {"file": self.args.file, "samples": self.stats.samples}

    def teardown(self) -> None:
        for pub in self._publishers.values():
            pub.undeclare()


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 when the whole file was replayed (or playback was stopped by a signal),
    1 when it stopped at damage in the file, 2 on bad arguments or an unreadable file."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        if "--info" in args:
            files = [a for a in args if not a.startswith("-")]
            if len(files) != 1:
                print("replay: --info takes exactly one FILE", file=sys.stderr)
                return 2
            table, complete = describe_recording(files[0])
            print(table)
            return 0 if complete else 1
        replayer = Replayer(args)
        rc = replayer.run()
    except RecordingError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    except (ConfigError, ZenohConfigError) as exc:
        print(f"replay: configuration error: {exc}", file=sys.stderr)
        return 2
    return rc if rc != 0 or replayer.finished_ok else 1


if __name__ == "__main__":
    sys.exit(main())
