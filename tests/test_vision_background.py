"""Background model (services/camera/vision/background.py)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.rig import load_rig
from services.camera.vision.background import BackgroundModel, robust_noise_dn
from services.simulator.optics import make_true_camera
from services.simulator.render import (
    ParticleView,
    RenderSettings,
    Scene,
    make_sim_camera,
    render_frame,
)

RIG = load_rig()


@pytest.fixture(scope="module")
def sim():
    return make_sim_camera(make_true_camera(RIG, "H"), RenderSettings(snr=20.0), seed=4)


@pytest.fixture(scope="module")
def clean():
    """The true illumination: a noiseless empty frame of the same settings."""
    s = make_sim_camera(make_true_camera(RIG, "H"), RenderSettings(snr=math.inf), seed=4)
    return render_frame(s, Scene(), np.random.default_rng(0)).astype(np.float32)


def particle_at(x, y, z):
    return Scene(particle=ParticleView((x, y, z), 600e-6))


def test_noise_estimate(sim):
    f = render_frame(sim, Scene(), np.random.default_rng(1))
    expected = sim.settings.background_dn / sim.settings.snr  # σ = level / SNR
    assert robust_noise_dn(f) == pytest.approx(expected, rel=0.06)


def test_median_of_frames_removes_a_moving_particle(sim, clean):
    rng = np.random.default_rng(2)
    frames = [render_frame(sim, particle_at(0.025, y, 0.040), rng).copy()
              for y in (0.020, 0.025, 0.030)]
    bg = BackgroundModel.from_frames(frames)
    cam = sim.optics
    for y in (0.020, 0.025, 0.030):
        (u, v), = cam.project(np.array([0.025, y, 0.040]))
        patch = bg.image[round(v) - 5 : round(v) + 6, round(u) - 5 : round(u) + 6]
        truth = clean[round(v) - 5 : round(v) + 6, round(u) - 5 : round(u) + 6]
        # one of the three samples is in shadow (−150 DN): the median is the smaller of two
        # clean samples, E[min(X1, X2)] = −σ/√π for X ~ N(0, σ²); the shadow itself is gone
        sigma = sim.settings.background_dn / sim.settings.snr
        assert float((patch - truth).mean()) == pytest.approx(-sigma / math.sqrt(math.pi),
                                                              abs=2.5)


def test_single_frame_estimate_ignores_the_particle(sim, clean):
    f = render_frame(sim, particle_at(0.025, 0.025, 0.040), np.random.default_rng(3))
    bg = BackgroundModel.from_single_frame(f, object_px=45.0)
    (u, v), = sim.optics.project(np.array([0.025, 0.025, 0.040]))
    ratio = bg.image[round(v), round(u)] / clean[round(v), round(u)]
    assert ratio == pytest.approx(1.0, abs=0.02)
    rel = np.abs(bg.image[100:-100:50, 100:-100:50] / clean[100:-100:50, 100:-100:50] - 1)
    assert float(np.median(rel)) < 0.01


def test_gain_follows_illumination_drift(sim):
    rng = np.random.default_rng(5)
    bg = BackgroundModel.from_frames([render_frame(sim, Scene(), rng).copy() for _ in range(3)])
    dim = render_frame(sim, Scene(illumination_gain=0.85), rng)
    assert bg.track_gain(dim) == pytest.approx(0.85, abs=0.005)
    d = bg.darkening(dim, 900, 1000, 1100, 1200)
    assert abs(float(d.mean())) < 0.005  # the dimmer frame is still "background"


def test_blend_moves_towards_the_frame_outside_excluded_boxes(sim):
    rng = np.random.default_rng(6)
    bg = BackgroundModel.from_frames([render_frame(sim, Scene(), rng).copy() for _ in range(3)])
    before = bg.image.copy()
    bright = np.full(bg.shape, 250, dtype=np.uint8)
    bg.blend(bright, alpha=0.5, exclude=[(100, 200, 150, 260)])
    np.testing.assert_allclose(bg.image[200:260, 100:150], before[200:260, 100:150])
    np.testing.assert_allclose(bg.image[500, 500], 0.5 * before[500, 500] + 125.0, rtol=1e-5)
    with pytest.raises(ValueError, match="alpha"):
        bg.blend(bright, alpha=0.0)


def test_wrong_frame_size_and_bad_files_are_refused(sim, tmp_path):
    bg = BackgroundModel(np.full((20, 30), 200.0), noise_dn=2.0)
    with pytest.raises(ValueError, match="shape"):
        bg.check_frame(np.zeros((21, 30), np.uint8))
    with pytest.raises(ValueError, match="not found"):
        BackgroundModel.load(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="not an image"):
        BackgroundModel.load(tmp_path / "junk.png")


def test_save_and_load_round_trip(sim, tmp_path):
    rng = np.random.default_rng(7)
    bg = BackgroundModel.from_frames([render_frame(sim, Scene(), rng).copy() for _ in range(3)])
    bg.save(tmp_path / "bg.npz")
    back = BackgroundModel.load(tmp_path / "bg.npz")
    np.testing.assert_allclose(back.image, bg.image)
    assert back.noise_dn == bg.noise_dn
    cv2.imwrite(str(tmp_path / "bg.png"), np.clip(bg.image, 0, 255).astype(np.uint8))
    png = BackgroundModel.load(tmp_path / "bg.png")
    assert np.abs(png.image - bg.image).max() <= 0.5 + 1e-3


def test_blended_leaves_the_model_in_use_alone(sim):
    rng = np.random.default_rng(7)
    bg = BackgroundModel.from_frames([render_frame(sim, Scene(), rng).copy() for _ in range(3)])
    before, gain = bg.image.copy(), bg.track_gain(render_frame(sim, Scene(), rng))
    bright = np.full(bg.shape, 250, dtype=np.uint8)
    new = bg.blended(bright, alpha=0.5)
    np.testing.assert_array_equal(bg.image, before)
    assert bg.gain == gain and new.gain == 1.0
    bg.blend(bright, alpha=0.5)
    np.testing.assert_array_equal(bg.image, new.image)
    np.testing.assert_array_equal(bg.low, new.low)
