"""``python -m tools.boardcheck --bus socketcan|pcan|kvaser|remote [--channel C] ...``: a
conformance test of one FPGA board against the CAN protocol of ``docs/can-protocol.md``.

It plays the gateway towards board ``--board B`` (of the rig's tiling, ``--rig FILE``; the
rig's ``can`` section gives classic or FD and the bit rates) and checks what the board
answers, frame by frame, with the project's own protocol code (``common/can/protocol.py``)
and wire-time model (``common/can/wiretime.py``). Only board B's ACKs (id 0x080 + B) count;
other boards on the bus may answer, they are ignored. Cases (``--cases`` picks some):

- ``transfer``: BEGIN, the board's chunks, its own BUFFER report (BEGIN's tag, complete, the
  CRC-32 of its stream), COMMIT, COMMITTED (swap done, outputs on, CRC-32 of the front
  buffer); a repeated COMMIT is answered the same way without a second swap;
- ``transfer-4bit``: the same at the lowest phase depth (4 bits);
- ``crc-mismatch``: one byte of one chunk changed: the report is complete and carries the
  CRC-32 of the bytes received, not the expected one;
- ``dropped-chunk``: one chunk left out: no report; CHECK answers incomplete; a COMMIT is
  refused (error flag) and the front buffer stays the last committed one;
- ``retransmission``: the left-out chunk sent again completes the buffer: the board reports by
  itself (BEGIN's tag), CHECK agrees, COMMIT swaps;
- ``check``: CHECK is answered at any time, each answer with its own request's tag;
- ``watchdog-off``: what the gateway's watchdog sends (OUTPUT 0): outputs off, buffers kept;
  OUTPUT 1 brings them back (the board has no watchdog of its own in this protocol);
- ``bad-frames``: control frames with a wrong CRC-8 or length, an unknown identifier, a chunk
  outside the board's range, a COMMIT of another seq, BEGINs of another tiling or of 9 bits:
  ignored, refused with the error flag, or REFUSED, and nothing reaches the outputs.

Per case: PASS or FAIL with what differed; per transfer the measured time from the first
frame handed to the bus to the board's last ACK (its receive stamp) against the model's exact
wire time of the same frames. The board is left with its outputs off. Exit 0 when every case
passes, 1 otherwise, 2 on a bad command line or a bus that does not open.

On the simulated rig: ``--bus remote --port PORT`` against the FPGA emulator
(``deploy/launch/can_server.sh`` and ``fpga_emulator.sh``). Real boards: run it with the
array's drive supply off or the board on the bench (the transfer cases switch outputs on).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from common.can import protocol as p
from common.can.bus import INTERFACES, BusConfig, BusLink, open_bus
from common.can.frame import Frame
from common.can.wiretime import BusTiming, frames_time_s
from common.rig import ConfigError, load_rig


class CheckFailedError(AssertionError):
    """One expectation of a case did not hold (the message says which and what came)."""


@dataclass
class CaseResult:
    """The outcome of one case; times in seconds."""

    name: str
    passed: bool
    detail: str
    transfers: list[dict[str, float]] = field(default_factory=list)


def _ack_text(ack: p.Ack | None) -> str:
    if ack is None:
        return "nothing"
    flags = "".join(n for bit, n in ((p.FLAG_COMPLETE, "C"), (p.FLAG_ENABLED, "E"),
                                     (p.FLAG_ERROR, "X")) if ack.flags & bit) or "-"
    return (f"ACK {ack.kind.name} flags {flags} seq {ack.seq} tag {ack.tag} "
            f"crc {ack.crc:#010x}")


class BoardCheck:
    """Plays the gateway towards one board over a :class:`BusLink`."""

    def __init__(self, link: BusLink, tiling: p.Tiling, board: int, fmt: p.FrameFormat,
                 timing: BusTiming, margin_s: float = 0.1, seed: int = 1) -> None:
        self.link, self.tiling, self.board, self.fmt = link, tiling, board, fmt
        self.timing, self.margin_s = timing, margin_s
        self.rng = np.random.default_rng(seed)
        self.seq = 0
        self.tag = 0
        self.front_crc: int | None = None  # CRC-32 of what the last good commit put in front
        self.front_seq: int | None = None
        self.sent: list[Frame] = []  # frames of the current transfer, for the model
        self.got: list[Frame] = []  # board B's ACK frames of the current transfer
        self.t_first = 0.0
        self.last_stamp = 0.0
        self.foreign = 0  # frames from other nodes, ignored

    # -- frames ----------------------------------------------------------------------------
    def next_tag(self) -> int:
        self.tag = (self.tag + 1) % 256
        return self.tag

    def next_seq(self) -> int:
        self.seq = (self.seq + 1) % 256
        return self.seq

    def stream(self, bits: int) -> bytes:
        """A random stream of this board's tile at ``bits`` bits."""
        tile = self.tiling.tile(self.board)
        levels = self.rng.integers(0, 1 << bits, size=(tile.y1 - tile.y0, tile.x1 - tile.x0))
        return p.pack_levels(levels, bits)

    def chunks(self, layout: p.Layout, stream: bytes) -> list[Frame]:
        return p.chunk_frames(layout, self.fmt, self.board, stream)

    def begin(self, bits: int, seq: int | None = None, boards: tuple[int, int] | None = None,
              ) -> tuple[int, int, Frame]:
        """(seq, tag, BEGIN frame) for a new hologram."""
        seq = self.next_seq() if seq is None else seq
        tag = self.next_tag()
        tiling = self.tiling if boards is None else p.Tiling(
            max(self.tiling.nx, boards[0]), max(self.tiling.ny, boards[1]), *boards)
        if bits == p.MAX_BITS + 1:  # a depth the board must refuse: built by hand
            body = bytes([seq, bits, 1 if self.fmt.fd else 0, tiling.boards_x,
                          tiling.boards_y, tag])
            return seq, tag, self.fmt.frame(p.ID_BEGIN, body + bytes([p.crc8(body)]))
        return seq, tag, p.begin_frame(self.fmt, seq, bits, tiling, tag)

    # -- bus -------------------------------------------------------------------------------
    def start_transfer(self) -> None:
        self.sent, self.got = [], []
        self.link.resync()

    def send(self, frames: list[Frame]) -> None:
        """Hand ``frames`` to the bus (one batch on the emulated bus). The transfer's start
        is the first frame's own bus stamp, on the link's clock like the board's answers to
        it (the wall clock less the time this program was kept off the CPU: a start read from
        the wall clock made a loaded transfer look up to 26 % faster than the wire)."""
        first = not self.sent
        with self.link.batch():
            for fr in frames:
                self.link.send(fr)
                if first:
                    self.t_first, first = self.link.last_stamp_s, False
        self.sent.extend(frames)

    def window_s(self, acks: int = 1) -> float:
        """How long an answer may take: the worst case of what is queued (every frame of the
        transfer so far, at 135/111 of its exact time) plus ``acks`` ACKs, plus the margin."""
        ack = p.ack_frame(self.fmt, p.Ack(0, p.AckKind.BUFFER, 0, 0, 0, 0))
        queued = frames_time_s(self.sent, self.timing) * 135 / 111
        return queued + acks * frames_time_s([ack], self.timing) * 1.25 + self.margin_s

    def receive(self, within_s: float,
                want: Callable[[p.Ack], bool] | None = None) -> list[p.Ack]:
        """Board B's ACKs within ``within_s``; returns at the first one ``want`` accepts."""
        out: list[p.Ack] = []
        deadline = time.monotonic() + within_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return out
            got = self.link.recv_stamped(remaining)
            if got is None:
                return out
            frame, stamp = got
            if frame.arbitration_id != p.ACK_BASE + self.board:
                self.foreign += 1
                continue
            try:
                rec = p.decode_frame(frame)
            except p.ProtocolError as exc:
                raise CheckFailedError(f"board {self.board} sent a frame the protocol refuses: "
                                       f"{exc}") from exc
            if not isinstance(rec, p.Ack):
                continue
            self.got.append(frame)
            self.last_stamp = stamp
            out.append(rec)
            if want is not None and want(rec):
                return out

    def expect(self, what: str, kind: p.AckKind, tag: int, within_s: float | None = None,
               ) -> p.Ack:
        """The ACK of ``kind`` answering request ``tag``; CheckFailedError otherwise (or when
        another answer of board B comes first)."""
        within = self.window_s() if within_s is None else within_s
        acks = self.receive(within, lambda a: a.kind == kind and a.tag == tag)
        if not acks or acks[-1].kind != kind or acks[-1].tag != tag:
            extra = f" (got {', '.join(_ack_text(a) for a in acks)})" if acks else ""
            raise CheckFailedError(f"{what}: no {kind.name} ACK with tag {tag} within "
                                   f"{within * 1e3:.0f} ms{extra}")
        if len(acks) > 1:
            raise CheckFailedError(f"{what}: unexpected answers before it: "
                                   f"{', '.join(_ack_text(a) for a in acks[:-1])}")
        return acks[-1]

    def silence(self, what: str, within_s: float | None = None) -> None:
        """Board B must not answer within the window."""
        acks = self.receive(self.window_s() if within_s is None else within_s)
        if acks:
            raise CheckFailedError(f"{what}: expected no answer, got "
                                   f"{', '.join(_ack_text(a) for a in acks)}")

    def transfer_times(self, report_stamp: float, n_sent: int, n_got: int) -> dict[str, float]:
        """Measured and modelled durations of the current transfer (s). ``wire``: the first
        frame's hand-over to the board's own report (its bus stamp), against the exact wire
        time of BEGIN, the chunks and the report back to back: no host in between. ``total``:
        to the COMMITTED answer's stamp, against the wire time of every frame; the difference
        is the turnaround of this program (and, on the emulated bus, the emulation's delivery
        delay, which the gateway's link clock leaves out) and of the board."""
        wire_model = frames_time_s([*self.sent[:n_sent], *self.got[:n_got]], self.timing)
        model = frames_time_s([*self.sent, *self.got], self.timing)
        return {"measured_s": report_stamp - self.t_first, "model_s": wire_model,
                "total_measured_s": self.last_stamp - self.t_first, "total_model_s": model,
                "frames": len(self.sent) + len(self.got)}

    # -- expectations ----------------------------------------------------------------------
    @staticmethod
    def need(cond: bool, text: str) -> None:
        if not cond:
            raise CheckFailedError(text)

    def commit_ok(self, what: str, seq: int, crc: int) -> p.Ack:
        tag = self.next_tag()
        self.send([p.commit_frame(self.fmt, seq, True, tag)])
        ack = self.expect(what, p.AckKind.COMMITTED, tag)
        self.need(ack.complete and not ack.error and ack.seq == seq and ack.crc == crc
                  and ack.enabled,
                  f"{what}: expected COMMITTED flags C+E seq {seq} crc {crc:#010x}, got "
                  f"{_ack_text(ack)}")
        self.front_crc, self.front_seq = crc, seq
        return ack

    # -- cases -----------------------------------------------------------------------------
    def case_transfer(self, bits: int = 8) -> list[dict[str, float]]:
        layout = p.Layout(self.tiling, bits, self.fmt.fd)
        stream = self.stream(bits)
        crc = p.crc32(stream)
        self.start_transfer()
        seq, tag, begin = self.begin(bits)
        self.send([begin, *self.chunks(layout, stream)])
        ack = self.expect("own report after the last chunk", p.AckKind.BUFFER, tag)
        self.need(ack.complete and ack.seq == seq and ack.crc == crc,
                  f"own report: expected BUFFER flags C seq {seq} tag {tag} crc {crc:#010x}, "
                  f"got {_ack_text(ack)}")
        report = (self.last_stamp, len(self.sent), len(self.got))
        self.commit_ok("COMMIT", seq, crc)
        times = self.transfer_times(*report)
        # a repeated COMMIT (the gateway missed the answer) is answered again, idempotent
        self.start_transfer()
        self.commit_ok("repeated COMMIT", seq, crc)
        return [times]

    def case_crc_mismatch(self) -> None:
        layout = p.Layout(self.tiling, 8, self.fmt.fd)
        stream = bytearray(self.stream(8))
        good = p.crc32(bytes(stream))
        stream[len(stream) // 2] ^= 0x5A
        bad = p.crc32(bytes(stream))
        self.start_transfer()
        seq, tag, begin = self.begin(8)
        self.send([begin, *self.chunks(layout, bytes(stream))])
        ack = self.expect("own report of the damaged buffer", p.AckKind.BUFFER, tag)
        self.need(ack.complete and ack.seq == seq, f"report: expected complete seq {seq}, "
                                                   f"got {_ack_text(ack)}")
        self.need(ack.crc == bad and ack.crc != good,
                  f"report: CRC-32 {ack.crc:#010x}, expected the received bytes' {bad:#010x} "
                  f"(the intact stream's is {good:#010x})")

    def _partial(self) -> tuple[p.Layout, bytes, int, int, int, int]:
        """BEGIN and every chunk but one; returns layout, stream, crc, seq, BEGIN's tag and
        the index (within the board's chunks) of the chunk left out."""
        layout = p.Layout(self.tiling, 8, self.fmt.fd)
        stream = self.stream(8)
        crc = p.crc32(stream)
        self.start_transfer()
        seq, tag, begin = self.begin(8)
        frames = self.chunks(layout, stream)
        left_out = len(frames) // 2
        self.send([begin, *frames[:left_out], *frames[left_out + 1:]])
        return layout, stream, crc, seq, tag, left_out

    def _check_buffer(self, what: str, seq: int, complete: bool, crc: int | None) -> p.Ack:
        tag = self.next_tag()
        self.send([p.check_frame(self.fmt, seq, tag)])
        ack = self.expect(what, p.AckKind.BUFFER, tag)
        self.need(ack.complete == complete and ack.seq == seq and (crc is None or ack.crc == crc),
                  f"{what}: expected BUFFER {'complete' if complete else 'incomplete'} seq {seq}"
                  + (f" crc {crc:#010x}" if crc is not None else "") + f", got {_ack_text(ack)}")
        return ack

    def case_dropped_chunk(self) -> None:
        _, _, _, seq, _, _ = self._partial()
        self.silence("a buffer with a chunk missing is not reported")
        self._check_buffer("CHECK of the incomplete buffer", seq, complete=False, crc=None)
        tag = self.next_tag()
        self.send([p.commit_frame(self.fmt, seq, True, tag)])
        ack = self.expect("COMMIT of an incomplete buffer", p.AckKind.COMMITTED, tag)
        self.need(ack.error and not ack.complete,
                  f"COMMIT of an incomplete buffer must be refused (flag X), got {_ack_text(ack)}")
        if self.front_crc is not None:
            self.need(ack.crc == self.front_crc and ack.seq == self.front_seq,
                      f"front buffer changed: expected seq {self.front_seq} crc "
                      f"{self.front_crc:#010x} (the last commit), got {_ack_text(ack)}")

    def case_retransmission(self) -> None:
        layout, stream, crc, seq, tag, left_out = self._partial()
        self._check_buffer("CHECK before the retransmission", seq, complete=False, crc=None)
        self.send([self.chunks(layout, stream)[left_out]])
        ack = self.expect("own report when the retransmitted chunk completes the buffer",
                          p.AckKind.BUFFER, tag)
        self.need(ack.complete and ack.crc == crc,
                  f"own report: expected complete crc {crc:#010x}, got {_ack_text(ack)}")
        # a damaged chunk replaced by its retransmission: CHECK reports the corrected buffer
        frames = self.chunks(layout, stream)
        bad = bytearray(frames[0].data)
        bad[0] ^= 0xFF
        self.send([Frame(frames[0].arbitration_id, bytes(bad), frames[0].is_fd, frames[0].brs)])
        damaged = self._check_buffer("CHECK after a damaged chunk", seq, True, None)
        self.need(damaged.crc != crc, "CHECK after a damaged chunk: CRC-32 unchanged")
        self.send([frames[0]])
        self._check_buffer("CHECK after its retransmission", seq, complete=True, crc=crc)
        self.commit_ok("COMMIT after the retransmission", seq, crc)

    def case_check(self) -> None:
        self.start_transfer()
        seq = self.front_seq if self.front_seq is not None else self.seq
        t1, t2 = self.next_tag(), self.next_tag()
        self.send([p.check_frame(self.fmt, seq, t1), p.check_frame(self.fmt, seq, t2)])
        acks = self.receive(self.window_s(2), lambda a: a.tag == t2)
        tags = [a.tag for a in acks if a.kind == p.AckKind.BUFFER]
        self.need(tags == [t1, t2], f"two CHECKs (tags {t1}, {t2}): expected one BUFFER answer "
                                    f"each, in order; got {', '.join(map(_ack_text, acks))}")

    def case_watchdog_off(self) -> None:
        self.start_transfer()
        tag = self.next_tag()
        self.send([p.output_frame(self.fmt, False, tag)])
        ack = self.expect("OUTPUT 0 (the watchdog's off)", p.AckKind.OUTPUT, tag)
        self.need(not ack.enabled, f"OUTPUT 0: outputs still on: {_ack_text(ack)}")
        if self.front_crc is not None:
            self.need(ack.crc == self.front_crc, f"OUTPUT 0 changed the front buffer: "
                                                 f"{_ack_text(ack)}")
        tag = self.next_tag()
        self.send([p.output_frame(self.fmt, True, tag)])
        ack = self.expect("OUTPUT 1", p.AckKind.OUTPUT, tag)
        self.need(ack.enabled, f"OUTPUT 1: outputs not on: {_ack_text(ack)}")

    def case_bad_frames(self) -> None:
        layout = p.Layout(self.tiling, 8, self.fmt.fd)
        stream = self.stream(8)
        crc = p.crc32(stream)
        self.start_transfer()
        seq, tag, begin = self.begin(8)
        self.send([begin, *self.chunks(layout, stream)])
        self.expect("own report", p.AckKind.BUFFER, tag)

        def damaged(frame: Frame) -> Frame:
            data = bytearray(frame.data)
            data[-1] ^= 0xFF  # the CRC-8
            return Frame(frame.arbitration_id, bytes(data), frame.is_fd, frame.brs)

        t = self.next_tag()
        self.send([damaged(p.commit_frame(self.fmt, seq, True, t))])
        self.silence("COMMIT with a wrong CRC-8 is ignored")
        self.send([damaged(p.check_frame(self.fmt, seq, self.next_tag())),
                   damaged(p.output_frame(self.fmt, False, self.next_tag())),
                   self.fmt.frame(p.ID_CHECK, p.check_frame(self.fmt, seq, self.next_tag())
                                  .data[:-1]),  # too short
                   self.fmt.frame(0x7F0, bytes(8))])  # an identifier the protocol does not use
        self.silence("CHECK / OUTPUT with a wrong CRC-8, a short CHECK, an unknown id")
        # a chunk of another board's range (or past the end) must not touch this buffer
        other = (layout.first_chunk(self.board) + layout.n_chunks(self.board)) % (
            layout.total_chunks + 1)
        self.send([self.fmt.frame(layout.chunk_id(other), bytes(layout.chunk_bytes))])
        self._check_buffer("CHECK after the ignored frames", seq, complete=True, crc=crc)
        t = self.next_tag()
        self.send([p.commit_frame(self.fmt, (seq + 1) % 256, True, t)])
        ack = self.expect("COMMIT of another seq", p.AckKind.COMMITTED, t)
        self.need(ack.error, f"COMMIT of another seq must be refused (flag X): {_ack_text(ack)}")
        if self.front_crc is not None:
            self.need(ack.crc == self.front_crc, f"COMMIT of another seq changed the front "
                                                 f"buffer: {_ack_text(ack)}")
        for label, kw in (("another tiling", {"boards": (self.tiling.boards_x + 1,
                                                         self.tiling.boards_y)}),
                          ("9 bits", {"bits": p.MAX_BITS + 1})):
            s, _, fr = self.begin(kw.get("bits", 8), boards=kw.get("boards"))
            self.send([fr])
            acks = self.receive(self.window_s(), lambda a: a.kind == p.AckKind.REFUSED)
            self.need(bool(acks) and acks[-1].kind == p.AckKind.REFUSED and acks[-1].error
                      and acks[-1].seq == s,
                      f"BEGIN of {label}: expected REFUSED (flag X) seq {s}, got "
                      f"{', '.join(map(_ack_text, acks)) or 'nothing'}")

    CASES: tuple[str, ...] = ("transfer", "transfer-4bit", "crc-mismatch", "dropped-chunk",
                              "retransmission", "check", "watchdog-off", "bad-frames")

    def run(self, name: str) -> CaseResult:
        """Run one case; never raises for a board that misbehaves (the result says how)."""
        method = {"transfer": lambda: self.case_transfer(8),
                  "transfer-4bit": lambda: self.case_transfer(4),
                  "crc-mismatch": self.case_crc_mismatch,
                  "dropped-chunk": self.case_dropped_chunk,
                  "retransmission": self.case_retransmission, "check": self.case_check,
                  "watchdog-off": self.case_watchdog_off,
                  "bad-frames": self.case_bad_frames}[name]
        try:
            transfers = method() or []
        except CheckFailedError as exc:
            self.drain()
            return CaseResult(name, False, str(exc))
        return CaseResult(name, True, "as specified", transfers)

    def drain(self) -> None:
        """Let late answers of a failed case go by before the next one."""
        self.receive(self.margin_s)

    def switch_off(self) -> bool:
        """Leave the board's outputs off (OUTPUT 0); True when it confirmed."""
        self.start_transfer()
        tag = self.next_tag()
        try:
            self.send([p.output_frame(self.fmt, False, tag)])
            ack = self.expect("final OUTPUT 0", p.AckKind.OUTPUT, tag)
        except (CheckFailedError, Exception):
            return False
        return not ack.enabled


# ---------------------------------------------------------------------------------------
# Command line


def _report_line(res: CaseResult) -> str:
    text = f"{'PASS' if res.passed else 'FAIL'}  {res.name:<15} {res.detail}"
    for t in res.transfers:
        excess = (t["measured_s"] / t["model_s"] - 1) * 100 if t["model_s"] else 0.0
        text += (f"\n      wire time to the report {t['measured_s'] * 1e3:6.2f} ms measured, "
                 f"{t['model_s'] * 1e3:6.2f} ms model ({excess:+.1f} %); to COMMITTED "
                 f"{t['total_measured_s'] * 1e3:6.2f} ms ({t['total_model_s'] * 1e3:.2f} ms on "
                 f"the wire), {t['frames']} frames")
    return text


def main(argv: list[str] | None = None) -> int:
    """Entry point (``python -m tools.boardcheck``)."""
    ap = argparse.ArgumentParser(prog="python -m tools.boardcheck",
                                 description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bus", required=True, choices=INTERFACES, help="python-can interface")
    ap.add_argument("--channel", default=None,
                    help="socketcan: can0; pcan: PCAN_USBBUS1; kvaser: 0; remote: the server's "
                         "channel (default acoustrap)")
    ap.add_argument("--host", default="127.0.0.1", help="remote: the CAN server's host")
    ap.add_argument("--port", type=int, default=54701, help="remote: the CAN server's port")
    ap.add_argument("--rig", default=None, help="rig TOML (tiling, FD, bit rates)")
    ap.add_argument("--rig-set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--board", type=int, default=0, help="index of the board under test")
    ap.add_argument("--cases", default=",".join(BoardCheck.CASES),
                    help=f"comma-separated subset of {', '.join(BoardCheck.CASES)}")
    ap.add_argument("--margin-s", type=float, default=0.1,
                    help="added to the worst-case wire time before an answer counts as missing")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the results here")
    args = ap.parse_args(argv)

    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in BoardCheck.CASES]
    if unknown or not cases:
        print(f"boardcheck: --cases = {args.cases!r}: unknown {', '.join(unknown) or 'none'}; "
              f"choose from {', '.join(BoardCheck.CASES)}", file=sys.stderr)
        return 2
    if not 0.0 < args.margin_s <= 10.0:
        print(f"boardcheck: --margin-s = {args.margin_s}: must lie in (0, 10] s",
              file=sys.stderr)
        return 2
    try:
        rig = load_rig(args.rig, args.rig_set)
        tiling = p.Tiling.from_rig(rig)
        if not 0 <= args.board < tiling.n_boards:
            raise ConfigError(f"--board = {args.board}: the rig has boards "
                              f"0..{tiling.n_boards - 1}")
        channel = args.channel or {"socketcan": "can0", "pcan": "PCAN_USBBUS1",
                                   "kvaser": "0"}.get(args.bus, "acoustrap")
        cfg = BusConfig(interface=args.bus, channel=channel, host=args.host, port=args.port)
        bus = open_bus(cfg, rig.can.fd, rig.can.nominal_bitrate, rig.can.data_bitrate)
    except (ConfigError, ValueError) as exc:
        print(f"boardcheck: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the interface's own error (no such device, no server)
        print(f"boardcheck: cannot open the {args.bus} bus {channel}: {type(exc).__name__}: "
              f"{exc}", file=sys.stderr)
        return 2
    link = BusLink(bus, cfg)
    timing = BusTiming(rig.can.nominal_bitrate, rig.can.data_bitrate if rig.can.fd else None)
    check = BoardCheck(link, tiling, args.board, p.FrameFormat(fd=rig.can.fd), timing,
                       margin_s=args.margin_s)
    print(f"boardcheck: board {args.board} of {tiling.boards_x}×{tiling.boards_y} on {args.bus} "
          f"{channel}, {'CAN FD' if rig.can.fd else 'classic CAN'} "
          f"{rig.can.nominal_bitrate // 1000} kbit/s"
          + (f" / {rig.can.data_bitrate // 1000} kbit/s" if rig.can.fd else ""), flush=True)
    results: list[CaseResult] = []
    try:
        for name in cases:
            res = check.run(name)
            results.append(res)
            print(_report_line(res), flush=True)
        off = check.switch_off()
    finally:
        link.close_quietly()
    passed = sum(r.passed for r in results)
    print(f"boardcheck: {passed}/{len(results)} cases passed; outputs "
          f"{'off' if off else 'NOT confirmed off'}; {check.foreign} frames of other nodes "
          "ignored")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"board": args.board, "bus": args.bus, "channel": channel,
                       "fd": rig.can.fd, "results": [asdict(r) for r in results],
                       "outputs_off": off}, fh, indent=2)
    return 0 if passed == len(results) and off else 1


if __name__ == "__main__":
    sys.exit(main())
