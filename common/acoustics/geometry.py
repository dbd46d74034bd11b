"""Array geometry of the phased array in {C_T} (ARCHITECTURE §2, §3).

Element order, used everywhere in the project: element ``i = iy * nx + ix`` (row-major from
the {C_T} origin, the top-left corner of the emitting face); its centre sits at
``((ix + 0.5) * pitch, (iy + 0.5) * pitch, 0)``; z points from the array into the water.
A phase vector of length N = nx * ny reshaped as ``(ny, nx)`` is therefore indexed ``[iy, ix]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.rig import RigConfig


@dataclass(frozen=True)
class ArrayGeometry:
    """Everything the propagator needs about the array and the medium, in SI units.

    Attributes:
        nx, ny: element counts along x and y.
        pitch_m: centre-to-centre spacing, m.
        element_size_m: side of a square element or diameter of a circular one, m.
        element_shape: ``"square"`` (sinc × sinc directivity) or ``"circle"`` (2 J1(x)/x).
        frequency_hz: drive frequency, Hz.
        sound_speed_m_s: speed of sound of the medium, m/s.
        density_kg_m3: density of the medium, kg/m³.
        source_pa_m: one element's on-axis far-field pressure amplitude × distance, Pa·m
            (the ``A`` of p = Σ A D exp(i(φ − k r))/r).
        centres_m: (N, 3) element centres in {C_T}, m, in element order.
    """

    nx: int
    ny: int
    pitch_m: float
    element_size_m: float
    element_shape: str
    frequency_hz: float
    sound_speed_m_s: float
    density_kg_m3: float
    source_pa_m: float
    centres_m: np.ndarray = field(repr=False, compare=False)

    @staticmethod
    def build(
        nx: int,
        ny: int,
        pitch_m: float,
        element_size_m: float,
        element_shape: str,
        frequency_hz: float,
        sound_speed_m_s: float,
        density_kg_m3: float,
        source_pa_m: float,
    ) -> ArrayGeometry:
        """Build a geometry from explicit values (tests, tools); validates every field."""
        checks = {
            "nx": (nx, 1, 1024),
            "ny": (ny, 1, 1024),
            "pitch_m": (pitch_m, 1e-6, 1.0),
            "element_size_m": (element_size_m, 1e-7, 1.0),
            "frequency_hz": (frequency_hz, 1.0, 1e10),
            "sound_speed_m_s": (sound_speed_m_s, 1.0, 1e5),
            "density_kg_m3": (density_kg_m3, 1e-3, 1e5),
            "source_pa_m": (source_pa_m, 0.0, 1e9),
        }
        for name, (value, lo, hi) in checks.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(
                    f"ArrayGeometry: field '{name}' = {value!r}: must lie in [{lo}, {hi}]"
                )
        if element_shape not in ("square", "circle"):
            raise ValueError(
                f"ArrayGeometry: field 'element_shape' = {element_shape!r}: "
                "must be square or circle"
            )
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
        centres = np.zeros((nx * ny, 3))
        centres[:, 0] = (ix.ravel() + 0.5) * pitch_m
        centres[:, 1] = (iy.ravel() + 0.5) * pitch_m
        centres.setflags(write=False)
        return ArrayGeometry(
            nx=int(nx),
            ny=int(ny),
            pitch_m=float(pitch_m),
            element_size_m=float(element_size_m),
            element_shape=element_shape,
            frequency_hz=float(frequency_hz),
            sound_speed_m_s=float(sound_speed_m_s),
            density_kg_m3=float(density_kg_m3),
            source_pa_m=float(source_pa_m),
            centres_m=centres,
        )

    @staticmethod
    def from_rig(rig: RigConfig) -> ArrayGeometry:
        """The geometry of ``rig.array`` in ``rig.medium`` (the one source of rig values)."""
        a, m = rig.array, rig.medium
        return ArrayGeometry.build(
            nx=a.nx,
            ny=a.ny,
            pitch_m=a.pitch_m,
            element_size_m=a.element_size_m,
            element_shape=a.element_shape,
            frequency_hz=a.frequency_hz,
            sound_speed_m_s=m.sound_speed_m_s,
            density_kg_m3=m.density_kg_m3,
            source_pa_m=a.source_pa_m,
        )

    @property
    def n_elements(self) -> int:
        """N = nx * ny."""
        return self.nx * self.ny

    @property
    def wavelength_m(self) -> float:
        """λ = c / f, m."""
        return self.sound_speed_m_s / self.frequency_hz

    @property
    def wavenumber_rad_m(self) -> float:
        """k = 2π f / c, rad/m."""
        return 2.0 * math.pi * self.frequency_hz / self.sound_speed_m_s

    @property
    def omega_rad_s(self) -> float:
        """ω = 2π f, rad/s."""
        return 2.0 * math.pi * self.frequency_hz

    @property
    def centre_m(self) -> np.ndarray:
        """Centre of the emitting face in {C_T}, m."""
        return np.array([self.nx * self.pitch_m / 2.0, self.ny * self.pitch_m / 2.0, 0.0])

    def index(self, ix: int, iy: int) -> int:
        """Element index of column ``ix`` and row ``iy`` (i = iy * nx + ix)."""
        if not (0 <= ix < self.nx and 0 <= iy < self.ny):
            raise ValueError(f"element (ix={ix}, iy={iy}) outside the {self.nx}×{self.ny} array")
        return iy * self.nx + ix

    def as_grid(self, per_element: np.ndarray) -> np.ndarray:
        """Reshape a length-N vector in element order to (ny, nx), indexed [iy, ix]."""
        v = np.asarray(per_element)
        if v.shape[0] != self.n_elements:
            raise ValueError(
                f"per-element vector has {v.shape[0]} entries, the array has {self.n_elements}"
            )
        return v.reshape((self.ny, self.nx, *v.shape[1:]))
