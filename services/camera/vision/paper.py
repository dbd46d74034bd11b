"""The paper's feature extraction (Section IV.A, Fig. 7), step by step, as mode "paper".

1. background subtraction: |I - g B| (uint8);
2. adaptive binarisation: a pixel is foreground when its difference exceeds the mean of its
   block (about twice the largest particle) by ``threshold_sigma`` noise σ
   (``cv2.adaptiveThreshold``, mean method);
3. coarse localisation: the number of foreground pixels in a sliding square window of the
   largest particle's size, for every window position at once from the integral image; the
   window with the most foreground pixels wins (it must hold at least ``min_fill`` of the
   smallest particle's disc area, else the frame is a miss);
4. dilation then erosion (a closing) inside that window, enlarged by half a window;
5. contour retrieval (outer contours; the largest is the particle);
6. RANSAC ellipse fit of the contour (``ellipse.fit_ellipse_ransac``); the centre is the
   feature. The contour runs through the centres of the boundary pixels, half a pixel inside
   the edge, so the diameter is the mean axis + 1 px.

A fit is accepted when its inlier fraction reaches ``min_inlier_fraction`` and its diameter
lies within the size prior (± ``size_tolerance``). The cost is dominated by the full-frame
steps 1-3 (tens of ms at 2448 × 2050), as in the paper (t_dip ≈ 60 ms for two images).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from services.camera.vision.background import BackgroundModel
from services.camera.vision.ellipse import fit_ellipse_ransac
from services.camera.vision.feature import Feature, SizePrior

MODE = "paper"


@dataclass(frozen=True)
class PaperConfig:
    """Parameters of the paper pipeline (px unless named otherwise)."""

    RULES: ClassVar[dict[str, Any]] = {
        "threshold_sigma": (0.0, 100.0), "min_fill": (0.0, 10.0), "morph_kernel_px": (1, 101),
        "ransac_iterations": (1, 100_000), "ransac_threshold_px": (0.01, 100.0),
        "min_inlier_fraction": (0.0, 1.0), "size_tolerance": (0.0, 0.9),
    }

    threshold_sigma: float = 5.0
    min_fill: float = 0.5
    morph_kernel_px: int = 5
    ransac_iterations: int = 100
    ransac_threshold_px: float = 1.0
    min_inlier_fraction: float = 0.5
    size_tolerance: float = 0.3
    seed: int = 0


class PaperDetector:
    """Stateless per frame (apart from the RANSAC random stream)."""

    def __init__(self, prior: SizePrior, config: PaperConfig | None = None) -> None:
        self.prior = prior
        self.cfg = config or PaperConfig()
        self.rng = np.random.default_rng(self.cfg.seed)

    def detect(self, frame: np.ndarray, bg: BackgroundModel) -> Feature:
        """Run the six steps on a full frame; a Feature or an explicit miss."""
        bg.check_frame(frame)
        h, w = frame.shape
        full = (0, 0, w, h)
        bg.track_gain(frame)
        # 1. background subtraction
        expected = cv2.convertScaleAbs(bg.image, alpha=bg.gain)
        diff = cv2.absdiff(frame, expected)
        # 2. adaptive binarisation
        block = int(2 * math.ceil(self.prior.max_px)) | 1
        offset = self.cfg.threshold_sigma * max(bg.noise_dn * bg.gain, 0.5)
        binary = cv2.adaptiveThreshold(
            diff, 1, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, block, -offset
        )
        # 3. sliding-window foreground count from the integral image
        s = math.ceil(self.prior.max_px)
        ii = cv2.integral(binary)  # (h + 1, w + 1) int32
        counts = ii[s:, s:] - ii[:-s, s:] - ii[s:, :-s] + ii[:-s, :-s]
        best = int(np.argmax(counts))
        wv, wu = divmod(best, counts.shape[1])
        need = self.cfg.min_fill * math.pi * (self.prior.min_px / 2) ** 2
        if counts[wv, wu] < need:
            return Feature.miss(full, MODE, "no window with enough foreground")
        # 4. closing in the (enlarged) window
        g = s // 2
        u0, v0 = max(wu - g, 0), max(wv - g, 0)
        u1, v1 = min(wu + s + g, w), min(wv + s + g, h)
        k = self.cfg.morph_kernel_px
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        patch = cv2.erode(cv2.dilate(binary[v0:v1, u0:u1], kernel), kernel)
        # 5. contours
        contours, _ = cv2.findContours(patch, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        roi = (u0, v0, u1, v1)
        if not contours:
            return Feature.miss(roi, MODE, "no contour")
        contour = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
        # 6. RANSAC ellipse
        fit = fit_ellipse_ransac(
            contour + np.array([u0, v0]), self.rng, self.cfg.ransac_iterations,
            self.cfg.ransac_threshold_px,
        )
        if fit is None or fit.inlier_fraction < self.cfg.min_inlier_fraction:
            return Feature.miss(roi, MODE, "no ellipse fits the contour")
        diameter = fit.diameter_px + 1.0
        tol = self.cfg.size_tolerance
        if not (self.prior.min_px * (1 - tol) <= diameter <= self.prior.max_px * (1 + tol)):
            return Feature.miss(roi, MODE, f"ellipse of {diameter:.1f} px is not particle-sized")
        return Feature(
            found=True,
            u=fit.u,
            v=fit.v,
            diameter_px=diameter,
            confidence=fit.inlier_fraction,
            roi=roi,
            mode=MODE,
            extra={"minor_px": fit.minor_px + 1.0, "major_px": fit.major_px + 1.0},
        )
