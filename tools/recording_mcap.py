"""MCAP files of Zenoh samples: the one format ``tools.record`` writes and ``tools.replay`` reads.

A recording holds every sample seen under a key expression, as it travelled: key, Zenoh
encoding, payload bytes untouched, the time the recorder received it and (when the sample
carried one) its Zenoh timestamp. Layout inside the MCAP file:

- one channel per (key, encoding): topic = the Zenoh key, message encoding = the Zenoh encoding
  string (``application/msgpack;Detection/1``), schema named after the same encoding (no schema
  data: the catalogue in ``common.messages`` is the schema);
- message ``log_time`` = receive time (wall clock, ns), ``publish_time`` = the sample's Zenoh
  timestamp (ns) or the receive time when the sample had none, ``sequence`` = the sample's
  rank in the recording;
- chunks without compression (camera frames are noise-rich mono8 images that barely
  compress, and compressing 5 MB at 30 frames/s would cost a core) but with a CRC-32 over
  every chunk, flushed at least every ``flush_s`` so a recorder that is killed loses at most
  that much.

Reading is sequential and defensive: a truncated file (recorder killed, disk full) or a
corrupt one (flipped bytes: CRC mismatch, a record length that makes no sense) yields every
sample up to the last good chunk and then stops, with :class:`ReadReport` saying at which byte
and why. Nothing after the first bad byte is trusted.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Channel, Chunk, Footer, Message, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"  # first and last 8 bytes of every MCAP file

PROFILE = "acoustrap-zenoh"  # MCAP header profile: samples of the acoustrap Zenoh key space
LIBRARY = "acoustrap tools.record"
CHUNK_BYTES = 256 * 1024  # chunk target size: small ones bound what a kill loses
RECORD_LIMIT_BYTES = 256 * 1024 * 1024  # refuse records claiming more (corrupt length field)


class RecordingError(ValueError):
    """A recording could not be opened or written (names the file and the reason)."""


@dataclass(frozen=True)
class RecordedSample:
    """One Zenoh sample as recorded.

    Attributes:
        key: the Zenoh key expression it was published on.
        encoding: the Zenoh encoding string (``application/msgpack;Detection/1``).
        log_time_ns: wall-clock time (ns) at which the recorder received it.
        publish_time_ns: the sample's Zenoh timestamp (ns), or ``log_time_ns`` without one.
        payload: the payload bytes, unchanged.
    """

    key: str
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


class RecordingWriter:
    """Appends :class:`RecordedSample` s to an MCAP file (one thread at a time).

    ``close()`` writes the summary and footer; until then the file is readable up to the last
    flushed chunk (``flush()`` is called automatically every ``flush_s`` seconds of writes).
    """

    def __init__(
        self, path: str | Path, *, chunk_bytes: int = CHUNK_BYTES, flush_s: float = 0.5
    ) -> None:
        if chunk_bytes < 1024:
            raise RecordingError(f"chunk_bytes = {chunk_bytes}: must be at least 1024")
        if not flush_s > 0:
            raise RecordingError(f"flush_s = {flush_s}: must be positive (seconds)")
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write the recording: {exc}") from exc
        self._writer = Writer(
            self._file,
            chunk_size=chunk_bytes,
            compression=CompressionType.NONE,
            enable_crcs=True,
        )
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.samples = 0
        self.payload_bytes = 0
        self.closed = False

    def _channel(self, key: str, encoding: str) -> int:
        ident = self._channels.get((key, encoding))
        if ident is None:
            schema = self._schemas.get(encoding)
            if schema is None:
                schema = self._writer.register_schema(name=encoding, encoding="", data=b"")
                self._schemas[encoding] = schema
            ident = self._writer.register_channel(
                topic=key, message_encoding=encoding, schema_id=schema
            )
            self._channels[(key, encoding)] = ident
        return ident

    def write(self, sample: RecordedSample) -> None:
        """Append one sample (flushing the chunk when ``flush_s`` has passed)."""
        if self.closed:
            raise RecordingError(f"{self.path}: recording already closed")
        channel = self._channel(sample.key, sample.encoding)
        self._writer.add_message(
            channel_id=channel,
            log_time=sample.log_time_ns,
            publish_time=sample.publish_time_ns,
            data=sample.payload,
            sequence=self.samples % 2**32,
        )
        self.samples += 1
        self.payload_bytes += len(sample.payload)
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        """Write the chunk in progress and flush the file (readable up to here after a kill)."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    @property
    def file_bytes(self) -> int:
        """Bytes in the file so far."""
        return self._file.tell()

    def close(self) -> None:
        """Finish the file: last chunk, summary (channels, statistics, indexes), footer."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class ReadReport:
    """How far a read got. ``complete`` only when the footer was reached and every count the
    file states (statistics) matches what was read."""

    path: str
    samples: int = 0
    good_bytes: int = 0  # offset just after the last record read intact
    complete: bool = False
    error: str = ""
    channels: dict[str, str] = field(default_factory=dict)  # key -> encoding

    def describe(self) -> str:
        """One line for people: what was read and, when it stopped early, where and why."""
        if self.complete:
            return f"{self.path}: {self.samples} samples, complete"
        return (
            f"{self.path}: stopped after {self.samples} good samples at byte {self.good_bytes}: "
            f"{self.error}"
        )


class RecordingReader:
    """Iterates the samples of an MCAP recording in file order, stopping at the first damage.

    ``for s in reader: ...`` yields :class:`RecordedSample`; afterwards ``reader.report`` says
    whether the file was complete or where and why reading stopped. A file that is not MCAP
    at all raises :class:`RecordingError` when iteration starts.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording")
        with open(self.path, "rb") as fh:
            head = fh.read(len(MAGIC))
        if head != MAGIC[: len(head)] or not head:
            raise RecordingError(f"{self.path}: not an MCAP recording (starts {head[:8]!r})")
        self.report = ReadReport(path=str(self.path))

    def __iter__(self) -> Iterator[RecordedSample]:
        self.report = ReadReport(path=str(self.path))
        with open(self.path, "rb") as fh:
            yield from self._read(fh)

    def _read(self, fh: BinaryIO) -> Iterator[RecordedSample]:
        rep = self.report
        channels: dict[int, Channel] = {}
        stated: Statistics | None = None
        saw_footer = False
        reader = StreamReader(
            fh, emit_chunks=True, validate_crcs=False, record_size_limit=RECORD_LIMIT_BYTES
        )
        records = reader.records
        try:
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except InvalidMagic as exc:
                    if saw_footer:
                        rep.error = f"corrupt trailing magic after the footer: {exc}"
                        return
                    raise RecordingError(f"{self.path}: not an MCAP recording ({exc})") from exc
                except EndOfFile:
                    rep.error = "file ends inside a record or before the footer (truncated)"
                    return
                except struct.error as exc:
                    rep.error = f"record cut short (truncated file): {exc}"
                    return
                except Exception as exc:  # zlib, unicode, value errors on garbage bytes
                    rep.error = f"corrupt record: {type(exc).__name__}: {exc}"
                    return
                inner = [record]
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:
                        rep.error = f"corrupt chunk: {type(exc).__name__}: {exc}"
                        return
                batch: list[RecordedSample] = []
                bad = ""
                for rec in inner:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec
                        rep.channels[rec.topic] = rec.message_encoding
                    elif isinstance(rec, Message):
                        ch = channels.get(rec.channel_id)
                        if ch is None:
                            bad = f"message on channel {rec.channel_id}, which no record declared"
                            break
                        batch.append(
                            RecordedSample(
                                key=ch.topic,
                                encoding=ch.message_encoding,
                                log_time_ns=int(rec.log_time),
                                publish_time_ns=int(rec.publish_time),
                                payload=bytes(rec.data),
                            )
                        )
                    elif isinstance(rec, Statistics):
                        stated = rec
                    elif isinstance(rec, Footer):
                        saw_footer = True
                for s in batch:
                    yield s
                    rep.samples += 1
                if bad:
                    rep.error = f"corrupt data: {bad}"
                    return
                rep.good_bytes = fh.tell()
            if not saw_footer:
                rep.error = "file ends before the footer (truncated)"
                return
            if stated is not None and stated.message_count != rep.samples:
                rep.error = (
                    f"the file states {stated.message_count} messages but {rep.samples} were "
                    "read intact"
                )
                return
            rep.complete = True
        finally:
            records.close()


def read_all(path: str | Path) -> tuple[list[RecordedSample], ReadReport]:
    """Every good sample of a recording, and the report (tests, small files)."""
    reader = RecordingReader(path)
    samples = list(reader)
    return samples, reader.report
