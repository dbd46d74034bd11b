"""The two simulated cameras on their common trigger: what each frame shows and when.

Glue between the world (:mod:`.twin`) and the camera models written in :mod:`.optics` (true
pinhole optics about the paper's J) and :mod:`.render` (the microscope-shadow renderer):

- the scenario's ``[imaging]`` table becomes the renderer's :class:`RenderSettings`
  (noise σ → SNR against the background level, ramp, blur, distractor counts);
- the distractors are drawn once per episode (static debris and bubbles, seen by both
  cameras);
- each trigger's scene is the particle at the trigger time (taken as mid-exposure), the
  hydrophone needle when it is in the tank, and the distractors;
- a camera loses a frame with probability ``frame_drop_rate``, independently per camera,
  from the episode's imaging random stream (deterministic for the seed);
- each camera's region of interest (:class:`Roi`, asked for with a ``RoiRequest``) is what
  it renders, and with the rig's camera model (``common.rig.CameraConfig``) it sets how fast
  the common trigger may fire (:meth:`CameraPair.period_s`: the slower camera's rate, both
  cameras triggered together) and when each frame is delivered (:class:`SensorTimeline`:
  exposure, readout after the previous readout, the frame buffer, the link).
"""

from __future__ import annotations

import collections
import concurrent.futures
import heapq
import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from common import messages as m
from common.rig import CameraConfig, RigConfig, Roi
from services.simulator.framewire import image_buffer
from services.simulator.optics import CAMERA_NAMES, make_true_cameras
from services.simulator.render import (
    Distractor,
    NeedleView,
    ParticleView,
    RenderSettings,
    Scene,
    SimCamera,
    make_sim_camera,
    noise_window,
    random_distractors,
    render_frame,
)
from services.simulator.scenario import ImagingSpec
from services.simulator.twin import Twin


def render_settings(imaging: ImagingSpec) -> RenderSettings:
    """The renderer's settings for the scenario's imaging table."""
    base = RenderSettings()
    snr = math.inf if imaging.noise_std_dn == 0 else base.background_dn / imaging.noise_std_dn
    return RenderSettings(
        snr=max(snr, 0.5),
        illumination_gradient=imaging.illumination_gradient,
        blur_px=imaging.blur_px,
        debris_count=imaging.debris,
        bubble_count=imaging.bubbles,
    ).validated("scenario [imaging]")


@dataclass
class Shot:
    """One camera's outcome for one trigger: the image, or None when the frame was lost;
    ``raw`` is the bytearray behind the image when it was rendered into one (the publisher
    sends those bytes without packing a copy)."""

    camera: str
    image: np.ndarray | None
    roi: Roi | None = None
    raw: bytearray | None = None


def roi_from_request(model: CameraConfig, req: m.RoiRequest) -> Roi | None:
    """The ROI the camera sets for ``req`` (None = full sensor), clamped as a camera does."""
    if req.full:
        return None
    return model.clamp_roi(req.offset_u, req.offset_v, req.width, req.height)


@dataclass(frozen=True)
class FrameTiming:
    """When one frame's steps happened (ns, the trigger clock = the simulator's wall clock;
    ``trigger_ns`` is the capture time, mid-exposure). ``lost``: the frame buffer was full
    when the frame was read out."""

    trigger_ns: int
    exposure_start_ns: int
    exposure_end_ns: int
    readout_end_ns: int
    transfer_end_ns: int
    lost: bool = False

    @property
    def delivered_ns(self) -> int:
        """When the frame is available to the camera service (the link's last packet)."""
        return self.transfer_end_ns

    def stamps(self, host: str) -> list[m.Stamp]:
        return [m.Stamp(stage=k, host=host, t_ns=t) for k, t in (
            ("exposure_start", self.exposure_start_ns), ("exposure_end", self.exposure_end_ns),
            ("readout_end", self.readout_end_ns), ("transfer_end", self.transfer_end_ns))]


class SensorTimeline:
    """One camera as the hardware times it: its sensor, its frame buffer and its link.

    Per trigger (:meth:`schedule`): the exposure lasts the exposure time centred on the
    capture time (``capture_ns`` is the moment the image shows, mid-exposure: the camera
    was triggered half an exposure before it); the readout of the ROI's rows starts when
    the exposure ends and the previous readout is done (interline CCD: the next frame
    exposes during the readout); the frame then waits in the buffer until the link is free
    and goes out at the model's stream rate. A frame that would need a buffer slot while
    ``frame_buffer_frames`` earlier ones are still held (read out, not yet sent) is lost.
    Untimed models deliver at the trigger.
    """

    def __init__(self, model: CameraConfig) -> None:
        self.model = model
        self.sensor_free_ns = 0
        self.link_free_ns = 0
        self.held: collections.deque[int] = collections.deque()  # transfer ends of held frames
        self.lost = 0

    def schedule(self, trigger_ns: int, exposure_s: float, roi: Roi | None) -> FrameTiming:
        """The timing of the frame triggered at ``trigger_ns`` (updates the pipeline)."""
        mdl = self.model
        half = round(exposure_s * 0.5e9)
        exp_start, exp_end = trigger_ns - half, trigger_ns + half
        if not mdl.timed:
            return FrameTiming(trigger_ns, exp_start, exp_end, trigger_ns, trigger_ns)
        width, rows = (mdl.width, mdl.height) if roi is None else (roi.width, roi.height)
        start = max(exp_end, self.sensor_free_ns)
        read_end = start + round(mdl.readout_s(rows) * 1e9)
        self.sensor_free_ns = read_end
        while self.held and self.held[0] <= start:
            self.held.popleft()
        if len(self.held) >= mdl.frame_buffer_frames:
            self.lost += 1
            return FrameTiming(trigger_ns, exp_start, exp_end, read_end, read_end, lost=True)
        tx_start = max(read_end, self.link_free_ns)
        tx_end = tx_start + round(mdl.transfer_s(width, rows) * 1e9)
        self.link_free_ns = tx_end
        self.held.append(tx_end)
        return FrameTiming(trigger_ns, exp_start, exp_end, read_end, tx_end)


class DeliveryQueue:
    """Frames waiting for the moment their camera delivers them (earliest first; thread-safe).
    ``put`` from the render thread, ``take`` from the delivery thread."""

    def __init__(self) -> None:
        self._heap: list[tuple[int, int, Any]] = []
        self._n = 0
        self._cond = threading.Condition()
        self._closed = False

    def put(self, due_ns: int, item: Any) -> None:
        with self._cond:
            heapq.heappush(self._heap, (due_ns, self._n, item))
            self._n += 1
            self._cond.notify()

    def take(self, clock_ns, timeout_s: float) -> tuple[bool, int, Any]:
        """(True, due_ns, item) once the earliest item is due by ``clock_ns()``, or (False,
        0, None) after ``timeout_s`` or when closed."""
        with self._cond:
            waited = 0.0
            while not self._closed:
                if self._heap:
                    due = self._heap[0][0]
                    wait = (due - clock_ns()) * 1e-9
                    if wait <= 0:
                        d, _, item = heapq.heappop(self._heap)
                        return True, d, item
                else:
                    wait = timeout_s - waited
                if waited >= timeout_s:
                    break
                step = min(max(wait, 0.0), timeout_s - waited, 0.05)
                self._cond.wait(step)
                waited += step
            return False, 0, None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class CameraPair:
    """Both cameras of the rig with their precomputed backgrounds (≈ 1 s to build)."""

    BUFFERS = 4  # full frames in flight per camera with ``reuse`` (render → delivery)

    def __init__(self, rig: RigConfig, imaging: ImagingSpec, seed: int) -> None:
        self.rig = rig
        self.imaging = imaging
        self.settings = render_settings(imaging)
        optics = make_true_cameras(rig)
        self.cameras: dict[str, SimCamera] = {
            name: make_sim_camera(optics[name], self.settings, seed=seed * 7 + i)
            for i, name in enumerate(CAMERA_NAMES)
        }
        self.distractors: tuple[Distractor, ...] = ()
        # a ring of full-frame buffers per camera: a frame waits for its delivery (≈ 110 ms
        # for a full GC2450 frame) while the next ones are rendered; bytearrays, so that the
        # publisher copies the pixels into shared memory without packing them first
        self._buffers = {name: [image_buffer(*cam.shape) for _ in range(self.BUFFERS)]
                         for name, cam in self.cameras.items()}
        self._next_buffer = 0
        self.timelines = {name: SensorTimeline(rig.camera) for name in self.cameras}
        self.rois: dict[str, Roi | None] = dict.fromkeys(self.cameras)
        self.rate_caps_hz: dict[str, float] = dict.fromkeys(self.cameras, 0.0)
        self._pending: dict[str, m.RoiRequest] = {}
        self._lock = threading.Lock()
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None  # renders V's frame

    # -- regions of interest and the trigger rate -----------------------------------------
    def request_roi(self, req: m.RoiRequest) -> None:
        """Take a camera's ROI request (any thread); it applies from the next trigger."""
        if req.camera not in self.cameras:
            raise ValueError(f"field 'camera' = {req.camera!r}: no such camera")
        with self._lock:
            self._pending[req.camera] = req

    def apply_requests(self) -> None:
        """At a trigger: the ROIs asked for since the last one take effect (latest wins)."""
        with self._lock:
            pending, self._pending = self._pending, {}
        for name, req in pending.items():
            self.rois[name] = roi_from_request(self.rig.camera, req)
            self.rate_caps_hz[name] = req.frame_rate_hz if self.rois[name] is not None else 0.0

    def period_s(self) -> float:
        """The common trigger's period for the ROIs in effect: full frames at the rig's
        ``fps``; with ROIs, the slowest camera's shortest period (both fire together), no
        shorter than any camera's rate cap."""
        if all(r is None for r in self.rois.values()):
            return 1.0 / self.rig.camera.fps
        mdl, exp = self.rig.camera, self.imaging.exposure_s
        period = 0.0
        for name, roi in self.rois.items():
            if roi is None:
                period = max(period, 1.0 / mdl.fps)
                continue
            period = max(period, mdl.min_period_s(roi.width, roi.height, exp))
            if self.rate_caps_hz[name] > 0:
                period = max(period, 1.0 / self.rate_caps_hz[name])
        return period

    def schedule(self, trigger_ns: int) -> dict[str, tuple[Roi | None, FrameTiming]]:
        """Each camera's ROI and frame timing for the trigger at ``trigger_ns``."""
        return {name: (self.rois[name], tl.schedule(trigger_ns, self.imaging.exposure_s,
                                                    self.rois[name]))
                for name, tl in self.timelines.items()}

    def new_episode(self, rng: np.random.Generator) -> None:
        """Draw this episode's distractors."""
        self.distractors = random_distractors(self.rig, self.settings, rng)

    def scene(self, twin: Twin) -> Scene:
        """What the cameras see now."""
        t = twin.truth()
        particle = None
        if t.present:
            particle = ParticleView(
                xyz_m=tuple(float(v) for v in t.position_m),
                diameter_m=twin.particle.diameter_m,
                velocity_m_s=tuple(float(v) for v in t.velocity_m_s),
            )
        needle = None
        h = twin.hydrophone
        if h.installed:
            needle = NeedleView(
                tip_xyz_m=tuple(float(v) for v in h.tip_m),
                axis=tuple(float(v) for v in h.shaft_direction),
                tip_diameter_m=max(h.tip_diameter_m, 50e-6),
            )
        return Scene(
            particle=particle,
            needle=needle,
            distractors=self.distractors,
            exposure_s=self.imaging.exposure_s,
        )

    def shoot(
        self, scene: Scene, rng: np.random.Generator, reuse: bool = False,
        rois: dict[str, Roi | None] | None = None,
    ) -> list[Shot]:
        """Render both cameras' frames of ``scene`` (a lost frame is not rendered), each
        only in its ROI (``rois``, default: the ROIs in effect). With ``reuse`` full frames
        live in buffers of this pair (saves a fresh 5 MB allocation per frame), a ring of
        :data:`BUFFERS`: an image stays valid until that many more renders."""
        return list(self.shots(scene, rng, reuse, rois))

    def shots(
        self, scene: Scene, rng: np.random.Generator, reuse: bool = False,
        rois: dict[str, Roi | None] | None = None,
    ) -> Iterator[Shot]:
        """:meth:`shoot` one camera at a time, H then V: the caller can publish H's frame
        while V's is still rendering. The random draws (frame lost, noise window) are made
        in the same order as before, H's then V's, before anything is rendered; V's frame
        renders on a worker thread of the pair while H's renders on the caller's (the
        renderer's array work runs without the GIL), so both are ready about when one
        would be."""
        rois = self.rois if rois is None else rois
        k = self._next_buffer
        self._next_buffer = (k + 1) % self.BUFFERS
        jobs: list[tuple[str, Any]] = []
        for name, cam in self.cameras.items():
            if self.imaging.frame_drop_rate > 0 and rng.random() < self.imaging.frame_drop_rate:
                jobs.append((name, None))
                continue
            jobs.append((name, noise_window(cam, rng)))
        pending = {}
        for name, noise_at in jobs[1:]:
            if noise_at is not None:
                pending[name] = self._worker().submit(self._render, name, scene, rois.get(name),
                                                      reuse, k, noise_at)
        for i, (name, noise_at) in enumerate(jobs):
            if noise_at is None:
                yield Shot(name, None)
            elif i == 0:
                yield self._render(name, scene, rois.get(name), reuse, k, noise_at)
            else:
                yield pending[name].result()

    def _render(self, name: str, scene: Scene, roi: Roi | None, reuse: bool, k: int,
                noise_at: tuple[int, int]) -> Shot:
        """One camera's frame of ``scene`` in ``roi`` (None: the full sensor)."""
        cam = self.cameras[name]
        if roi is not None:
            raw, out = image_buffer(roi.height, roi.width)
            img = render_frame(cam, scene, None, out=out, window=roi.window, noise_at=noise_at)
        else:
            raw, out = self._buffers[name][k] if reuse else image_buffer(*cam.shape)
            img = render_frame(cam, scene, None, out=out, noise_at=noise_at)
        return Shot(name, img, roi, raw)

    def _worker(self) -> concurrent.futures.ThreadPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="render-V")
        return self._pool

    def close(self) -> None:
        """Stop the render worker (the pair renders on the caller's thread afterwards)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
