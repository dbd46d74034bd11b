"""The paper's pipeline (services/camera/vision/paper.py) on rendered frames."""

from __future__ import annotations

import math

import pytest

from common.rig import load_rig
from services.camera.vision.feature import SizePrior
from services.camera.vision.paper import MODE, PaperConfig, PaperDetector
from services.camera.vision.testframes import make_synthetic_camera, random_particle_frames
from services.simulator.render import RenderSettings, Scene, render_frame

RIG = load_rig()


@pytest.fixture(scope="module")
def cam():
    return make_synthetic_camera(RIG, "H", RenderSettings(snr=30.0), seed=3)


def test_finds_particles_with_sub_pixel_error(cam):
    det = PaperDetector(SizePrior.from_rig(RIG, "H"))
    for frame, truth in random_particle_frames(cam, RIG, 4):
        f = det.detect(frame, cam.background)
        assert f.found and f.mode == MODE, f.reason
        assert math.hypot(f.u - truth.u, f.v - truth.v) < 0.3
        # the binarised disc is a little larger than the half-contrast disc when defocused
        assert f.diameter_px == pytest.approx(truth.diameter_px, rel=0.15)
        u0, v0, u1, v1 = f.roi
        assert u0 <= truth.u < u1 and v0 <= truth.v < v1


def test_empty_frame_is_a_miss(cam):
    det = PaperDetector(SizePrior.from_rig(RIG, "H"))
    f = det.detect(render_frame(cam.sim, Scene(), cam.rng), cam.background)
    assert not f.found and "window" in f.reason


def test_size_prior_rejects_wrong_sized_objects(cam):
    """With a prior for much larger particles the real one is refused by the size check."""
    big = SizePrior(min_px=120.0, max_px=200.0)
    det = PaperDetector(big, PaperConfig(min_fill=0.01))
    frame, _ = next(random_particle_frames(cam, RIG, 1))
    assert not det.detect(frame, cam.background).found
