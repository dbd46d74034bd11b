"""zenoh-cli (the real third-party client, as a subprocess) reads acoustrap messages through
the project's decoder plugin. Multicast scouting is always switched off on its command line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from common import messages as m
from common.keys import Topic
from tests.harness import RigProcesses

pytestmark = pytest.mark.integration

ZENOH_CLI = shutil.which("zenoh", path=str(Path(sys.executable).parent))


def _cli(rig: RigProcesses, *args: str) -> list[str]:
    # exactly the README's command line (client mode: the CLI listens on nothing)
    return [ZENOH_CLI, "--mode", "client", "--connect", rig.endpoint,
            "--cfg", "scouting/multicast/enabled:false", *args]


@pytest.mark.skipif(ZENOH_CLI is None, reason="zenoh-cli is a test dependency; not installed")
def test_zenoh_cli_reads_status_and_a_decoded_message() -> None:
    with RigProcesses() as rig:
        rig.start("timing", "--set", "publish_period_s=0.1")
        # A status reply, decoded by the plugin.
        out = subprocess.run(
            _cli(rig, "get", "-s", rig.keys.status("timing"), "--decoder", "acoustrap"),
            capture_output=True, text=True, timeout=30, check=True,
        ).stdout.strip().splitlines()
        assert out and out[0].startswith("Status/1 ")
        status = json.loads(out[0].split(" ", 1)[1])
        assert status["service"] == "timing" and status["state"] == "running"

        # A published estimate, through `subscribe`, until the first decoded line.
        proc = subprocess.Popen(
            _cli(rig, "subscribe", "-k", rig.keys.topic("timing", Topic.ESTIMATE),
                 "--decoder", "acoustrap"),
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        watchdog = threading.Timer(20.0, proc.kill)  # never hang the suite on a silent CLI
        watchdog.start()
        try:
            line = proc.stdout.readline().strip()
        finally:
            watchdog.cancel()
            proc.terminate()
            proc.wait(10)
        assert line.startswith("TimingEstimate/1 ")
        est = json.loads(line.split(" ", 1)[1])
        assert est["t_dip"]["median_s"] == pytest.approx(0.060)
        assert est["t_dip"]["source"] == "default"


def test_decoder_plugin_on_garbage() -> None:
    from common.zenoh_cli_codec import decode_to_text

    assert decode_to_text("k", b"\xc1").startswith("<not msgpack")
    payload, _ = m.encode(m.Heartbeat(service="controller", seq=1, t_ns=2))
    assert decode_to_text("k", payload).startswith("Heartbeat/1 ")
