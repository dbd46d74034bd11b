"""Multi-process: router + timing service as real processes (ARCHITECTURE §5)."""

from __future__ import annotations

import signal
import time

import pytest

from common import messages as m
from common.keys import Topic
from tests.harness import RigProcesses, get_queue, wait_for

pytestmark = pytest.mark.integration


def _estimate(q, pred, timeout: float = 10.0) -> m.TimingEstimate:
    deadline = time.monotonic() + timeout
    while True:
        est = get_queue(q, max(0.01, deadline - time.monotonic()), "timing estimate")
        if pred(est):
            return est


def test_timing_service_end_to_end() -> None:
    with RigProcesses() as rig:
        k = rig.keys
        estimates = rig.subscribe(k.topic("timing", Topic.ESTIMATE), m.TimingEstimate)
        events = rig.liveliness_events()
        proc = rig.start("timing", "--set", "publish_period_s=0.2")

        st = rig.status("timing")
        assert st.state == "running" and st.service == "timing" and st.version

        # One query over every process's status gets one reply from each (own reply keys).
        replies = [r.ok for r in rig.session.get(k.all_status(), timeout=5.0) if r.ok]
        services = {m.decode(r.payload.to_bytes(), r.encoding, m.Status).service for r in replies}
        assert {"router", "timing"} <= services
        assert {str(r.key_expr) for r in replies} >= {k.status("router"), k.status("timing")}

        # No samples yet: the configured defaults (paper: 60 ms, 90 ms), and it says so.
        est = _estimate(estimates, lambda e: True)
        assert est.defaults_used and est.t_dip.source == "default"
        assert est.t_dip.median_s == pytest.approx(0.060)
        assert est.t_trans.median_s == pytest.approx(0.090)

        det_key = k.topic("camera", Topic.DETECTION, "H")
        rig.wait_subscribers(det_key)
        # Pairs: t_dip of a pair is the later camera's; pairs of (H, V) ms below.
        t0 = time.time_ns()
        pairs = [(40, 55), (62, 50), (70, 71)]  # pair t_dip: 55, 62, 71 → median 62 ms
        for tid, (dh, dv) in enumerate(pairs, start=1):
            tr = m.Trace(trigger_id=tid, capture_ns=t0)
            for cam, dip in (("H", dh), ("V", dv)):
                rig.put(k.topic("camera", Topic.DETECTION, cam),
                        m.Detection(camera=cam, found=True, u=1.0, v=2.0,
                                    t_dip_ns=dip * 1_000_000, trace=tr))
        est = _estimate(estimates, lambda e: e.t_dip.count == 3)
        assert est.t_dip.source == "measured"
        assert est.t_dip.median_s == pytest.approx(0.062)

        # Applied: capture → controller stamp +60 ms → commit +80 ms later.
        for tid, trans_ms in ((1, 80), (2, 100)):
            cap = time.time_ns()
            tr = (m.Trace(trigger_id=tid, capture_ns=cap)
                  .stamped("capture", t_ns=cap)
                  .stamped("controller", t_ns=cap + 60_000_000)
                  .stamped("commit", t_ns=cap + (60 + trans_ms) * 1_000_000))
            rig.put(k.topic("gateway", Topic.APPLIED),
                    m.Applied(trap_id=tid, ok=True, enabled=True, t_tx_start_ns=cap,
                              t_commit_ns=cap + (60 + trans_ms) * 1_000_000, trace=tr))
        est = _estimate(estimates, lambda e: e.t_trans.count == 2 and e.frame_to_field.count == 2)
        assert est.t_trans.median_s == pytest.approx(0.090)  # median of 80 and 100 ms
        assert est.frame_to_field.median_s == pytest.approx(0.150)  # of 140 and 160 ms
        assert not est.defaults_used

        # Malformed payloads are refused, counted, and the service keeps answering.
        rig.put_raw(det_key, b"\x81\xa3bad\xc1", m.Detection.ENCODING)
        rig.put_raw(det_key, b"not msgpack at all", "text/plain")
        good, _ = m.encode(m.Detection(camera="H", found=False, trace=m.Trace(
            trigger_id=99, capture_ns=1)))
        rig.put_raw(det_key, good, "application/msgpack;Detection/9")
        st = wait_for(lambda: (s := rig.status("timing")).counters.get("refused", 0) >= 3 and s,
                      what="3 refused messages in status")
        assert "refused message" in st.last_error
        assert rig.status("timing").state == "running"

        # SIGTERM: exit 0 and a liveliness DELETE.
        assert proc.stop(signal.SIGTERM) == 0
        seen = []
        while ("DELETE", "timing", "main") not in seen:
            seen.append(get_queue(events, 5.0, "liveliness DELETE after SIGTERM"))
        assert ("PUT", "timing", "main") in seen


def test_sigkill_gives_liveliness_delete_within_one_second() -> None:
    with RigProcesses() as rig:
        proc = rig.start("timing", instance="victim")
        events = rig.liveliness_events()
        t_kill = time.monotonic()
        proc.popen.send_signal(signal.SIGKILL)
        while True:
            ev = get_queue(events, 2.0, "liveliness DELETE after SIGKILL")
            if ev == ("DELETE", "timing", "victim"):
                break
        assert time.monotonic() - t_kill < 1.0


def test_bad_config_exits_with_clear_error() -> None:
    with RigProcesses() as rig:
        proc = rig.start("timing", "--set", "window_s=-3", wait=False)
        assert proc.popen.wait(20) == 2
        assert "field 'window_s' = -3: must lie in [0.1, 86400.0]" in proc.log()
