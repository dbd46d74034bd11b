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
  from the episode's imaging random stream (deterministic for the seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.rig import RigConfig
from services.simulator.optics import CAMERA_NAMES, make_true_cameras
from services.simulator.render import (
    Distractor,
    NeedleView,
    ParticleView,
    RenderSettings,
    Scene,
    SimCamera,
    make_sim_camera,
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
    """One camera's outcome for one trigger: the image, or None when the frame was lost."""

    camera: str
    image: np.ndarray | None


class CameraPair:
    """Both cameras of the rig with their precomputed backgrounds (≈ 1 s to build)."""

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
        self._buffers = {name: np.empty(cam.shape, dtype=np.uint8)
                         for name, cam in self.cameras.items()}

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
        self, scene: Scene, rng: np.random.Generator, reuse: bool = False
    ) -> list[Shot]:
        """Render both cameras' frames of ``scene`` (a lost frame is not rendered). With
        ``reuse`` the images live in buffers of this pair, valid until the next call (saves a
        fresh 5 MB allocation per frame in the service, which publishes them at once)."""
        shots = []
        for name, cam in self.cameras.items():
            if self.imaging.frame_drop_rate > 0 and rng.random() < self.imaging.frame_drop_rate:
                shots.append(Shot(name, None))
                continue
            out = self._buffers[name] if reuse else None
            shots.append(Shot(name, render_frame(cam, scene, rng, out=out)))
        return shots
