"""``python -m services.camera --camera H|V``: one camera's frames in, detections out.

Built on the lead's runtime (``common/runtime.py``: config, rig, Zenoh session, liveliness,
status, clean exit). Keys (``common.keys``; ``<r>`` = ``acoustrap/<rig>``):

- in: the frame source (``sources``); with the simulator, ``<r>/simulator/<cam>/frame``
  (CameraFrame); newest frame wins, stale ones are dropped (``dropped_stale``);
- out: ``<r>/camera/<cam>/detection`` (Detection) for every processed frame, found or an
  explicit miss, with the frame's trace plus a ``camera`` stamp and t_dip = capture →
  publication (ns, this host's clock); ``<r>/camera/<cam>/preview`` (Preview, JPEG with the
  overlay) every ``preview.period_s``.

Region-of-interest tracking (``[roi]``, :mod:`services.camera.roi`): while the locator
tracks the particle (``<r>/locator/state`` arrives) and the detector holds it, the service
asks its camera (``FrameSource.set_roi``; the simulated camera via ``<r>/simulator/<cam>/roi``)
for a window around the predicted position, re-centred as the particle moves, and falls back
to full frames when it loses the particle. A window frame's pixels are measured in a
full-sensor canvas, so every detection is in full-sensor pixels whatever the offsets.

The background model starts from ``background.file`` or, without one, from the first frame
(grey closing, robust to the particle), and then folds in a frame every
``background.blend_period_s`` outside the particle's region. Previews and blends run on a
thread of their own (``chores``, newest wins), never in the frame loop: a blended model is
taken at the next frame. Frames are decoded without copying their pixels
(``sources/framewire.py``). Frames of the wrong size, type
or time are refused and counted (``refused_frames``); undecodable messages are counted by
the runtime (``refused``). A source that fails is disconnected, reported in the status
(state ``reconnecting`` / ``no frames``) and reconnected every ``reconnect_s``.
"""

from __future__ import annotations

import argparse
import collections
import time
from dataclasses import replace
from typing import Any

import numpy as np

from common import messages as m
from common.keys import Topic
from common.rig import ConfigError
from common.runtime import Service
from services.camera.config import CameraServiceConfig
from services.camera.preview import preview_jpeg
from services.camera.roi import FrameCanvas, RoiTracker, lead_periods
from services.camera.sources.base import (
    EndOfStreamError,
    Frame,
    FrameError,
    FrameSource,
    FrameTimeoutError,
    SourceUnavailableError,
)
from services.camera.sources.files import FilesSource
from services.camera.sources.framewire import decode_frame
from services.camera.sources.genicam import GenICamSource
from services.camera.sources.opencv import OpenCVSource
from services.camera.sources.simulator import SimulatorSource
from services.camera.vision.background import BackgroundModel
from services.camera.vision.fast import FastDetector
from services.camera.vision.feature import Feature, SizePrior
from services.camera.vision.paper import PaperDetector

STAGE = "camera"  # the stamp this service adds to each trace
STAGE_RX = "camera_rx"  # the frame arrived (before decoding)


class CameraService(Service):
    """One camera: frames from a source, the particle's image feature, detections."""

    NAME = "camera"
    CONFIG = CameraServiceConfig

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--camera", required=True, choices=("H", "V"),
                            help="which camera: H (side) or V (top)")

    def default_instance(self, args: argparse.Namespace) -> str:
        return args.camera

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        cfg: CameraServiceConfig = self.cfg
        self.camera: str = self.args.camera
        if not cfg.particle_min_m < cfg.particle_max_m:
            raise ConfigError(
                f"field 'particle_min_m' = {cfg.particle_min_m!r}: must be below "
                f"particle_max_m = {cfg.particle_max_m!r}"
            )
        self.prior = SizePrior.from_rig(self.rig, self.camera, cfg.particle_min_m,
                                        cfg.particle_max_m)
        self.background: BackgroundModel | None = None
        self.background_origin = "none"
        if cfg.background.file:
            try:
                self.background = BackgroundModel.load(cfg.background.file,
                                                       cfg.background.coarse_step)
            except ValueError as exc:
                raise ConfigError(f"field 'background.file': {exc}") from exc
            self.background_origin = "file"
        self.fast = FastDetector(self.prior, cfg.fast)
        self.paper = PaperDetector(self.prior, cfg.paper)
        self.t_dip_ms: collections.deque[float] = collections.deque(maxlen=200)
        self.process_ms: collections.deque[float] = collections.deque(maxlen=200)
        self.last_feature: Feature | None = None
        self.last_trigger = 0
        self._last_preview = 0.0
        self._last_blend = time.monotonic()
        self._last_frame = time.monotonic()
        self.source: FrameSource | None = None
        self.connected = False
        self.roi = RoiTracker(cfg.roi, self.rig.camera)
        self.canvas = FrameCanvas()
        self._canvas_stale = True
        self._period_s = 1.0 / self.rig.camera.fps  # measured between consecutive captures
        self._blended: BackgroundModel | None = None  # from the chores thread, not yet in use
        self._last_capture_ns = 0

    # -- setup ----------------------------------------------------------------------------
    def make_source(self) -> FrameSource:
        """The configured frame source of this camera."""
        cfg: CameraServiceConfig = self.cfg
        w, h = self.rig.camera.width, self.rig.camera.height

        def drop() -> None:
            self.count("dropped_stale")

        if cfg.source == "simulator":
            return SimulatorSource(self.camera, w, h, self.keys, self.subscribe, cfg.simulator,
                                   on_drop=drop, publish_roi=self.roi_pub.put)
        if cfg.source == "files":
            return FilesSource(self.camera, w, h, cfg.files, on_drop=drop)
        if cfg.source == "opencv":
            return OpenCVSource(self.camera, w, h, cfg.opencv, on_drop=drop)
        return GenICamSource(self.camera, w, h, cfg.genicam, on_drop=drop)

    def setup(self) -> None:
        self.det_pub = self.publisher("camera", Topic.DETECTION, self.camera)
        self.preview_pub = self.publisher("camera", Topic.PREVIEW, self.camera)
        self.roi_pub = self.publisher("simulator", Topic.ROI, self.camera)
        if self.cfg.roi.enabled:
            self.subscribe(self.keys.topic("locator", Topic.STATE), m.ParticleState,
                           self.on_locator_state)
        self.source = self.make_source()
        # preview and background blending run beside the frame loop, not in it: a full
        # frame's blend (~15-30 ms) or JPEG (~5-10 ms) would hold up the next frame's t_dip
        self.chores = self.latest_slot(on_drop=lambda: self.count("chores_skipped"))
        self.spawn_thread(self.chores_loop, f"chores-{self.camera}")
        self.spawn_thread(self.frame_loop, f"frames-{self.camera}")

    def decode_sample(self, sample: Any, expected: type | tuple[type, ...]) -> Any:
        """Frames are decoded without copying their pixels (``sources/framewire.py``: the
        same validation, the image a view of the payload); other messages as usual."""
        if expected is not m.CameraFrame:
            return super().decode_sample(sample, expected)
        self.count("in")
        t_rx = time.time_ns()
        if sample.payload.as_shm() is not None:
            self.count("frames_shm")  # came through Zenoh shared memory
        try:
            msg = decode_frame(sample.payload.to_bytes(), sample.encoding)
            # when the frame reached this process (transport vs detection in the traces)
            return replace(msg, trace=msg.trace.stamped(STAGE_RX, t_ns=t_rx))
        except m.MessageError as exc:
            self.error(f"refused message on {sample.key_expr}: {exc}", counter="refused")
            return None

    def on_locator_state(self, msg: m.ParticleState) -> None:
        """The locator tracks the particle (its state arrived now)."""
        self.roi.locator_ns = time.time_ns()

    def teardown(self) -> None:
        if self.source is not None:
            self.source.disconnect()

    # -- the frame loop -----------------------------------------------------------------
    def frame_loop(self) -> None:
        """Connect (and reconnect) the source; process the newest frame, one at a time."""
        cfg: CameraServiceConfig = self.cfg
        assert self.source is not None
        while not self.stop_event.is_set():
            if not self.connected:
                try:
                    self.source.connect()
                    self.connected = True
                    self._last_frame = time.monotonic()
                    self.state = "running"
                except SourceUnavailableError as exc:
                    self.state = "reconnecting"
                    self.error(str(exc), counter="source_errors")
                    self.stop_event.wait(cfg.reconnect_s)
                    continue
            try:
                frame = self.source.async_read(timeout_s=min(cfg.frame_timeout_s, 0.5))
            except FrameTimeoutError:
                if time.monotonic() - self._last_frame > cfg.frame_timeout_s:
                    if self.state != "no frames":
                        self.count("frame_timeouts")
                    self.state = "no frames"
                continue
            except FrameError as exc:
                self.error(str(exc), counter="refused_frames")
                continue
            except EndOfStreamError:
                self.state = "end of recording"
                self.stop_event.wait(cfg.reconnect_s)
                continue
            except Exception as exc:  # the backend failed: report, drop it, reconnect
                self.error(f"source {self.source.kind} failed: {exc}", counter="source_errors")
                self.source.disconnect()
                self.connected = False
                self.count("reconnects")
                self.state = "reconnecting"
                continue
            self._last_frame = time.monotonic()
            self.state = "running"
            try:
                self.process(frame)
            except ValueError as exc:
                self.error(f"frame {frame.trace.trigger_id} refused: {exc}",
                           counter="refused_frames")

    def process(self, frame: Frame) -> Feature | None:
        """Detect, publish the Detection (and a preview when due), update the background;
        then ask the camera for the window (or full frames) the next frames need."""
        cfg: CameraServiceConfig = self.cfg
        img = frame.image
        self.count("frames")
        window = frame.is_window(self.rig.camera.width, self.rig.camera.height)
        if self._blended is not None:  # the chores thread folded a frame in: use it now
            self.background, self._blended = self._blended, None
            self._canvas_stale = True
        if window:
            if self.background is None:  # a window cannot start a background: full frames
                self.count("windows_without_background")
                self.request_window(None)
                return None
            if self._canvas_stale:
                self.canvas.refresh(self.background)
                self._canvas_stale = False
            img = self.canvas.paste(img, frame.offset_u, frame.offset_v)
            self.count("window_frames")
        if self.background is None:
            self.background = BackgroundModel.from_single_frame(
                img, 1.3 * self.prior.max_px, cfg.background.coarse_step
            )
            self.background_origin = "estimated from the first frame"
        if self._last_capture_ns and frame.capture_ns > self._last_capture_ns:
            self._period_s = (frame.capture_ns - self._last_capture_ns) * 1e-9
        self._last_capture_ns = frame.capture_ns
        t0 = time.perf_counter()
        if cfg.mode == "paper":
            feature = self.paper.detect(img, self.background)
        else:
            feature = self.fast.detect(img, self.background, frame.capture_ns * 1e-9)
        self.process_ms.append((time.perf_counter() - t0) * 1e3)
        now = time.time_ns()
        t_dip = max(0, now - frame.capture_ns)
        msg = m.Detection(
            camera=self.camera,
            found=feature.found,
            u=feature.u if feature.found else None,
            v=feature.v if feature.found else None,
            diameter_px=float(feature.diameter_px),
            confidence=float(min(max(feature.confidence, 0.0), 1.0)),
            roi=[int(x) for x in feature.roi],
            mode=feature.mode,
            t_dip_ns=min(t_dip, 60 * 10**9),
            trace=frame.trace.stamped(STAGE, t_ns=now),
        )
        self.det_pub.put(msg)
        self.count("detections" if feature.found else "misses")
        self.t_dip_ms.append(t_dip * 1e-6)
        self.last_feature, self.last_trigger = feature, frame.trace.trigger_id
        mono = time.monotonic()
        preview = cfg.preview.period_s > 0 and mono - self._last_preview >= cfg.preview.period_s
        blend = not window and cfg.background.blend_period_s > 0 and (
            mono - self._last_blend >= cfg.background.blend_period_s)
        if preview or blend:
            if preview:
                self._last_preview = mono
            if blend:
                self._last_blend = mono
            # a window frame's canvas is redrawn by the next window: the preview gets a copy
            shown = img.copy() if (preview and window) else img
            self.chores.put((shown, feature, frame.trace.trigger_id, preview, blend))
        if cfg.roi.enabled:
            delivered = frame.trace.stamp_of("transfer_end")
            self.follow(feature, frame.capture_ns,
                        0.0 if delivered is None else (delivered.t_ns - frame.capture_ns) * 1e-9)
        return feature

    def follow(self, feature: Feature, capture_ns: int, delivery_s: float = 0.0) -> None:
        """Ask for the window the tracker wants after this detection (when it changes),
        centred where the particle will be at the first frame the request can reach: a frame
        its camera delivered ``delivery_s`` after capture (the trace's ``transfer_end``; 0
        from sources that do not say) is predicted past the triggers fired meanwhile."""
        now = time.time_ns()
        ahead_s = capture_ns * 1e-9 + lead_periods(
            delivery_s, self._period_s, self.cfg.roi.lead_frames) * self._period_s
        pred = self.fast.predict(ahead_s) if self.cfg.mode == "fast" else None
        uv = None if pred is None else (pred[0], pred[1])
        before = self.roi.window
        want = self.roi.update(feature, uv, now)
        if want != before:
            self.request_window(want)

    def request_window(self, window: Any) -> None:
        """Ask the source for ``window`` (None: full frames); a source without ROI keeps
        full frames and ROI tracking stops asking."""
        assert self.source is not None
        if self.source.set_roi(window, self.cfg.roi.frame_rate_hz):
            self.count("roi_requests" if window is not None else "roi_full_requests")
        else:
            self.roi.window = None

    def publish_preview(self, img: np.ndarray, feature: Feature, trigger_id: int) -> None:
        cfg: CameraServiceConfig = self.cfg
        jpeg = preview_jpeg(img, feature, cfg.preview.scale, cfg.preview.quality)
        h, w = img.shape
        self.preview_pub.put(m.Preview(camera=self.camera, jpeg=jpeg, width=w // cfg.preview.scale,
                                       height=h // cfg.preview.scale, trigger_id=trigger_id))

    def chores_loop(self) -> None:
        """Previews and background blends of the frames the frame loop hands over (newest
        wins): beside the frame loop, so that neither delays a detection."""
        while not self.stop_event.is_set():
            ok, item = self.chores.take(timeout=0.2)
            if not ok:
                continue
            img, feature, trigger_id, preview, blend = item
            try:
                if preview:
                    self.publish_preview(img, feature, trigger_id)
                if blend:
                    self.blend_background(img, feature)
            except Exception as exc:  # a chore must not stop the camera
                self.log.exception("chores of frame %d failed", trigger_id)
                self.error(f"chores of frame {trigger_id} failed: {type(exc).__name__}: {exc}")

    def blend_background(self, img: np.ndarray, feature: Feature) -> None:
        """Fold the frame into the background outside the particle (2 diameters around it,
        or the whole search region when the track is uncertain). The blended model is a new
        one that the frame loop takes at its next frame (the one in use is not touched)."""
        current = self.background
        assert current is not None
        exclude = []
        if feature.found and feature.u is not None and feature.v is not None:
            r = int(2 * max(feature.diameter_px, self.prior.max_px))
            exclude.append((max(int(feature.u) - r, 0), max(int(feature.v) - r, 0),
                            int(feature.u) + r, int(feature.v) + r))
        self._blended = current.blended(img, self.cfg.background.alpha, exclude)
        self.count("background_blends")

    # -- status -------------------------------------------------------------------------
    def details(self) -> Any:
        f = self.last_feature
        return {
            "camera": self.camera,
            "source": self.cfg.source,
            "connected": bool(self.source is not None and self.connected
                              and self.source.is_connected),
            "mode": self.cfg.mode,
            "background": self.background_origin,
            "last_trigger": self.last_trigger,
            "t_dip_ms_median": float(np.median(self.t_dip_ms)) if self.t_dip_ms else None,
            "process_ms_median": float(np.median(self.process_ms)) if self.process_ms else None,
            "roi": None if self.roi.window is None else list(self.roi.window.window),
            "frame_period_ms": round(self._period_s * 1e3, 3),
            "last": None if f is None else {
                "found": f.found, "u": None if f.u is None else float(f.u),
                "v": None if f.v is None else float(f.v), "diameter_px": float(f.diameter_px),
                "mode": f.mode, "reason": f.reason,
            },
        }
