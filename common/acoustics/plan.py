"""The planning model's trap for each contrast, per force model: kind and drive parameters.

The operator names a contrast only ("positive": PS-like, f1 > 0; "negative": PDMS-like,
f1 < 0), never a size. The controller places the trap this table names, and the hologram
service prepares the rest tables for the same (kind, drive) at start-up, so both read it from
here (docs/acoustics.md §9.8-9.9).

- Gor'kov (ka ≪ 1; the paper, Section III): positive contrast in the pressure null of the
  octahedral trap, negative in a single focus, both at full level.
- Partial-wave (valid at the particles' ka = 2-3.4): the octahedron gives PS no stable
  equilibrium; a charge-1 vortex lifts PS by its travelling-wave force and confines it in its
  dark core, above the vortex's focus. At full level (50 Pa·m) PS 520 µm rests 5.5-8 mm above
  it but PS 400 µm only at some depths, weakly (K_x ≈ 9-13 µN/m, circling in the twin) and
  several mm from where PS 520 µm rests, so one table cannot place both. Driven at
  :data:`POSITIVE_VORTEX_LEVEL` = 0.135 (element amplitude 6.75 Pa·m) both sizes have a stable
  equilibrium at vortex depths 28-46 mm, 1.8-3.2 mm above the focus, within 0.17-0.28 mm of
  each other, with K_x = 19-25 µN/m (PS 400) and 41-59 µN/m (PS 520); both stay stable from
  level 0.09 to 0.18 (0.135 is the geometric middle of 0.09-0.2: an array 0.67-1.33 × as
  strong as planned). At full level a focus pushes
  PDMS up with more than its weight everywhere near it (at 50 Pa·m its focal pressure is
  ~1.3 MPa); it holds PDMS only when driven at a focal pressure of ~40-65 kPa, which the
  phase-only array realises with the checkerboard carrier (``pressure_pa``,
  :mod:`common.acoustics.traps`). :data:`NEGATIVE_FOCUS_PRESSURE_PA` is the middle (geometric
  mean) of the band, 43-63 kPa, in which both of the paper's PDMS sizes (500 and 700 µm,
  fluid sphere ρ = c = 1030; the elastic one with c_T = 30 m/s gives the same) have a stable
  equilibrium on the axis at every focus depth 25-45 mm: PDMS 700 µm needs 40-43 kPa to be
  lifted, PDMS 500 µm is laterally unstable above 63-70 kPa (it rises into the diverging
  beam, where the lateral well vanishes). At 53 kPa they rest 1.8-2.7 mm (500 µm) and
  1.0-2.0 mm (700 µm) above the focus, as the paper's 1.6-2.5 mm; the band allows the array
  to be 0.81-1.19 × as strong as planned for both sizes (statically; the twin holds over a
  wider range). Figures: docs/acoustics.md §9.9 (``python -m tools.drivelevel``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from common.acoustics.gorkov import Material
    from common.rig import MediumConfig

CONTRASTS = ("positive", "negative")
NEGATIVE_FOCUS_PRESSURE_PA = 53.0e3  # focal pressure amplitude of the PDMS focus (module doc)
POSITIVE_VORTEX_LEVEL = 0.135  # drive level of the PS vortex (module doc)

# contrast → trap kind, per force model (``array.force_model``)
TRAPS_OF_MODEL: dict[str, dict[str, str]] = {
    "gorkov": {"positive": "octahedron", "negative": "focus"},
    "partial-wave": {"positive": "vortex", "negative": "focus"},
}
# contrast → the trap's drive parameters (``TrapCommand.params``), per force model
TRAP_PARAMS_OF_MODEL: dict[str, dict[str, dict[str, float]]] = {
    "gorkov": {"positive": {}, "negative": {}},
    "partial-wave": {"positive": {"level": POSITIVE_VORTEX_LEVEL},
                     "negative": {"pressure_pa": NEGATIVE_FOCUS_PRESSURE_PA}},
}

# contrast → the height (m) above the planned trap's centre at which a particle of that
# contrast is expected to rest before anything about it is known: the starting point of the
# controller's rest learning (``rest_learning``; learning replaces it within a few updates, so
# it is a prior, not a table to fight). Partial-wave: the middle of the Table-I particles'
# rest heights over the focus depths 30-46 mm (PS 400/520 µm in the 0.135 vortex 1.75-3.23
# mm, PDMS 500/700 µm in the 53-kPa focus 1.0-2.7 mm; docs/acoustics.md §9.9), so that a
# particle caught near the workspace's top rests inside it and in both cameras' view rather
# than 2-3 mm above it. Gor'kov: its traps rest them within 0.3 mm of the centre, inside
# the zone: no prior.
REST_HEIGHT_PRIOR_OF_MODEL: dict[str, dict[str, float]] = {
    "gorkov": {"positive": 0.0, "negative": 0.0},
    "partial-wave": {"positive": 2.5e-3, "negative": 1.85e-3},
}


# contrast → how fast that rest height grows with the trap centre's height z (m per m):
# a beam trap rests its particle higher above the centre the farther the centre is from the
# array. From the planned drives' rest tables (`rest_tables.json`, 500 µm): vortex/PS at
# 0.135, 1.36 mm at z = 23.75 → 3.27 mm at 50 (0.073 per mm, linear to 5 %); focus/PDMS at
# 53 kPa 1.97 → 3.17 mm over z = 35-50 mm (0.080 per mm; it rises from 0.044 to 0.097 there,
# and is ~0 below 31 mm). So a learned rest offset holds at the depth it was learned at, and a
# carry along z moves the rest point (1 + slope) × the centre: PS 520 µm carried 8 mm down
# came to rest 0.6 mm past the target without it. Gor'kov: its traps rest the particle at
# the centre: none.
REST_HEIGHT_SLOPE_OF_MODEL: dict[str, dict[str, float]] = {
    "gorkov": {"positive": 0.0, "negative": 0.0},
    "partial-wave": {"positive": 0.073, "negative": 0.080},
}


def rest_height_slope(contrast: str, force_model: str) -> float:
    """d(rest height above the centre)/d(centre z) of the planned trap for ``contrast``
    (dimensionless; :data:`REST_HEIGHT_SLOPE_OF_MODEL`)."""
    planned_trap(contrast, force_model)  # the same checks, the same errors
    return REST_HEIGHT_SLOPE_OF_MODEL[force_model][contrast]


def rest_height_prior_m(contrast: str, force_model: str) -> float:
    """Where a particle of ``contrast`` is expected to rest above the planned trap's centre
    before it is measured (m; :data:`REST_HEIGHT_PRIOR_OF_MODEL`)."""
    planned_trap(contrast, force_model)  # the same checks, the same errors
    return REST_HEIGHT_PRIOR_OF_MODEL[force_model][contrast]


def planned_trap(contrast: str, force_model: str) -> tuple[str, dict[str, float]]:
    """(kind, drive params) of the trap for ``contrast`` under ``force_model``; ValueError
    naming the bad one."""
    if force_model not in TRAPS_OF_MODEL:
        raise ValueError(f"force_model = {force_model!r}: must be one of "
                         f"{', '.join(TRAPS_OF_MODEL)}")
    if contrast not in CONTRASTS:
        raise ValueError(f"contrast = {contrast!r}: must be one of {', '.join(CONTRASTS)}")
    return (TRAPS_OF_MODEL[force_model][contrast],
            dict(TRAP_PARAMS_OF_MODEL[force_model][contrast]))


def planned_drives(force_model: str) -> list[tuple[str, str, dict[str, Any]]]:
    """(contrast, kind, params) of every planned trap under ``force_model`` that is driven
    below full level (the rest tables the hologram prepares for them)."""
    out: list[tuple[str, str, dict[str, Any]]] = []
    for contrast in CONTRASTS:
        kind, params = planned_trap(contrast, force_model)
        if params:
            out.append((contrast, kind, params))
    return out


def contrast_of(material: Material, medium: MediumConfig) -> str:
    """"negative" when the sphere is more compressible than the medium (Gor'kov's
    f1 = 1 − κ_p/κ_0 < 0, κ_0 = 1/(ρ0 c0²): PDMS), else "positive" (PS)."""
    kappa0 = 1.0 / (medium.density_kg_m3 * medium.sound_speed_m_s**2)
    return "negative" if material.compressibility_1_pa > kappa0 else "positive"
