"""Simulated cameras: true optics (services/simulator/optics.py) and rendering (render.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.rig import ConfigError, load_rig
from services.simulator.optics import (
    OpticsConfig,
    make_true_camera,
    make_true_cameras,
    project,
    split_affine_rows,
)
from services.simulator.render import (
    Distractor,
    NeedleView,
    ParticleView,
    RenderSettings,
    Scene,
    make_sim_camera,
    random_distractors,
    render_frame,
)

RIG = load_rig()
FLAT = RenderSettings(
    snr=math.inf, illumination_gradient=0.0, vignetting=0.0, illumination_texture=0.0
)
UNEVEN = RenderSettings(snr=math.inf)  # default gradient, vignetting and texture, no noise


@pytest.fixture(scope="module")
def cams():
    return make_true_cameras(RIG)


@pytest.fixture(scope="module")
def flat(cams):
    return {n: make_sim_camera(c, FLAT) for n, c in cams.items()}


@pytest.fixture(scope="module")
def uneven(cams):
    return {n: make_sim_camera(c, UNEVEN, seed=3) for n, c in cams.items()}


def point_projecting_to(cam, uv_target, start):
    """Newton iterations in the plane normal to the camera axis: a point whose image is uv."""
    x = np.asarray(start, dtype=float)
    for _ in range(10):
        r = np.asarray(uv_target) - cam.project(x)[0]
        x = x + np.linalg.pinv(cam.jacobian(x)) @ r
    return x


def shadow_centroid(frame: np.ndarray, empty: np.ndarray) -> tuple[float, float]:
    """Intensity centroid (u = column, v = row) of the relative darkening 1 - frame / empty
    (relative, so that uneven illumination does not weight one side of the disc), less a
    floor of 0.02 (~4 DN) that removes the 8-bit rounding pattern of the faint tails; the
    floor is subtracted from a symmetric profile, so it moves no centre."""
    w = 1.0 - frame.astype(float) / empty.astype(float) - 0.02
    w[w < 0] = 0.0
    rows, cols = np.indices(w.shape)
    return float((w * cols).sum() / w.sum()), float((w * rows).sum() / w.sum())


def test_reference_point_projects_on_prior_pixel_and_jacobian_near_prior(cams):
    prior = RIG.calibration_prior
    ref = np.asarray(prior.reference_xyz_m)
    j_prior = np.asarray(prior.jacobian_px_per_m)
    for name, rows, ref_uv in (
        ("H", slice(0, 2), prior.reference_uv_h_px),
        ("V", slice(2, 4), prior.reference_uv_v_px),
    ):
        cam = cams[name]
        np.testing.assert_allclose(cam.project(ref)[0], ref_uv, atol=1e-9)
        jac = cam.jacobian(ref)
        # small rotations + perspective: within 2 % of the prior's scale, but not equal to it
        err = np.abs(jac - j_prior[rows]).max()
        assert 10.0 < err < 0.02 * 63000.0


def test_jacobian_matches_finite_differences(cams):
    x0 = np.array([0.02, 0.03, 0.045])
    for cam in cams.values():
        num = np.zeros((2, 3))
        for i in range(3):
            dx = np.zeros(3)
            dx[i] = 1e-6
            num[:, i] = (cam.project(x0 + dx)[0] - cam.project(x0 - dx)[0]) / 2e-6
        np.testing.assert_allclose(cam.jacobian(x0), num, rtol=1e-6, atol=1e-3)


def test_split_affine_rows_reconstructs():
    a = np.asarray(RIG.calibration_prior.jacobian_px_per_m)[:2]
    k, q = split_affine_rows(a)
    np.testing.assert_allclose(k @ q, a, atol=1e-6)
    np.testing.assert_allclose(q @ q.T, np.eye(2), atol=1e-12)
    assert k[1, 0] == 0.0


def test_magnification_follows_depth(cams):
    """Pinhole: m = f / Z, so it shrinks by D / (D + Δ) with Δ the extra depth."""
    cam = cams["H"]
    ref = np.asarray(RIG.calibration_prior.reference_xyz_m)
    m0 = cam.magnification_px_per_m(ref)[0]
    deeper = ref + 0.01 * cam.rotation[2]  # 10 mm farther along the optical axis
    m1 = cam.magnification_px_per_m(deeper)[0]
    d = float(cam.depth_m(ref)[0])
    assert m1 == pytest.approx(m0 * d / (d + 0.01), rel=1e-9)
    assert 60000 < m0 < 66000  # the paper's ~63 px/mm


def test_global_jacobian_errors_are_of_the_papers_order():
    """Fit Eq. 1's J on 24 reference points (like the paper's calibration) to the true
    optics, localise with Eq. 2 over the workspace: errors tens of µm, below 100 µm."""
    cams = make_true_cameras(RIG)
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(RIG.workspace.min_m), np.asarray(RIG.workspace.max_m)

    def uv4(p):
        return np.hstack([cams["H"].project(p), cams["V"].project(p)])

    cal = lo + (hi - lo) * rng.random((24, 3))
    uv = uv4(cal)
    j = np.linalg.lstsq(cal - cal.mean(0), uv - uv.mean(0), rcond=None)[0].T
    grid = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], 7) for i in range(3)]), -1)
    pts = grid.reshape(-1, 3)
    est = (np.linalg.pinv(j) @ (uv4(pts) - uv.mean(0)).T).T + cal.mean(0)  # Eq. 2
    err = np.linalg.norm(est - pts, axis=1)
    rms = math.sqrt(float((err**2).mean()))
    assert 10e-6 < rms < 60e-6
    assert err.max() < 100e-6
    # An affine camera (pupil at infinity) would be exact: the error is the perspective.
    tele = {
        n: make_true_camera(RIG, n, OpticsConfig(pupil_distance_m=1000.0)) for n in "HV"
    }
    uv_t = np.hstack([tele["H"].project(cal), tele["V"].project(cal)])
    j_t = np.linalg.lstsq(cal - cal.mean(0), uv_t - uv_t.mean(0), rcond=None)[0].T
    uvp = np.hstack([tele["H"].project(pts), tele["V"].project(pts)])
    est_t = (np.linalg.pinv(j_t) @ (uvp - uv_t.mean(0)).T).T + cal.mean(0)
    assert np.linalg.norm(est_t - pts, axis=1).max() < 2e-6


def test_pixel_centre_convention(cams, flat):
    """A particle imaged at exactly (u, v) = (1000, 800) is symmetric about column 1000 and
    row 800: pixel centres at integer coordinates, u = column, v = row."""
    cam = cams["H"]
    x = point_projecting_to(cam, (1000.0, 800.0), RIG.calibration_prior.reference_xyz_m)
    u, v = project(cam, x[None])
    assert abs(u[0] - 1000.0) < 1e-9 and abs(v[0] - 800.0) < 1e-9
    frame = render_frame(flat["H"], Scene(particle=ParticleView(tuple(x), 500e-6)),
                         np.random.default_rng(0))
    row = frame[800, 970:1031].astype(int)
    col = frame[770:831, 1000].astype(int)
    np.testing.assert_array_less(np.abs(row - row[::-1]), 2)
    np.testing.assert_array_less(np.abs(col - col[::-1]), 2)
    assert frame[800, 1000 - 12] < 120 and frame[800, 1000 + 12] < 120  # inside the disc
    assert frame[800, 1000 - 22] > 190 and frame[800, 1000 + 22] > 190  # outside


@pytest.mark.parametrize("name", ["H", "V"])
def test_noiseless_centroid_within_005_px_of_projection(cams, uneven, name):
    cam = cams[name]
    empty = render_frame(uneven[name], Scene(), np.random.default_rng(0))
    rng = np.random.default_rng(11)
    lo, hi = np.asarray(RIG.workspace.min_m), np.asarray(RIG.workspace.max_m)
    for k in range(6):
        xyz = lo + (hi - lo) * rng.random(3)
        vel = (0.0, 0.0, -0.015) if k % 2 else (0.0, 0.0, 0.0)  # falling: motion blur
        scene = Scene(particle=ParticleView(tuple(xyz), 450e-6, vel), exposure_s=0.004)
        frame = render_frame(uneven[name], scene, np.random.default_rng(k))
        uc, vc = shadow_centroid(frame, empty)
        (u, v), = cam.project(xyz)
        assert math.hypot(uc - u, vc - v) < 0.05, (k, uc - u, vc - v)


def test_disc_has_the_projected_diameter(cams, flat):
    cam = cams["V"]
    xyz = np.asarray(RIG.calibration_prior.reference_xyz_m)  # in focus
    d = 600e-6
    frame = render_frame(flat["V"], Scene(particle=ParticleView(tuple(xyz), d)),
                         np.random.default_rng(0))
    bg = FLAT.background_dn
    # the edge (half contrast) lies at r = R for the erfc profile: count pixels darker
    dark = (frame < bg * (1 - FLAT.shadow_contrast / 2)).sum()
    # the bright centre spot stays below the threshold (1 - 0.75 + 0.2 < 0.625)
    r_expected = 0.5 * d * cam.magnification_px_per_m(xyz)[0]
    assert math.sqrt(dark / math.pi) == pytest.approx(r_expected, rel=0.03)


def test_defocus_and_motion_blur_widen_the_edge(cams, flat):
    cam = cams["H"]
    ref = np.asarray(RIG.calibration_prior.reference_xyz_m)

    def soft_pixels(scene):
        f = render_frame(flat["H"], scene, np.random.default_rng(0)).astype(float)
        bg = FLAT.background_dn
        return int(((f < bg - 10) & (f > bg * (1 - FLAT.shadow_contrast) + 10)).sum())

    sharp = soft_pixels(Scene(particle=ParticleView(tuple(ref), 500e-6)))
    deep = ref + 0.012 * cam.rotation[2]  # 12 mm behind the focal plane
    blurred = soft_pixels(Scene(particle=ParticleView(tuple(deep), 500e-6)))
    moving = soft_pixels(
        Scene(particle=ParticleView(tuple(ref), 500e-6, (0.0, 0.0, -0.05)), exposure_s=0.004)
    )
    assert blurred > 2 * sharp
    assert moving > 2 * sharp


def test_noise_level_follows_snr(cams):
    s = RenderSettings(snr=20.0, illumination_gradient=0, vignetting=0, illumination_texture=0)
    sim = make_sim_camera(cams["H"], s, seed=5)
    f = render_frame(sim, Scene(), np.random.default_rng(0)).astype(float)
    assert f[500:1500, 500:1500].std() == pytest.approx(s.background_dn / s.snr, rel=0.05)


def test_deterministic_for_a_seed(uneven):
    rng_scene = np.random.default_rng(2)
    settings = RenderSettings(debris_count=4, bubble_count=2)
    scene = Scene(
        particle=ParticleView((0.02, 0.03, 0.04), 500e-6, (0, 0, -0.01)),
        distractors=random_distractors(RIG, settings, rng_scene),
        needle=NeedleView((0.03, 0.02, 0.035)),
    )
    noisy = make_sim_camera(make_true_camera(RIG, "H"), RenderSettings(snr=20), seed=9)
    a = render_frame(noisy, scene, np.random.default_rng(42)).copy()
    b = render_frame(noisy, scene, np.random.default_rng(42))
    c = render_frame(noisy, scene, np.random.default_rng(43))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    d = random_distractors(RIG, settings, np.random.default_rng(2))
    assert d == scene.distractors and len(d) == 6


def test_distractors_and_needle_look_as_described(cams, flat):
    cam = cams["H"]
    ref = np.asarray(RIG.calibration_prior.reference_xyz_m)
    bubble = Distractor("bubble", tuple(ref), 800e-6)
    f = render_frame(flat["H"], Scene(distractors=(bubble,)), np.random.default_rng(0))
    (u, v), = cam.project(ref)
    r = 0.5 * 800e-6 * cam.magnification_px_per_m(ref)[0]
    bg = FLAT.background_dn
    assert f[round(v), round(u)] > bg + 20  # bright centre
    assert f[round(v), round(u + 0.85 * r)] < bg - 40  # dark ring
    tip = ref + np.array([0.0, 0.004, 0.0])
    needle = NeedleView(tuple(tip))
    f = render_frame(flat["H"], Scene(needle=needle), np.random.default_rng(0))
    (ut, vt), = cam.project(tip)
    axis_uv = cam.jacobian(tip) @ np.asarray(needle.axis)
    axis_uv /= np.linalg.norm(axis_uv)
    inside = np.array([ut, vt]) + 60 * axis_uv  # on the shaft, 60 px from the tip
    beyond = np.array([ut, vt]) - 20 * axis_uv  # past the tip
    assert f[round(inside[1]), round(inside[0])] < 0.3 * bg
    assert abs(int(f[round(beyond[1]), round(beyond[0])]) - bg) < 3


def test_partially_outside_objects_are_clipped(flat, cams):
    cam = cams["V"]
    x = point_projecting_to(cam, (2.0, 1000.0), RIG.calibration_prior.reference_xyz_m)
    f = render_frame(flat["V"], Scene(particle=ParticleView(tuple(x), 500e-6)),
                     np.random.default_rng(0))
    assert f.shape == (RIG.camera.height, RIG.camera.width) and f.dtype == np.uint8
    assert f[1000, 0] < 120


def test_bad_inputs_name_the_field():
    with pytest.raises(ConfigError, match="snr"):
        RenderSettings(snr=-1.0).validated()
    with pytest.raises(ConfigError, match="debris_count"):
        RenderSettings(debris_count=2.5).validated()  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="pupil_distance_m"):
        make_true_camera(RIG, "H", OpticsConfig(pupil_distance_m=-1.0))
    with pytest.raises(ConfigError, match="camera name"):
        make_true_camera(RIG, "X")
    sim = make_sim_camera(make_true_camera(RIG, "H"), FLAT)
    with pytest.raises(ValueError, match="exposure_s"):
        render_frame(sim, Scene(exposure_s=math.nan), np.random.default_rng(0))
    with pytest.raises(ValueError, match="particle"):
        render_frame(
            sim, Scene(particle=ParticleView((math.nan, 0, 0), 5e-4)), np.random.default_rng(0)
        )
    bad_kind = dataclasses.replace(Distractor("debris", (0.02, 0.02, 0.04), 1e-4), kind="fish")
    with pytest.raises(ValueError, match=r"distractors\[0\].kind"):
        render_frame(sim, Scene(distractors=(bad_kind,)), np.random.default_rng(0))
