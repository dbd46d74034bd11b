"""The hydrophone needle's tip in an image, for the eye-to-hand calibration (paper, II.B).

The needle is a dark, opaque, tapered shaft that enters the image from one side and ends at
a rounded tip. The *tip point* reported is the centre of that rounded end: the point half a
tip width behind the extreme edge, on the shaft's centre line (the simulator renders the
needle's tip position there; the sensitive element of a needle hydrophone sits at its end).

1. coarse: on the background model's coarse grid, the largest dark elongated component
   (longer than ``min_length_px``) is the needle; the principal axis of its pixels gives the
   direction; of the two ends, the tip is the one with the narrower cross-section;
2. fine: the darkening d = 1 - I / (g B) is resampled (bilinear, ``cv2.remap``) on a strip
   aligned with the axis around the coarse tip; the centre line is re-estimated from the
   strip's rows (straight-line fit) and the strip resampled once more along it;
3. the edge E is where the centre-line profile crosses half the shaft's darkening (linear
   interpolation between samples); the half width w(s) of rows behind the edge is fitted by
   a straight line (the taper) and the cap's radius r solves r = w(r) (the cap's centre is r
   behind E); the tip point is E + r along the axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.camera.vision.background import BackgroundModel


@dataclass(frozen=True)
class NeedleConfig:
    """Parameters of the needle-tip detector (px; relative darkening)."""

    threshold: float = 0.3
    min_length_px: float = 120.0
    strip_back_px: int = 80
    strip_front_px: int = 30


@dataclass(frozen=True)
class NeedleTip:
    """Tip point (u, v) px, unit direction (du, dv) from the tip into the shaft, the tip's
    half width (px) and a confidence; found=False with a reason on a miss."""

    found: bool
    u: float | None = None
    v: float | None = None
    axis: tuple[float, float] = (0.0, 0.0)
    tip_radius_px: float = 0.0
    confidence: float = 0.0
    reason: str = ""


def _strip(
    d: np.ndarray, origin: np.ndarray, axis: np.ndarray, s: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Resample d on the grid origin + s · axis + t · normal (rows s, columns t)."""
    normal = np.array([-axis[1], axis[0]])
    ss, tt = np.meshgrid(s, t, indexing="ij")
    mx = (origin[0] + ss * axis[0] + tt * normal[0]).astype(np.float32)
    my = (origin[1] + ss * axis[1] + tt * normal[1]).astype(np.float32)
    return cv2.remap(d, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _half_width(row: np.ndarray, level: float, dt: float) -> float:
    """Half the width of the part of a profile above ``level`` (sub-sample, linear)."""
    above = row > level
    if not above.any():
        return 0.0
    idx = np.nonzero(above)[0]
    i0, i1 = idx[0], idx[-1]
    left = i0 - (row[i0] - level) / (row[i0] - row[i0 - 1]) if i0 > 0 else float(i0)
    right = i1 + (row[i1] - level) / (row[i1] - row[i1 + 1]) if i1 + 1 < len(row) else float(i1)
    return 0.5 * (right - left) * dt


def detect_needle_tip(
    frame: np.ndarray, bg: BackgroundModel, config: NeedleConfig | None = None
) -> NeedleTip:
    """Find the needle's tip point in ``frame`` (see the module docstring)."""
    cfg = config or NeedleConfig()
    bg.check_frame(frame)
    bg.track_gain(frame)
    step = bg.coarse_step
    low = bg.darkening_low(frame)
    mask = (low > cfg.threshold).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return NeedleTip(found=False, reason="nothing dark in the frame")
    contour = max(contours, key=cv2.contourArea)
    blob = np.zeros_like(mask)
    cv2.drawContours(blob, [contour], -1, 1, thickness=-1)
    ys, xs = np.nonzero(blob)
    pts = np.column_stack([xs, ys]).astype(np.float64) * step + step // 2
    centre = pts.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((pts - centre).T))
    axis = evecs[:, 1]
    proj = (pts - centre) @ axis
    length = float(proj.max() - proj.min())
    if length < cfg.min_length_px or evals[1] < 9 * max(evals[0], 1e-9):
        return NeedleTip(found=False, reason="no elongated dark shaft (needle) in the frame")
    # the tip is the narrower end: compare cross-sections near both ends
    perp = (pts - centre) @ np.array([-axis[1], axis[0]])
    band = 0.1 * length
    width_lo = np.ptp(perp[proj < proj.min() + band]) if np.any(proj < proj.min() + band) else 0
    width_hi = np.ptp(perp[proj > proj.max() - band]) if np.any(proj > proj.max() - band) else 0
    if width_lo <= width_hi:
        tip0, into = centre + proj.min() * axis, axis
    else:
        tip0, into = centre + proj.max() * axis, -axis
    # fine: darkening around the coarse tip, strip along the axis
    h, w = frame.shape
    reach = cfg.strip_back_px + cfg.strip_front_px + 4 * step
    u0, v0 = max(int(tip0[0] - reach), 0), max(int(tip0[1] - reach), 0)
    u1, v1 = min(int(tip0[0] + reach) + 1, w), min(int(tip0[1] + reach) + 1, h)
    d = bg.darkening(frame, v0, v1, u0, u1)
    origin = tip0 - np.array([u0, v0], dtype=float)
    s = np.arange(-cfg.strip_front_px - 2 * step, cfg.strip_back_px + 1, 1.0)
    half_t = 40
    t = np.arange(-half_t, half_t + 1, 0.5)
    strip = _strip(d, origin, into, s, t)
    plateau = float(np.percentile(strip[strip > cfg.threshold], 90)) if np.any(
        strip > cfg.threshold
    ) else 0.0
    if plateau <= cfg.threshold:
        return NeedleTip(found=False, reason="needle too faint at full resolution")
    level = 0.5 * plateau
    # re-estimate the centre line from the rows behind the tip (weighted centroid per row)
    wts = np.clip(strip - level, 0.0, None)
    rows = wts.sum(axis=1)
    usable = (rows > 0) & (s > 10)
    if usable.sum() < 5:
        return NeedleTip(found=False, reason="needle shaft not visible behind the tip")
    tc = (wts[usable] * t[None, :]).sum(axis=1) / rows[usable]
    slope, icpt = np.polyfit(s[usable], tc, 1)
    normal = np.array([-into[1], into[0]])
    into = into + slope * normal
    into /= np.linalg.norm(into)
    origin = origin + icpt * normal
    strip = _strip(d, origin, into, s, t)
    centre_line = strip[:, half_t * 2 - 2 : half_t * 2 + 3].mean(axis=1)
    above = np.nonzero(centre_line > level)[0]
    if len(above) == 0 or above[0] == 0:
        return NeedleTip(found=False, reason="needle tip edge not found")
    i = above[0]
    frac = (level - centre_line[i - 1]) / (centre_line[i] - centre_line[i - 1])
    s_edge = s[i - 1] + frac * (s[i] - s[i - 1])
    # taper: half width of the rows behind the cap, straight-line fit, cap radius r = w(r)
    widths = np.array([_half_width(strip[k], level, 0.5) for k in range(len(s))])
    w_guess = float(np.median(widths[(s > s_edge + 4) & (s < s_edge + 20)]))
    sel = (s > s_edge + 2 * w_guess + 2) & (s < s_edge + 2 * w_guess + 40) & (widths > 0)
    if sel.sum() < 5:
        return NeedleTip(found=False, reason="needle taper not measurable")
    k_slope, w0 = np.polyfit(s[sel] - s_edge, widths[sel], 1)
    radius = float(w0 / (1.0 - k_slope)) if k_slope < 0.9 else float(w0)
    tip = origin + (s_edge + radius) * into + np.array([u0, v0], dtype=float)
    resid = widths[sel] - (w0 + k_slope * (s[sel] - s_edge))
    confidence = float(np.clip(1.0 - np.std(resid) / max(radius, 1e-6), 0.0, 1.0))
    return NeedleTip(
        found=True,
        u=float(tip[0]),
        v=float(tip[1]),
        axis=(float(into[0]), float(into[1])),
        tip_radius_px=radius,
        confidence=confidence,
    )

