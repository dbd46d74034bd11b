"""RANSAC ellipse fit for contour points (the last step of the paper's Fig. 7 pipeline).

OpenCV has no robust ellipse fit. This one draws minimal samples of 5 points, fits the
conic a x² + b xy + c y² + d x + e y + f = 0 through them (null vector of the 5 × 6 design
matrix, all samples at once with a batched SVD), keeps the conics that are ellipses
(b² - 4ac < 0), counts inliers by the Sampson distance |C(p)| / |∇C(p)| (the first-order
geometric distance), and refits the best sample's inliers with ``cv2.fitEllipse``.
Points are centred and scaled before fitting for conditioning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class EllipseFit:
    """Centre (u, v) in px, full axis lengths (major ≥ minor) in px, angle in rad, and the
    inlier fraction of the contour."""

    u: float
    v: float
    major_px: float
    minor_px: float
    angle_rad: float
    inlier_fraction: float
    n_points: int

    @property
    def diameter_px(self) -> float:
        """Mean of the two axes, px."""
        return 0.5 * (self.major_px + self.minor_px)


def _conics(samples: np.ndarray) -> np.ndarray:
    """Conic coefficients (K, 6) through each sample of 5 points (K, 5, 2)."""
    x, y = samples[..., 0], samples[..., 1]
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)
    _, _, vt = np.linalg.svd(design)
    return vt[:, -1, :]


def _sampson(conics: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Sampson distances (K, N) of points (N, 2) to conics (K, 6)."""
    x, y = pts[:, 0][None, :], pts[:, 1][None, :]
    a, b, c, d, e, f = (conics[:, i][:, None] for i in range(6))
    val = a * x * x + b * x * y + c * y * y + d * x + e * y + f
    gx = 2 * a * x + b * y + d
    gy = b * x + 2 * c * y + e
    return np.abs(val) / np.sqrt(gx * gx + gy * gy + 1e-300)


def fit_ellipse_ransac(
    points: np.ndarray,
    rng: np.random.Generator,
    iterations: int = 100,
    threshold_px: float = 1.0,
) -> EllipseFit | None:
    """Robust ellipse through contour points (N, 2) as (u, v) px; None when no ellipse has
    at least 5 inliers."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = len(pts)
    if n < 5:
        return None
    centre = pts.mean(axis=0)
    scale = float(np.sqrt(((pts - centre) ** 2).sum(axis=1).mean())) or 1.0
    norm = (pts - centre) / scale
    idx = np.argsort(rng.random((iterations, n)), axis=1)[:, :5]
    conics = _conics(norm[idx])
    is_ellipse = conics[:, 1] ** 2 - 4 * conics[:, 0] * conics[:, 2] < 0
    if not np.any(is_ellipse):
        return None
    conics = conics[is_ellipse]
    dist = _sampson(conics, norm) * scale
    inliers = dist < threshold_px
    best = int(np.argmax(inliers.sum(axis=1)))
    chosen = pts[inliers[best]]
    if len(chosen) < 5:
        return None
    (u, v), (ax1, ax2), angle_deg = cv2.fitEllipse(chosen.astype(np.float32))
    if not (math.isfinite(u) and math.isfinite(v) and ax1 > 0 and ax2 > 0):
        return None
    major, minor = max(ax1, ax2), min(ax1, ax2)
    if minor < 1.0:
        return None  # degenerate (points on a line)
    angle = math.radians(angle_deg) + (math.pi / 2 if ax2 > ax1 else 0.0)
    return EllipseFit(
        u=float(u),
        v=float(v),
        major_px=float(major),
        minor_px=float(minor),
        angle_rad=angle,
        inlier_fraction=float(len(chosen) / n),
        n_points=n,
    )
