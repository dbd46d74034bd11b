"""The camera pair glue: imaging settings, scenes from the world, frame loss, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.rig import load_rig
from services.simulator.cameras import CameraPair, render_settings
from services.simulator.optics import make_true_cameras
from services.simulator.scenario import SCENARIO_DIR, load_scenario
from services.simulator.twin import Twin

# small sensors keep the test fast; optics and rendering are the same code as full size
RIG = load_rig(overrides=["camera.width=640", "camera.height=512",
                          "calibration_prior.reference_uv_h_px=[320.0, 256.0]",
                          "calibration_prior.reference_uv_v_px=[320.0, 256.0]"])


def world(*overrides: str) -> tuple[Twin, CameraPair]:
    sc = load_scenario(SCENARIO_DIR / "example.toml", RIG, list(overrides))
    tw = Twin(RIG, sc)
    pair = CameraPair(RIG, sc.imaging, sc.seed)
    pair.new_episode(tw.rng["imaging"])
    return tw, pair


def test_imaging_keys_become_render_settings() -> None:
    sc = load_scenario(SCENARIO_DIR / "example.toml", RIG,
                       ["imaging.noise_std_dn=4.0", "imaging.debris=3", "imaging.bubbles=2"])
    s = render_settings(sc.imaging)
    assert s.snr == pytest.approx(s.background_dn / 4.0)
    assert (s.debris_count, s.bubble_count) == (3, 2)
    assert s.illumination_gradient == sc.imaging.illumination_gradient
    quiet = load_scenario(SCENARIO_DIR / "example.toml", RIG, ["imaging.noise_std_dn=0.0"])
    assert math.isinf(render_settings(quiet.imaging).snr)


def test_scene_follows_the_world() -> None:
    tw, pair = world("imaging.debris=3", "imaging.bubbles=1")
    assert pair.scene(tw).particle is None and pair.scene(tw).needle is None
    assert len(pair.scene(tw).distractors) == 4
    ref = np.asarray(RIG.calibration_prior.reference_xyz_m)
    tw.drop(ref, np.array([0.0, 0.0, -0.004]))
    tw.hydrophone_read(tw.hydrophone.rotation.T @ (ref + 0.002 - tw.hydrophone.offset_m))
    scene = pair.scene(tw)
    assert scene.particle is not None and scene.particle.xyz_m == pytest.approx(tuple(ref))
    assert scene.particle.velocity_m_s[2] == pytest.approx(-0.004)
    assert scene.needle is not None
    np.testing.assert_allclose(scene.needle.tip_xyz_m, tw.hydrophone.tip_m)
    np.testing.assert_allclose(scene.needle.axis, tw.hydrophone.shaft_direction)
    # the particle darkens both images where the true optics project it
    optics = make_true_cameras(RIG)
    shots = pair.shoot(scene, np.random.default_rng(0))
    for shot in shots:
        u, v = optics[shot.camera].project(ref[None])[0]
        img = shot.image.astype(float)
        patch = img[round(v) - 2 : round(v) + 3, round(u) - 2 : round(u) + 3]
        assert patch.mean() < 0.7 * np.median(img)


def test_frame_loss_rate_and_determinism() -> None:
    tw, pair = world("imaging.frame_drop_rate=0.5")
    rng = np.random.default_rng(3)
    lost = [s.image is None for _ in range(200) for s in pair.shoot(pair.scene(tw), rng)]
    assert 0.4 < np.mean(lost) < 0.6
    tw, pair = world("imaging.frame_drop_rate=1.0")
    assert all(s.image is None for s in pair.shoot(pair.scene(tw), rng))
    a = world()[1].shoot(pair.scene(tw), np.random.default_rng(9))
    b = world()[1].shoot(pair.scene(tw), np.random.default_rng(9))
    for sa, sb in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa.image, sb.image)


def test_the_two_frames_rendered_on_two_threads_are_the_sequential_renders() -> None:
    """``shots`` renders V on a worker thread with the draws made in the old order first:
    the frames are those of one-camera-at-a-time rendering with the same random stream."""
    from services.simulator.render import render_frame

    tw, pair = world("imaging.debris=2")
    tw.drop(np.asarray(RIG.calibration_prior.reference_xyz_m), np.array([0.0, 0.0, -0.01]))
    scene = pair.scene(tw)
    shots = list(pair.shots(scene, np.random.default_rng(4), reuse=True))
    rng = np.random.default_rng(4)
    for shot in shots:
        ref = render_frame(pair.cameras[shot.camera], scene, rng)
        np.testing.assert_array_equal(shot.image, ref)
        assert shot.raw is not None and bytes(shot.raw) == ref.tobytes()
    pair.close()
