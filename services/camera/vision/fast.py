"""Mode "fast": the detector the loop runs (≤ 1 ms per frame while tracking).

Per frame it works on the relative darkening d = 1 - I / (g B) of the background model
(``background.py``), never on the whole frame at full resolution:

- tracking: a search region around the position predicted from the last two detections
  (constant image velocity), ``search_radius_diameters`` track diameters plus the predicted
  step; the particle is the candidate nearest the prediction whose diameter agrees with the
  track's (± ``diameter_tolerance``);
- acquisition (no track, or the particle not found in the region): a coarse search of the
  whole frame on the background model's coarse grid (strided samples, box-averaged: an
  image pyramid level at ~1/16 of the pixels), candidates from its connected components
  ranked by their darkening, each then measured at full resolution.

A candidate is a connected component of d > threshold (``threshold`` and at least
``threshold_sigma`` noise σ). Its plateau p is the 90th percentile of d in it; the half-
contrast region d > p / 2 gives the diameter (2 √(area / π): at half contrast the edge of a
blurred disc sits at its true radius), the fill (area over the ellipse inscribed in its
box: a bubble's ring fills about half) and the aspect ratio (from second moments).
Distractors are rejected by size (the prior), by dark mass (Σ d over the shadow, which blur
conserves, must reach ``min_particle_contrast`` × the smallest particle's disc area: a
defocused speck spreads into a particle-sized blob but keeps its small mass), by shape
(fill, aspect, a centre at least ``min_centre_fraction`` p dark: a bubble's bright centre
fails) and, while tracking, by consistency with the track.

The sub-pixel centre is the intensity-weighted centroid of max(d - floor, 0) in a window
centred on the current estimate (two passes), floor = max(0.03, 3 σ_rel): the weights are
the background-subtracted shadow, relative so that uneven illumination does not tilt them,
and the floor removes noise-only pixels symmetrically (unbiased for a symmetric shadow,
and for motion blur, whose centroid is the mid-exposure position).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from services.camera.vision.background import BackgroundModel
from services.camera.vision.feature import Feature, SizePrior

TRACK = "fast-track"
ACQUIRE = "fast-acquire"


@dataclass(frozen=True)
class FastConfig:
    """Parameters of the fast detector (relative darkening, px or diameters as named)."""

    RULES: ClassVar[dict[str, Any]] = {
        "threshold": (0.001, 1.0), "threshold_sigma": (0.0, 100.0),
        "search_radius_diameters": (0.5, 100.0), "size_tolerance": (0.0, 0.9),
        "diameter_tolerance": (0.0, 10.0), "max_aspect": (1.0, 100.0), "min_fill": (0.0, 2.0),
        "min_centre_fraction": (-1.0, 1.0), "min_particle_contrast": (0.0, 1.0),
        "max_candidates": (1, 1000),
    }

    threshold: float = 0.15
    threshold_sigma: float = 5.0
    search_radius_diameters: float = 2.0
    size_tolerance: float = 0.25
    diameter_tolerance: float = 0.35
    max_aspect: float = 1.8
    min_fill: float = 0.7
    min_centre_fraction: float = 0.3
    min_particle_contrast: float = 0.3
    max_candidates: int = 8


@dataclass
class _Candidate:
    u: float
    v: float
    diameter_px: float
    plateau: float
    fill: float
    aspect: float
    mass: float
    confidence: float


class FastDetector:
    """Tracker with a coarse full-frame search; keeps the last two detections."""

    def __init__(self, prior: SizePrior, config: FastConfig | None = None) -> None:
        self.prior = prior
        self.cfg = config or FastConfig()
        self.track: list[tuple[float, float, float, float]] = []  # (t_s, u, v, diameter)

    def reset(self) -> None:
        """Forget the track (next frame is an acquisition)."""
        self.track = []

    # -- public ---------------------------------------------------------------------------
    def detect(self, frame: np.ndarray, bg: BackgroundModel, t_s: float | None = None) -> Feature:
        """Find the particle in ``frame`` (captured at ``t_s`` seconds, any epoch; frames
        are assumed 1 s apart when None). Updates the track."""
        bg.check_frame(frame)
        bg.track_gain(frame)
        if t_s is None:
            t_s = (self.track[-1][0] + 1.0) if self.track else 0.0
        feature = None
        if self.track:
            feature = self._track(frame, bg, t_s)
        if feature is None or not feature.found:
            tracked_roi = feature.roi if feature is not None else None
            feature = self._acquire(frame, bg)
            if tracked_roi is not None and not feature.found:
                feature = Feature.miss(tracked_roi, ACQUIRE, feature.reason)
        if feature.found:
            self.track = [*self.track[-1:], (t_s, feature.u, feature.v, feature.diameter_px)]
        else:
            self.track = []
        return feature

    def predict(self, t_s: float) -> tuple[float, float, float, float] | None:
        """(u, v, step length px, diameter) predicted at t_s from the track, or None."""
        if not self.track:
            return None
        t1, u1, v1, d1 = self.track[-1]
        if len(self.track) == 1 or self.track[-1][0] <= self.track[0][0]:
            return u1, v1, 0.0, d1
        t0, u0, v0, _ = self.track[0]
        k = (t_s - t1) / (t1 - t0)
        du, dv = k * (u1 - u0), k * (v1 - v0)
        return u1 + du, v1 + dv, math.hypot(du, dv), d1

    # -- modes ----------------------------------------------------------------------------
    def _threshold(self, bg: BackgroundModel) -> float:
        return max(self.cfg.threshold, self.cfg.threshold_sigma * bg.noise_rel)

    def _track(self, frame: np.ndarray, bg: BackgroundModel, t_s: float) -> Feature:
        pred = self.predict(t_s)
        assert pred is not None
        up, vp, step, dia = pred
        half = self.cfg.search_radius_diameters * dia + step
        roi = _clip_box(frame.shape, up - half, vp - half, up + half, vp + half)
        if roi is None:
            return Feature.miss((0, 0, 0, 0), TRACK, "prediction left the image")
        cands = self._candidates_in(frame, bg, roi)
        tol = self.cfg.diameter_tolerance
        good = [c for c in cands if abs(c.diameter_px - dia) <= tol * dia]
        if not good:
            return Feature.miss(roi, TRACK, "no track-consistent candidate in the region")
        best = min(good, key=lambda c: math.hypot(c.u - up, c.v - vp))
        reach = 0.75 * best.diameter_px + 6.0
        u0, v0, u1, v1 = roi
        if not (u0 <= best.u - reach and best.u + reach < u1 and v0 <= best.v - reach
                and best.v + reach < v1):
            # the shadow touches the region's edge (a poor prediction): measure it again in
            # a region centred on it, so that no part of it is cut off
            box = _clip_box(frame.shape, best.u - 2 * reach, best.v - 2 * reach,
                            best.u + 2 * reach, best.v + 2 * reach)
            again = self._candidates_in(frame, bg, box) if box is not None else []
            if again:
                best = min(again, key=lambda c: math.hypot(c.u - best.u, c.v - best.v))
        return _feature(best, roi, TRACK)

    def _acquire(self, frame: np.ndarray, bg: BackgroundModel) -> Feature:
        h, w = frame.shape
        full = (0, 0, w, h)
        p = bg.coarse_step
        low = bg.darkening_low(frame)
        mask = (low > 0.6 * self._threshold(bg)).astype(np.uint8)
        # outer contours: ~20x cheaper than labelling the coarse grid with statistics
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            return Feature.miss(full, ACQUIRE, "nothing dark in the frame")
        max_side = self.prior.max_px * (1 + self.cfg.size_tolerance) / p + 4
        # pre-filters on the coarse grid, with margins (the grid aliases small things):
        # the dark mass (Σ d × step², about conserved by the box average) and the width
        min_mass = 0.5 * self.cfg.min_particle_contrast * math.pi * (self.prior.min_px / 2) ** 2
        min_side = 0.5 * self.prior.min_px * (1 - self.cfg.size_tolerance) / p
        ranked = []
        for contour in contours:
            x0, y0, bw, bh = cv2.boundingRect(contour)
            if bw > max_side or bh > max_side:
                continue  # larger than any particle (needle, large blobs)
            if max(bw, bh) < min_side:
                continue
            sub = low[y0 : y0 + bh, x0 : x0 + bw] * mask[y0 : y0 + bh, x0 : x0 + bw]
            mom = cv2.moments(sub)
            score = mom["m00"]
            if score * p * p < min_mass:
                continue
            ranked.append((score, (x0 + mom["m10"] / score, y0 + mom["m01"] / score)))
        ranked.sort(key=lambda item: -item[0])
        best: _Candidate | None = None
        half = 0.75 * self.prior.max_px * (1 + self.cfg.size_tolerance) + p
        for _, (cx, cy) in ranked[: self.cfg.max_candidates]:
            uc, vc = bg.coarse_to_full(cx, cy)
            box = _clip_box(frame.shape, uc - half, vc - half, uc + half, vc + half)
            if box is None:
                continue
            for c in self._candidates_in(frame, bg, box):
                if best is None or c.confidence > best.confidence:
                    best = c
        if best is None:
            return Feature.miss(full, ACQUIRE, "no particle-like candidate")
        return _feature(best, full, ACQUIRE)

    # -- measurement ----------------------------------------------------------------------
    def _candidates_in(
        self, frame: np.ndarray, bg: BackgroundModel, box: tuple[int, int, int, int]
    ) -> list[_Candidate]:
        """Particle-like components in ``box`` (u0, v0, u1, v1), measured at full res."""
        u0, v0, u1, v1 = box
        d = bg.darkening(frame, v0, v1, u0, u1)
        thr = self._threshold(bg)
        mask = (d > thr).astype(np.uint8)
        # outer contours + a filled mask per object: ~10x cheaper than labelling with stats
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        tol = self.cfg.size_tolerance
        min_d, max_d = self.prior.min_px * (1 - tol), self.prior.max_px * (1 + tol)
        min_area = 0.5 * math.pi * (min_d / 2) ** 2
        min_mass = self.cfg.min_particle_contrast * math.pi * (self.prior.min_px / 2) ** 2
        floor = max(0.03, 3.0 * bg.noise_rel)
        out = []
        for contour in contours:
            x0, y0, bw, bh = cv2.boundingRect(contour)
            if bw * bh < min_area or max(bw, bh) > 2.5 * max_d:
                continue
            own = np.zeros((bh, bw), np.uint8)
            cv2.drawContours(own, [contour], -1, 1, thickness=-1, offset=(-x0, -y0))
            own &= mask[y0 : y0 + bh, x0 : x0 + bw]  # holes (a bubble's centre) stay out
            own_b = own.view(bool)
            sub_d = d[y0 : y0 + bh, x0 : x0 + bw]
            vals = sub_d[own_b]
            if vals.size < min_area:
                continue
            k90 = int(0.9 * (vals.size - 1))
            plateau = float(np.partition(vals, k90)[k90])
            half_mask = (own_b & (sub_d > 0.5 * plateau)).view(np.uint8)
            m = cv2.moments(half_mask, binaryImage=True)
            if m["m00"] < 1:
                continue
            diameter = 2.0 * math.sqrt(m["m00"] / math.pi)
            if not (min_d <= diameter <= max_d):
                continue
            _, _, box_w, box_h = cv2.boundingRect(half_mask)
            fill = m["m00"] / (math.pi / 4 * box_w * box_h)
            mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
            spread = math.hypot(0.5 * (mu20 - mu02), mu11)
            lam1, lam2 = 0.5 * (mu20 + mu02) + spread, 0.5 * (mu20 + mu02) - spread
            aspect = math.sqrt(lam1 / max(lam2, 1e-9))
            if fill < self.cfg.min_fill or aspect > self.cfg.max_aspect:
                continue
            cu = x0 + m["m10"] / m["m00"]
            cv = y0 + m["m01"] / m["m00"]
            ci, cj = round(cv) - y0, round(cu) - x0
            centre = float(sub_d[max(ci - 1, 0) : ci + 2, max(cj - 1, 0) : cj + 2].mean())
            if centre < self.cfg.min_centre_fraction * plateau:
                continue
            # sub-pixel centroid of the floored shadow, window centred on the estimate;
            # pixels of other objects above the threshold do not count
            others = mask.copy()
            others[y0 : y0 + bh, x0 : x0 + bw] &= 1 - own
            reach_u = 0.5 * box_w + max(4.0, 0.15 * diameter)
            reach_v = 0.5 * box_h + max(4.0, 0.15 * diameter)
            total, count = 0.0, 0
            for _ in range(2):
                a0, a1 = max(round(cu - reach_u), 0), min(round(cu + reach_u) + 1, u1 - u0)
                b0, b1 = max(round(cv - reach_v), 0), min(round(cv + reach_v) + 1, v1 - v0)
                wgt = np.maximum(d[b0:b1, a0:a1] - floor, 0.0)
                np.putmask(wgt, others[b0:b1, a0:a1], 0.0)
                mw = cv2.moments(wgt)
                total = mw["m00"]
                if total <= 0:
                    break
                cu, cv = a0 + mw["m10"] / total, b0 + mw["m01"] / total
                count = cv2.countNonZero(wgt)
            mass = total + floor * count
            if mass < min_mass:
                continue
            conf = (
                min(1.0, (plateau - thr) / max(plateau, 1e-6) * 1.5)
                * min(1.0, fill)
                * min(1.0, 1.3 / aspect)
            )
            out.append(
                _Candidate(u0 + cu, v0 + cv, diameter, plateau, fill, aspect, mass,
                           max(conf, 0.0))
            )
        return out


def _clip_box(
    shape: tuple[int, ...], u0: float, v0: float, u1: float, v1: float
) -> tuple[int, int, int, int] | None:
    h, w = shape[:2]
    a0, b0 = max(math.floor(u0), 0), max(math.floor(v0), 0)
    a1, b1 = min(math.ceil(u1) + 1, w), min(math.ceil(v1) + 1, h)
    if a1 - a0 < 2 or b1 - b0 < 2:
        return None
    return a0, b0, a1, b1


def _feature(c: _Candidate, roi: tuple[int, int, int, int], mode: str) -> Feature:
    return Feature(
        found=True,
        u=c.u,
        v=c.v,
        diameter_px=c.diameter_px,
        confidence=c.confidence,
        roi=roi,
        mode=mode,
        extra={"plateau": c.plateau, "fill": c.fill, "aspect": c.aspect, "mass_px": c.mass},
    )
