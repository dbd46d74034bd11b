"""The simulator's scenario file: what particle is dropped where, in which water, seen how.

A scenario is one TOML file (documented in ``docs/scenario.md``; examples under
``deploy/scenarios/``). It is validated like the rig file (``common.rig``): unknown keys and
bad values are refused with an error naming the file, the dotted key and the value, and
nothing half-loaded is returned. Values are SI; the unit is part of each key's name.

Loading reuses ``common.rig``'s table builder (unknown keys, types, tuple lengths) and adds
this file's value ranges and the checks that need the rig (release region inside the tank).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from common.rig import ConfigError, RigConfig, _build, apply_overrides

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "deploy" / "scenarios"
DEFAULT_SCENARIO_FILE = SCENARIO_DIR / "example.toml"

MATERIALS = ("PS", "PDMS", "custom")
_CUSTOM_ONLY = ("density_kg_m3", "c_l_m_s", "c_t_m_s")


@dataclass(frozen=True)
class ParticleSpec:
    """The particle: a literature material (``PS``, ``PDMS``) or ``custom`` with its own
    density and longitudinal / transverse sound speeds (c_t_m_s = 0 for a fluid-like one)."""

    material: str = "PS"
    diameter_m: float = 400e-6
    density_kg_m3: float = 1050.0
    c_l_m_s: float = 2350.0
    c_t_m_s: float = 1120.0


@dataclass(frozen=True)
class ReleaseSpec:
    """Where and how fast the particle enters: each value is drawn uniformly from its
    [low, high] range with the scenario's seed (low = high pins it)."""

    x_m: tuple[float, float] = (0.023, 0.027)
    y_m: tuple[float, float] = (0.023, 0.027)
    z_m: tuple[float, float] = (0.050, 0.054)
    vx_m_s: tuple[float, float] = (-0.0003, 0.0003)
    vy_m_s: tuple[float, float] = (-0.0003, 0.0003)
    vz_m_s: tuple[float, float] = (-0.002, 0.0)


@dataclass(frozen=True)
class FlowSpec:
    """Uniform background flow of the water (m/s, {C_T})."""

    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ArraySpec:
    """The simulated array: element amplitude = rig.array.source_pa_m × amplitude_scale."""

    amplitude_scale: float = 1.0


@dataclass(frozen=True)
class StreamingSpec:
    """Eckart acoustic streaming along +z in the focal column (``streaming.py``); off by
    default. absorption_np_m_hz2 is α / f² of water (α = 0.13 Np/m at 2.3 MHz)."""

    enabled: bool = False
    absorption_np_m_hz2: float = 25.0e-15
    beam_radius_m: float = 0.5e-3
    outer_radius_m: float = 0.025
    scale: float = 1.0


@dataclass(frozen=True)
class ImagingSpec:
    """What the true cameras add to a perfect image (passed to the renderer)."""

    noise_std_dn: float = 2.0
    illumination_gradient: float = 0.15
    blur_px: float = 0.8
    distractors: int = 0
    frame_drop_rate: float = 0.0


@dataclass(frozen=True)
class HydrophoneSpec:
    """The needle hydrophone's stage: stage coordinates s map to {C_T} as R s + offset, R the
    rotation by the small angles rotation_rad (x, y, z; applied z·y·x); the tip averages the
    pressure over tip_diameter_m and reads with relative noise noise_rel."""

    rotation_rad: tuple[float, float, float] = (0.004, -0.006, 0.012)
    offset_m: tuple[float, float, float] = (0.0004, -0.0003, 0.0006)
    tip_diameter_m: float = 200e-6
    noise_rel: float = 0.01
    park_stage_m: tuple[float, float, float] = (0.025, 0.025, 0.058)


@dataclass(frozen=True)
class PhysicsSpec:
    """Fixed integration step (s): 1 kHz or finer."""

    dt_s: float = 0.5e-3


@dataclass(frozen=True)
class Scenario:
    """One simulated experiment. ``seed`` makes every random draw of the episode repeatable."""

    description: str = ""
    seed: int = 1
    particle: ParticleSpec = field(default_factory=ParticleSpec)
    release: ReleaseSpec = field(default_factory=ReleaseSpec)
    flow: FlowSpec = field(default_factory=FlowSpec)
    array: ArraySpec = field(default_factory=ArraySpec)
    streaming: StreamingSpec = field(default_factory=StreamingSpec)
    imaging: ImagingSpec = field(default_factory=ImagingSpec)
    hydrophone: HydrophoneSpec = field(default_factory=HydrophoneSpec)
    physics: PhysicsSpec = field(default_factory=PhysicsSpec)


# (low, high) for numbers, allowed values for strings; tuples are checked item by item.
_RANGES: dict[str, Any] = {
    "seed": (0, 2**63 - 1),
    "particle.material": MATERIALS,
    "particle.diameter_m": (1e-6, 5e-3),
    "particle.density_kg_m3": (1.0, 30_000.0),
    "particle.c_l_m_s": (1.0, 20_000.0),
    "particle.c_t_m_s": (0.0, 20_000.0),
    "release.vx_m_s": (-1.0, 1.0),
    "release.vy_m_s": (-1.0, 1.0),
    "release.vz_m_s": (-1.0, 1.0),
    "flow.velocity_m_s": (-0.1, 0.1),
    "array.amplitude_scale": (0.0, 100.0),
    "streaming.absorption_np_m_hz2": (0.0, 1e-9),
    "streaming.beam_radius_m": (1e-5, 0.02),
    "streaming.outer_radius_m": (1e-4, 1.0),
    "streaming.scale": (0.0, 1e4),
    "imaging.noise_std_dn": (0.0, 100.0),
    "imaging.illumination_gradient": (0.0, 1.0),
    "imaging.blur_px": (0.0, 50.0),
    "imaging.distractors": (0, 100),
    "imaging.frame_drop_rate": (0.0, 1.0),
    "hydrophone.rotation_rad": (-0.2, 0.2),
    "hydrophone.offset_m": (-0.01, 0.01),
    "hydrophone.tip_diameter_m": (0.0, 2e-3),
    "hydrophone.noise_rel": (0.0, 0.5),
    "physics.dt_s": (1e-5, 1e-3),
}


def _check_ranges(obj: Any, where: str, prefix: str = "") -> None:
    """Check every field of the (nested) dataclass ``obj`` against _RANGES."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        dotted = f"{prefix}{f.name}"
        if is_dataclass(value):
            _check_ranges(value, where, dotted + ".")
            continue
        rule = _RANGES.get(dotted)
        if rule is None:
            continue
        items = list(enumerate(value)) if isinstance(value, tuple) else [(None, value)]
        for i, item in items:
            key = dotted if i is None else f"{dotted}[{i}]"
            if isinstance(rule[0], str):
                if item not in rule:
                    raise ConfigError(
                        f"{where}: field '{key}' = {item!r}: must be one of {', '.join(rule)}"
                    )
            elif not rule[0] <= item <= rule[1]:
                raise ConfigError(f"{where}: field '{key}' = {item!r}: must lie in {list(rule)}")


def _check_with_rig(sc: Scenario, rig: RigConfig, where: str) -> None:
    """Rules that involve more than one field, or the rig."""
    r = sc.release
    radius = 0.5 * sc.particle.diameter_m
    for axis, name in enumerate(("x_m", "y_m", "z_m")):
        lo, hi = getattr(r, name)
        if lo > hi:
            raise ConfigError(f"{where}: field 'release.{name}' = {[lo, hi]!r}: low exceeds high")
        t_lo, t_hi = rig.tank.min_m[axis] + radius, rig.tank.max_m[axis] - radius
        if lo < t_lo or hi > t_hi:
            raise ConfigError(
                f"{where}: field 'release.{name}' = {[lo, hi]!r}: must lie inside the tank "
                f"[{t_lo:.6g}, {t_hi:.6g}] m (tank less the particle's radius)"
            )
    for name in ("vx_m_s", "vy_m_s", "vz_m_s"):
        lo, hi = getattr(r, name)
        if lo > hi:
            raise ConfigError(f"{where}: field 'release.{name}' = {[lo, hi]!r}: low exceeds high")
    s = sc.streaming
    if s.outer_radius_m <= s.beam_radius_m:
        raise ConfigError(
            f"{where}: field 'streaming.outer_radius_m' = {s.outer_radius_m!r}: must exceed "
            f"streaming.beam_radius_m = {s.beam_radius_m!r}"
        )
    p = sc.particle
    if p.material == "custom" and p.c_t_m_s > 0 and p.c_l_m_s**2 <= 4.0 / 3.0 * p.c_t_m_s**2:
        raise ConfigError(
            f"{where}: field 'particle.c_t_m_s' = {p.c_t_m_s!r}: needs c_l² > 4/3 c_t² "
            f"(c_l_m_s = {p.c_l_m_s!r}) for a positive bulk modulus"
        )
    if not math.isfinite(sc.physics.dt_s):  # pragma: no cover - refused by the builder
        raise ConfigError(f"{where}: field 'physics.dt_s' = {sc.physics.dt_s!r}: not finite")


def scenario_from_dict(
    data: dict[str, Any], rig: RigConfig, where: str = "<dict>"
) -> Scenario:
    """Validate a raw table (as TOML gives it) into a :class:`Scenario` for ``rig``."""
    particle = data.get("particle", {})
    if isinstance(particle, dict) and particle.get("material", "PS") != "custom":
        for key in _CUSTOM_ONLY:
            if key in particle:
                raise ConfigError(
                    f"{where}: field 'particle.{key}' = {particle[key]!r}: only applies to "
                    f"material = \"custom\" (material is {particle.get('material', 'PS')!r})"
                )
    sc: Scenario = _build(Scenario, data, where, "")
    _check_ranges(sc, where)
    _check_with_rig(sc, rig, where)
    return sc


def load_scenario(
    path: str | Path | None, rig: RigConfig, overrides: list[str] | None = None
) -> Scenario:
    """Load and validate a scenario TOML file (``deploy/scenarios/example.toml`` when None).

    ``overrides`` are ``section.key=value`` strings as for the rig. Raises
    :class:`~common.rig.ConfigError` naming the file, the key and the bad value.
    """
    p = Path(path) if path is not None else DEFAULT_SCENARIO_FILE
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: scenario file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    where = str(p)
    if overrides:
        raw = apply_overrides(raw, overrides)
        where += " (with overrides " + ", ".join(overrides) + ")"
    return scenario_from_dict(raw, rig, where)
