"""Generates ``common/can/acoustrap.dbc``, the protocol's frames for cantools and bus tools.

The DBC is written from the constants of :mod:`common.can.protocol`, so the two cannot drift;
the committed file is checked against this generator by the tests. Regenerate with
``python -m common.can.dbc``.

Layout in the DBC: the broadcast control frames (OUTPUT, BEGIN, CHECK, COMMIT), one ACK message
per board address (``Ack_00`` .. ``Ack_63``), one message per classic chunk index
(``Chunk_000`` .. ``Chunk_767``, eight 8-bit signals ``B0..B7``) and per FD chunk index
(``ChunkFd_000`` .. ``ChunkFd_255``, eight 64-bit little-endian words ``W0..W7``, marked as
CAN FD). All signals are little-endian (Intel) and unsigned.
"""

from __future__ import annotations

import sys
from pathlib import Path

from common.can import protocol as p

DBC_PATH = Path(__file__).resolve().parent / "acoustrap.dbc"

_HEADER = """VERSION "acoustrap-can-1"

NS_ :
\tCM_
\tBA_DEF_
\tBA_
\tVAL_
\tBA_DEF_DEF_

BS_:

BU_: Gateway Boards
"""


def _sig(name: str, start: int, length: int, receiver: str, maximum: int | None = None) -> str:
    hi = (1 << length) - 1 if maximum is None else maximum
    return f' SG_ {name} : {start}|{length}@1+ (1,0) [0|{hi}] "" {receiver}\n'


def _crc8_sig(n_bytes: int, receiver: str) -> str:
    return _sig("Crc8", 8 * (n_bytes - 1), 8, receiver)


def generate() -> str:
    """The DBC text."""
    out = [_HEADER, "\n"]
    comments: list[str] = []
    fd_ids: list[int] = []

    out.append(f"BO_ {p.ID_OUTPUT} Output: {p.OUTPUT_LEN} Gateway\n")
    out.append(_sig("Enable", 0, 8, "Boards", 1) + _sig("Tag", 8, 8, "Boards")
               + _crc8_sig(p.OUTPUT_LEN, "Boards") + "\n")
    comments.append(f'CM_ BO_ {p.ID_OUTPUT} "Switch every board\'s outputs on/off; buffers '
                    'unchanged. Boards answer with Ack kind OUTPUT.";')

    out.append(f"BO_ {p.ID_BEGIN} Begin: {p.BEGIN_LEN} Gateway\n")
    out.append(
        _sig("Seq", 0, 8, "Boards")
        + _sig("Bits", 8, 8, "Boards", p.MAX_BITS)
        + _sig("FdChunks", 16, 1, "Boards")
        + _sig("BoardsX", 24, 8, "Boards", p.MAX_BOARDS)
        + _sig("BoardsY", 32, 8, "Boards", p.MAX_BOARDS)
        + _sig("Tag", 40, 8, "Boards")
        + _crc8_sig(p.BEGIN_LEN, "Boards")
        + "\n"
    )
    comments.append(f'CM_ BO_ {p.ID_BEGIN} "A hologram starts: reset back buffers for Seq at '
                    'Bits per element; each board reports (Ack kind BUFFER, this Tag) when its '
                    'last chunk arrives; a board configured for another tiling answers '
                    'REFUSED.";')

    out.append(f"BO_ {p.ID_CHECK} Check: {p.CHECK_LEN} Gateway\n")
    out.append(_sig("Seq", 0, 8, "Boards") + _sig("Tag", 8, 8, "Boards")
               + _crc8_sig(p.CHECK_LEN, "Boards") + "\n")
    comments.append(f'CM_ BO_ {p.ID_CHECK} "Every board reports its back buffer (Ack kind '
                    'BUFFER with its CRC-32): after a retransmission, or when a report is late.";')

    out.append(f"BO_ {p.ID_COMMIT} Commit: {p.COMMIT_LEN} Gateway\n")
    out.append(
        _sig("Seq", 0, 8, "Boards")
        + _sig("Enable", 8, 8, "Boards", 1)
        + _sig("Tag", 16, 8, "Boards")
        + _crc8_sig(p.COMMIT_LEN, "Boards")
        + "\n"
    )
    comments.append(f'CM_ BO_ {p.ID_COMMIT} "Every board whose back buffer is complete for Seq '
                    'swaps buffers on this frame (Ack kind COMMITTED).";')

    for b in range(p.MAX_BOARDS):
        fid = p.ACK_BASE + b
        out.append(f"BO_ {fid} Ack_{b:02d}: {p.ACK_LEN} Boards\n")
        out.append(
            _sig("Flags", 0, 4, "Gateway")
            + _sig("Kind", 4, 4, "Gateway")
            + _sig("Seq", 8, 8, "Gateway")
            + _sig("Tag", 16, 8, "Gateway")
            + _sig("Crc32", 24, 32, "Gateway")
            + _crc8_sig(p.ACK_LEN, "Gateway")
            + "\n"
        )
    comments.append(f'CM_ BO_ {p.ACK_BASE} "Ack_NN is board NN\'s answer; Flags bit0 complete, '
                    'bit1 outputs on, bit2 refused; Tag echoes the request answered; '
                    'Crc32 of the back (BUFFER) or front buffer.";')

    for i in range(p.CHUNK_CLASSIC_COUNT):
        fid = p.CHUNK_CLASSIC_BASE + i
        out.append(f"BO_ {fid} Chunk_{i:03d}: {p.CLASSIC_CHUNK_BYTES} Gateway\n")
        out.append("".join(_sig(f"B{k}", 8 * k, 8, "Boards") for k in range(8)) + "\n")
    comments.append(f'CM_ BO_ {p.CHUNK_CLASSIC_BASE} "Chunk_III carries bytes 8*III.. of the '
                    'concatenated board streams (each padded to whole chunks).";')

    for i in range(p.CHUNK_FD_COUNT):
        fid = p.CHUNK_FD_BASE + i
        fd_ids.append(fid)
        out.append(f"BO_ {fid} ChunkFd_{i:03d}: {p.FD_CHUNK_BYTES} Gateway\n")
        out.append("".join(_sig(f"W{k}", 64 * k, 64, "Boards") for k in range(8)) + "\n")
    comments.append(f'CM_ BO_ {p.CHUNK_FD_BASE} "ChunkFd_III carries bytes 64*III.. of the '
                    'concatenated board streams, CAN FD with bit-rate switch.";')

    out.append("\n".join(comments) + "\n\n")
    out.append(
        'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved",'
        '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
        '"reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";\n'
        'BA_DEF_ "BusType" STRING ;\n'
        'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";\n'
        'BA_DEF_DEF_ "BusType" "CAN FD";\n'
    )
    out.append("".join(f'BA_ "VFrameFormat" BO_ {fid} 14;\n' for fid in fd_ids))
    kinds = " ".join(f'{int(k)} "{k.name}"' for k in p.AckKind)
    out.append("".join(f"VAL_ {p.ACK_BASE + b} Kind {kinds} ;\n" for b in range(p.MAX_BOARDS)))
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    """Write the DBC (or, with ``--check``, exit 1 when the committed file differs)."""
    args = sys.argv[1:] if argv is None else argv
    text = generate()
    if "--check" in args:
        same = DBC_PATH.exists() and DBC_PATH.read_text(encoding="utf-8") == text
        print(f"{DBC_PATH}: {'up to date' if same else 'differs from the generator'}")
        return 0 if same else 1
    DBC_PATH.write_text(text, encoding="utf-8")
    print(f"wrote {DBC_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
