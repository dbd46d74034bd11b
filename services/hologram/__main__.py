"""``python -m services.hologram``: trap commands → phase-only holograms for the array.

- subscribes to ``acoustrap/<rig>/controller/trap`` (``TrapCommand``), latest wins: a command
  that arrives while the previous one is being synthesised replaces any not yet started;
- publishes ``acoustrap/<rig>/hologram/phases`` (``Hologram``: levels[iy, ix] quantised to
  ``bits``, enable flag, trap id, the command's trace with a ``hologram`` stamp added);
- a command outside ``rig.workspace`` or with bad parameters is refused: counted
  (``refused``), logged, shown as ``last_error`` in the status, and nothing is published;
- ``off`` publishes a hologram with the array disabled;
- the rest tables are computed with the array amplitude the hydrophone calibration measured
  (the rig's calibration file, format 2 ``array.source_pa_m``), else the rig file's; the
  status shows which (``source_pa_m``, ``amplitude_from``); a table no stored one fits is
  computed at start-up (progress logged) and kept in a cache file for the next start.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from common import messages as m
from common.acoustics import MATERIALS
from common.acoustics.plan import contrast_of, planned_drives
from common.acoustics.rest import default_cache_file
from common.calibration import CalibrationError, source_amplitude_pa_m
from common.keys import Topic
from common.rig import ConfigError
from common.runtime import Service
from services.hologram.core import CommandRefusedError, HologramBuilder


@dataclass(frozen=True)
class HologramConfig:
    """Options of the hologram service."""

    bits: int = 0  # phase depth of the published levels; 0: the rig's array.phase_bits
    # rest-position tables computed at start-up (commands with rest_material use them)
    rest_kinds: tuple[str, str] = ("focus", "octahedron")
    rest_materials: tuple[str, str] = ("PS", "PDMS")
    # tables no stored one fits (a measured amplitude, another array) are computed (~10 s each
    # under the partial-wave force) and kept in this file for the next start; "" takes
    # common.acoustics.rest.default_cache_file(), rest_cache = false keeps them in memory only
    rest_cache: bool = True
    rest_cache_file: str = ""

    RULES: ClassVar[dict[str, tuple[float, float]]] = {"bits": (0, 16)}


class HologramService(Service):
    """Trap command → hologram."""

    NAME = "hologram"
    CONFIG = HologramConfig

    def setup(self) -> None:
        try:
            self.source_pa_m, self.amplitude_from = source_amplitude_pa_m(self.rig)
        except CalibrationError as exc:
            raise ConfigError(f"rig field 'calibration_file': {exc}") from exc
        self.log.info("array amplitude %.2f Pa·m: %s", self.source_pa_m, self.amplitude_from)
        cache = None
        if self.cfg.rest_cache:
            cache = (Path(self.cfg.rest_cache_file).expanduser() if self.cfg.rest_cache_file
                     else default_cache_file())
        self.builder = HologramBuilder(self.rig, self.cfg.bits or None, self.source_pa_m,
                                       rest_cache_file=cache)
        unknown = [x for x in self.cfg.rest_materials if x not in MATERIALS]
        if unknown:
            raise ConfigError(f"field 'rest_materials' = {unknown[0]!r}: not a known material")
        # the planned traps driven below full level (e.g. the PDMS focus at 53 kPa under the
        # partial-wave model), for each configured rest material
        driven = tuple((kind, MATERIALS[x], prm)
                       for contrast, kind, prm in planned_drives(self.rig.array.force_model)
                       for x in dict.fromkeys(self.cfg.rest_materials)
                       if contrast_of(MATERIALS[x], self.rig.medium) == contrast)
        self.builder.rest.prepare(self.cfg.rest_kinds,
                                  tuple(MATERIALS[x] for x in self.cfg.rest_materials), driven,
                                  progress=self._table_ready)
        self.last: dict[str, Any] = {}
        self.synth_ms_max = 0.0
        self.pub = self.publisher("hologram", Topic.PHASES)
        self.subscribe(
            self.keys.topic("controller", Topic.TRAP), m.TrapCommand, self.on_command, latest=True
        )

    def _table_ready(self, what: str, i: int, n: int, seconds: float, computed: bool) -> None:
        """Start-up progress: a rest table computed (~10 s each under the partial-wave force
        when no stored one fits the rig, e.g. at a measured amplitude) or read."""
        if computed:
            self.log.info("rest table %d/%d %s: computed in %.1f s (kept in %s)", i, n, what,
                          seconds, self.builder.rest.cache_file)
        else:
            self.log.debug("rest table %d/%d %s: stored", i, n, what)

    def on_command(self, cmd: m.TrapCommand) -> None:
        try:
            holo = self.builder.build(cmd)
        except CommandRefusedError as exc:
            self.error(f"refused trap command: {exc}", counter="refused")
            return
        synth_ms = self.builder.last_synth_s * 1e3
        self.synth_ms_max = max(self.synth_ms_max, synth_ms)
        self.count(f"holograms.{cmd.kind}")
        self.last = {
            "trap_id": cmd.trap_id,
            "kind": cmd.kind,
            "position_m": [float(v) for v in cmd.position_m],
            "enabled": holo.enabled,
            "synth_ms": synth_ms,
            "centre_m": None if self.builder.last_centre_m is None
            else [float(v) for v in self.builder.last_centre_m],
        }
        # published last: whoever receives it and then asks the status finds it there (a test
        # that did so raced the bookkeeping, 1 run in 3)
        self.pub.put(holo)

    def details(self) -> Any:
        builder = getattr(self, "builder", None)  # the status queryable exists before setup()
        if builder is None:
            return None
        return {"bits": builder.bits, "last": self.last, "synth_ms_max": self.synth_ms_max,
                "source_pa_m": self.source_pa_m, "amplitude_from": self.amplitude_from}


if __name__ == "__main__":
    sys.exit(HologramService.main())
