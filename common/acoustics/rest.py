"""Where a held particle comes to rest in a trap, and placing a trap so it rests on target.

Under gravity a particle does not rest at a trap's geometric centre but where the radiation
force balances its net weight: in the Gor'kov model PS in the tuned octahedral trap rests
about 0.27 mm below the centre, PDMS in a focus a few tens of µm above the focal point. The
paper notes the PS deviation "can further be improved by customising the octahedral trap per
particle". :class:`RestCompensator` does this: it tabulates, once per (trap kind, material),
the equilibrium offset over the workspace depth on the array axis, and places a trap's centre
at ``target − offset(z)`` so that the particle rests at ``target``.

Both the Gor'kov force and the weight scale with the particle's volume, so the offset does not
depend on the diameter, only on the material (ka ≪ 1 model; the real particles have
ka = 2-3.4, so on hardware the table is a starting point to calibrate, not a measurement).
"""

from __future__ import annotations

import threading

import numpy as np

from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import Material, Particle
from common.acoustics.trapmetrics import equilibrium
from common.acoustics.traps import synthesize
from common.rig import RigConfig

REFERENCE_DIAMETER_M = 500e-6  # any diameter gives the same offset (volume cancels)


class RestCompensator:
    """Equilibrium offsets of a trap kind for a material, tabulated over depth (m)."""

    def __init__(self, rig: RigConfig, geom: ArrayGeometry, samples: int = 7) -> None:
        self.rig = rig
        self.geom = geom
        self.samples = samples
        self._tables: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()

    def _axis_point(self, z_m: float) -> np.ndarray:
        lo, hi = self.rig.workspace.min_m, self.rig.workspace.max_m
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z_m])

    def table(self, kind: str, material: Material) -> tuple[np.ndarray, np.ndarray]:
        """(depths (S,), offsets (S, 3)) for ``kind`` and ``material``; computed on first use
        (about a second) — call :meth:`prepare` at start-up to keep it off the loop's path.
        Depths where no stable equilibrium exists are left out."""
        key = (kind, material.name)
        with self._lock:
            if key in self._tables:
                return self._tables[key]
        lo, hi = self.rig.workspace.min_m[2], self.rig.workspace.max_m[2]
        particle = Particle(material, REFERENCE_DIAMETER_M)
        depths, offsets = [], []
        for z in np.linspace(lo, hi, self.samples):
            centre = self._axis_point(float(z))
            phases = synthesize(kind, self.geom, centre, {})
            eq, ok = equilibrium(self.geom, phases, centre, particle, self.rig.medium)
            if ok:
                depths.append(float(z))
                offsets.append(eq - centre)
        result = (np.array(depths), np.array(offsets).reshape(-1, 3))
        with self._lock:
            self._tables[key] = result
        return result

    def prepare(self, kinds: tuple[str, ...], materials: tuple[Material, ...]) -> None:
        """Tabulate every (kind, material) pair now."""
        for kind in kinds:
            for mat in materials:
                self.table(kind, mat)

    def offset(self, kind: str, material: Material, z_m: float) -> np.ndarray:
        """Rest offset (3,) m at depth ``z_m`` (linear in z, clamped at the table's ends);
        zero when the trap holds the material nowhere on the axis."""
        depths, offsets = self.table(kind, material)
        if depths.size == 0:
            return np.zeros(3)
        return np.array([np.interp(z_m, depths, offsets[:, a]) for a in range(3)])

    def centre_for_rest(self, kind: str, material: Material, target_m: np.ndarray) -> np.ndarray:
        """The trap centre (3,) m that makes ``material`` rest at ``target_m``: solves
        c + offset(c_z) = target by fixed-point iteration (offset varies slowly with z)."""
        target = np.asarray(target_m, dtype=float)
        centre = target.copy()
        for _ in range(3):
            centre = target - self.offset(kind, material, float(centre[2]))
        return centre
