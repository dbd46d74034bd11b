"""The service runtime every acoustrap process is built on (ARCHITECTURE §4).

A service subclasses :class:`Service`, names itself, gives its config dataclass, and
overrides :meth:`Service.setup` (declare subscriptions, publishers, queryables) and, if it
has periodic work, :meth:`Service.tick`. The runtime provides:

- configuration: ``--config FILE`` (a TOML file for the service's own dataclass, validated
  like the rig), ``--set field=value`` overrides, ``--rig FILE`` / ``--rig-set a.b=v``;
- a Zenoh session from ``deploy/zenoh/peer.json5`` (``--zenoh``, ``--connect``,
  ``--listen`` override it), multicast scouting always off;
- a liveliness token ``acoustrap/<rig>/alive/<service>/<instance>``;
- a status queryable (state, uptime, counters in/out/refused, last error, version, details)
  and a clock-probe queryable for the timing service's offset estimation;
- message decoding with validation: a bad message is counted, logged (rate-limited) and
  dropped, never fatal; latest-wins subscriptions that drop stale work rather than queue it;
- clean shutdown on SIGTERM/SIGINT: undeclare everything, close the session, exit 0.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common import messages as m
from common.keys import SINGLETON, Keys
from common.rig import ConfigError, RigConfig, load_config, load_rig
from common.zsession import PEER_CONFIG, ShmPool, ZenohConfigError, open_session

VERSION = "0.1.0"


@dataclass(frozen=True)
class NoConfig:
    """Config of a service that has no options of its own."""


class LatestSlot:
    """Hands the newest item to a worker thread; an item not yet taken when a newer one
    arrives is dropped (and counted). Used for frames, commands and holograms: the loop
    always works on the freshest data, never on a queue of stale work."""

    def __init__(self, on_drop: Callable[[], None] | None = None) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._has = False
        self._closed = False
        self._on_drop = on_drop

    def put(self, item: Any) -> None:
        with self._cond:
            if self._has and self._on_drop is not None:
                self._on_drop()
            self._item, self._has = item, True
            self._cond.notify()

    def take(self, timeout: float | None = None) -> tuple[bool, Any]:
        """Wait for an item; returns (True, item) or (False, None) on timeout/close."""
        with self._cond:
            if not self._has and not self._closed:
                self._cond.wait(timeout)
            if not self._has:
                return False, None
            item, self._item, self._has = self._item, None, False
            return True, item

    @property
    def pending(self) -> bool:
        """True when an item waits to be taken."""
        with self._cond:
            return self._has

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class Publisher:
    """A declared Zenoh publisher that encodes catalogue messages and counts what it sends.

    With ``shm_bytes`` > 0, payloads of at least ``SHM_MIN_BYTES`` travel through a Zenoh
    shared-memory pool of that size (camera frames between processes on one host)."""

    SHM_MIN_BYTES = 64 * 1024

    def __init__(self, service: Service, key: str, shm_bytes: int = 0, **kwargs: Any) -> None:
        self.key = key
        self._service = service
        self._pub = service.session.declare_publisher(key, **kwargs)
        self._shm = ShmPool(shm_bytes) if shm_bytes > 0 else None

    def put(self, msg: Any) -> None:
        payload, encoding = m.encode(msg)
        if self._shm is not None and len(payload) >= self.SHM_MIN_BYTES:
            self._pub.put(self._shm.wrap(payload), encoding=encoding)
        else:
            self._pub.put(payload, encoding=encoding)
        self._service.count("out")

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches (Zenoh matching status)."""
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):  # already closed with the session
            self._pub.undeclare()


class Service:
    """Base of every process. Subclasses set NAME and CONFIG and override setup()/tick()."""

    NAME: str = "service"
    CONFIG: type = NoConfig
    TICK_S: float | None = None  # period of tick(); None: no periodic work
    ZENOH_CONFIG: Path = PEER_CONFIG
    ZENOH_MODE: str | None = None

    def __init__(self, argv: list[str] | None = None) -> None:
        args = self.build_parser().parse_args(argv)
        self.args = args
        self.instance: str = args.instance or self.default_instance(args)
        logging.basicConfig(
            level=getattr(logging, args.log_level.upper(), logging.INFO),
            format=f"%(asctime)s {self.NAME}/{self.instance} %(levelname)s %(message)s",
            stream=sys.stderr,
        )
        self.log = logging.getLogger(f"acoustrap.{self.NAME}")
        self.rig: RigConfig = load_rig(args.rig, args.rig_set)
        self.cfg = load_config(self.CONFIG, args.config, args.set)
        self.keys = Keys(self.rig.name)
        self.counters: Counter[str] = Counter()
        self.last_error = ""
        self.state = "starting"
        self.stop_event = threading.Event()
        self.started = time.monotonic()
        self.session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._slots: list[LatestSlot] = []
        self._last_log: dict[str, float] = {}

    # -- command line --------------------------------------------------------------------
    def build_parser(self) -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(
            prog=f"python -m services.{self.NAME}", description=self.__doc__
        )
        p.add_argument("--config", help="service TOML config file")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                       help="override one field of the service config")
        p.add_argument("--rig", help="rig TOML file (default: deploy/rig/paper.toml)")
        p.add_argument("--rig-set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                       help="override one field of the rig config")
        p.add_argument("--zenoh", default=str(self.ZENOH_CONFIG), help="Zenoh JSON5 config")
        p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to connect to (replaces the config's list)")
        p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on (replaces the config's list)")
        p.add_argument("--instance", default=None, help="instance name (several processes)")
        p.add_argument("--log-level", default="info")
        self.add_arguments(p)
        return p

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """Hook for service-specific flags."""

    def default_instance(self, args: argparse.Namespace) -> str:
        return SINGLETON

    # -- counters, errors, status ------------------------------------------------------
    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def error(self, text: str, counter: str = "errors") -> None:
        """Record an error: counter, last_error in status, and a rate-limited log line."""
        with self._lock:
            self.counters[counter] += 1
            self.last_error = text
        now = time.monotonic()
        if now - self._last_log.get(counter, -1e9) > 1.0:
            self._last_log[counter] = now
            self.log.warning("%s (%s=%d)", text, counter, self.counters[counter])

    def details(self) -> Any:
        """Service-specific status details (JSON-like); override."""
        return None

    def status(self) -> m.Status:
        with self._lock:
            counters = dict(self.counters)
            last_error = self.last_error
        return m.Status(
            service=self.NAME, instance=self.instance, host=m.HOST, state=self.state,
            uptime_s=time.monotonic() - self.started, version=VERSION, pid=os.getpid(),
            counters=counters, last_error=last_error, details=self.details(),
        )

    # -- Zenoh plumbing -----------------------------------------------------------------
    def publisher(self, service: str, topic: str, instance: str | None = None, **kw: Any):
        """Declare a publisher on ``acoustrap/<rig>/<service>/[<instance>/]<topic>``
        (keyword arguments go to :class:`Publisher`, e.g. ``shm_bytes``, ``congestion_control``)."""
        pub = Publisher(self, self.keys.topic(service, topic, instance), **kw)
        self._entities.append(pub)
        return pub

    def decode_sample(self, sample: zenoh.Sample, expected: type | tuple[type, ...]) -> Any:
        """Decode a sample; on failure count it as refused, log and return None."""
        self.count("in")
        try:
            return m.decode(sample.payload.to_bytes(), sample.encoding, expected)
        except m.MessageError as exc:
            self.error(f"refused message on {sample.key_expr}: {exc}", counter="refused")
            return None

    def subscribe(
        self,
        key: str,
        expected: type | tuple[type, ...],
        handler: Callable[[Any], None],
        *,
        latest: bool = False,
        name: str | None = None,
    ) -> None:
        """Subscribe to ``key``; ``handler(msg)`` gets each valid message.

        With ``latest=True`` the handler runs on a worker thread of its own and only ever
        sees the newest message: one that arrives while the handler is busy replaces any
        not yet handled (counted as ``dropped_stale``). Otherwise the handler runs on
        Zenoh's callback thread and must be quick. Handler exceptions are counted and logged.
        """
        label = name or key.rsplit("/", 1)[-1]

        def guarded(msg: Any) -> None:
            try:
                handler(msg)
            except Exception as exc:
                self.log.exception("handler for %s failed", key)
                self.error(f"handler for {label} failed: {type(exc).__name__}: {exc}")

        if latest:
            slot = self.latest_slot(on_drop=lambda: self.count(f"dropped_stale.{label}"))

            def worker() -> None:
                while not self.stop_event.is_set():
                    ok, msg = slot.take(timeout=0.2)
                    if ok:
                        guarded(msg)

            self.spawn_thread(worker, f"latest-{label}")

            def on_sample(sample: zenoh.Sample) -> None:
                msg = self.decode_sample(sample, expected)
                if msg is not None:
                    slot.put(msg)
        else:

            def on_sample(sample: zenoh.Sample) -> None:
                msg = self.decode_sample(sample, expected)
                if msg is not None:
                    guarded(msg)

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, key: str, handler: Callable[[str, bool], None]) -> None:
        """Follow liveliness tokens under ``key`` (e.g. ``keys.alive("locator")``), those
        already present included: ``handler(token_key, alive)`` on each appearance (True)
        and disappearance (False). Undeclared with the service's other entities."""

        def on(sample: zenoh.Sample) -> None:
            try:
                handler(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:
                self.error(f"liveliness handler for {key} failed: {type(exc).__name__}: {exc}")

        self._entities.append(
            self.session.liveliness().declare_subscriber(key, on, history=True)
        )

    def latest_slot(self, on_drop: Callable[[], None] | None = None) -> LatestSlot:
        """A :class:`LatestSlot` that the runtime closes at shutdown (waking its taker)."""
        slot = LatestSlot(on_drop=on_drop)
        self._slots.append(slot)
        return slot

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Declare a queryable; exceptions in ``handler`` are answered with an error reply."""

        def on_query(query: zenoh.Query) -> None:
            try:
                handler(query)
            except Exception as exc:
                self.error(f"query on {key} failed: {type(exc).__name__}: {exc}")
                with contextlib.suppress(Exception):
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())

        self._entities.append(self.session.declare_queryable(key, on_query))

    @staticmethod
    def reply(query: zenoh.Query, msg: Any, key: str | None = None) -> None:
        """Answer ``query`` with a catalogue message."""
        payload, encoding = m.encode(msg)
        query.reply(key or str(query.key_expr), payload, encoding=encoding)

    def spawn_thread(self, target: Callable[[], None], name: str) -> None:
        """Run ``target`` on a daemon thread that :meth:`run` joins at shutdown (the target
        should return once ``stop_event`` is set)."""
        t = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    # -- lifecycle --------------------------------------------------------------------
    def setup(self) -> None:
        """Declare subscriptions, publishers and queryables. Override."""

    def tick(self) -> None:
        """Periodic work every TICK_S seconds. Override."""

    def teardown(self) -> None:
        """Release service resources (called before the session closes). Override."""

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self.stop_event.set()

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.log.info("signal %d: shutting down", signum)
        self.stop_event.set()

    def run(self, install_signals: bool = True) -> int:
        """Open the session, declare token and queryables, run until SIGTERM/SIGINT (or until
        :meth:`stop` when embedded in another program's thread with
        ``install_signals=False``)."""
        if install_signals:
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)
        self.session = open_session(
            self.args.zenoh, mode=self.ZENOH_MODE, connect=self.args.connect,
            listen=self.args.listen,
        )
        # Replies carry this process's own key (not the query's wildcard), so a query over
        # every process (keys.all_status()) gets one distinct reply from each.
        status_key = self.keys.status(self.NAME, self.instance)
        clock_key = self.keys.clock(self.NAME, self.instance)
        self.queryable(status_key, lambda q: self.reply(q, self.status(), key=status_key))
        self.queryable(
            clock_key,
            lambda q: self.reply(q, m.ClockReply(host=m.HOST, t_ns=time.time_ns()), key=clock_key),
        )
        try:
            self.setup()
        except BaseException:
            # a bad calibration file, say: close what is open, or the session's threads keep
            # the process from exiting after main() has printed the error (it hung for
            # minutes with its liveliness never declared)
            self._close(None)
            raise
        token = self.session.liveliness().declare_token(self.keys.alive(self.NAME, self.instance))
        self.state = "running" if self.state == "starting" else self.state
        self.log.info("up: %s (status at %s)", self.keys.alive(self.NAME, self.instance),
                      status_key)
        try:
            next_tick = time.monotonic()
            while not self.stop_event.is_set():
                if self.TICK_S is None:
                    self.stop_event.wait(0.5)
                    continue
                try:
                    self.tick()
                except Exception as exc:
                    self.log.exception("tick failed")
                    self.error(f"tick failed: {type(exc).__name__}: {exc}")
                next_tick += self.TICK_S
                delay = next_tick - time.monotonic()
                if delay < 0:
                    next_tick = time.monotonic()
                    delay = 0
                self.stop_event.wait(delay)
        finally:
            self._close(token)
            self.log.info("stopped")
        return 0

    def _close(self, token: Any) -> None:
        """Stop the slots, tear down, undeclare ``token`` (if any) and every entity, join
        the threads and close the session."""
        self.state = "stopping"
        for slot in self._slots:
            slot.close()
        try:
            self.teardown()
        except Exception:
            self.log.exception("teardown failed")
        if token is not None:
            token.undeclare()
        for ent in reversed(self._entities):
            with contextlib.suppress(Exception):
                ent.undeclare()
        self.stop_event.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.session.close()

    @classmethod
    def main(cls, argv: list[str] | None = None) -> int:
        """Entry point for ``python -m services.<name>``: config errors exit 2 with the
        message, a clean stop exits 0."""
        try:
            service = cls(argv)
        except (ConfigError, ZenohConfigError) as exc:
            print(f"{cls.NAME}: configuration error: {exc}", file=sys.stderr)
            return 2
        try:
            return service.run()
        except (ConfigError, ZenohConfigError) as exc:
            print(f"{cls.NAME}: configuration error: {exc}", file=sys.stderr)
            return 2
