"""What a detector returns for one frame, and the size prior detectors search with."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.rig import ConfigError, RigConfig

# Rows of the rig's prior image Jacobian that belong to each camera (Eq. 1 order).
_J_ROWS = {"H": (0, 1), "V": (2, 3)}


@dataclass(frozen=True)
class Feature:
    """One frame's result. found=False is an explicit miss (u = v = None, ``reason`` says
    why). (u, v) = (column, row) with pixel centres at integers; diameter in px;
    confidence in [0, 1]; roi = searched region (u0, v0, u1, v1), half-open."""

    found: bool
    u: float | None = None
    v: float | None = None
    diameter_px: float = 0.0
    confidence: float = 0.0
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)
    mode: str = ""
    reason: str = ""
    extra: dict = field(default_factory=dict)

    @staticmethod
    def miss(roi: tuple[int, int, int, int], mode: str, reason: str) -> Feature:
        """An explicit miss."""
        return Feature(found=False, roi=roi, mode=mode, reason=reason)


@dataclass(frozen=True)
class SizePrior:
    """The particle's expected image diameter range, px (the paper's "prior knowledge of
    particle size" that sizes the sliding window)."""

    min_px: float
    max_px: float

    def __post_init__(self) -> None:
        if not (0.0 < self.min_px < self.max_px and math.isfinite(self.max_px)):
            raise ConfigError(
                f"size prior: field 'min_px'/'max_px' = {self.min_px!r}/{self.max_px!r}: "
                "need 0 < min_px < max_px"
            )

    @property
    def expected_px(self) -> float:
        """Geometric mean of the range, px."""
        return math.sqrt(self.min_px * self.max_px)

    @staticmethod
    def from_rig(
        rig: RigConfig, camera: str, min_m: float = 350e-6, max_m: float = 800e-6
    ) -> SizePrior:
        """Diameter range [min_m, max_m] (m) converted with the camera's scale in the rig's
        calibration prior (mean norm of its two J rows, px/m)."""
        if camera not in _J_ROWS:
            raise ConfigError(f"camera {camera!r}: must be H or V")
        jac = np.asarray(rig.calibration_prior.jacobian_px_per_m, dtype=float)
        scale = float(np.linalg.norm(jac[list(_J_ROWS[camera])], axis=1).mean())
        return SizePrior(min_px=min_m * scale, max_px=max_m * scale)
