"""``deploy/launch/rig.sh`` brings up a machine's processes and the operator drives the rig
with ``tools.ctl`` and zenoh-cli's put (the encoder plugin), all as separate processes.

Every wait is on liveliness tokens (``tools.ctl wait-alive``, liveliness subscribers) or on
published messages, never a fixed sleep. rig.sh runs in a session of its own; it is stopped
with SIGTERM (it then stops its processes by PID) and, should it fail to, its process group is
killed, so nothing it started outlives the test.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from common import messages as m
from common.acoustics.plan import TRAPS_OF_MODEL
from common.keys import Keys, Topic
from common.rig import load_rig
from common.zsession import loopback_endpoint, open_session
from tests.harness import REPO, Proc, free_port, get_queue, wait_for

pytestmark = pytest.mark.integration

RIG_SH = REPO / "deploy" / "launch" / "rig.sh"
ZENOH_CLI = shutil.which("zenoh", path=str(Path(sys.executable).parent))
KEYS = Keys("sim")
ALL_SIM = ["router", "fpga_emulator", "gateway", "hologram", "simulator", "camera/H",
           "camera/V", "locator", "timing", "controller"]


class Rig:
    """rig.sh as a started process, with the endpoint and log directory it was given."""

    def __init__(self, tmp: Path, *flags: str, port: int | None = None) -> None:
        self.port, self.can_port = port or free_port(), free_port()
        self.endpoint = loopback_endpoint(self.port)
        self.log_dir = tmp / "log"
        # SIGINT back to its default for rig.sh (env execs bash: same PID): a test run
        # started from a background job inherits SIGINT ignored, and a shell cannot trap a
        # signal ignored at its start, so the Ctrl-C test would wait in vain (it did, twice)
        argv = ["env", "--default-signal=INT", "bash", str(RIG_SH), *flags,
                "--endpoint", self.endpoint,
                "--can-port", str(self.can_port), "--log-dir", str(self.log_dir)]
        out = open(tmp / "rig-sh.out", "wb")  # noqa: SIM115 - closed below
        env = {**os.environ, "ACOUSTRAP_PYTHON": sys.executable, "OPENBLAS_NUM_THREADS": "1"}
        popen = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        out.close()
        self.proc = Proc("rig.sh", popen, tmp / "rig-sh.out")

    def ctl(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        # the router may take a while on a loaded machine: wait for it as for a reply
        return subprocess.run([sys.executable, "-m", "tools.ctl", "--connect", self.endpoint,
                               "--timeout-query-s", "30", *args], cwd=REPO,
                              capture_output=True, text=True, timeout=timeout)

    def log(self) -> str:
        try:
            return (self.log_dir / "rig.log").read_text(errors="replace")
        except OSError:
            return ""

    def started_pids(self) -> list[int]:
        """The PIDs rig.sh reported starting (each process runs in a session of its own)."""
        return [int(x) for x in re.findall(r"rig\.sh\[\w+\]: started \S+ \(pid (\d+)\)",
                                           self.log())]

    def stop(self, sig: int = signal.SIGTERM) -> int:
        code = self.proc.stop(sig, timeout=90.0)
        # rig.sh stops its processes itself; if it could not, none of them may outlive it:
        # what it started for this test, by PID (checked to still be one of the rig's)
        for pid in self.started_pids():
            with contextlib.suppress(OSError):
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
                if str(self.endpoint).encode() in cmdline or b"can_remote" in cmdline:
                    os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # its own helpers (log prefixers)
        return code


@contextlib.contextmanager
def rig_sh(tmp: Path, *flags: str, port: int | None = None) -> Iterator[Rig]:
    rig = Rig(tmp, *flags, port=port)
    try:
        yield rig
    finally:
        rig.stop()


def _states(session, q: queue.Queue) -> object:
    def on(sample) -> None:
        q.put(m.decode(sample.payload.to_bytes(), sample.encoding, m.ControllerState))

    return session.declare_subscriber(KEYS.topic("controller", Topic.STATE), on)


def _wait_state(q: queue.Queue, state: str, timeout: float = 30.0) -> m.ControllerState:
    while True:
        st = get_queue(q, timeout, f"controller state {state}")
        if st.state == state:
            return st


def _liveliness(session, service: str, instance: str = "main") -> queue.Queue:
    q: queue.Queue = queue.Queue()
    sub = session.liveliness().declare_subscriber(
        KEYS.alive(service, instance), lambda s: q.put(str(s.kind).split(".")[-1]))
    q.sub = sub  # keep it declared as long as the queue lives
    return q


@pytest.mark.skipif(ZENOH_CLI is None, reason="zenoh-cli is a test dependency; not installed")
def test_rig_sh_all_sim_then_ctl_and_zenoh_cli_operate_it(tmp_path: Path) -> None:
    with rig_sh(tmp_path, "--role", "all", "--sim",
                "--scenario", str(REPO / "deploy" / "scenarios" / "ps400.toml")) as rig:
        up = rig.ctl("wait-alive", *ALL_SIM, "--timeout-s", "150", timeout=180)
        assert up.returncode == 0, up.stderr + rig.log()[-4000:]

        res = rig.ctl("--json", "status")
        assert res.returncode == 0, res.stderr
        rows = {f"{r['service']}/{r['instance']}": r for r in json.loads(res.stdout)}
        for name in ALL_SIM:
            full = name if "/" in name else f"{name}/main"
            want = "idle" if name == "controller" else "running"  # its state is the machine's
            assert rows[full]["alive"] and rows[full]["status"]["state"] == want, rows[full]
        assert rows["controller/main"]["status"]["details"]["state"] == "idle"

        session = open_session(mode="client", connect=[rig.endpoint], listen=[])
        try:
            states: queue.Queue = queue.Queue()
            sub = _states(session, states)
            # zenoh-cli's put through the encoder plugin: JSON in, a validated command out
            z = [ZENOH_CLI, "--mode", "client", "--connect", rig.endpoint,
                 "--cfg", "scouting/multicast/enabled:false", "put", "-k",
                 KEYS.topic("controller", Topic.COMMAND), "--encoder", "acoustrap", "-v"]
            subprocess.run([*z, '{"action": "arm", "material": "positive"}'], check=True,
                           timeout=60, capture_output=True)
            armed = _wait_state(states, "armed")
            kind = TRAPS_OF_MODEL[load_rig().array.force_model]["positive"]
            assert f"positive contrast → {kind} trap" in armed.reason
            subprocess.run([*z, '{"action": "disarm"}'], check=True, timeout=60,
                           capture_output=True)
            assert _wait_state(states, "idle").reason == "disarmed by operator: array off"
            bad = subprocess.run([*z, '{"action": "arm", "material": "plastic"}'], timeout=60,
                                 capture_output=True, text=True)
            assert bad.returncode != 0 and "field 'material' = 'plastic'" in bad.stderr

            # the console: refusals carry the controller's reason and exit 1
            res = rig.ctl("reset")
            assert res.returncode == 1
            assert "reset refused in state idle" in res.stderr
            res = rig.ctl("arm", "--material", "positive")
            assert res.returncode == 0, res.stderr
            assert res.stdout.startswith("controller armed: armed by operator")
            res = rig.ctl("--json", "arm", "--material", "positive")
            assert res.returncode == 1
            assert "already armed" in json.loads(res.stdout)["refused"]

            res = rig.ctl("drop", "--json")
            assert res.returncode == 0, res.stderr
            assert json.loads(res.stdout)["truth"]["present"] is True
            res = rig.ctl("wait-held", "--timeout-s", "90", timeout=150)
            assert res.returncode == 0, res.stdout + res.stderr + rig.log()[-3000:]
            assert "held:" in res.stdout

            res = rig.ctl("--json", "status")
            rows = {f"{r['service']}/{r['instance']}": r for r in json.loads(res.stdout)}
            assert rows["controller/main"]["status"]["details"]["state"] == "holding"
            assert rows["controller/main"]["status"]["state"] == "holding"

            res = rig.ctl("move", "--to", "25,25,70")  # above the workspace: refused, why
            assert res.returncode == 1 and "outside the workspace" in res.stderr, res.stderr
            res = rig.ctl("move", "--to", "25,25,42")
            assert res.returncode == 0, res.stdout + res.stderr
            res = rig.ctl("wait-held", "--timeout-s", "30", timeout=60)  # holding, arrived
            assert res.returncode == 0, res.stdout + res.stderr
            res = rig.ctl("off")
            assert res.returncode == 0 and "array off by operator (was holding)" in res.stdout
            sub.undeclare()
        finally:
            session.close()
        assert rig.stop() == 0
        log = rig.log()
        assert "all stopped" in log
        # the controller stopped first: it switched the array off while the rest was up
        order = [line.split("stopped ", 1)[1] for line in log.splitlines()
                 if "rig.sh[all]: stopped " in line]
        assert order[0] == "controller" and order[-1] == "router", order


def test_rig_sh_restarts_a_process_that_dies_up_to_the_limit(tmp_path: Path) -> None:
    with rig_sh(tmp_path, "--role", "host", "--max-restarts", "1") as rig:
        up = rig.ctl("wait-alive", "router", "locator", "timing", "controller",
                     "--timeout-s", "90", timeout=120)
        assert up.returncode == 0, up.stderr + rig.log()[-3000:]
        session = open_session(mode="client", connect=[rig.endpoint], listen=[])
        try:
            events = _liveliness(session, "timing")
            for round_ in (1, 2):
                res = rig.ctl("--json", "status")
                rows = {f"{r['service']}/{r['instance']}": r for r in json.loads(res.stdout)}
                pid = rows["timing/main"]["status"]["pid"]
                while not events.empty():
                    events.get_nowait()
                os.kill(pid, signal.SIGKILL)  # a process rig.sh started for this test
                assert get_queue(events, 30, "timing's token deleted") == "DELETE"
                if round_ == 1:
                    assert get_queue(events, 60, "timing's token back") == "PUT"
                    # rig.sh learns of the token through its own wait-alive (a ctl process,
                    # seconds to start on a loaded machine): the second kill waits until it
                    # has said so, or it lands while rig.sh is still waiting
                    wait_for(lambda: "timing alive again" in rig.log(), 60,
                             "rig.sh seeing timing alive again")
            # the log is the only trace of rig.sh giving up: a condition with no event
            wait_for(lambda: "gave up after 1 restarts" in rig.log(), 30, "rig.sh giving up")
        finally:
            session.close()
        code = rig.stop()
        log = rig.log()
        assert "timing (pid" in log and "exited with code 137; restart 1/1" in log, log[-3000:]
        assert "timing alive again" in log
        assert "gave up after 1 restarts" in log
        assert code == 1  # a process could not be kept up


def test_rig_sh_refuses_a_bad_command_line(tmp_path: Path) -> None:
    for flags, why in ((["--role", "kitchen"], "--role = 'kitchen'"),
                       (["--role", "host", "--can-port", "x"], "--can-port = 'x'"),
                       (["--role", "host", "--config-dir", str(tmp_path / "nope")],
                        "not a directory")):
        res = subprocess.run(["bash", str(RIG_SH), *flags], cwd=REPO, capture_output=True,
                             text=True, timeout=30)
        assert res.returncode == 2 and why in res.stderr, res.stderr


def test_rig_sh_takes_configs_and_the_zenoh_file_from_the_config_dir(tmp_path: Path) -> None:
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "controller.toml").write_text('strategy = "paper"\ndependencies = ""\n')
    (conf / "timing.toml").write_text("window_s = 4.0\n")
    port = free_port()
    # a client config of this machine, as deploy/multihost/<role>.json5 would be
    (conf / "zenoh.json5").write_text(json.dumps({
        "mode": "client", "connect": {"endpoints": [loopback_endpoint(port)], "timeout_ms": -1,
                                      "exit_on_failure": False},
        "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}))
    with rig_sh(tmp_path, "--role", "host", "--config-dir", str(conf), port=port) as rig:
        up = rig.ctl("wait-alive", "router", "locator", "timing", "controller",
                     "--timeout-s", "90", timeout=120)
        assert up.returncode == 0, up.stderr + rig.log()[-3000:]
        res = rig.ctl("arm", "--material", "negative")
        assert res.returncode == 0, res.stderr
        assert "strategy paper" in res.stdout  # the controller read DIR/controller.toml
        res = rig.ctl("--json", "status")
        rows = {r["service"]: r for r in json.loads(res.stdout)}
        assert rows["controller"]["status"]["details"]["dependencies"] == {}
        pids = rig.started_pids()
        # Ctrl-C in a terminal: SIGINT to rig.sh's whole process group; the processes, each in
        # a session of its own, do not get it: rig.sh stops them in order with SIGTERM
        os.killpg(rig.proc.pid, signal.SIGINT)
        assert rig.proc.popen.wait(90) == 0
        for pid in pids:
            assert not Path(f"/proc/{pid}").exists() or b"zombie" in Path(
                f"/proc/{pid}/status").read_bytes().lower(), pid
    log = rig.log()
    order = [line.split("stopped ", 1)[1] for line in log.splitlines()
             if "rig.sh[host]: stopped " in line]
    assert order == ["controller", "timing", "locator", "router"], order
    assert "controller/main INFO signal 15: shutting down" in log
    assert f"--config {conf}/controller.toml" in log and f"--config {conf}/timing.toml" in log
    assert f"--zenoh {conf}/zenoh.json5" in log


def test_rig_sh_gives_up_on_a_process_that_cannot_start(tmp_path: Path) -> None:
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "controller.toml").write_text("max_attempts = 0\n")  # out of range: exit 2
    with rig_sh(tmp_path, "--role", "host", "--config-dir", str(conf),
                "--max-restarts", "1") as rig:
        up = rig.ctl("wait-alive", "router", "locator", "timing", "--timeout-s", "90",
                     timeout=120)
        assert up.returncode == 0, up.stderr + rig.log()[-3000:]
        wait_for(lambda: "controller (pid" in rig.log() and "gave up after 1 restarts"
                 in rig.log(), 120, "rig.sh giving up on the controller")
        assert rig.ctl("wait-alive", "timing", "--timeout-s", "5").returncode == 0  # others run
        code = rig.stop()
    log = rig.log()
    assert "controller exited while rig.sh waited for it" in log
    assert "field 'max_attempts'" in log  # the controller's own message, in the one log
    assert code == 1
