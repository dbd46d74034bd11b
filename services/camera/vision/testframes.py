"""Frames with known truth, rendered by the simulator's cameras, for the vision tests and
``tools/bench_vision.py`` (one place that sets up a camera, its background and a particle
track, so tests and benchmark measure the same thing)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from common.rig import RigConfig
from services.camera.vision.background import BackgroundModel
from services.simulator.optics import TrueCamera, make_true_camera
from services.simulator.render import (
    ParticleView,
    RenderSettings,
    Scene,
    SimCamera,
    make_sim_camera,
    random_distractors,
    render_frame,
)


@dataclass(frozen=True)
class Truth:
    """The particle's true image position (u, v) px and diameter px (None: no particle)."""

    u: float | None
    v: float | None
    diameter_px: float


@dataclass
class SyntheticCamera:
    """A simulated camera with a background learnt from empty frames."""

    optics: TrueCamera
    sim: SimCamera
    background: BackgroundModel
    rng: np.random.Generator


def make_synthetic_camera(
    rig: RigConfig, name: str, settings: RenderSettings | None = None, seed: int = 0,
    background_frames: int = 5,
) -> SyntheticCamera:
    """Camera ``name`` of the rig, rendering with ``settings``; the background model is the
    median of ``background_frames`` empty frames."""
    optics = make_true_camera(rig, name)
    sim = make_sim_camera(optics, settings or RenderSettings(), seed=seed)
    rng = np.random.default_rng(seed + 100)
    empties = [render_frame(sim, Scene(), rng).copy() for _ in range(background_frames)]
    return SyntheticCamera(optics, sim, BackgroundModel.from_frames(empties), rng)


def truth_of(cam: SyntheticCamera, p: ParticleView | None) -> Truth:
    """Projected centre and diameter of a particle through the true optics."""
    if p is None:
        return Truth(None, None, 0.0)
    xyz = np.asarray(p.xyz_m, dtype=float)[None]
    (u, v), = cam.optics.project(xyz)
    mag = float(cam.optics.magnification_px_per_m(xyz)[0])
    return Truth(float(u), float(v), p.diameter_m * mag)


def falling_track(
    cam: SyntheticCamera,
    rig: RigConfig,
    n_frames: int,
    diameter_m: float = 500e-6,
    distractors: bool = False,
    exposure_s: float = 0.003,
    start_m: tuple[float, float, float] = (0.024, 0.026, 0.048),
    velocity_m_s: tuple[float, float, float] = (0.0004, -0.0006, -0.012),
) -> Iterator[tuple[float, np.ndarray, Truth]]:
    """(t_s, frame, truth) of a particle falling at constant velocity at the rig's frame rate,
    with the settings' distractors when ``distractors``."""
    dt = 1.0 / rig.camera.fps
    dis = random_distractors(rig, cam.sim.settings, cam.rng) if distractors else ()
    x = np.asarray(start_m, dtype=float)
    vel = np.asarray(velocity_m_s, dtype=float)
    for k in range(n_frames):
        p = ParticleView(tuple(x + k * dt * vel), diameter_m, tuple(vel))
        scene = Scene(particle=p, distractors=dis, exposure_s=exposure_s)
        yield k * dt, render_frame(cam.sim, scene, cam.rng), truth_of(cam, p)


def distractor_frames(
    cam: SyntheticCamera, rig: RigConfig, n_frames: int
) -> Iterator[np.ndarray]:
    """Frames with the settings' distractors (new ones each frame) and no particle."""
    for _ in range(n_frames):
        dis = random_distractors(rig, cam.sim.settings, cam.rng)
        yield render_frame(cam.sim, Scene(distractors=dis), cam.rng)


def random_particle_frames(
    cam: SyntheticCamera, rig: RigConfig, n_frames: int, diameters_m: tuple[float, float] = (
        400e-6, 700e-6)
) -> Iterator[tuple[np.ndarray, Truth]]:
    """Frames with one still particle at a uniform random place of the workspace and a
    uniform random diameter."""
    lo, hi = np.asarray(rig.workspace.min_m), np.asarray(rig.workspace.max_m)
    for _ in range(n_frames):
        xyz = lo + (hi - lo) * cam.rng.random(3)
        p = ParticleView(tuple(xyz), float(cam.rng.uniform(*diameters_m)))
        yield render_frame(cam.sim, Scene(particle=p), cam.rng), truth_of(cam, p)


def with_snr(settings: RenderSettings, snr: float) -> RenderSettings:
    """A copy of the settings at another SNR (math.inf: noiseless)."""
    return replace(settings, snr=snr if snr > 0 else math.inf)
