"""``python -m tools.record --out FILE [--key EXPR] [--connect EP]``: record Zenoh samples to MCAP.

Records every sample published under a key expression (default ``acoustrap/<rig>/**``) with its
key, encoding, receive time, Zenoh timestamp and payload, unchanged, to an MCAP file
(:mod:`tools.recording_mcap`: one channel per key, the encoding as message encoding and schema
name). Camera frames (5 MB each) are recorded as they are.

The Zenoh callback only stamps the sample and hands it to a writer thread through a queue
bounded in bytes: the recorder never stalls the session; when the disk cannot keep up, new
samples are dropped and counted (``dropped`` in the status and the progress line) rather than
queued without limit. Progress (samples, MB, MB/s, queue, drops) is logged every
``progress_s``. SIGTERM/SIGINT finish the file (summary and footer) and exit 0; after a kill
the file still holds every chunk flushed so far (``flush_s``), which ``tools.replay`` reads.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from common.rig import ConfigError
from common.runtime import Service
from common.zsession import ZenohConfigError
from tools.recording_mcap import CHUNK_BYTES, RecordedSample, RecordingError, RecordingWriter


@dataclass(frozen=True)
class RecordConfig:
    """Recorder options (``--set field=value``)."""

    chunk_bytes: int = CHUNK_BYTES  # MCAP chunk target, bytes
    flush_s: float = 0.5  # longest time a received sample waits before reaching the file, s
    max_queue_bytes: int = 1024 * 1024 * 1024  # payload bytes waiting for the disk before drops
    progress_s: float = 2.0  # period of the progress line, s

    RULES = {  # noqa: RUF012 - validation table read by common.rig.build_config
        "chunk_bytes": (1024, 1 << 30),
        "flush_s": (0.01, 60.0),
        "max_queue_bytes": (1 << 20, 1 << 40),
        "progress_s": (0.1, 3600.0),
    }


def sample_time_ns(sample: zenoh.Sample, fallback_ns: int) -> int:
    """The sample's Zenoh timestamp in ns since the epoch, or ``fallback_ns`` without one."""
    ts = sample.timestamp
    if ts is None:
        return fallback_ns
    try:
        return int(ts.get_time().timestamp() * 1e9)
    except Exception:  # a timestamp this version cannot convert: keep the receive time
        return fallback_ns


class Recorder(Service):
    """Records every sample under ``--key`` to ``--out`` (MCAP)."""

    NAME = "record"
    CONFIG = RecordConfig
    TICK_S = 0.1

    def build_parser(self) -> argparse.ArgumentParser:
        p = super().build_parser()
        p.prog = "python -m tools.record"
        return p

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--out", required=True, help="MCAP file to write")
        parser.add_argument("--key", default=None,
                            help="key expression to record (default acoustrap/<rig>/**)")

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        self.key_expr = self.args.key or self.keys.everything()
        try:
            zenoh.KeyExpr(self.key_expr)
        except Exception as exc:
            raise RecordingError(f"--key = {self.key_expr!r}: not a key expression: {exc}") from exc
        self._queue: queue.Queue[RecordedSample | None] = queue.Queue()
        self._queued_bytes = 0
        self._qlock = threading.Lock()
        self._writer = RecordingWriter(
            self.args.out, chunk_bytes=self.cfg.chunk_bytes, flush_s=self.cfg.flush_s
        )
        self._writer_thread = threading.Thread(target=self._drain, name="mcap-writer",
                                               daemon=True)
        self._subscriber: Any = None
        self._t0 = time.monotonic()
        self._last_progress = self._t0
        self._last_bytes = 0

    # -- receive side (Zenoh thread: stamp and enqueue only) ---------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            self.count("ignored_delete")
            return
        payload = sample.payload.to_bytes()
        with self._qlock:
            if self._queued_bytes + len(payload) > self.cfg.max_queue_bytes:
                drop = True
            else:
                drop = False
                self._queued_bytes += len(payload)
        if drop:
            self.error(f"disk behind: dropped a sample on {sample.key_expr}", counter="dropped")
            return
        self.count("in")
        self._queue.put(
            RecordedSample(
                key=str(sample.key_expr),
                encoding=str(sample.encoding),
                log_time_ns=now,
                publish_time_ns=sample_time_ns(sample, now),
                payload=payload,
            )
        )

    # -- writer side -----------------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._writer.write(item)
                self.count("out")
            except Exception as exc:
                self.error(f"cannot write {self.args.out}: {type(exc).__name__}: {exc}",
                           counter="write_errors")
            finally:
                with self._qlock:
                    self._queued_bytes -= len(item.payload)

    # -- lifecycle -------------------------------------------------------------------------
    def setup(self) -> None:
        self._writer_thread.start()
        self._subscriber = self.session.declare_subscriber(self.key_expr, self._on_sample)
        self.log.info("recording %s to %s", self.key_expr, self.args.out)

    def progress(self) -> str:
        """One progress line: samples written, MB, write rate, queue and drops."""
        now = time.monotonic()
        written = self._writer.payload_bytes
        rate = (written - self._last_bytes) / max(now - self._last_progress, 1e-9)
        self._last_bytes, self._last_progress = written, now
        with self._qlock:
            queued = self._queued_bytes
        return (
            f"{self._writer.samples} samples, {written / 1e6:.1f} MB, {rate / 1e6:.1f} MB/s, "
            f"queued {queued / 1e6:.1f} MB, dropped {self.counters['dropped']}"
        )

    def tick(self) -> None:
        if time.monotonic() - self._last_progress >= self.cfg.progress_s:
            self.log.info("%s", self.progress())

    def details(self) -> Any:
        return {"out": str(self.args.out), "key": self.key_expr,
                "samples": self._writer.samples, "payload_bytes": self._writer.payload_bytes}

    def teardown(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
        self._queue.put(None)
        self._writer_thread.join()
        self._writer.close()
        self.log.info("closed %s: %s", self.args.out, self.progress())


def main(argv: list[str] | None = None) -> int:
    """Entry point; bad arguments exit 2 with the reason."""
    try:
        recorder = Recorder(argv)
    except RecordingError as exc:
        print(f"record: {exc}", file=sys.stderr)
        return 2
    except (ConfigError, ZenohConfigError) as exc:
        print(f"record: configuration error: {exc}", file=sys.stderr)
        return 2
    return recorder.run()


if __name__ == "__main__":
    sys.exit(main())
