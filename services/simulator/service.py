"""The simulator process: the digital twin on Zenoh (``python -m services.simulator``).

Keys (all from ``common.keys``; ``<r>`` = ``acoustrap/<rig>``):

- subscribes ``<r>/fpga/array`` (``ArrayState``): the hologram the FPGA boards committed is
  applied to the field at the next physics step;
- publishes ``<r>/simulator/H/frame`` and ``<r>/simulator/V/frame`` (``CameraFrame``, mono8,
  through Zenoh shared memory on one host) on the common trigger, each frame's trace holding
  the trigger id, the capture time and a ``capture`` stamp and, with the rig's timed camera
  model, the ``exposure_start``, ``exposure_end``, ``readout_end`` and ``transfer_end``
  stamps; a timed frame is published when the real camera would deliver it
  (``transfer_end``, :class:`~services.simulator.cameras.SensorTimeline`), not when it is
  rendered;
- subscribes ``<r>/simulator/*/roi`` (``RoiRequest``): a camera's region of interest from
  the next trigger on (rendered alone, offsets in the frame); the trigger then fires as fast
  as both cameras' ROIs allow (full frames: the rig's ``camera.fps``);
- publishes ``<r>/simulator/truth`` (``SimTruth``) at every trigger and after reset/drop
  (tests, benchmarks and the visualiser only: no loop service reads it);
- queryables (parameters in the selector, SI units):
  ``<r>/simulator/reset[?seed=N]`` new episode, no particle → ``SimTruth``;
  ``<r>/simulator/drop[?x=&y=&z=[&vx=&vy=&vz=]]`` release the particle (from the scenario's
  ranges without parameters) → ``SimTruth``;
  ``<r>/simulator/truth`` → ``SimTruth``;
  ``<r>/simulator/hydrophone[?x=&y=&z=]`` move the stage (stage coordinates, m) and read the
  pressure amplitude → ``HydrophoneReading``; ``?remove=1`` takes the needle out of the tank.

Pacing: the physics runs in fixed steps locked to the wall clock (monotonic). At each trigger
the physics thread takes the scene (the world at the trigger time) and hands it to a render
thread, which renders both frames at once (V's on a worker thread) and publishes each as
soon as it is ready (each frame's pixels are rendered into a buffer that is copied once,
into shared memory: ``services/simulator/framewire.py``) while the physics goes on; a trigger whose
scene the render thread has not taken when the next one comes is dropped (latest wins,
counted as ``frames_late``). When the physics falls behind it runs without sleeping; triggers
more than ``max_lag_s`` late are not rendered either (``frames_late``); physics is never
skipped. If the lag still exceeds ``resync_s`` the simulated clock is re-aligned to the wall
clock (counted as ``resyncs``, logged): simulated time then runs on from where it was, so
holograms and frames stay consistent with each other. Status details (``lag_s``,
``real_time_factor``: simulated over wall time over the last ≥ 2 s, restarted at a re-alignment;
above 1 while a lag is caught up, at most 1 + resync_s / 2 s) and ``SimTruth.real_time_factor``
say how far behind it is.
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import zenoh

from common import messages as m
from common.keys import Topic
from common.runtime import Service
from services.simulator.cameras import CameraPair, DeliveryQueue
from services.simulator.framewire import FramePublisher
from services.simulator.scenario import load_scenario
from services.simulator.twin import Twin, UnstableError

REPO = Path(__file__).resolve().parents[2]
SERVICE = "simulator"
TOPIC_RESET = "reset"
TOPIC_DROP = "drop"
TOPIC_HYDROPHONE = "hydrophone"


@dataclass(frozen=True)
class SimulatorConfig:
    """The simulator service's options (``--set field=value``).

    scenario: scenario TOML file (relative paths from the repository root).
    cameras: render and publish the two cameras' frames.
    drop_on_start: release a particle as soon as the service runs.
    shm_mb: size of each camera's Zenoh shared-memory pool, MB.
    max_lag_s: triggers later than this behind the wall clock are not rendered.
    resync_s: a lag beyond this re-aligns the simulated clock to the wall clock.
    batch_s: simulated time advanced per hold of the world's lock (keeps queries responsive).
    wake_s: when caught up, the loop sleeps this long (or to the next trigger) and then runs
        the steps due in one batch (fewer wake-ups; the physics trails the wall clock by ≤ this).
    render_wait_s: after a trigger the physics waits up to this long for the render thread to
        publish the trigger's frames, then catches up (0 = no wait). The physics runs in
        Python and holds the GIL; each of the renderer's many hand-overs of the GIL then
        waits up to the switch interval, which made rendering both frames take 2-3× its CPU.
    """

    RULES: ClassVar[dict[str, Any]] = {
        "shm_mb": (0, 4096),
        "max_lag_s": (0.0, 60.0),
        "resync_s": (0.01, 3600.0),
        "batch_s": (0.001, 1.0),
        "wake_s": (0.0, 0.05),
        "render_wait_s": (0.0, 0.1),
    }
    scenario: str = "deploy/scenarios/example.toml"
    cameras: bool = True
    drop_on_start: bool = False
    shm_mb: int = 64
    max_lag_s: float = 0.25
    resync_s: float = 1.0
    batch_s: float = 0.01
    wake_s: float = 0.004
    render_wait_s: float = 0.015


class QueryError(ValueError):
    """A query's parameters are malformed (answered with an error reply naming them)."""


def query_params(query: zenoh.Query, allowed: tuple[str, ...]) -> dict[str, str]:
    """The selector parameters of ``query``; unknown names are refused."""
    out: dict[str, str] = {}
    for key, value in query.parameters:
        if key not in allowed:
            raise QueryError(
                f"parameter '{key}' = {value!r}: unknown (allowed: {', '.join(allowed) or 'none'})"
            )
        out[key] = value
    return out


def float_params(params: dict[str, str], names: tuple[str, ...]) -> np.ndarray | None:
    """All of ``names`` as floats (array), or None when none is given; partial sets refused."""
    given = [n for n in names if n in params]
    if not given:
        return None
    if len(given) != len(names):
        missing = [n for n in names if n not in params]
        raise QueryError(f"parameters {', '.join(names)}: give all or none (missing {missing})")
    out = []
    for n in names:
        try:
            v = float(params[n])
        except ValueError as exc:
            raise QueryError(f"parameter '{n}' = {params[n]!r}: not a number") from exc
        if not math.isfinite(v):
            raise QueryError(f"parameter '{n}' = {params[n]!r}: must be finite")
        out.append(v)
    return np.array(out)


class RunningStat:
    """Mean and maximum of recent samples (a bounded window)."""

    def __init__(self, size: int = 256) -> None:
        self.values: collections.deque[float] = collections.deque(maxlen=size)

    def add(self, v: float) -> None:
        self.values.append(v)

    def summary(self, scale: float = 1.0) -> dict[str, float]:
        if not self.values:
            return {"mean": 0.0, "p90": 0.0, "n": 0}
        a = np.asarray(self.values) * scale
        return {"mean": float(a.mean()), "p90": float(np.percentile(a, 90)), "n": len(a)}


class SimulatorService(Service):
    """The digital twin: tank, particle physics, both cameras, the hydrophone stage."""

    NAME = SERVICE
    CONFIG = SimulatorConfig

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--scenario-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
            help="override one key of the scenario file",
        )

    def __init__(self, argv: list[str] | None = None) -> None:
        super().__init__(argv)
        # The render thread must start on a trigger's frames while the physics thread runs a
        # batch (a falling particle: ~0.35 ms per step, mostly Python holding the GIL): with
        # CPython's default 5 ms switch interval each GIL hand-over could add up to 5 ms to
        # capture → published.
        sys.setswitchinterval(5e-4)
        path = Path(self.cfg.scenario)
        self.scenario_path = path if path.is_absolute() else REPO / path
        # Loaded here so that a bad scenario exits 2 with its message before Zenoh starts.
        self.scenario = load_scenario(self.scenario_path, self.rig, self.args.scenario_set)
        self.twin = Twin(self.rig, self.scenario)

    # -- setup -----------------------------------------------------------------------------
    def setup(self) -> None:
        cfg: SimulatorConfig = self.cfg
        self.world_lock = threading.Lock()
        self.camera_pair = (
            CameraPair(self.rig, self.scenario.imaging, self.scenario.seed) if cfg.cameras else None
        )
        if self.camera_pair is not None:
            self.camera_pair.new_episode(self.twin.rng["imaging"])
        shm = int(cfg.shm_mb) * 1024 * 1024
        # frames go out through FramePublisher: the rendered bytes copied once, into SHM
        self.frame_pubs = {
            cam: FramePublisher(self.session, self.keys.topic(SERVICE, Topic.FRAME, cam), shm)
            for cam in ("H", "V")
        } if cfg.cameras else {}
        self.truth_pub = self.publisher(SERVICE, Topic.TRUTH)
        self.trigger_id = 0
        self.rtf = 0.0
        self.lag_s = 0.0
        self.render_s = RunningStat()
        self.publish_s = RunningStat()
        self.step_s = RunningStat()
        # CPU time of the working thread (what the work needs, whatever the machine's load)
        self.step_cpu_s = RunningStat()
        self.frame_cpu_s = RunningStat()
        self.deliver_late_s = RunningStat()  # delivery behind the camera model's time
        self.period_now_s = 1.0 / self.rig.camera.fps
        # closed by the runtime on shutdown
        self.render_slot = self.latest_slot(on_drop=lambda: self.count("frames_late", 2))
        self.rendered = threading.Event()  # the render thread published the last trigger's
        self._render_queued = False
        self.delivery = DeliveryQueue()

        self.subscribe(self.keys.topic("fpga", Topic.ARRAY), m.ArrayState, self.on_array)
        if self.camera_pair is not None:
            self.subscribe(self.keys.topic(SERVICE, Topic.ROI, "*"), m.RoiRequest, self.on_roi)
        k = self.keys
        self.queryable(k.topic(SERVICE, TOPIC_RESET), self.on_reset)
        self.queryable(k.topic(SERVICE, TOPIC_DROP), self.on_drop)
        self.queryable(k.topic(SERVICE, Topic.TRUTH), self.on_truth)
        self.queryable(k.topic(SERVICE, TOPIC_HYDROPHONE), self.on_hydrophone)
        if cfg.drop_on_start:
            self.twin.drop()
        self.log.info(
            "scenario %s: %s, dt %.3g s, cameras %s", self.scenario_path, self.twin.particle.label,
            self.twin.dt_s, "on" if cfg.cameras else "off",
        )
        self.spawn_thread(self.loop, "physics")
        if self.camera_pair is not None:
            self.spawn_thread(self.render_loop, "render")
            self.spawn_thread(self.delivery_loop, "delivery")

    def teardown(self) -> None:
        delivery = getattr(self, "delivery", None)
        if delivery is not None:
            delivery.close()
        for pub in getattr(self, "frame_pubs", {}).values():
            pub.undeclare()
        pair = getattr(self, "camera_pair", None)
        if pair is not None:
            pair.close()

    # -- Zenoh handlers ----------------------------------------------------------------------
    def on_roi(self, msg: m.RoiRequest) -> None:
        assert self.camera_pair is not None
        try:
            self.camera_pair.request_roi(msg)
        except ValueError as exc:
            self.error(f"RoiRequest refused: {exc}", counter="refused")
            return
        self.count("roi_requests")

    def on_array(self, msg: m.ArrayState) -> None:
        try:
            with self.world_lock:
                self.twin.apply_levels(msg.levels, msg.bits, msg.enabled, msg.trap_id)
        except ValueError as exc:
            self.error(f"ArrayState refused: {exc}", counter="refused")
            return
        self.count("holograms_applied")

    def _answer(self, query: zenoh.Query, action: Any) -> None:
        """Run ``action()`` and reply with its message, or an error reply naming the field."""
        try:
            msg = action()
        except (QueryError, ValueError) as exc:
            self.error(f"query {query.key_expr}: {exc}", counter="queries_refused")
            query.reply_err(str(exc).encode())
            return
        self.count("queries")
        self.reply(query, msg)

    def on_reset(self, query: zenoh.Query) -> None:
        def action() -> m.SimTruth:
            p = query_params(query, ("seed",))
            seed = None
            if "seed" in p:
                try:
                    seed = int(p["seed"])
                except ValueError as exc:
                    raise QueryError(f"parameter 'seed' = {p['seed']!r}: not an integer") from exc
            with self.world_lock:
                self.twin.reset(seed)
                if self.camera_pair is not None:
                    self.camera_pair.new_episode(self.twin.rng["imaging"])
                truth = self.truth_message()
            self.truth_pub.put(truth)
            return truth

        self._answer(query, action)

    def on_drop(self, query: zenoh.Query) -> None:
        def action() -> m.SimTruth:
            p = query_params(query, ("x", "y", "z", "vx", "vy", "vz"))
            pos = float_params(p, ("x", "y", "z"))
            vel = float_params(p, ("vx", "vy", "vz"))
            if vel is not None and pos is None:
                raise QueryError("parameters vx, vy, vz: need x, y, z as well")
            with self.world_lock:
                self.twin.drop(pos, vel)
                truth = self.truth_message()
            self.count("drops")
            self.truth_pub.put(truth)
            return truth

        self._answer(query, action)

    def on_truth(self, query: zenoh.Query) -> None:
        def action() -> m.SimTruth:
            query_params(query, ())
            with self.world_lock:
                return self.truth_message()

        self._answer(query, action)

    def on_hydrophone(self, query: zenoh.Query) -> None:
        def action() -> m.HydrophoneReading:
            p = query_params(query, ("x", "y", "z", "remove"))
            stage = float_params(p, ("x", "y", "z"))
            with self.world_lock:
                h = self.twin.hydrophone
                if p.get("remove", "0") not in ("0", "false"):
                    h.installed = False
                    return m.HydrophoneReading(
                        stage_m=h.stage_m.copy(), pressure_pa=0.0, installed=False,
                        t_ns=time.time_ns(),
                    )
                reading = self.twin.hydrophone_read(stage)
                return m.HydrophoneReading(
                    stage_m=h.stage_m.copy(), pressure_pa=float(reading), installed=True,
                    t_ns=time.time_ns(),
                )

        self._answer(query, action)

    # -- truth -------------------------------------------------------------------------------
    def truth_message(self) -> m.SimTruth:
        """The world's truth as a message (call with the world lock held)."""
        t = self.twin.truth()
        return m.SimTruth(
            t_ns=time.time_ns(),
            sim_time_s=t.sim_time_s,
            episode=t.episode,
            present=t.present,
            position_m=t.position_m,
            velocity_m_s=np.clip(t.velocity_m_s, -10.0, 10.0),
            diameter_m=self.twin.particle.diameter_m,
            material=self.twin.particle.material.name,
            trigger_id=self.trigger_id,
            array_trap_id=t.array_trap_id,
            array_enabled=t.array_enabled,
            real_time_factor=min(max(self.rtf, 0.0), 1e6),
        )

    # -- the physics / trigger loop -------------------------------------------------------------
    def loop(self) -> None:
        """The physics thread: :meth:`pace`, restarted (after a logged error) should anything
        unexpected escape it, so that the world never silently stops."""
        while not self.stop_event.is_set():
            try:
                self.pace()
            except Exception as exc:
                self.log.exception("physics loop failed")
                self.error(f"physics loop failed: {type(exc).__name__}: {exc}")
                self.stop_event.wait(0.5)

    def pace(self) -> None:
        """Keep the world in step with the wall clock and fire the common camera trigger."""
        dt = self.twin.dt_s
        batch = max(1, round(self.cfg.batch_s / dt))
        origin = time.monotonic()
        wall_origin_ns = time.time_ns()
        clock_steps = 0  # steps since the service started (episodes reset the twin's own)
        next_trigger = 0.0  # clock seconds of the next trigger
        window: collections.deque[tuple[float, float]] = collections.deque()
        while not self.stop_event.is_set():
            now = time.monotonic() - origin
            clock = clock_steps * dt
            if clock + 1e-12 >= next_trigger:
                period = self.trigger(wall_origin_ns + round(next_trigger * 1e9),
                                      now - next_trigger)
                if self._render_queued and self.cfg.render_wait_s > 0:
                    # leave the GIL to the renderer until the frames are out (then catch up)
                    self.rendered.wait(self.cfg.render_wait_s)
                next_trigger += period
                window.append((now, clock))
                # the shortest run of triggers spanning ≥ 2 s of wall time (once there is one):
                # catching up a lag ≤ resync_s then gives at most 1 + resync_s / 2 s
                while len(window) > 2 and window[-1][0] - window[1][0] >= 2.0:
                    window.popleft()
                if len(window) >= 2 and window[-1][0] > window[0][0]:
                    self.rtf = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])
                self.lag_s = now - clock
                continue
            if now - clock > self.cfg.resync_s:
                slip = now - clock
                origin += slip
                wall_origin_ns += round(slip * 1e9)
                window.clear()  # its wall times are of the old alignment: the factor restarts
                self.error(f"{slip:.3f} s behind the wall clock: simulated clock re-aligned",
                           counter="resyncs")
                continue
            behind = int((now - clock) / dt)
            if behind <= 0:
                wake = min(clock + max(dt, self.cfg.wake_s), next_trigger)
                self.stop_event.wait(max(0.0, wake - (time.monotonic() - origin)))
                continue
            to_trigger = max(1, math.ceil((next_trigger - clock) / dt - 1e-9))
            n = min(behind, batch, to_trigger)
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                with self.world_lock:
                    self.twin.step(n)
            except UnstableError as exc:
                self.error(str(exc), counter="unstable")
            self.step_s.add((time.perf_counter() - t0) / n)
            self.step_cpu_s.add((time.thread_time() - c0) / n)
            clock_steps += n
            self.count("steps", n)

    def trigger(self, capture_ns: int, late_s: float) -> float:
        """One common trigger: the cameras' ROIs asked for take effect, each camera's frame
        is scheduled on its timeline, the scene goes to the render thread (unless too late);
        truth. Returns the period to the next trigger (s)."""
        self.trigger_id += 1
        pair = self.camera_pair
        plan = None
        if pair is not None:
            pair.apply_requests()
            plan = pair.schedule(capture_ns)
            self.period_now_s = pair.period_s()
        with self.world_lock:
            truth = self.truth_message()
            scene = pair.scene(self.twin) if pair is not None else None
        if scene is not None:
            if late_s > self.cfg.max_lag_s:
                self.count("frames_late", len(self.frame_pubs))
                self._render_queued = False
            else:
                self.rendered.clear()
                self._render_queued = True
                self.render_slot.put((self.trigger_id, capture_ns, scene, plan))
        self.truth_pub.put(truth)
        return self.period_now_s

    def render_loop(self) -> None:
        """Render and publish both cameras' frames of the newest trigger's scene."""
        assert self.camera_pair is not None
        while not self.stop_event.is_set():
            ok, item = self.render_slot.take(timeout=0.2)
            if not ok:
                continue
            trigger_id, capture_ns, scene, plan = item
            try:
                self.publish_frames(trigger_id, capture_ns, scene, plan)
            except Exception as exc:  # a render or publish failure must not stop the cameras
                self.log.exception("frame %d failed", trigger_id)
                self.error(f"frame {trigger_id} failed: {type(exc).__name__}: {exc}")
            finally:
                if not self.render_slot.pending:
                    self.rendered.set()

    def publish_frames(self, trigger_id: int, capture_ns: int, scene: Any,
                       plan: dict[str, Any]) -> None:
        """Render both frames (each in its ROI; V's on the pair's worker thread meanwhile):
        an untimed frame is published as soon as it is rendered, a timed one waits in the
        delivery queue for its camera's delivery time."""
        assert self.camera_pair is not None
        c0 = time.thread_time()
        rois = {name: roi for name, (roi, _) in plan.items()}
        timed = self.rig.camera.timed
        render_s, n = 0.0, 0
        t_render = time.perf_counter()
        for shot in self.camera_pair.shots(scene, self.twin.rng["imaging"], reuse=True,
                                           rois=rois):
            n += 1
            render_s += time.perf_counter() - t_render
            if shot.image is None:
                self.count("frames_dropped")
            elif plan[shot.camera][1].lost:
                self.count("frames_lost_buffer")
            else:
                timing = plan[shot.camera][1]
                stamps = [m.Stamp(stage="capture", host=m.HOST, t_ns=capture_ns)]
                if timed:
                    stamps += timing.stamps(m.HOST)
                msg = m.CameraFrame(
                    camera=shot.camera,
                    image=shot.image,
                    exposure_s=self.scenario.imaging.exposure_s,
                    trace=m.Trace(trigger_id=trigger_id, capture_ns=capture_ns, stamps=stamps),
                    offset_u=0 if shot.roi is None else shot.roi.u0,
                    offset_v=0 if shot.roi is None else shot.roi.v0,
                )
                if timed:
                    self.delivery.put(timing.delivered_ns, (msg, shot.raw))
                else:
                    self.publish_frame(msg, shot.raw)
            t_render = time.perf_counter()
        self.render_s.add(render_s / max(1, n))
        self.frame_cpu_s.add((time.thread_time() - c0) / max(1, n))

    def publish_frame(self, msg: m.CameraFrame, raw: bytearray | None = None) -> None:
        """Publish one frame now, with the ``simulator`` stamp (``raw``: the bytes behind
        ``msg.image``, sent without a packing copy)."""
        t1 = time.perf_counter()
        self.frame_pubs[msg.camera].put(replace(msg, trace=msg.trace.stamped("simulator")), raw)
        self.publish_s.add(time.perf_counter() - t1)
        self.count("out")
        self.count("frames_published")

    def delivery_loop(self) -> None:
        """Publish each timed frame when its camera delivers it (``transfer_end``)."""
        while not self.stop_event.is_set():
            ok, due_ns, item = self.delivery.take(time.time_ns, 0.2)
            if not ok:
                continue
            msg, raw = item
            self.deliver_late_s.add((time.time_ns() - due_ns) * 1e-9)
            try:
                self.publish_frame(msg, raw)
            except Exception as exc:  # a publish failure must not stop the cameras
                self.log.exception("frame %d not published", msg.trace.trigger_id)
                self.error(f"frame {msg.trace.trigger_id} not published: "
                           f"{type(exc).__name__}: {exc}")

    def details(self) -> Any:
        twin = getattr(self, "twin", None)
        if twin is None:
            return None
        return {
            "scenario": str(self.scenario_path),
            "particle": twin.particle.label,
            "episode": twin.episode,
            "sim_time_s": round(twin.sim_time_s, 6),
            "dt_s": twin.dt_s,
            "trigger_id": self.trigger_id,
            "real_time_factor": round(self.rtf, 4),
            "lag_s": round(self.lag_s, 4),
            "physics_step_us": self.step_s.summary(1e6),
            "physics_step_cpu_us": self.step_cpu_s.summary(1e6),
            "frame_cpu_ms": self.frame_cpu_s.summary(1e3),  # render + encode + publish, CPU
            "render_ms_per_frame": self.render_s.summary(1e3),
            "publish_ms_per_frame": self.publish_s.summary(1e3),
            # how long after the camera model's delivery time frames went out (rendering late)
            "delivery_late_ms": self.deliver_late_s.summary(1e3),
            "trigger_period_ms": round(self.period_now_s * 1e3, 3),
            "rois": None if self.camera_pair is None else {
                name: None if r is None else list(r.window)
                for name, r in self.camera_pair.rois.items()},
            "field_anchors": twin.field.anchors,
            "force_evaluations": twin.force_evaluations,  # exact radiation force (per step)
            "force_linear": twin.force_linear,  # steps on the first-order model at rest
            "hydrophone_installed": twin.hydrophone.installed,
        }

