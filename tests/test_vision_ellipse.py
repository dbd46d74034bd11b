"""RANSAC ellipse fit (services/camera/vision/ellipse.py)."""

from __future__ import annotations

import math

import numpy as np

from services.camera.vision.ellipse import fit_ellipse_ransac


def ellipse_points(n, cu, cv, a, b, angle, rng, noise=0.0):
    """n points on the ellipse (semi-axes a ≥ b, rotated by angle), with Gaussian noise."""
    t = rng.uniform(0, 2 * math.pi, n)
    x, y = a * np.cos(t), b * np.sin(t)
    c, s = math.cos(angle), math.sin(angle)
    pts = np.column_stack([cu + c * x - s * y, cv + s * x + c * y])
    return pts + rng.normal(0, noise, pts.shape)


def test_recovers_ellipse_despite_outliers():
    rng = np.random.default_rng(1)
    good = ellipse_points(140, 812.3, 401.7, 18.0, 15.0, 0.4, rng, noise=0.1)
    bad = rng.uniform([780, 370], [845, 435], (60, 2))  # 30 % outliers
    fit = fit_ellipse_ransac(np.vstack([good, bad]), rng, iterations=200)
    assert fit is not None
    assert math.hypot(fit.u - 812.3, fit.v - 401.7) < 0.05
    assert abs(fit.major_px - 36.0) < 0.2 and abs(fit.minor_px - 30.0) < 0.2
    assert 0.65 < fit.inlier_fraction < 0.8
    assert abs(math.remainder(fit.angle_rad - 0.4, math.pi)) < 0.02


def test_plain_fit_is_ruined_by_the_same_outliers():
    """The baseline RANSAC improves on: a least-squares fit of all points is far off."""
    import cv2

    rng = np.random.default_rng(1)
    good = ellipse_points(140, 812.3, 401.7, 18.0, 15.0, 0.4, rng, noise=0.1)
    bad = rng.uniform([780, 370], [845, 435], (60, 2))
    (u, v), (ax1, ax2), _ = cv2.fitEllipse(np.vstack([good, bad]).astype(np.float32))
    assert math.hypot(u - 812.3, v - 401.7) > 0.2 or abs(max(ax1, ax2) - 36.0) > 1.0


def test_too_few_or_degenerate_points():
    rng = np.random.default_rng(0)
    assert fit_ellipse_ransac(np.zeros((4, 2)), rng) is None
    line = np.column_stack([np.arange(30.0), 2 * np.arange(30.0)])
    assert fit_ellipse_ransac(line, rng) is None
