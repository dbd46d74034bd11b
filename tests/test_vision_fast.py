"""Fast detector (services/camera/vision/fast.py) on rendered frames with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.rig import load_rig
from services.camera.vision.fast import ACQUIRE, TRACK, FastDetector
from services.camera.vision.feature import SizePrior
from services.camera.vision.testframes import (
    distractor_frames,
    falling_track,
    make_synthetic_camera,
    random_particle_frames,
)
from services.simulator.render import ParticleView, RenderSettings, Scene, render_frame

RIG = load_rig()
DISTRACTING = RenderSettings(snr=20.0, debris_count=12, bubble_count=5)


@pytest.fixture(scope="module")
def cam_h():
    return make_synthetic_camera(RIG, "H", DISTRACTING, seed=1)


@pytest.fixture(scope="module")
def cam_v():
    return make_synthetic_camera(RIG, "V", RenderSettings(snr=20.0), seed=2)


def detector(name: str) -> FastDetector:
    return FastDetector(SizePrior.from_rig(RIG, name))


def test_tracks_a_falling_particle_to_a_tenth_of_a_pixel(cam_v):
    det = detector("V")
    errs, modes = [], []
    for t, frame, truth in falling_track(cam_v, RIG, 12):
        f = det.detect(frame, cam_v.background, t)
        assert f.found, f.reason
        errs.append(math.hypot(f.u - truth.u, f.v - truth.v))
        modes.append(f.mode)
        assert f.diameter_px == pytest.approx(truth.diameter_px, rel=0.1)
        assert 0.0 < f.confidence <= 1.0
    assert modes[0] == ACQUIRE and set(modes[1:]) == {TRACK}
    assert math.sqrt(np.mean(np.square(errs))) < 0.1


def test_tracking_search_region_is_small_and_around_the_particle(cam_v):
    det = detector("V")
    frames = list(falling_track(cam_v, RIG, 3))
    for t, frame, _ in frames[:2]:
        det.detect(frame, cam_v.background, t)
    t, frame, truth = frames[2]
    f = det.detect(frame, cam_v.background, t)
    u0, v0, u1, v1 = f.roi
    assert u0 < truth.u < u1 and v0 < truth.v < v1
    assert (u1 - u0) * (v1 - v0) < 0.01 * frame.size


def test_acquires_still_particles_anywhere_in_the_workspace(cam_v):
    for frame, truth in random_particle_frames(cam_v, RIG, 6):
        det = detector("V")
        f = det.detect(frame, cam_v.background)
        assert f.found and f.mode == ACQUIRE, f.reason
        assert math.hypot(f.u - truth.u, f.v - truth.v) < 0.25


def test_empty_frames_are_explicit_misses(cam_v):
    det = detector("V")
    empty = render_frame(cam_v.sim, Scene(), cam_v.rng)
    f = det.detect(empty, cam_v.background)
    assert not f.found and f.u is None and f.reason


def test_no_false_detection_on_distractor_only_frames(cam_h):
    det = detector("H")
    for frame in distractor_frames(cam_h, RIG, 15):
        f = det.detect(frame, cam_h.background)
        assert not f.found, (f.u, f.v, f.diameter_px, f.extra)


def test_finds_the_particle_among_distractors(cam_h):
    det = detector("H")
    errs = []
    for t, frame, truth in falling_track(cam_h, RIG, 8, distractors=True):
        f = det.detect(frame, cam_h.background, t)
        assert f.found, f.reason
        errs.append(math.hypot(f.u - truth.u, f.v - truth.v))
    assert max(errs) < 0.3


def test_lost_particle_is_reacquired_elsewhere(cam_v):
    det = detector("V")
    for t, frame, _ in falling_track(cam_v, RIG, 3):
        det.detect(frame, cam_v.background, t)
    assert det.track
    empty = render_frame(cam_v.sim, Scene(), cam_v.rng)
    miss = det.detect(empty, cam_v.background, 0.3)
    assert not miss.found and not det.track
    p = ParticleView((0.012, 0.036, 0.030), 450e-6)
    far = render_frame(cam_v.sim, Scene(particle=p), cam_v.rng)
    f = det.detect(far, cam_v.background, 0.4)
    (u, v), = cam_v.optics.project(np.array(p.xyz_m))
    assert f.found and f.mode == ACQUIRE and math.hypot(f.u - u, f.v - v) < 0.25


def test_follows_illumination_drift(cam_v):
    det = detector("V")
    p = ParticleView((0.025, 0.025, 0.040), 500e-6)
    frame = render_frame(cam_v.sim, Scene(particle=p, illumination_gain=0.8), cam_v.rng)
    f = det.detect(frame, cam_v.background)
    (u, v), = cam_v.optics.project(np.array(p.xyz_m))
    assert f.found and math.hypot(f.u - u, f.v - v) < 0.2


def test_wrong_size_frame_is_refused(cam_v):
    with pytest.raises(ValueError, match="shape"):
        detector("V").detect(np.zeros((100, 100), np.uint8), cam_v.background)
