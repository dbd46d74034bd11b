"""Region-of-interest tracking: while the particle is tracked, ask the camera for a small
window around where it will be, at the higher frame rate the sensor then allows.

The camera's readout time grows with the number of rows it reads (``common.rig.
CameraConfig.readout_s``: the GC2450 reads a full frame in 66.7 ms, 160 rows in 6.3 ms), so
a window around the particle cuts both the delivery time of each frame (t_dip) and the
trigger period. :class:`RoiTracker` decides, frame by frame:

- **full frames** for acquisition: until the detector has found the particle in
  ``acquire_frames`` consecutive frames while the locator tracks it (a ``ParticleState``
  newer than ``locator_timeout_s``; 0 = do not wait for the locator);
- **a window** of ``width`` × ``height`` px centred on the position predicted
  ``lead_frames`` trigger periods ahead, or further when the frame came late: a request
  takes effect from the next trigger after it arrives (:func:`lead_periods`); the window
  follows the particle: it is re-centred once the prediction is more than
  ``recentre_fraction`` of its half-size off centre, long before the particle reaches its
  edge;
- **back to full frames** after ``lost_frames`` consecutive misses in the window, or when
  the locator stops tracking.

Both cameras' windows have the same size by configuration, and the simulated cameras fire
on one trigger at the slower camera's rate, so both stay triggered together.
:class:`FrameCanvas` lets the full-frame detector work on a window's pixels: the window is
pasted into a full-sensor image of the background and restored after the detection, so
features come out in full-sensor pixel coordinates (the calibration's) whatever the offsets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from common.rig import CameraConfig, Roi
from services.camera.vision.background import BackgroundModel
from services.camera.vision.feature import Feature


@dataclass(frozen=True)
class RoiConfig:
    """ROI tracking (px, frames, s as named); ``enabled`` = false keeps full frames."""

    RULES: ClassVar[dict[str, Any]] = {
        "width": (16, 100_000), "height": (16, 100_000), "recentre_fraction": (0.0, 1.0),
        "lead_frames": (0.0, 100.0), "acquire_frames": (1, 1000), "lost_frames": (1, 1000),
        "frame_rate_hz": (0.0, 100_000.0), "locator_timeout_s": (0.0, 60.0),
    }

    enabled: bool = False
    width: int = 256
    height: int = 240
    recentre_fraction: float = 0.4
    lead_frames: float = 1.0
    acquire_frames: int = 3
    lost_frames: int = 2
    frame_rate_hz: float = 0.0
    locator_timeout_s: float = 0.5


REQUEST_MARGIN_S = 0.003  # a request reaches the camera within this (Zenoh, one host)


def lead_periods(age_s: float, period_s: float, lead_frames: float) -> float:
    """How many trigger periods after a frame's capture the window asked for now is centred
    on: ``lead_frames``, but never a trigger that fires before the request can take effect.
    A frame its camera delivered ``age_s`` after capture (a full GC2450 frame: 110 ms, more
    than one 66.7 ms period) must be predicted past the triggers fired meanwhile:
    ⌈(age + margin) / period⌉ periods (the margin covers the detection and the request).
    Without that the first window of an acquisition on full frames was centred one period
    short of a falling particle (~2 mm, 120 px at 30 mm/s: the edge of a 240-row window),
    lost, and acquisition started over."""
    if not (period_s > 0 and math.isfinite(age_s)):
        return lead_frames
    return max(lead_frames, float(math.ceil((max(age_s, 0.0) + REQUEST_MARGIN_S) / period_s)))


def centred_window(model: CameraConfig, u: float, v: float, width: int,
                   height: int) -> Roi | None:
    """A ``width`` × ``height`` window centred on (u, v) as ``model`` sets it (offsets on
    its step, inside the sensor); None when that is the whole sensor."""
    return model.clamp_roi(round(u - width / 2), round(v - height / 2), width, height)


class RoiTracker:
    """Which window (or the full sensor, None) to ask for after each detection."""

    def __init__(self, cfg: RoiConfig, model: CameraConfig) -> None:
        self.cfg, self.model = cfg, model
        self.window: Roi | None = None  # what was asked for last
        self.found_run = 0
        self.miss_run = 0
        self.locator_ns = 0  # arrival (this host's clock) of the locator's last state

    def locator_tracks(self, now_ns: int) -> bool:
        timeout = self.cfg.locator_timeout_s
        return timeout == 0 or now_ns - self.locator_ns <= timeout * 1e9

    def update(self, feature: Feature, predicted: tuple[float, float] | None,
               now_ns: int) -> Roi | None:
        """The window for the next frames after ``feature``; ``predicted`` = the (u, v)
        the detector's track expects ``lead_frames`` periods ahead (None: no track)."""
        cfg = self.cfg
        if feature.found:
            self.found_run, self.miss_run = self.found_run + 1, 0
        else:
            self.found_run, self.miss_run = 0, self.miss_run + 1
        if not cfg.enabled or not self.locator_tracks(now_ns):
            self.window = None
            return None
        if self.window is not None and self.miss_run >= cfg.lost_frames:
            self.window = None  # lost in the window: acquisition on full frames
            return None
        if predicted is None or not feature.found:
            return self.window  # one miss in the window: keep it, the track may come back
        if self.window is None and self.found_run < cfg.acquire_frames:
            return None
        u, v = predicted
        if not (math.isfinite(u) and math.isfinite(v)):
            return self.window
        w = self.window
        if w is None or self._off_centre(w, u, v):
            self.window = centred_window(self.model, u, v, cfg.width, cfg.height)
        return self.window

    def _off_centre(self, w: Roi, u: float, v: float) -> bool:
        uc, vc = w.centre()
        return max(abs(u - uc) / (w.width / 2), abs(v - vc) / (w.height / 2)) > (
            self.cfg.recentre_fraction)


class FrameCanvas:
    """A full-sensor image of the background into which a window's pixels are pasted, so
    the full-frame detector measures a window frame in sensor coordinates."""

    def __init__(self) -> None:
        self.fill: np.ndarray | None = None  # uint8 background at the model's gain
        self.image: np.ndarray | None = None
        self._pasted: tuple[int, int, int, int] | None = None

    def refresh(self, background: BackgroundModel) -> None:
        """Re-draw the canvas from the background model (after it changed)."""
        bg = background.image * np.float32(background.gain)
        self.fill = np.clip(np.rint(bg), 0, 255).astype(np.uint8)
        self.image = self.fill.copy()
        self._pasted = None

    def paste(self, window_image: np.ndarray, u0: int, v0: int) -> np.ndarray:
        """The canvas with ``window_image`` at (u0, v0) (the previous paste removed)."""
        assert self.image is not None and self.fill is not None
        self.restore()
        h, w = window_image.shape
        self.image[v0 : v0 + h, u0 : u0 + w] = window_image
        self._pasted = (u0, v0, w, h)
        return self.image

    def restore(self) -> None:
        """Put the background back where the last window was pasted."""
        if self._pasted is not None and self.image is not None and self.fill is not None:
            u0, v0, w, h = self._pasted
            self.image[v0 : v0 + h, u0 : u0 + w] = self.fill[v0 : v0 + h, u0 : u0 + w]
            self._pasted = None
