"""The background model shared by every detector: the empty scene's illumination.

The model is a full-resolution image ``B`` (float32, DN) learnt from frames without the
particle, times a global gain ``g`` that follows slow illumination drift:

- ``B`` comes from the per-pixel median of a few particle-free frames (:meth:`from_frames`),
  or, when no such frames exist (a single image on the command line, a service that starts
  with the particle in view), from one frame by a grey closing larger than the particle
  (:meth:`from_single_frame`): dark objects smaller than the kernel vanish, the smooth
  illumination stays;
- ``g`` is re-estimated on every frame from a sparse grid of pixels (every 48th row and
  column: ~2200 samples, < 0.1 ms) as the median of frame / B, which a particle, the
  needle or a few specks cannot move (:meth:`track_gain`);
- :meth:`blend` folds a frame into ``B`` with a small weight, outside the regions that
  hold an object (the service calls it about once a second: ~15 ms at full resolution).

A coarse copy serves the full-frame search: every ``coarse_step``-th pixel of every
``coarse_step``-th row (offset step // 2), then a 3 × 3 box average of those samples, so each
coarse pixel averages 9 samples spread over 3 steps (12 px for step 4). Sampling a strided
view and box-filtering 1/16 of the pixels costs < 1 ms where an area resize of the full
frame costs ~10 ms; the price is aliasing of features much smaller than the step, which
the coarse search does not care about (it only proposes candidates, measured at full
resolution). The relative sensor noise σ/B is measured as well; thresholds are set from it.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

GAIN_STEP = 48  # grid step of the gain samples, px (~2200 samples at 2448 × 2050)


def robust_noise_dn(frame: np.ndarray) -> float:
    """Sensor noise σ (DN) of one frame from horizontal neighbour differences: for white
    noise Δ has σ√2; the smooth illumination adds almost nothing; the median of |Δ|
    (× 1.4826 for a Gaussian) ignores objects. Measured on every 4th row for speed."""
    rows = frame[::4].astype(np.int16)
    diff = np.abs(np.diff(rows, axis=1)).ravel()
    mad = float(np.median(diff))
    if mad == 0.0:  # noiseless or heavily quantised: fall back to the RMS of Δ
        return float(np.sqrt(np.mean(diff.astype(np.float64) ** 2)) / math.sqrt(2.0))
    return 1.4826 * mad / math.sqrt(2.0)


class BackgroundModel:
    """Illumination B (float32, full resolution) × gain, with a low-resolution copy."""

    def __init__(self, image: np.ndarray, noise_dn: float, coarse_step: int = 4) -> None:
        img = np.asarray(image)
        if img.ndim != 2 or img.size == 0:
            raise ValueError(f"background: image shape {img.shape}: expected a 2-D image")
        if not (isinstance(coarse_step, int) and 1 <= coarse_step <= 64):
            raise ValueError(
                f"background: field 'coarse_step' = {coarse_step!r}: expected 1..64"
            )
        self.image = np.maximum(img.astype(np.float32), 1.0)
        self.noise_dn = float(noise_dn)
        self.coarse_step = coarse_step
        self.gain = 1.0
        self._refresh_derived()

    def _refresh_derived(self) -> None:
        self.low = self.coarse(self.image)
        self._grid = self.image[::GAIN_STEP, ::GAIN_STEP].copy()
        self.level = float(np.median(self._grid))

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape  # type: ignore[return-value]

    @property
    def noise_rel(self) -> float:
        """Relative noise σ / B at the median level (a darkening of this size is noise)."""
        return self.noise_dn / max(self.level * self.gain, 1.0)

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_frames(cls, frames: list[np.ndarray], coarse_step: int = 4) -> BackgroundModel:
        """Per-pixel median of particle-free frames (mean of two when only two)."""
        if not frames:
            raise ValueError("background: no frames to learn from")
        shapes = {f.shape for f in frames}
        if len(shapes) != 1:
            raise ValueError(f"background: frames of different shapes {sorted(shapes)}")
        stack = np.stack([np.asarray(f) for f in frames])
        img = np.median(stack, axis=0) if len(frames) >= 3 else stack.mean(axis=0)
        return cls(img, robust_noise_dn(frames[0]), coarse_step)

    @classmethod
    def from_single_frame(
        cls, frame: np.ndarray, object_px: float, coarse_step: int = 4
    ) -> BackgroundModel:
        """Estimate the illumination of one frame that may contain dark objects up to
        ``object_px`` across: grey closing (max then min filter) at 1/4 resolution with a
        kernel 1.5 × the object, smoothed, rescaled to remove the max filter's bias on noise
        (median ratio frame / estimate = 1) and scaled back up. Accurate to a few tenths of
        a percent for smooth illumination; a model from empty frames is better."""
        f = np.asarray(frame)
        h, w = f.shape
        small = cv2.resize(f.astype(np.float32), (w // 4, h // 4), interpolation=cv2.INTER_AREA)
        k = max(3, math.ceil(1.5 * object_px / 4.0) | 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        closed = cv2.morphologyEx(small, cv2.MORPH_CLOSE, kernel)
        closed = cv2.GaussianBlur(closed, (0, 0), k / 2.0)
        # the max filter rides on the noise peaks: rescale so that the typical pixel of the
        # frame (objects are few) sits at ratio 1
        closed *= np.float32(np.median(small[::4, ::4] / closed[::4, ::4]))
        img = cv2.resize(closed, (w, h), interpolation=cv2.INTER_LINEAR)
        return cls(img, robust_noise_dn(f), coarse_step)

    @classmethod
    def load(cls, path: str | Path, coarse_step: int = 4) -> BackgroundModel:
        """Read a background saved by :meth:`save` (.npz) or any grey image OpenCV reads."""
        p = Path(path)
        if not p.exists():
            raise ValueError(f"background: file {str(p)!r} not found")
        if p.suffix == ".npz":
            with np.load(p) as data:
                return cls(data["image"], float(data["noise_dn"]), coarse_step)
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"background: file {str(p)!r} is not an image OpenCV can read")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return cls(img, robust_noise_dn(img), coarse_step)

    def save(self, path: str | Path) -> None:
        """Write the model (image at the current gain, noise) as .npz."""
        np.savez(Path(path), image=self.image * self.gain, noise_dn=self.noise_dn)

    # -- use ---------------------------------------------------------------------------
    def check_frame(self, frame: np.ndarray) -> None:
        """Refuse a frame of another size than the model."""
        if frame.shape != self.image.shape:
            raise ValueError(
                f"frame shape {frame.shape} does not match the background {self.image.shape}"
            )

    def track_gain(self, frame: np.ndarray) -> float:
        """Update the global gain from the sparse grid (median of frame / B); returns it."""
        samples = frame[::GAIN_STEP, ::GAIN_STEP].astype(np.float32)
        ratio = float(np.median(samples / self._grid))
        if math.isfinite(ratio) and ratio > 0:
            self.gain = ratio
        return self.gain

    def expected(self, v0: int, v1: int, u0: int, u1: int) -> np.ndarray:
        """Background of a region at the current gain (float32, DN)."""
        return self.image[v0:v1, u0:u1] * np.float32(self.gain)

    def darkening(self, frame: np.ndarray, v0: int, v1: int, u0: int, u1: int) -> np.ndarray:
        """Relative darkening 1 - I / (g B) of a region (float32; 0 = background, 1 = black,
        negative = brighter than the background)."""
        region = frame[v0:v1, u0:u1].astype(np.float32)
        return 1.0 - region / self.expected(v0, v1, u0, u1)

    def coarse(self, image: np.ndarray) -> np.ndarray:
        """The coarse copy of a full image (float32; see the module docstring)."""
        s = self.coarse_step
        samples = image[s // 2 :: s, s // 2 :: s].astype(np.float32)
        return cv2.blur(samples, (3, 3), borderType=cv2.BORDER_REPLICATE)

    def coarse_to_full(self, j: float, i: float) -> tuple[float, float]:
        """Full-resolution (u, v) of coarse pixel (column j, row i)."""
        s = self.coarse_step
        return s // 2 + j * s, s // 2 + i * s

    def darkening_low(self, frame: np.ndarray) -> np.ndarray:
        """Relative darkening of the whole frame on the coarse grid."""
        return 1.0 - self.coarse(frame) / (self.low * np.float32(self.gain))

    def blend(
        self,
        frame: np.ndarray,
        alpha: float = 0.05,
        exclude: list[tuple[int, int, int, int]] | None = None,
    ) -> None:
        """B ← (1 - α) g B + α I outside the ``exclude`` boxes (u0, v0, u1, v1); gain → 1."""
        new = self.blended(frame, alpha, exclude)
        self.image, self.gain = new.image, new.gain
        self._refresh_derived()

    def blended(
        self,
        frame: np.ndarray,
        alpha: float = 0.05,
        exclude: list[tuple[int, int, int, int]] | None = None,
    ) -> BackgroundModel:
        """A new model: this one with ``frame`` folded in as :meth:`blend` does (this model
        is not changed, so another thread may go on using it meanwhile)."""
        if not (0.0 < alpha <= 1.0):
            raise ValueError(f"background: field 'alpha' = {alpha!r}: expected (0, 1]")
        self.check_frame(frame)
        gain = self.gain
        kept = []
        for u0, v0, u1, v1 in exclude or []:
            kept.append(((u0, v0, u1, v1), self.image[v0:v1, u0:u1] * np.float32(gain)))
        new = cv2.addWeighted(
            self.image, (1.0 - alpha) * gain, frame.astype(np.float32), alpha, 0.0
        )
        for (u0, v0, u1, v1), old in kept:
            new[v0:v1, u0:u1] = old
        np.maximum(new, 1.0, out=new)
        return BackgroundModel(new, self.noise_dn, self.coarse_step)
