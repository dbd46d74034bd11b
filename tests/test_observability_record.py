"""Record and replay: the MCAP format helper, truncated and corrupt files, playback timing, and
a real router + recorder + replayer round trip of every catalogue message."""

from __future__ import annotations

import itertools
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import messages as m
from tests.harness import REPO, RigProcesses, get_queue
from tests.message_examples import examples
from tools.recording_mcap import (
    RecordedSample,
    RecordingError,
    RecordingReader,
    RecordingWriter,
    read_all,
)
from tools.replay import KeyFilter, play

PY = sys.executable


def _samples(n: int, big_every: int = 0) -> list[RecordedSample]:
    out = []
    for i in range(n):
        size = 40_000 if big_every and i % big_every == 0 else 300
        out.append(RecordedSample(
            key=f"acoustrap/sim/test/{'HV'[i % 2]}/topic", encoding=f"application/x-test;{i % 3}",
            log_time_ns=1_000_000_000 + i * 1_000_000, publish_time_ns=1_000_000_000 + i,
            payload=bytes([i % 251]) * size + i.to_bytes(4, "little")))
    return out


def _write(path: Path, samples: list[RecordedSample]) -> bytes:
    with RecordingWriter(path, chunk_bytes=4096) as w:
        for s in samples:
            w.write(s)
    return path.read_bytes()


def test_round_trip_keeps_key_encoding_times_payload(tmp_path: Path) -> None:
    written = _samples(200, big_every=17)
    _write(tmp_path / "a.mcap", written)
    read, rep = read_all(tmp_path / "a.mcap")
    assert rep.complete and rep.error == ""
    assert read == written
    assert set(rep.channels) == {s.key for s in written}


def test_truncated_file_yields_a_prefix_and_says_where(tmp_path: Path) -> None:
    written = _samples(120, big_every=10)
    data = _write(tmp_path / "a.mcap", written)
    cut_file = tmp_path / "cut.mcap"
    previous = 0
    for cut in range(9, len(data), max(1, len(data) // 97)):
        cut_file.write_bytes(data[:cut])
        read, rep = read_all(cut_file)
        assert read == written[: len(read)], f"cut at {cut}: not a prefix"
        assert not rep.complete, f"cut at {cut}: a truncated file is not complete"
        assert "truncated" in rep.error, rep.error
        assert rep.good_bytes <= cut
        assert len(read) >= previous  # more file, never fewer samples
        previous = len(read)
    assert previous > 100  # the last cuts keep nearly everything


def test_corrupt_bytes_stop_at_the_last_good_chunk(tmp_path: Path) -> None:
    written = _samples(120, big_every=10)
    data = _write(tmp_path / "a.mcap", written)
    bad_file = tmp_path / "bad.mcap"
    stopped_early = 0
    for pos in range(40, len(data) - 200, max(1, len(data) // 61)):
        bad = bytearray(data)
        bad[pos] ^= 0x5A
        bad_file.write_bytes(bytes(bad))
        read, rep = read_all(bad_file)
        # never a wrong sample: whatever is read is exactly what was written
        assert read == written[: len(read)], f"flip at {pos}: a damaged sample got through"
        if not rep.complete:
            stopped_early += 1
            assert rep.error and str(rep.good_bytes) in rep.describe()
    assert stopped_early > 0.8 * len(range(40, len(data) - 200, max(1, len(data) // 61)))


def test_not_mcap_is_refused_with_the_file_name(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"definitely not a recording")
    with pytest.raises(RecordingError, match=r"x\.mcap: not an MCAP recording"):
        RecordingReader(p)
    with pytest.raises(RecordingError, match="no such recording"):
        RecordingReader(tmp_path / "missing.mcap")


class FakeClock:
    """A clock that advances only when the player waits."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class FakeStop:
    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock

    def is_set(self) -> bool:
        return False

    def wait(self, dt: float) -> bool:
        self.clock.t += dt
        return False


def test_play_keeps_recorded_gaps_scaled_by_speed() -> None:
    clock = FakeClock()
    samples = _samples(10)
    put_at: list[float] = []
    stats = play(samples, lambda s: put_at.append(clock()), speed=2.0, clock=clock,
                 stop=FakeStop(clock))  # type: ignore[arg-type]
    # recorded gaps are 1 ms; at speed 2 the puts are 0.5 ms apart
    gaps = [b - a for a, b in itertools.pairwise(put_at)]
    assert gaps == pytest.approx([0.0005] * 9)
    assert stats.samples == 10 and stats.max_late_s == 0.0


def test_play_filter_and_speed_zero() -> None:
    keep = KeyFilter(["acoustrap/sim/test/H/*"], [])
    got: list[RecordedSample] = []
    stats = play(_samples(10), got.append, speed=0.0, keep=keep)
    assert [s.key for s in got] == ["acoustrap/sim/test/H/topic"] * 5
    assert stats.skipped == 5
    with pytest.raises(ValueError, match="speed"):
        play([], got.append, speed=-1.0)
    with pytest.raises(RecordingError, match="--key"):
        KeyFilter(["a//b"])


def _run(argv: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([PY, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.mark.integration
def test_record_then_replay_every_catalogue_message(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    msgs = examples()
    sent: list[tuple[str, bytes, str]] = []
    with RigProcesses() as rig:
        rec = rig.spawn("record", [PY, "-m", "tools.record", "--connect", rig.endpoint,
                                   "--out", str(out), "--set", "progress_s=0.2"])
        rig.wait_alive("record", proc=rec)
        probe = rig.keys.topic("test", "probe")
        pub = rig.wait_subscribers(probe)  # the recorder's subscriber is routed
        for i, msg in enumerate(msgs):
            payload, enc = m.encode(msg)
            key = rig.keys.topic("test", type(msg).SCHEMA.lower())
            rig.put_raw(key, payload, enc)
            sent.append((key, payload, enc))
            time.sleep(0.01 if i % 2 else 0.03)
        pub.undeclare()
        # everything arrived once the recorder's status counts it
        deadline = time.monotonic() + 10
        while rig.status("record").counters.get("out", 0) < len(sent):
            assert time.monotonic() < deadline, "recorder did not write every sample"
            time.sleep(0.05)
        assert rec.stop(signal.SIGTERM) == 0, rec.log()
        assert "closed" in rec.log() and "samples" in rec.log()

    read, rep = read_all(out)
    assert rep.complete, rep.describe()
    assert [(s.key, s.payload, s.encoding) for s in read] == sent
    gaps = [(b.log_time_ns - a.log_time_ns) / 1e9 for a, b in itertools.pairwise(read)]
    assert all(g >= 0 for g in gaps)  # receive order and times
    # the sender slept 20 ms per message on average; receive times span most of that
    assert sum(gaps) >= 0.5 * 0.02 * (len(sent) - 1)

    info = _run(["-m", "tools.replay", "--info", str(out)])
    assert info.returncode == 0, info.stderr
    assert "acoustrap/sim/test/detection" in info.stdout and "complete" in info.stdout

    speed = 0.5
    with RigProcesses() as rig:
        q: queue.Queue = queue.Queue()
        sub = rig.session.declare_subscriber(
            f"{rig.keys.root}/test/*",
            lambda s: q.put((time.monotonic(), str(s.key_expr), s.payload.to_bytes(),
                             str(s.encoding))))
        rep_proc = rig.spawn("replay", [PY, "-m", "tools.replay", str(out), "--connect",
                                        rig.endpoint, "--wait-for", sent[0][0],
                                        "--speed", str(speed)])
        got = [get_queue(q, 20.0, f"replayed sample {i}") for i in range(len(sent))]
        assert rep_proc.popen.wait(20) == 0, rep_proc.log()
        sub.undeclare()
    assert [(k, p, e) for _, k, p, e in got] == sent  # same keys, payloads, encodings, order
    span = got[-1][0] - got[0][0]
    # original pacing, slowed by --speed: the recorded span / 0.5 (minus scheduling jitter)
    assert span >= 0.9 * sum(gaps) / speed, (span, sum(gaps))


@pytest.mark.integration
def test_replay_of_a_truncated_file_plays_the_good_part_and_exits_1(tmp_path: Path) -> None:
    written = []
    for i, msg in enumerate(examples() * 3):
        payload, enc = m.encode(msg)
        written.append(RecordedSample(key="acoustrap/sim/test/a", encoding=enc,
                                      log_time_ns=i * 1_000_000, publish_time_ns=0,
                                      payload=payload))
    full = tmp_path / "full.mcap"
    with RecordingWriter(full, chunk_bytes=2048) as w:
        for s in written:
            w.write(s)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    good, rep = read_all(cut)
    assert 0 < len(good) < len(written)
    with RigProcesses() as rig:
        q = rig.subscribe("acoustrap/sim/test/a")
        proc = rig.spawn("replay", [PY, "-m", "tools.replay", str(cut), "--connect",
                                    rig.endpoint, "--wait-for", "acoustrap/sim/test/a",
                                    "--speed", "0"])
        got = [get_queue(q, 20.0, "replayed sample") for _ in good]
        assert proc.popen.wait(20) == 1
        log = proc.log()
    assert [m.encode(g)[0] for g in got] == [s.payload for s in good]
    assert f"stopped after {len(good)} good samples at byte {rep.good_bytes}" in log
    assert "truncated" in log
    bad_arg = _run(["-m", "tools.replay", str(tmp_path / "nope.mcap")])
    assert bad_arg.returncode == 2 and "no such recording" in bad_arg.stderr
