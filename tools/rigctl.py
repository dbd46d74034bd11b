"""Run a rig's processes on loopback: the router, services, the CAN server.

``with LoopbackRig() as rig:`` picks a free loopback port, starts ``services.router`` on it,
opens a session, and lets the caller start services (``rig.start("timing")``), wait for their
liveliness tokens (never a fixed sleep), query status, publish and subscribe. Every process it
started is ended by PID on exit, also on errors (SIGTERM, then SIGKILL). It also starts the
python-can-remote server (``rig.start_can_server()``, always bound to 127.0.0.1).

Used by the demo, the trial runner, the benchmarks and the multi-process tests
(``tests/harness.py``), so there is one process manager in the project.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from common import messages as m
from common.keys import SINGLETON, Keys
from common.zsession import get_replies, loopback_endpoint, open_session

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 10.0, proc: subprocess.Popen | None = None) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:port."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode} before listening on {port}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


def _exit_on_sigterm(signum: int, _frame: Any) -> None:
    raise SystemExit(128 + signum)


#: Set (to anything but "" or "0") to keep every rig's log directory, also of rigs that closed
#: cleanly; by default those are removed when the program that ran them exits.
KEEP_LOGS_ENV = "ACOUSTRAP_KEEP_LOGS"
_clean_log_dirs: list[Path] = []


def _remove_clean_log_dirs() -> None:
    """At exit, remove the log directories of rigs that closed without an error (a test or
    trial that failed keeps its logs in /tmp/acoustrap-rig-*, and says where)."""
    for d in _clean_log_dirs:
        shutil.rmtree(d, ignore_errors=True)


atexit.register(_remove_clean_log_dirs)


class Proc:
    """A started process with its log file."""

    def __init__(self, name: str, popen: subprocess.Popen, log_path: Path) -> None:
        self.name, self.popen, self.log_path = name, popen, log_path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Send ``sig`` and wait; SIGKILL if it does not end within ``timeout``."""
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        return self.popen.returncode


class LoopbackRig:
    """A router plus services on loopback; a context manager that ends what it started."""

    def __init__(self, rig_name: str = "sim", rig_set: list[str] | None = None) -> None:
        self.port = free_port()
        self.endpoint = loopback_endpoint(self.port)
        self.rig_name = rig_name
        self.rig_set = list(rig_set or [])
        if rig_name != "sim":
            self.rig_set.append(f"name={rig_name}")
        self.keys = Keys(rig_name)
        self.procs: list[Proc] = []
        self.tmp = Path(tempfile.mkdtemp(prefix="acoustrap-rig-"))
        self.session = None

    # -- lifecycle --------------------------------------------------------------------
    def __enter__(self) -> LoopbackRig:
        # SIGTERM to the program that runs the rig (a trial runner, the demo, pytest) ends its
        # processes too: turn it into SystemExit so that __exit__ runs.
        self._old_sigterm = None
        if threading.current_thread() is threading.main_thread():
            self._old_sigterm = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        try:
            router = self.spawn("router", [sys.executable, "-m", "services.router",
                                           "--listen", self.endpoint, *self.rig_flags()])
            wait_port(self.port, proc=router.popen)
            self.session = open_session(connect=[self.endpoint], listen=["tcp/127.0.0.1:0"])
            self.wait_alive("router")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.close()
        if exc_type is None and os.environ.get(KEEP_LOGS_ENV, "") in ("", "0"):
            # logs stay readable until the program exits (a caller may still read proc.log())
            _clean_log_dirs.append(self.tmp)
        else:
            print(f"rig: process logs kept in {self.tmp}", file=sys.stderr)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()
        if getattr(self, "_old_sigterm", None) is not None:
            signal.signal(signal.SIGTERM, self._old_sigterm)
            self._old_sigterm = None
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def rig_flags(self) -> list[str]:
        """The ``--rig-set`` flags every process of this rig gets (its name, overrides)."""
        out: list[str] = []
        for s in self.rig_set:
            out += ["--rig-set", s]
        return out

    # -- processes ----------------------------------------------------------------------
    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Proc:
        """Start any command with output to a log file in the test's temp dir."""
        log_path = self.tmp / f"{name}-{len(self.procs)}.log"
        log = open(log_path, "wb")  # noqa: SIM115 - closed with the process
        # launch scripts run the interpreter that runs this (the CI's venv, a user's .venv)
        full_env = {"OPENBLAS_NUM_THREADS": "1", "ACOUSTRAP_PYTHON": sys.executable,
                    **os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        popen = subprocess.Popen(argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                 env=full_env, stdin=subprocess.DEVNULL)
        log.close()
        proc = Proc(name, popen, log_path)
        self.procs.append(proc)
        return proc

    def start(self, service: str, *args: str, instance: str | None = None,
              wait: bool = True, timeout: float = 20.0) -> Proc:
        """Start ``python -m services.<service>`` connected to this router, and (by default)
        wait for its liveliness token."""
        argv = [sys.executable, "-m", f"services.{service}", "--connect", self.endpoint,
                *self.rig_flags(), *args]
        if instance is not None:
            argv += ["--instance", instance]
        proc = self.spawn(f"{service}-{instance or SINGLETON}", argv)
        if wait:
            try:
                self.wait_alive(service, instance, timeout=timeout, proc=proc)
            except Exception as exc:
                raise RuntimeError(f"{service} did not come up: {exc}\n{proc.log()}") from exc
        return proc

    def start_can_server(self, channel: str = "acoustrap") -> tuple[Proc, str]:
        """Start python-can-remote's server on a free loopback port (always ``-H 127.0.0.1``).
        Returns the process and the client channel URL."""
        port = free_port()
        proc = self.spawn("can_remote", [sys.executable, "-m", "can_remote", "-i", "virtual",
                                         "-c", channel, "-H", "127.0.0.1", "-p", str(port)])
        wait_port(port, proc=proc.popen)
        return proc, f"ws://127.0.0.1:{port}/"

    # -- Zenoh helpers ------------------------------------------------------------------
    def alive(self) -> set[tuple[str, str]]:
        """(service, instance) of every liveliness token present now."""
        out = set()
        for reply in self.session.liveliness().get(self.keys.alive(), timeout=2.0):
            if reply.ok is not None:
                _, svc, inst = Keys.parse_alive(str(reply.ok.key_expr))
                out.add((svc, inst))
        return out

    def liveliness_events(self) -> queue.Queue:
        """A queue of (kind, service, instance) liveliness events from now on, kind being
        'PUT' (appeared) or 'DELETE' (gone)."""
        q: queue.Queue = queue.Queue()

        def on(sample: Any) -> None:
            _, svc, inst = Keys.parse_alive(str(sample.key_expr))
            q.put((str(sample.kind).split(".")[-1], svc, inst))

        sub = self.session.liveliness().declare_subscriber(self.keys.alive(), on)
        self._keep(sub)
        return q

    def wait_alive(self, service: str, instance: str | None = None, timeout: float = 20.0,
                   proc: Proc | None = None) -> None:
        """Wait for ``acoustrap/<rig>/alive/<service>/<instance>`` (liveliness, no sleeps)."""
        key = self.keys.alive(service, instance)
        got = threading.Event()

        def on(sample: Any) -> None:
            if str(sample.kind).endswith("PUT"):
                got.set()

        sub = self.session.liveliness().declare_subscriber(key, on, history=True)
        try:
            deadline = time.monotonic() + timeout
            while not got.wait(0.1):
                if proc is not None and proc.popen.poll() is not None:
                    raise RuntimeError(f"exited with code {proc.popen.returncode}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no liveliness token {key} within {timeout} s")
        finally:
            sub.undeclare()

    def status(self, service: str, instance: str | None = None, timeout: float = 5.0) -> m.Status:
        """Query one process's status."""
        key = self.keys.status(service, instance)
        for reply in get_replies(self.session, key, timeout):
            if reply.ok is not None:
                return m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.Status)
        raise TimeoutError(f"no status reply on {key}")

    def put(self, key: str, msg: Any) -> None:
        payload, encoding = m.encode(msg)
        self.session.put(key, payload, encoding=encoding)

    def put_raw(self, key: str, payload: bytes, encoding: str | None = None) -> None:
        self.session.put(key, payload, encoding=encoding)

    def subscribe(self, key: str, expected: type | tuple[type, ...] | None = None) -> queue.Queue:
        """A queue receiving every decoded message published on ``key`` from now on."""
        q: queue.Queue = queue.Queue()

        def on(sample: Any) -> None:
            q.put(m.decode(sample.payload.to_bytes(), sample.encoding, expected))

        self._keep(self.session.declare_subscriber(key, on))
        return q

    def wait_subscribers(self, key: str, timeout: float = 10.0) -> Any:
        """Declare a publisher on ``key`` and wait until it has a matching subscriber
        (Zenoh matching status); returns the publisher."""
        pub = self.session.declare_publisher(key)
        self._keep(pub)
        deadline = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no subscriber matches {key} within {timeout} s")
            time.sleep(0.02)
        return pub

    def _keep(self, entity: Any) -> None:
        self.__dict__.setdefault("_entities", []).append(entity)


def wait_for(pred: Any, timeout: float = 10.0, what: str = "condition") -> Any:
    """Poll ``pred()`` until truthy (for conditions that have no event to wait on)."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached within {timeout} s")
        time.sleep(0.02)


def get_queue(q: queue.Queue, timeout: float = 10.0, what: str = "message") -> Any:
    """``q.get`` with a clear error on timeout."""
    try:
        return q.get(timeout=timeout)
    except queue.Empty as exc:
        raise TimeoutError(f"no {what} within {timeout} s") from exc
