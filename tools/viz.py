"""``python -m tools.viz [--connect EP] [--save FILE.rrd] [--viewer URL] [--rig FILE]``: the
Rerun bridge of a running rig.

Subscribes to the rig's keys and logs what :class:`tools.recording_rerun.RerunBridge` draws
(previews with detections, the 3D scene, hologram phases and field slices, timing, deviations,
controller state, CAN and status counters) to a ``.rrd`` file (``--save``) and/or a Rerun
viewer that listens on ``--viewer URL`` (e.g. one started with ``rerun --bind 127.0.0.1``, URL
``rerun+http://127.0.0.1:9876/proxy``). It keeps up by dropping, not queueing: previews go
through latest-wins slots (one per camera), full camera frames are never subscribed, field
slices are rate-limited (``--set slice_period_s=...``), and every service's status is polled
every ``status_period_s``. SIGTERM/SIGINT flush the recording and exit 0.

Scripts start it as a subprocess through :mod:`tools.rigctl` (the demo does) and stop it with
SIGTERM. The bridge itself (:class:`RerunBridge`) has no Zenoh of its own and can be fed
messages in-process.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from common import messages as m
from common.keys import Topic
from common.rig import ConfigError
from common.runtime import Service
from common.zsession import ZenohConfigError
from tools.recording_rerun import BridgeConfig, RerunBridge

REPO = Path(__file__).resolve().parent.parent
APPLICATION_ID = "acoustrap"


@dataclass(frozen=True)
class VizConfig(BridgeConfig):
    """Bridge options plus how often the services' status is polled (s)."""

    status_period_s: float = 2.0

    RULES = {**BridgeConfig.RULES, "status_period_s": (0.1, 3600.0)}  # noqa: RUF012


class VizService(Service):
    """Bridges the rig's Zenoh keys to Rerun (file and/or viewer)."""

    NAME = "viz"
    CONFIG = VizConfig
    TICK_S = 0.1

    def build_parser(self) -> argparse.ArgumentParser:
        p = super().build_parser()
        p.prog = "python -m tools.viz"
        return p

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--save", default=None, metavar="FILE.rrd",
                            help="write the Rerun recording to this file")
        parser.add_argument("--viewer", default=None, metavar="URL",
                            help="stream to a Rerun viewer's gRPC URL "
                                 "(e.g. rerun+http://127.0.0.1:9876/proxy)")
        parser.add_argument("--recording-id", default=None,
                            help="Rerun recording id (default: a fresh one)")

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        a = self.args
        if a.save is None and a.viewer is None:
            raise ConfigError("give --save FILE.rrd and/or --viewer URL (no viewer is spawned)")
        if a.save is not None and not str(a.save).endswith(".rrd"):
            raise ConfigError(f"--save = {a.save!r}: a Rerun recording file ends in .rrd")
        if a.save is not None and not Path(a.save).resolve().parent.is_dir():
            raise ConfigError(f"--save = {a.save!r}: folder {Path(a.save).parent} does not exist")
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=a.recording_id)
        self.bridge = RerunBridge(self.rig, self.rec, self.cfg)
        sinks: list[Any] = []
        if a.save is not None:
            sinks.append(rr.FileSink(str(a.save)))
        if a.viewer is not None:
            sinks.append(rr.GrpcSink(a.viewer))
        self.rec.set_sinks(*sinks, default_blueprint=self.bridge.blueprint())
        self._last_status = -1e9
        self._slicer = threading.Thread(target=self._slice_loop, name="field-slices",
                                        daemon=True)

    def _slice_loop(self) -> None:
        """Field slices on their own thread: seconds of propagator work must not hold up the
        status polls or the message handlers."""
        while not self.stop_event.wait(0.05):
            try:
                if self.bridge.log_field_slices():
                    self.count("field_slices")
            except Exception as exc:
                self.log.exception("field slices failed")
                self.error(f"field slices failed: {type(exc).__name__}: {exc}")

    def _on(self, key: str) -> Any:
        def handler(msg: Any) -> None:
            if self.bridge.handle(key, msg):
                self.count("out")
        return handler

    def setup(self) -> None:
        k = self.keys
        self.bridge.log_static_scene()
        for cam in ("H", "V"):
            self.subscribe(k.topic("camera", Topic.PREVIEW, cam), m.Preview,
                           self._on(k.topic("camera", Topic.PREVIEW, cam)), latest=True,
                           name=f"preview_{cam}")
            self.subscribe(k.topic("camera", Topic.DETECTION, cam), m.Detection,
                           self._on(k.topic("camera", Topic.DETECTION, cam)))
        plain = [
            ("locator", Topic.STATE, m.ParticleState),
            ("locator", Topic.PREDICTION, m.Prediction),
            ("controller", Topic.TRAP, m.TrapCommand),
            ("controller", Topic.STATE, m.ControllerState),
            ("hologram", Topic.PHASES, m.Hologram),
            ("fpga", Topic.ARRAY, m.ArrayState),
            ("gateway", Topic.APPLIED, m.Applied),
            ("timing", Topic.ESTIMATE, m.TimingEstimate),
            ("simulator", Topic.TRUTH, m.SimTruth),
        ]
        for service, topic, cls in plain:
            key = k.topic(service, topic)
            self.subscribe(key, cls, self._on(key))
        self._slicer.start()
        self.log.info("bridging %s to %s", k.root,
                      " and ".join(x for x in (self.args.save, self.args.viewer) if x))

    def _on_status_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            return
        sample = reply.ok
        status = self.decode_sample(sample, m.Status)
        if status is None:
            return
        try:
            self.bridge.handle(str(sample.key_expr), status)
        except Exception as exc:  # Zenoh would swallow it: count and log instead
            self.log.exception("status of %s/%s not drawn", status.service, status.instance)
            self.error(f"status not drawn: {type(exc).__name__}: {exc}")

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._last_status >= self.cfg.status_period_s:
            self._last_status = now
            # no consolidation: replies to the wildcard query carry the query's key (the
            # runtime replies on query.key_expr), so the default would keep only one
            self.session.get(self.keys.all_status(), self._on_status_reply, timeout=1.0,
                             consolidation=zenoh.ConsolidationMode.NONE)

    def details(self) -> Any:
        return {"save": self.args.save, "viewer": self.args.viewer,
                "entities": len(self.bridge.logged)}

    def teardown(self) -> None:
        if self._slicer.is_alive():
            self._slicer.join(timeout=30.0)
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()
        self.log.info("recording flushed (%d entities, %d logs)", len(self.bridge.logged),
                      sum(self.bridge.logged.values()))


def main(argv: list[str] | None = None) -> int:
    """Entry point: configuration errors exit 2 with the reason, a clean stop exits 0."""
    try:
        service = VizService(argv)
    except (ConfigError, ZenohConfigError) as exc:
        print(f"viz: configuration error: {exc}", file=sys.stderr)
        return 2
    return service.run()


if __name__ == "__main__":
    sys.exit(main())
