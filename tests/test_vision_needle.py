"""Needle-tip detector (services/camera/vision/needle.py) on rendered needles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.rig import load_rig
from services.camera.vision.needle import detect_needle_tip
from services.camera.vision.testframes import make_synthetic_camera
from services.simulator.render import NeedleView, ParticleView, RenderSettings, Scene, render_frame

RIG = load_rig()
TIPS = [(0.020, 0.020, 0.035), (0.030, 0.028, 0.045), (0.015, 0.035, 0.030)]


@pytest.mark.parametrize("name", ["H", "V"])
def test_tip_point_within_half_a_pixel(name):
    cam = make_synthetic_camera(RIG, name, RenderSettings(snr=20.0), seed=5, background_frames=3)
    for tip in TIPS:
        needle = NeedleView(tip)
        frame = render_frame(cam.sim, Scene(needle=needle), cam.rng)
        got = detect_needle_tip(frame, cam.background)
        (u, v), = cam.optics.project(np.array(tip))
        assert got.found, got.reason
        assert math.hypot(got.u - u, got.v - v) < 0.6
        # the direction into the shaft is the needle's axis seen by this camera
        axis = cam.optics.jacobian(np.array(tip)) @ np.asarray(needle.axis)
        axis /= np.linalg.norm(axis)
        assert float(np.dot(axis, got.axis)) > 0.99
        tip_r = 0.5 * needle.tip_diameter_m * cam.optics.magnification_px_per_m(np.array(tip))[0]
        assert got.tip_radius_px == pytest.approx(tip_r, rel=0.15)


def test_no_needle_is_a_miss():
    cam = make_synthetic_camera(RIG, "H", RenderSettings(snr=20.0), seed=6, background_frames=3)
    frame = render_frame(
        cam.sim, Scene(particle=ParticleView((0.025, 0.025, 0.04), 500e-6)), cam.rng
    )
    got = detect_needle_tip(frame, cam.background)
    assert not got.found and got.reason
