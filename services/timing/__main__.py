"""``python -m services.timing``: measures the loop's latencies from the stamps every stage
leaves and publishes running estimates (ARCHITECTURE §5).

- t_dip: each Detection's ``t_dip_ns`` (capture → publication, camera host's monotonic
  clock); the pair's t_dip is the later of the two cameras of one trigger.
- t_trans: from the controller's stamp on the trap command to the gateway's commit stamp, as
  carried by the Applied event's trace (command → hologram → CAN → every board committed).
- frame-to-field: from the trigger's capture time to the commit.
Stamps from different hosts are brought to this host's clock with offsets estimated by
round-trip probes of every process's clock queryable. With no samples yet the configured
defaults (the paper's 60 ms and 90 ms) are published with ``source="default"``.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import ClassVar

from common import messages as m
from common.keys import Topic
from common.runtime import Service
from services.timing.stats import ClockOffsets, RollingStat

STAGE_COMMAND = "controller"  # the controller stamps trap commands with this stage
STAGE_COMMIT = "commit"  # the gateway stamps the commit of every board with this stage
STAGE_HOLOGRAM = "hologram"  # the hologram service's stamp


@dataclass(frozen=True)
class TimingServiceConfig:
    """Options of the timing service (seconds)."""

    window_s: float = 30.0  # sliding window of the statistics
    publish_period_s: float = 1.0  # steady publication rate
    min_interval_s: float = 0.05  # publication on change is throttled to this
    clock_probe_period_s: float = 5.0  # round-trip probes of every process's clock
    pair_timeout_s: float = 2.0  # a trigger's H/V pair is given up after this

    RULES: ClassVar[dict[str, tuple[float, float]]] = {
        "window_s": (0.1, 86400.0),
        "publish_period_s": (0.01, 3600.0),
        "min_interval_s": (0.0, 60.0),
        "clock_probe_period_s": (0.1, 3600.0),
        "pair_timeout_s": (0.01, 60.0),
    }


class Timing(Service):
    """Latency estimator of the loop."""

    NAME = "timing"
    CONFIG = TimingServiceConfig
    TICK_S = 0.02

    def setup(self) -> None:
        c = self.cfg
        self.t_dip = RollingStat(c.window_s)
        self.t_trans = RollingStat(c.window_s)
        self.f2f = RollingStat(c.window_s)
        self.t_synth = RollingStat(c.window_s)
        self.clocks = ClockOffsets(window_s=max(60.0, 4 * c.clock_probe_period_s))
        self._pairs: dict[int, tuple[float, dict[str, int]]] = {}
        self._pairs_lock = threading.Lock()
        self._dirty = True
        self._last_pub = 0.0
        self._last_probe = -1e9
        self._probing = False
        k = self.keys
        self.pub = self.publisher("timing", Topic.ESTIMATE)
        self.subscribe(k.topic("camera", Topic.DETECTION, "*"), m.Detection, self.on_detection)
        self.subscribe(k.topic("hologram", Topic.PHASES), m.Hologram, self.on_hologram)
        self.subscribe(k.topic("gateway", Topic.APPLIED), m.Applied, self.on_applied)
        self.subscribe(k.topic("controller", Topic.TRAP), m.TrapCommand, self.on_command)

    # -- samples -------------------------------------------------------------------------
    def _local(self, stamp: m.Stamp) -> int:
        return self.clocks.to_local(stamp.host, stamp.t_ns)

    def on_detection(self, det: m.Detection) -> None:
        now = time.monotonic()
        tid = det.trace.trigger_id
        with self._pairs_lock:
            first, seen = self._pairs.get(tid, (now, {}))
            seen[det.camera] = det.t_dip_ns
            if {"H", "V"} <= set(seen):
                del self._pairs[tid]
                pair = max(seen.values())
            else:
                self._pairs[tid] = (first, seen)
                pair = None
            timeout = self.cfg.pair_timeout_s
            for old in [t for t, (t0, _) in self._pairs.items() if now - t0 > timeout]:
                del self._pairs[old]
                self.count("pairs_incomplete")
        if pair is not None:
            self.t_dip.add(pair * 1e-9, now)
            self.count("t_dip_samples")
            self._dirty = True

    def on_command(self, cmd: m.TrapCommand) -> None:
        self.count("commands")

    def on_hologram(self, holo: m.Hologram) -> None:
        if holo.trace is None:
            return
        cmd, syn = holo.trace.stamp_of(STAGE_COMMAND), holo.trace.stamp_of(STAGE_HOLOGRAM)
        if cmd and syn:
            self.t_synth.add(max(0, self._local(syn) - self._local(cmd)) * 1e-9, time.monotonic())

    def on_applied(self, ev: m.Applied) -> None:
        if not ev.ok:
            self.count("applied_failed")
            return
        if ev.trace is None:
            self.count("applied_untraced")
            return
        now = time.monotonic()
        commit = ev.trace.stamp_of(STAGE_COMMIT)
        commit_local = self._local(commit) if commit else ev.t_commit_ns
        cmd = ev.trace.stamp_of(STAGE_COMMAND)
        if cmd is not None:
            dt = commit_local - self._local(cmd)
            if dt >= 0:
                self.t_trans.add(dt * 1e-9, now)
                self.count("t_trans_samples")
                self._dirty = True
            else:
                self.error(f"negative t_trans {dt} ns for trap {ev.trap_id}", "negative_spans")
        if ev.trace.trigger_id > 0:
            cap = ev.trace.stamp_of("capture")
            cap_local = self._local(cap) if cap else ev.trace.capture_ns
            dt = commit_local - cap_local
            if dt >= 0:
                self.f2f.add(dt * 1e-9, now)
                self.count("f2f_samples")
                self._dirty = True

    # -- estimates -------------------------------------------------------------------------
    def _stat(self, stat: RollingStat, default_s: float, now: float) -> m.LatencyStat:
        s = stat.summary(now)
        if s is None:
            return m.LatencyStat(median_s=default_s, p90_s=default_s, count=0, source="default")
        return m.LatencyStat(median_s=s[0], p90_s=s[1], count=s[2], source="measured")

    def estimate(self) -> m.TimingEstimate:
        now = time.monotonic()
        t = self.rig.timing
        dip = self._stat(self.t_dip, t.t_dip_default_s, now)
        trans = self._stat(self.t_trans, t.t_trans_default_s, now)
        f2f = self._stat(self.f2f, t.t_dip_default_s + t.t_trans_default_s, now)
        return m.TimingEstimate(
            t_dip=dip, t_trans=trans, frame_to_field=f2f,
            defaults_used=dip.source == "default" or trans.source == "default",
            window_s=self.cfg.window_s, clock_offsets_ns=self.clocks.all_offsets(),
            t_ns=time.time_ns(),
        )

    def tick(self) -> None:
        now = time.monotonic()
        due = now - self._last_pub >= self.cfg.publish_period_s
        if due or (self._dirty and now - self._last_pub >= self.cfg.min_interval_s):
            self._dirty = False
            self._last_pub = now
            self.pub.put(self.estimate())
        if now - self._last_probe >= self.cfg.clock_probe_period_s and not self._probing:
            self._last_probe = now
            self._probing = True
            threading.Thread(target=self.probe_clocks, daemon=True).start()

    def probe_clocks(self) -> None:
        """One round of clock probes to every process of the rig (Cristian's method)."""
        try:
            t0 = time.time_ns()
            for reply in self.session.get(self.keys.all_clocks(), timeout=2.0):
                t1 = time.time_ns()
                if reply.ok is None:
                    continue
                try:
                    r = m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, m.ClockReply)
                except m.MessageError as exc:
                    self.error(f"bad clock reply: {exc}", "refused")
                    continue
                if r.host != m.HOST:
                    self.clocks.add_probe(r.host, t0, r.t_ns, t1, time.monotonic())
        except Exception as exc:
            if not self.stop_event.is_set():
                self.error(f"clock probe failed: {exc}")
        finally:
            self._probing = False

    def details(self) -> dict:
        est = self.estimate()
        synth = self.t_synth.summary(time.monotonic())
        return {
            "t_dip": m.to_plain(est.t_dip),
            "t_trans": m.to_plain(est.t_trans),
            "frame_to_field": m.to_plain(est.frame_to_field),
            "t_synth_median_s": synth[0] if synth else None,
            "clock_offsets_ns": est.clock_offsets_ns,
        }


if __name__ == "__main__":
    sys.exit(Timing.main())
