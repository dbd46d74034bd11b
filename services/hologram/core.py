"""Trap command → hologram, without any transport (the service wraps this; tests use it).

A command is checked before anything is synthesised: the position must lie inside
``rig.workspace`` (except for ``off``, which switches the array off wherever it is) and the
parameters must be valid for the kind. Trap commands travel with ``params`` as a map of
numbers (``TrapCommand.params``), so non-numeric parameters arrive encoded as numbers and are
translated here: twin ``axis`` 0 → "x", 1 → "y"; vortex ``charge`` and ib ``iterations`` must
be whole numbers. A refused command raises :class:`CommandRefusedError` with a message naming the
field and the value; nothing is published for it.

``rest_material`` ("PS" or "PDMS") asks for a trap placed so that a particle of that material
*rests* at the commanded position under gravity (:mod:`common.acoustics.rest`): the trap's
centre is shifted by the tabulated equilibrium offset. The hologram's ``position_m`` stays the
commanded rest position.

``phase_bits`` (a whole number, 1 ≤ phase_bits ≤ this service's depth) asks for a coarser
hologram than the service's own (fewer CAN bytes: 5 bits are 5/8 of the payload of 8). The
levels come from :func:`common.acoustics.traps.synthesize_levels` at every depth: the drive
level's carrier in whole phase steps, so that a trap far below full level keeps its pressure
when the steps are coarse (in the twin the planned PDMS focus and PS vortex at 5 bits rest the
particle within 0.04 mm and 4 % of the stiffness of the float phases). The controller does not
ask for it: carrying with 5-bit holograms was slower, not faster (docs/results.md).

Drive parameters (every kind: ``level``, 0 < level ≤ 1, the fraction of the trap's full
pressure; a focus: ``pressure_pa``, its focal pressure amplitude in Pa) are realised with
phases only by :func:`common.acoustics.traps.drive_params` and :func:`synthesize` (a
checkerboard carrier, docs/acoustics.md §9.9); ``pressure_pa`` is turned into a level at this
service's element amplitude. With ``rest_material`` the rest table of that drive is used (the
planned drives are prepared at start-up, :mod:`common.acoustics.plan`; another drive's table
is computed on first use, seconds under the partial-wave force).

The rest offsets depend on the array's amplitude (the trap's force ∝ source_pa_m², the weight
does not): ``source_pa_m`` is the element amplitude the tables are computed with, the one the
hydrophone calibration measured (``common.calibration.source_amplitude_pa_m``) when the rig's
calibration file holds it, else the rig file's. The phases themselves do not depend on it.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.acoustics import MATERIALS, ArrayGeometry, TrapError
from common.acoustics.rest import RestCompensator
from common.acoustics.traps import (
    LEVEL_PARAM,
    PRESSURE_PARAM,
    check_level,
    drive_params,
    synthesize_levels,
)
from common.rig import RigConfig

STAGE = "hologram"  # the stamp this service adds to the trace (the timing service reads it)
PHASE_BITS_PARAM = "phase_bits"  # a coarser depth for this command (module docstring)


class CommandRefusedError(ValueError):
    """The command cannot be turned into a hologram; the message says which field and why."""


def _whole(kind: str, name: str, value: float) -> int:
    if not float(value).is_integer():
        raise CommandRefusedError(
            f"trap '{kind}': parameter '{name}' = {value!r}: must be a whole number"
        )
    return int(value)


def params_from_message(kind: str, params: dict[str, float]) -> dict[str, Any]:
    """Translate the numeric map of a TrapCommand into :func:`synthesize` parameters."""
    out: dict[str, Any] = dict(params)
    if kind == "twin" and "axis" in out:
        axis = out["axis"]
        if axis not in (0, 1):
            raise CommandRefusedError(f"trap 'twin': parameter 'axis' = {axis!r}: 0 (x) or 1 (y)")
        out["axis"] = "x" if axis == 0 else "y"
    if kind == "vortex" and "charge" in out:
        out["charge"] = _whole(kind, "charge", out["charge"])
    if kind == "ib" and "iterations" in out:
        out["iterations"] = _whole(kind, "iterations", out["iterations"])
    return out


def drive_of(params: dict[str, Any]) -> dict[str, float]:
    """The drive parameters (``level``, ``pressure_pa``) of a command's params."""
    return {k: v for k, v in params.items() if k in (LEVEL_PARAM, PRESSURE_PARAM)}


class HologramBuilder:
    """Builds :class:`messages.Hologram` from :class:`messages.TrapCommand` for one rig."""

    def __init__(self, rig: RigConfig, bits: int | None = None,
                 source_pa_m: float | None = None, rest_cache_file: Path | None = None
                 ) -> None:
        if source_pa_m is not None:  # the measured amplitude: rest tables made for it (a stored
            # table is keyed by the rig's array.source_pa_m, so the rig carries it too)
            rig = replace(rig, array=replace(rig.array, source_pa_m=float(source_pa_m)))
        self.rig = rig
        self.geom = ArrayGeometry.from_rig(rig)
        self.bits = rig.array.phase_bits if bits is None else int(bits)
        if not 1 <= self.bits <= 16:
            raise ValueError(f"bits = {bits!r}: must lie in [1, 16]")
        self.last_synth_s = 0.0
        self.rest = RestCompensator(rig, self.geom, cache_file=rest_cache_file)
        self.last_centre_m: np.ndarray | None = None

    def check(self, cmd: m.TrapCommand) -> dict[str, Any]:
        """Refuse a command outside the workspace or with bad parameters; returns the params."""
        pos = np.asarray(cmd.position_m, dtype=float)
        if cmd.kind == "off":
            if cmd.params:
                raise CommandRefusedError(
                    f"trap 'off': parameter '{sorted(cmd.params)[0]}': 'off' takes no parameters"
                )
            return {}
        if not self.rig.in_workspace(pos.tolist()):
            lo, hi = self.rig.workspace.min_m, self.rig.workspace.max_m
            raise CommandRefusedError(
                f"trap {cmd.trap_id} '{cmd.kind}': field 'position_m' = "
                f"{[round(v, 6) for v in pos.tolist()]} m: outside the workspace "
                f"{list(lo)}..{list(hi)}"
            )
        params = params_from_message(cmd.kind, dict(cmd.params))
        if PHASE_BITS_PARAM in params:
            bits = params[PHASE_BITS_PARAM]
            if not (isinstance(bits, (int, float)) and not isinstance(bits, bool)
                    and float(bits).is_integer() and 1 <= bits <= self.bits):
                raise CommandRefusedError(
                    f"trap {cmd.trap_id} '{cmd.kind}': parameter '{PHASE_BITS_PARAM}' = "
                    f"{bits!r}: must be a whole number in [1, {self.bits}] (this service's "
                    "depth)")
            params[PHASE_BITS_PARAM] = int(bits)
        rest = params.get("rest_material")
        if rest is not None and rest not in MATERIALS:
            raise CommandRefusedError(
                f"trap {cmd.trap_id} '{cmd.kind}': parameter 'rest_material' = {rest!r}: "
                f"must be one of {', '.join(MATERIALS)}"
            )
        try:  # the drive is checked before any rest table is looked up or computed
            drive_params(cmd.kind, self.geom, pos, drive_of(params), self.rig.array.source_pa_m)
            if LEVEL_PARAM in params:
                check_level(cmd.kind, params[LEVEL_PARAM])
        except TrapError as exc:
            raise CommandRefusedError(f"trap {cmd.trap_id}: {exc}") from exc
        return params

    def build(self, cmd: m.TrapCommand) -> m.Hologram:
        """The hologram for ``cmd`` (levels[iy, ix], ``bits`` deep); raises CommandRefusedError."""
        params = self.check(cmd)
        bits = params.pop(PHASE_BITS_PARAM, self.bits)
        t0 = time.perf_counter()
        if cmd.kind == "off":
            levels = np.zeros((self.geom.ny, self.geom.nx), dtype=np.uint16)
            enabled = False
        else:
            centre = np.asarray(cmd.position_m, dtype=float)
            rest = params.pop("rest_material", None)
            if rest is not None:
                centre = self.rest.centre_for_rest(cmd.kind, MATERIALS[rest], centre,
                                                   params=drive_of(params) or None)
            self.last_centre_m = centre
            try:
                params = drive_params(cmd.kind, self.geom, centre, params,
                                      self.rig.array.source_pa_m)
                levels = self.geom.as_grid(
                    synthesize_levels(cmd.kind, self.geom, centre, params, bits)).copy()
            except TrapError as exc:
                raise CommandRefusedError(f"trap {cmd.trap_id}: {exc}") from exc
            enabled = True
        self.last_synth_s = time.perf_counter() - t0
        trace = cmd.trace.stamped(STAGE) if cmd.trace is not None else None
        return m.Hologram(
            trap_id=cmd.trap_id,
            kind=cmd.kind,
            position_m=np.asarray(cmd.position_m, dtype=float),
            levels=levels,
            bits=bits,
            enabled=enabled,
            trace=trace,
        )
