"""``python -m tools.bench zenoh --json FILE``: Zenoh transport figures for the rig.

- one-hop latency of 1 KiB messages between two processes connected to a local router
  (ping-pong, half the round trip; p50 and p99), for peers (direct link learnt by gossip)
  and for clients (every message through the router);
- throughput of 5 MB frames (one camera's 2448 × 2050 mono8 image plus header) between two
  processes, with and without Zenoh shared memory. The rig needs 30 frames/s (two cameras
  at 15 FPS); the goal is ≥ 60 frames/s and p99 ≤ 2 ms for 1 KiB.

The baseline measured in the same run is a plain TCP socket on loopback doing the same
ping-pong and the same bulk transfer: it bounds what any middleware can reach here.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common.zsession import ShmPool, loopback_endpoint, make_config

REPO = Path(__file__).resolve().parent.parent
FRAME_BYTES = 2448 * 2050 + 200
PING_BYTES = 1024


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise TimeoutError(f"router not listening on {port}")


def _session(endpoint: str, mode: str, shm: bool = True):
    """A session like the services'; ``shm=False`` switches Zenoh shared memory off entirely
    (otherwise Zenoh moves large payloads through shared memory by itself on one host)."""
    import zenoh

    listen = ["tcp/127.0.0.1:0"] if mode == "peer" else []
    conf = make_config(mode=mode, connect=[endpoint], listen=listen)
    conf.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    return zenoh.open(conf)


# -- roles run in child processes --------------------------------------------------------
def role_echo(endpoint: str, mode: str) -> None:
    """Answer every ping with a pong of the same payload, until stdin closes."""
    s = _session(endpoint, mode)
    pub = s.declare_publisher("bench/pong")
    sub = s.declare_subscriber("bench/ping", lambda sample: pub.put(sample.payload))
    print("ready", flush=True)
    sys.stdin.read()
    sub.undeclare()
    s.close()


def role_sink(endpoint: str, shm: bool, expect: int) -> None:
    """Receive ``expect`` frames, touch every byte, print frames/s as JSON."""
    s = _session(endpoint, "peer", shm)
    got: list[float] = []
    done = threading.Event()
    shm_seen = [0]

    def on(sample) -> None:
        if sample.payload.as_shm() is not None:
            shm_seen[0] += 1
        data = sample.payload.to_bytes()
        if len(data) != FRAME_BYTES:
            return
        got.append(time.perf_counter())
        if len(got) >= expect:
            done.set()

    sub = s.declare_subscriber("bench/frame", on)
    print("ready", flush=True)
    ok = done.wait(120)
    n = len(got)
    rate = (n - 1) / (got[-1] - got[0]) if n > 1 else 0.0
    print(json.dumps({"frames": n, "complete": ok, "frames_per_s": rate,
                      "received_as_shm": shm_seen[0]}), flush=True)
    sub.undeclare()
    s.close()


# -- measurements in the parent --------------------------------------------------------
def _spawn(*args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "tools.bench_zenoh", *args], cwd=REPO,
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline().strip()
    if line != "ready":
        p.kill()
        raise RuntimeError(f"bench child {args} did not start: {line!r}")
    return p


def zenoh_latency(endpoint: str, mode: str, n: int) -> dict:
    echo = _spawn("--role", "echo", "--endpoint", endpoint, "--mode", mode)
    s = _session(endpoint, mode)
    try:
        pub = s.declare_publisher("bench/ping")
        got = threading.Event()
        s.declare_subscriber("bench/pong", lambda _sample: got.set())
        payload = os.urandom(PING_BYTES)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        # warm up until the pongs flow (the subscriber path may take a moment to settle)
        while time.monotonic() < deadline:
            got.clear()
            pub.put(payload)
            if got.wait(0.2):
                break
        rtts = []
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            if not got.wait(1.0):
                continue
            rtts.append(time.perf_counter() - t0)
        one_hop = np.array(rtts) / 2.0
        return {"mode": mode, "samples": len(rtts), "p50_ms": float(np.median(one_hop) * 1e3),
                "p99_ms": float(np.percentile(one_hop, 99) * 1e3)}
    finally:
        s.close()
        echo.stdin.close()
        echo.wait(10)


def zenoh_throughput(endpoint: str, shm: bool, n: int) -> dict:
    sink = _spawn("--role", "sink", "--endpoint", endpoint, "--shm", "1" if shm else "0",
                  "--expect", str(n))
    s = _session(endpoint, "peer", shm)
    try:
        import zenoh

        pub = s.declare_publisher("bench/frame", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        pool = ShmPool(16 * FRAME_BYTES) if shm else None
        frame = os.urandom(FRAME_BYTES)
        t0 = time.perf_counter()
        for _ in range(n + 5):  # a few extra in case the first ones race the subscription
            pub.put(pool.wrap(frame) if pool else frame)
        send_s = time.perf_counter() - t0
        out = json.loads(sink.stdout.readline())
        out.update({"shm": shm, "send_s": send_s,
                    "shm_fallbacks": pool.fallbacks if pool else None})
        return out
    finally:
        s.close()
        sink.wait(30)


def tcp_baseline(n_ping: int, n_frames: int) -> dict:
    """Plain TCP on loopback: ping-pong of 1 KiB and bulk 5 MB frames, same sizes."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]

    def echo() -> None:
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while True:
            data = conn.recv(PING_BYTES, socket.MSG_WAITALL)
            if len(data) < PING_BYTES:
                break
            conn.sendall(data)
        conn.close()

    t = threading.Thread(target=echo, daemon=True)
    t.start()
    c = socket.create_connection(("127.0.0.1", port))
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    payload = os.urandom(PING_BYTES)
    rtts = []
    for _ in range(n_ping):
        t0 = time.perf_counter()
        c.sendall(payload)
        c.recv(PING_BYTES, socket.MSG_WAITALL)
        rtts.append(time.perf_counter() - t0)
    c.close()
    t.join(5)

    def sink() -> None:
        conn, _ = srv.accept()
        for _ in range(n_frames):
            conn.recv(FRAME_BYTES, socket.MSG_WAITALL)
        conn.close()

    t = threading.Thread(target=sink, daemon=True)
    t.start()
    c = socket.create_connection(("127.0.0.1", port))
    frame = os.urandom(FRAME_BYTES)
    t0 = time.perf_counter()
    for _ in range(n_frames):
        c.sendall(frame)
    t.join(60)
    rate = n_frames / (time.perf_counter() - t0)
    c.close()
    srv.close()
    one_hop = np.array(rtts) / 2
    return {"p50_ms": float(np.median(one_hop) * 1e3), "p99_ms": float(np.percentile(one_hop, 99)
            * 1e3), "frames_per_s": rate}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench zenoh")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--pings", type=int, default=2000)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--role", choices=["echo", "sink"], help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="peer", help=argparse.SUPPRESS)
    ap.add_argument("--expect", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--shm", default="1", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "echo":
        role_echo(args.endpoint, args.mode)
        return 0
    if args.role == "sink":
        role_sink(args.endpoint, args.shm == "1", args.expect)
        return 0

    port = _free_port()
    endpoint = loopback_endpoint(port)
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_port(port)
        print("measuring 1 KiB one-hop latency (peer, client) ...", flush=True)
        lat = [zenoh_latency(endpoint, mode, args.pings) for mode in ("peer", "client")]
        print("measuring 5 MB frame throughput (without, with shared memory) ...", flush=True)
        thr = [zenoh_throughput(endpoint, shm, args.frames) for shm in (False, True)]
        print("measuring the plain-TCP baseline ...", flush=True)
        base = tcp_baseline(args.pings, args.frames)
    finally:
        router.terminate()
        router.wait(10)

    result = {"latency_1KiB": lat, "throughput_5MB": thr, "tcp_baseline": base,
              "goals": {"p99_ms_max": 2.0, "frames_per_s_min": 60.0}}
    print(f"\n{'1 KiB one-hop':<28}{'p50 ms':>10}{'p99 ms':>10}")
    for r in lat:
        print(f"{'zenoh ' + r['mode']:<28}{r['p50_ms']:>10.3f}{r['p99_ms']:>10.3f}")
    print(f"{'plain TCP (baseline)':<28}{base['p50_ms']:>10.3f}{base['p99_ms']:>10.3f}")
    print(f"\n{'5 MB frames':<28}{'frames/s':>10}")
    for r in thr:
        label = "zenoh shm" if r["shm"] else "zenoh tcp"
        print(f"{label:<28}{r['frames_per_s']:>10.1f}   (received as shm: {r['received_as_shm']})")
    print(f"{'plain TCP (baseline)':<28}{base['frames_per_s']:>10.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
