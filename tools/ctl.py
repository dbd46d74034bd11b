"""``python -m tools.ctl``: the operator console of a real or a simulated rig.

Commands (positions in millimetres in {C_T}, as a person types them; messages carry metres)::

    status                                   every process: alive, state, counters, last error
    arm [--material positive|negative] [--strategy S] [--param NAME=VALUE ...]
    disarm | reset | off                     off: the array off now, in any state
    trap KIND --at X,Y,Z [--material M]      a manual trap (the paper's manual mode)
    move --to X,Y,Z                          carry the held particle (the controller decides)
    watch [--duration-s T]                   transitions, held/lost, latencies: one line each
    wait-held [--timeout-s T]                exit 0 once the controller holds a particle
    drop [--at X,Y,Z] [--velocity VX,VY,VZ]  release the particle (simulated rig; mm, mm/s)
    wait-alive SERVICE[/INSTANCE] ... [--timeout-s T]   until their liveliness tokens are up
                                             (deploy/launch/rig.sh waits with it)

Connection: ``--connect ENDPOINT`` (default ``tcp/127.0.0.1:7447``, the loopback router),
``--zenoh FILE`` for a config such as ``deploy/multihost/operator.json5`` (its endpoints unless
``--connect`` is given), ``--rig NAME|FILE`` (the rig's name, or its TOML file; default the
rig of ``deploy/rig/paper.toml``). The console is a Zenoh client (it listens on nothing) and
multicast scouting is off, as in every project configuration.

Commands go to the controller as a query on ``acoustrap/<rig>/controller/command``: the reply
is the controller's state after the command, or its reason for refusing it, which is printed
(stderr) with exit code 1. ``--json`` (before or after the command) prints JSON instead: one
object per command, one object per line for ``watch``. Exit codes: 0 done (held, for
wait-held), 1 refused / not held / failed, 2 bad command line, 3 nothing answered (router,
controller or simulator unreachable).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common import messages as m
from common.keys import SINGLETON, Keys, Topic
from common.rig import ConfigError, load_rig
from common.zsession import ZenohConfigError, get_replies, open_session
from services.controller.config import STRATEGIES

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# the common flags' defaults, filled in after parsing (the flags are accepted before and after
# the command, so the parsers themselves must leave a flag that was not given unset)
COMMON_DEFAULTS: dict[str, Any] = {"connect": None, "zenoh": None, "rig": None, "json": False,
                                   "timeout_query_s": 5.0}
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3



class UnreachableError(RuntimeError):
    """No process answered (router, controller or simulator not up)."""


class RefusedError(RuntimeError):
    """The controller (or the simulator) refused, with its reason."""


# ---------------------------------------------------------------------------------------
# Parsing helpers


def parse_mm(text: str, what: str = "--at") -> np.ndarray:
    """``"25,25,40"`` (mm) → metres; argparse error naming the flag and value otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"{what} = {text!r}: expected X,Y,Z in millimetres, "
                                         "e.g. 25,25,40")
    return np.asarray(values) * 1e-3


def parse_param(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` with a numeric value (a controller option for this arm)."""
    name, sep, value = str(text).partition("=")
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not sep or not name or not np.isfinite(number):
        raise argparse.ArgumentTypeError(f"--param = {text!r}: expected NAME=NUMBER, e.g. "
                                         "max_attempts=3")
    return name, number


def _mm(v: Any) -> str:
    return "[" + ", ".join(f"{x * 1e3:.3f}" for x in v) + "] mm"


def _stamp(t: float | None = None) -> str:
    t = time.time() if t is None else t
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t * 1000) % 1000:03d}"


# ---------------------------------------------------------------------------------------
# The console


class Console:
    """The operator's view of one rig over an open Zenoh session."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout_s: float = 5.0) -> None:
        self.session, self.keys, self.timeout_s = session, keys, timeout_s

    # -- commands to the controller -----------------------------------------------------
    def command(self, cmd: m.ControllerCommand) -> m.ControllerState:
        """Send one command and return the controller's state after it; RefusedError with
        the controller's reason, UnreachableError when no controller answers."""
        key = self.keys.topic("controller", Topic.COMMAND)
        payload, encoding = m.encode(cmd)
        replies = get_replies(self.session, key, self.timeout_s, payload=payload,
                              encoding=encoding)
        for reply in replies:
            if reply.ok is not None:
                return m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding,
                                m.ControllerState)
            raise RefusedError(reply.err.payload.to_bytes().decode(errors="replace"))
        raise UnreachableError(f"no controller answered on {key} within {self.timeout_s} s")

    # -- status -------------------------------------------------------------------------
    def alive(self) -> set[tuple[str, str]]:
        """(service, instance) of every liveliness token of the rig."""
        out = set()
        for reply in self.session.liveliness().get(self.keys.alive(), timeout=self.timeout_s):
            if reply.ok is not None:
                try:
                    _, svc, inst = Keys.parse_alive(str(reply.ok.key_expr))
                except ValueError:
                    continue
                out.add((svc, inst))
        return out

    def status(self) -> list[dict[str, Any]]:
        """Every process of the rig: liveliness and its status reply (None when it has no
        token or did not answer), sorted by service and instance."""
        alive = self.alive()
        found: dict[tuple[str, str], m.Status | str] = {}
        for reply in get_replies(self.session, self.keys.all_status(), self.timeout_s):
            if reply.ok is None:
                continue
            try:
                st = m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.Status)
            except m.MessageError as exc:
                parts = str(reply.ok.key_expr).split("/")
                found[(parts[2], parts[3]) if len(parts) > 3 else ("?", "?")] = str(exc)
                continue
            found[(st.service, st.instance)] = st
        rows = []
        for svc, inst in sorted(alive | set(found)):
            st = found.get((svc, inst))
            row: dict[str, Any] = {"service": svc, "instance": inst,
                                   "alive": (svc, inst) in alive}
            if isinstance(st, m.Status):
                row["status"] = m.to_plain(st)
            elif isinstance(st, str):
                row["status_error"] = st
            rows.append(row)
        return rows

    def wait_alive(self, wanted: list[tuple[str, str]], timeout_s: float) -> set[tuple[str, str]]:
        """Wait until every (service, instance) has its liveliness token, or ``timeout_s``;
        returns the ones still missing (empty: all up)."""
        missing = set(wanted)
        lock = threading.Lock()
        done = threading.Event()

        def on(sample: Any) -> None:
            try:
                _, svc, inst = Keys.parse_alive(str(sample.key_expr))
            except ValueError:
                return
            with lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    missing.discard((svc, inst))
                elif (svc, inst) in wanted:
                    missing.add((svc, inst))
                if not missing:
                    done.set()

        sub = self.session.liveliness().declare_subscriber(self.keys.alive(), on, history=True)
        try:
            with lock:
                if not missing:
                    done.set()
            done.wait(timeout_s)
        finally:
            sub.undeclare()
        with lock:
            return set(missing)

    def controller_state(self) -> dict[str, Any] | None:
        """The controller's status details (state, reason, ...) or None."""
        key = self.keys.status("controller")
        for reply in get_replies(self.session, key, self.timeout_s):
            if reply.ok is not None:
                st = m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.Status)
                return st.details if isinstance(st.details, dict) else None
        return None

    # -- the simulated rig --------------------------------------------------------------
    def drop(self, position_m: np.ndarray | None, velocity_m_s: np.ndarray | None) -> m.SimTruth:
        """Release the simulator's particle (from the scenario's ranges without arguments)."""
        key = self.keys.topic("simulator", "drop")
        params: dict[str, str] = {}
        if position_m is not None:
            params.update({n: repr(float(v)) for n, v in zip("xyz", position_m)})
        if velocity_m_s is not None:
            params.update({n: repr(float(v)) for n, v in zip(("vx", "vy", "vz"), velocity_m_s)})
        selector = zenoh.Selector(key, params) if params else key
        for reply in get_replies(self.session, selector, self.timeout_s):
            if reply.ok is not None:
                return m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.SimTruth)
            why = reply.err.payload.to_bytes().decode(errors="replace")
            raise RefusedError(f"simulator: {why}")
        raise UnreachableError(f"no simulator answered on {key} within {self.timeout_s} s "
                               "(drop works on a simulated rig only)")

    # -- following the controller --------------------------------------------------------
    def follow(self, on_event: Callable[[dict[str, Any]], None], stop: threading.Event,
               latency_period_s: float = 1.0) -> None:
        """Call ``on_event`` for each controller transition or refusal, trap held or lost,
        latency estimate (at most every ``latency_period_s``), failed transfer and process
        coming or going, until ``stop`` is set. Events are dicts with an ``event`` field."""
        events: queue.Queue = queue.Queue()
        k = self.keys

        def decoder(cls: type, kind: str) -> Callable[[Any], None]:
            def on(sample: Any) -> None:
                try:
                    events.put((kind, m.decode(sample.payload.to_bytes(), sample.encoding, cls)))
                except m.MessageError as exc:
                    events.put(("refused", f"{sample.key_expr}: {exc}"))
            return on

        def on_alive(sample: Any) -> None:
            try:
                _, svc, inst = Keys.parse_alive(str(sample.key_expr))
            except ValueError:
                return
            events.put(("alive", (svc, inst, sample.kind == zenoh.SampleKind.PUT)))

        subs = [
            self.session.declare_subscriber(k.topic("controller", Topic.STATE),
                                            decoder(m.ControllerState, "state")),
            self.session.declare_subscriber(k.topic("timing", Topic.ESTIMATE),
                                            decoder(m.TimingEstimate, "latency")),
            self.session.declare_subscriber(k.topic("gateway", Topic.APPLIED),
                                            decoder(m.Applied, "applied")),
            self.session.liveliness().declare_subscriber(k.alive(), on_alive),
        ]
        last: tuple[str, str] | None = None
        next_latency = 0.0
        try:
            while not stop.is_set():
                try:
                    kind, msg = events.get(timeout=0.1)
                except queue.Empty:
                    continue
                now = time.time()
                if kind == "state":
                    refused = msg.state == msg.previous and "refused" in msg.reason
                    if last == (msg.state, msg.reason):
                        continue  # the periodic re-publication of the same state
                    if not refused:  # a refusal changes nothing: the state stays as it was
                        last = (msg.state, msg.reason)
                    name = ("refused" if refused else "held" if msg.state == "holding"
                            else "lost" if msg.state == "lost" else "state")
                    on_event({"event": name, "t": now, "state": msg.state,
                              "previous": msg.previous, "reason": msg.reason,
                              "trap_id": msg.trap_id, "attempts": msg.attempts})
                elif kind == "latency":
                    if now < next_latency:
                        continue
                    next_latency = now + latency_period_s
                    on_event({"event": "latency", "t": now, **{
                        name: {"median_s": s.median_s, "p90_s": s.p90_s, "count": s.count,
                               "source": s.source}
                        for name, s in (("t_dip", msg.t_dip), ("t_trans", msg.t_trans),
                                        ("frame_to_field", msg.frame_to_field))}})
                elif kind == "applied":
                    if not msg.ok:
                        on_event({"event": "transfer-failed", "t": now, "trap_id": msg.trap_id,
                                  "error": msg.error})
                elif kind == "alive":
                    svc, inst, up = msg
                    on_event({"event": "up" if up else "gone", "t": now, "service": svc,
                              "instance": inst})
                else:
                    on_event({"event": "bad-message", "t": now, "error": msg})
        finally:
            for sub in subs:
                sub.undeclare()

    def wait_held(self, timeout_s: float,
                  on_event: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Wait until the controller is holding (or failed, or ``timeout_s`` passed); returns
        the last state event, with ``held`` True or False."""
        stop = threading.Event()
        result: dict[str, Any] = {}

        def on(ev: dict[str, Any]) -> None:
            if on_event is not None:
                on_event(ev)
            if "state" in ev:
                result.update(ev)
                if ev["state"] in ("holding", "failed"):
                    stop.set()

        t0 = time.monotonic()
        follower = threading.Thread(target=self.follow, args=(on, stop), daemon=True)
        follower.start()
        # A controller that already holds publishes it only every state_period_s: ask now.
        details = self.controller_state()
        if details is not None and (details.get("state") in ("holding", "failed")
                                    or "state" not in result):
            # the state now (unless a published one came first): what a timeout reports when
            # no state is published within it (the period is state_period_s, 1 s shipped)
            result.update({"event": "state", "state": details.get("state", "?"),
                           "reason": details.get("reason", ""), "t": time.time()})
            if details.get("state") in ("holding", "failed"):
                stop.set()
        elif details is None and not stop.is_set():
            stop.set()
            follower.join(5)
            raise UnreachableError(f"no controller answered on {self.keys.status('controller')}")
        stop.wait(max(0.0, timeout_s - (time.monotonic() - t0)))
        stop.set()
        follower.join(5)
        result["held"] = result.get("state") == "holding"
        result["waited_s"] = time.monotonic() - t0
        return result


# ---------------------------------------------------------------------------------------
# Output


def format_state(st: m.ControllerState) -> str:
    """One line for the controller's state after a command."""
    return f"controller {st.state}: {st.reason}"


def format_status_row(row: dict[str, Any]) -> list[str]:
    """Lines of one process in ``status``."""
    name = f"{row['service']}/{row['instance']}"
    alive = "alive" if row["alive"] else "NO TOKEN"
    st = row.get("status")
    if st is None:
        why = row.get("status_error", "no status reply")
        return [f"{name:<22} {alive:<8} {why}"]
    head = (f"{name:<22} {alive:<8} {st['state']:<9} up {st['uptime_s']:8.1f} s  "
            f"pid {st['pid']:<7} {st['host']}")
    lines = [head]
    details = st.get("details")
    if row["service"] == "controller" and isinstance(details, dict):
        lines.append(f"    state {details.get('state')}: {details.get('reason')}")
        if details.get("last_refusal"):
            lines.append(f"    last refusal: {details['last_refusal']}")
    counters = st.get("counters") or {}
    if counters:
        text = " ".join(f"{k}={v}" for k, v in sorted(counters.items()))
        lines.append(f"    {text if len(text) <= 200 else text[:197] + '...'}")
    if st.get("last_error"):
        lines.append(f"    last error: {st['last_error']}")
    return lines


def format_event(ev: dict[str, Any]) -> str:
    """One line of ``watch``."""
    t = _stamp(ev.get("t"))
    kind = ev["event"]
    if kind in ("state", "held", "lost"):
        tag = {"held": "HELD ", "lost": "LOST "}.get(kind, "")
        return (f"{t} {tag}{ev['previous']} → {ev['state']}: {ev['reason']}"
                + (f" (trap {ev['trap_id']}, attempt {ev['attempts']})" if ev["trap_id"] else ""))
    if kind == "refused":
        return f"{t} refused: {ev['reason']}"
    if kind == "latency":
        def one(name: str, label: str) -> str:
            s = ev[name]
            mark = "" if s["source"] == "measured" else " (default)"
            return f"{label} {s['median_s'] * 1e3:.1f} ms (p90 {s['p90_s'] * 1e3:.1f}){mark}"
        return (f"{t} latency {one('t_dip', 't_dip')}  {one('t_trans', 't_trans')}  "
                f"{one('frame_to_field', 'frame→field')}  [{ev['t_trans']['count']} samples]")
    if kind == "transfer-failed":
        return f"{t} transfer of trap {ev['trap_id']} failed: {ev['error']}"
    if kind in ("up", "gone"):
        return f"{t} {ev['service']}/{ev['instance']} {kind}"
    return f"{t} {kind}: {ev.get('error', '')}"


def _emit(args: argparse.Namespace, obj: Any, text: str, err: bool = False) -> None:
    if args.json:
        print(json.dumps(obj, sort_keys=True, default=str), flush=True)
    else:
        print(text, file=sys.stderr if err else sys.stdout, flush=True)


# ---------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    # defaults on the main parser only: a flag given after the command must not be reset
    sup = argparse.SUPPRESS
    common.add_argument("--connect", action="append", default=sup, metavar="ENDPOINT",
                        help=f"router endpoint (default {DEFAULT_ENDPOINT}; repeatable)")
    common.add_argument("--zenoh", default=sup, metavar="FILE",
                        help="Zenoh config, e.g. deploy/multihost/operator.json5")
    common.add_argument("--rig", default=sup, metavar="NAME|FILE",
                        help="rig name or rig TOML file (default: deploy/rig/paper.toml)")
    common.add_argument("--json", action="store_true", default=sup, help="print JSON")
    common.add_argument("--timeout-query-s", type=float, default=sup, metavar="T",
                        help="how long to wait for the router and for a reply (default 5 s)")

    ap = argparse.ArgumentParser(prog="python -m tools.ctl", parents=[common],
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def add(name: str, text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], help=text, description=text)

    add("status", "every process: alive, state, counters, last error")
    p = add("arm", "arm the controller (it then traps the next particle it sees)")
    p.add_argument("--material", default="", choices=("positive", "negative"),
                   help="contrast: positive (PS: octahedral trap) or negative (PDMS: focus)")
    p.add_argument("--strategy", default="", help=f"placement strategy ({', '.join(STRATEGIES)})")
    p.add_argument("--param", action="append", default=[], type=parse_param,
                   metavar="NAME=VALUE", help="override a numeric controller option")
    add("disarm", "disarm: array off, controller idle")
    add("reset", "clear a failed or fault state (back to armed)")
    add("off", "switch the array off now, in any state")
    p = add("trap", "place a manual trap (the paper's manual mode)")
    p.add_argument("kind", choices=tuple(k for k in m.TRAP_KINDS if k != "off"))
    p.add_argument("--at", required=True, type=lambda s: parse_mm(s, "--at"), metavar="X,Y,Z",
                   help="trap centre in mm in {C_T}")
    p.add_argument("--material", default="", choices=("", "positive", "negative"),
                   help="contrast of the particle (rest compensation), if known")
    p = add("move", "carry the held particle to a point")
    p.add_argument("--to", required=True, type=lambda s: parse_mm(s, "--to"), metavar="X,Y,Z",
                   help="target in mm in {C_T}")
    p = add("watch", "follow the controller: one line per event")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    p.add_argument("--latency-period-s", type=float, default=1.0,
                   help="at most one latency line per this many seconds")
    p = add("wait-held", "wait until a particle is held (exit 0), failed or timed out (1)")
    p.add_argument("--timeout-s", type=float, default=60.0)
    p.add_argument("--quiet", action="store_true", help="do not print the events meanwhile")
    p = add("wait-alive", "wait for processes' liveliness tokens")
    p.add_argument("processes", nargs="+", metavar="SERVICE[/INSTANCE]",
                   help="e.g. controller camera/H (instance main when not given)")
    p.add_argument("--timeout-s", type=float, default=60.0)
    p = add("drop", "release the particle (simulated rig only)")
    p.add_argument("--at", default=None, type=lambda s: parse_mm(s, "--at"), metavar="X,Y,Z",
                   help="release point in mm (default: the scenario's)")
    p.add_argument("--velocity", default=None, type=lambda s: parse_mm(s, "--velocity"),
                   metavar="VX,VY,VZ", help="initial velocity in mm/s (needs --at)")
    return ap


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line, common flags before or after the command."""
    args = build_parser().parse_args(argv)
    for name, default in COMMON_DEFAULTS.items():
        if not hasattr(args, name):
            setattr(args, name, default)
    return args


def _rig_name(spec: str | None) -> str:
    if spec is None:
        return load_rig().name
    if spec.endswith(".toml") or Path(spec).is_file():
        return load_rig(spec).name
    return spec


def run(args: argparse.Namespace, console: Console) -> int:
    """Run one parsed command on ``console``; returns the exit code."""
    cmd = args.cmd
    if cmd == "status":
        rows = console.status()
        if not rows:
            raise UnreachableError(f"no process of rig {console.keys.rig} answered")
        if args.json:
            print(json.dumps(rows, sort_keys=True, default=str))
        else:
            for row in rows:
                print("\n".join(format_status_row(row)))
        return EXIT_OK
    if cmd in ("arm", "disarm", "reset", "off", "trap", "move"):
        fields: dict[str, Any] = {"action": cmd}
        if cmd == "arm":
            fields.update(material=args.material, strategy=args.strategy,
                          params=dict(args.param))
        elif cmd == "trap":
            fields.update(kind=args.kind, position_m=args.at, material=args.material)
        elif cmd == "move":
            fields.update(position_m=args.to)
        try:
            st = console.command(m.ControllerCommand(**fields))
        except RefusedError as exc:
            _emit(args, {"ok": False, "command": cmd, "refused": str(exc)},
                  f"refused: {exc}", err=True)
            return EXIT_REFUSED
        _emit(args, {"ok": True, "command": cmd, "state": m.to_plain(st)}, format_state(st))
        return EXIT_OK
    if cmd == "drop":
        if args.velocity is not None and args.at is None:
            raise argparse.ArgumentTypeError("--velocity needs --at")
        truth = console.drop(args.at, args.velocity)
        _emit(args, {"ok": True, "truth": m.to_plain(truth)},
              f"dropped: particle ({truth.material}, {truth.diameter_m * 1e6:.0f} µm) at "
              f"{_mm(truth.position_m)}, episode {truth.episode}")
        return EXIT_OK
    if cmd == "wait-alive":
        wanted = []
        for spec in args.processes:
            svc, _, inst = spec.partition("/")
            wanted.append((svc, inst or SINGLETON))
        t0 = time.monotonic()
        missing = console.wait_alive(wanted, args.timeout_s)
        names = sorted(f"{s}/{i}" for s, i in missing)
        if missing:
            _emit(args, {"ok": False, "missing": names},
                  f"not alive after {args.timeout_s:g} s: {', '.join(names)}", err=True)
            return EXIT_REFUSED
        _emit(args, {"ok": True, "alive": sorted(args.processes),
                     "waited_s": time.monotonic() - t0},
              f"alive: {' '.join(args.processes)} ({time.monotonic() - t0:.1f} s)")
        return EXIT_OK
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def show(ev: dict[str, Any]) -> None:
        _emit(args, ev, format_event(ev))

    if cmd == "watch":
        if args.duration_s is not None:
            timer = threading.Timer(args.duration_s, stop.set)
            timer.daemon = True  # a watch ended otherwise (SIGTERM) must not wait for it
            timer.start()
        try:
            console.follow(show, stop, latency_period_s=args.latency_period_s)
        except KeyboardInterrupt:
            stop.set()
        return EXIT_OK
    # wait-held
    res = console.wait_held(args.timeout_s, None if args.quiet or args.json else show)
    if res["held"]:
        text = f"held: {res.get('reason', '')} (after {res['waited_s']:.1f} s)"
    elif res.get("state") == "failed":
        text = f"not held: failed: {res.get('reason', '')}"
    else:
        text = (f"not held within {args.timeout_s:g} s (state {res.get('state', '?')}: "
                f"{res.get('reason', '')})")
    _emit(args, {"ok": res["held"], **res}, text, err=not res["held"])
    return EXIT_OK if res["held"] else EXIT_REFUSED


def main(argv: list[str] | None = None) -> int:
    """Entry point (``python -m tools.ctl``)."""
    args = parse_args(argv)
    try:
        keys = Keys(_rig_name(args.rig))
        connect = args.connect
        if connect is None and args.zenoh is None:
            connect = [DEFAULT_ENDPOINT]
        session = open_session(args.zenoh, mode="client", connect=connect,
                               listen=[] if args.zenoh is None else None,
                               connect_timeout_s=args.timeout_query_s)
    except (ConfigError, ZenohConfigError, ValueError) as exc:
        print(f"ctl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # zenoh refuses to open (bad endpoint, no router in client mode)
        print(f"ctl: cannot open a Zenoh session: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    try:
        return run(args, Console(session, keys, timeout_s=args.timeout_query_s))
    except UnreachableError as exc:
        _emit(args, {"ok": False, "unreachable": str(exc)}, f"ctl: {exc}", err=True)
        return EXIT_UNREACHABLE
    except RefusedError as exc:
        _emit(args, {"ok": False, "refused": str(exc)}, f"refused: {exc}", err=True)
        return EXIT_REFUSED
    except argparse.ArgumentTypeError as exc:
        print(f"ctl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    finally:
        session.close()


def exit_now(code: int) -> None:
    """End the process with ``code`` once stdout and stderr are flushed, without the
    interpreter's teardown: a Zenoh callback thread still inside the Rust library when
    Python finalises is ended with pthread_exit, whose unwinding through Rust frames aborts
    the process ("FATAL: exception not rethrown", exit 134: seen once in the test suite after
    ``wait-held`` had printed its answer), turning a console command that worked into a
    failure. The session is closed by then (``main``); nothing else is left to clean up."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    exit_now(main())
