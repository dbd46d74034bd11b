"""``tools.boardcheck`` against the FPGA emulator on the python-can-remote bus: a conforming
board passes every case with the wire time the model gives, a misbehaving one fails."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.harness import REPO, RigProcesses

pytestmark = pytest.mark.integration

CASES = ("transfer", "transfer-4bit", "crc-mismatch", "dropped-chunk", "retransmission",
         "check", "watchdog-off", "bad-frames")


def _boardcheck(port: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.boardcheck", "--bus", "remote",
                           "--port", port, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)


def _emulator(rig: RigProcesses, *sets: str) -> str:
    _, url = rig.start_can_server()
    port = url.rsplit(":", 1)[1].strip("/")
    flags = ["--set", f"bus.port={port}"]
    for s in sets:
        flags += ["--set", s]
    rig.start("fpga_emulator", *flags)
    return port


def test_the_emulated_boards_conform(tmp_path: Path) -> None:
    out = tmp_path / "boardcheck.json"
    with RigProcesses() as rig:
        port = _emulator(rig)
        res = _boardcheck(port, "--board", "2", "--json", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    for case in CASES:
        assert f"PASS  {case} " in res.stdout, res.stdout
    assert "8/8 cases passed; outputs off" in res.stdout
    data = json.loads(out.read_text())
    assert data["board"] == 2 and data["outputs_off"] is True
    transfers = [t for r in data["results"] for t in r["transfers"]]
    assert len(transfers) == 2  # 8 and 4 bits
    for t in transfers:
        # the emulator delivers at wire time: never faster than the model, whatever the load
        # (its stamps and schedule convert wall and monotonic time as one pair: common.clocks).
        # How much later it is (the wire idles when a loaded sender hands frames over late) is
        # a figure, printed by boardcheck and measured by tools.bench_can, not asserted here.
        assert t["measured_s"] >= t["model_s"] * 0.999, t
        assert t["total_measured_s"] >= t["total_model_s"] * 0.99, t
    # 8 bits: BEGIN, 79 chunks (625 bytes), the report; at 500 kbit/s about 18.5 ms
    assert transfers[0]["model_s"] == pytest.approx(0.0185, abs=0.001)


def test_a_board_that_answers_late_fails_with_the_reason() -> None:
    """A board 3 s late fails against a 1 s margin (generous, so that a loaded test machine's
    emulated bus, late by up to a few hundred ms, does not fail the conforming neighbour)."""
    with RigProcesses() as rig:
        port = _emulator(rig, 'faults.slow_boards="1"', "faults.slow_delay_s=3.0")
        res = _boardcheck(port, "--board", "1", "--cases", "transfer,watchdog-off",
                          "--margin-s", "1.0")
        ok = _boardcheck(port, "--board", "0", "--cases", "transfer",  # its neighbour is fine
                         "--margin-s", "1.0")
    assert res.returncode == 1, res.stdout
    assert "FAIL  transfer        own report after the last chunk: no BUFFER ACK" in res.stdout
    assert "0/2 cases passed" in res.stdout or "1/2 cases passed" in res.stdout
    assert ok.returncode == 0, ok.stdout + ok.stderr


def test_bad_command_lines_exit_2() -> None:
    res = _boardcheck("54701", "--cases", "transfer,teleport")
    assert res.returncode == 2 and "unknown teleport" in res.stderr
    res = _boardcheck("54701", "--board", "4")
    assert res.returncode == 2 and "--board = 4: the rig has boards 0..3" in res.stderr
