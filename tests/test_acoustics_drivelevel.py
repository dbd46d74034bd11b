"""The drive level realised with phases only (common.acoustics.traps; docs/acoustics.md §9.9).

Physics tested here, with the formulas:

- carrier: φ_i + s_i δ, s_i = (−1)^(ix+iy), δ = arccos ℓ, so q_i = A e^{iφ_i}(cos δ + i s_i sin δ)
  and p(P) = cos δ p_φ(P) + i sin δ p_φs(P). Hence | |p(P)|/|p_φ(P)| − cos δ | ≤ sin δ · ε
  with ε = |p_φs(P)|/|p_φ(P)|, the checkerboard's residue at the focus: it is ≤ 1e-3 in the
  workspace (measured ≤ 3.2e-4, the alternating signs of neighbouring elements cancel), so the
  focal ratio must equal cos δ within 1e-3; with the rig's 8-bit phases the quantisation error
  e_i (uniform, ±π/256) adds Σ q_i (i e_i) / Σ q_i ≈ σ_e/√N = (π/256/√3)/50 ≈ 1.4e-4 (random,
  since φ_i varies), so 2e-3 holds there with a margin of 5 σ.
- grating equation: a phase step of π per pitch d along x and y is k_t = (π/d)(1, 1), so the
  diverted part leaves at sin θ = |k_t|/k = λ/(d√2) along the diagonals (27.1° here), and its
  maxima in the plane of a focus at height z lie at ≈ z tan θ/√2 from the focus in x and y
  (14.5 mm at z = 40 mm; the test finds them on a 1 mm grid within 1.5 mm).
- the force near the focus is that of an ideal focus with element amplitude ℓ A (what amplitude
  control would give), within 2 % of the weight along the fall path (measured ≤ 1.4 %).
- PDMS 500 and 700 µm (fluid spheres) have a stable equilibrium 1-3 mm above a focus driven at
  the planned 53 kPa and none within 8 mm above it at full level: the finding the level is
  for (docs/acoustics.md §9.8).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common import messages as m
from common.acoustics import (
    PDMS,
    PS,
    ArrayGeometry,
    Particle,
    TrapError,
    dequantise,
    pressure,
    quantise,
    synthesize,
)
from common.acoustics.forcemodel import make_force_model
from common.acoustics.plan import NEGATIVE_FOCUS_PRESSURE_PA, contrast_of, planned_trap
from common.acoustics.rest import RestCompensator, params_key
from common.acoustics.trapmetrics import find_equilibrium
from common.acoustics.traps import (
    apply_level,
    checkerboard,
    drive_params,
    level_carrier_rad,
    level_lobe_angle_rad,
    synthesize_levels,
)
from common.rig import load_rig
from services.controller.config import ControllerConfig
from services.hologram.core import CommandRefusedError, HologramBuilder

RIG = load_rig()
GEOM = ArrayGeometry.from_rig(RIG)
A = RIG.array.source_pa_m
PW_RIG = replace(RIG, array=replace(RIG.array, force_model="partial-wave"))
POINTS = [np.array(p) for p in ([0.025, 0.025, 0.040], [0.030, 0.028, 0.035],
                                 [0.010, 0.012, 0.025], [0.037, 0.039, 0.048])]


def _p(phases: np.ndarray, point: np.ndarray) -> complex:
    return complex(pressure(GEOM, phases, point[None, :], A)[0])


def test_checkerboard_and_carrier() -> None:
    s = GEOM.as_grid(checkerboard(GEOM))
    assert s[0, 0] == 1 and s[0, 1] == -1 and s[1, 0] == -1 and s[1, 1] == 1
    assert level_carrier_rad(1.0) == 0.0
    assert level_carrier_rad(0.5) == pytest.approx(math.pi / 3)


@pytest.mark.parametrize("point", POINTS, ids=lambda p: str((p * 1e3).round(1).tolist()))
def test_focal_pressure_scales_by_cos_delta(point: np.ndarray) -> None:
    full = synthesize("focus", GEOM, point)
    pf = _p(full, point)
    residue = abs(_p(apply_level(GEOM, full, 0.0 + 1e-12), point)) / abs(pf)  # δ = 90°
    assert residue < 1e-3
    for level in (1.0, 0.8, 0.5, 0.2, 0.05, 0.02):
        phases = synthesize("focus", GEOM, point, {"level": level})
        assert np.allclose(phases, apply_level(GEOM, full, level))
        assert abs(abs(_p(phases, point)) / abs(pf) - level) < 1e-3
        q = dequantise(quantise(phases, 8), 8)  # what the boards play
        assert abs(abs(_p(q, point)) / abs(pf) - level) < 2e-3


def test_a_planted_sign_error_breaks_the_scaling() -> None:
    """The carrier must alternate: a uniform phase δ on every element only rotates the focus
    (|p| unchanged), which the ratio test above would catch."""
    point = POINTS[0]
    full = synthesize("focus", GEOM, point)
    wrong = full + level_carrier_rad(0.05)  # s_i = +1 everywhere
    assert abs(abs(_p(wrong, point)) / abs(_p(full, point)) - 0.05) > 0.9


def test_diverted_power_leaves_in_the_diagonal_grating_lobes() -> None:
    theta = level_lobe_angle_rad(GEOM)
    assert math.sin(theta) == pytest.approx(GEOM.wavelength_m / (GEOM.pitch_m * math.sqrt(2)))
    assert math.degrees(theta) == pytest.approx(27.1, abs=0.1)
    point = np.array([0.025, 0.025, 0.040])
    phases = synthesize("focus", GEOM, point, {"level": 0.04})
    xs = np.arange(-0.005, 0.0551, 1e-3)  # 1 mm grid over the plane: the lobe within 1.5 mm
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, point[2])], axis=1)
    mag = np.abs(pressure(GEOM, phases, pts, A))
    focal = abs(_p(phases, point))
    predicted = point[2] * math.tan(theta) / math.sqrt(2)
    for sx in (1, -1):
        for sy in (1, -1):  # each quadrant holds one lobe, ≈ z tan θ/√2 off in x and in y
            quad = (np.sign(pts[:, 0] - point[0]) == sx) & (np.sign(pts[:, 1] - point[1]) == sy)
            i = np.flatnonzero(quad)[np.argmax(mag[quad])]
            assert abs(abs(pts[i, 0] - point[0]) - predicted) < 1.5e-3
            assert abs(abs(pts[i, 1] - point[1]) - predicted) < 1.5e-3
            assert mag[i] > 5 * focal  # the power went there
    # and within 10 mm of the focus's vertical the field is the reduced focus's own, ℓ p_φ:
    # the diverted part sin δ p_φs adds less than 2 % of the focal pressure there
    ns = np.arange(-0.01, 0.01001, 5e-4)  # 0.5 mm grid there
    hx, hy = np.meshgrid(ns, ns)
    near = np.stack([point[0] + hx.ravel(), point[1] + hy.ravel(), np.full(hx.size, point[2])],
                    axis=1)[np.hypot(hx.ravel(), hy.ravel()) < 10e-3]
    ideal = 0.04 * pressure(GEOM, synthesize("focus", GEOM, point), near, A)
    assert np.abs(pressure(GEOM, phases, near, A) - ideal).max() < 0.02 * focal


def test_force_near_the_focus_is_the_ideal_reduced_focus() -> None:
    """Along the vertical from 2 mm below the focus to z = 55 mm (the fall path)."""
    point = np.array([0.030, 0.028, 0.035])
    level = 0.04
    zs = np.arange(point[2] - 2e-3, 0.0551, 1e-3)
    path = np.stack([np.full(zs.size, point[0]), np.full(zs.size, point[1]), zs], axis=1)
    full = synthesize("focus", GEOM, point)
    for part in (Particle(PDMS, 500e-6), Particle(PS, 520e-6)):
        model = make_force_model("partial-wave", part, RIG.medium, GEOM.frequency_hz)
        w = part.net_weight_n(RIG.medium)
        f_lvl = model.force(GEOM, apply_level(GEOM, full, level), path, A)
        f_ideal = model.force(GEOM, full, path, A * level)
        assert np.max(np.linalg.norm(f_lvl - f_ideal, axis=1)) < 0.02 * w
        assert np.max(f_ideal[:, 2]) > 0.5 * w  # the comparison is not between two zeros


def test_pdms_rests_above_the_planned_focus_and_not_at_full_level() -> None:
    point = np.array([0.025, 0.025, 0.040])
    prm = drive_params("focus", GEOM, point, {"pressure_pa": NEGATIVE_FOCUS_PRESSURE_PA}, A)
    phases = synthesize("focus", GEOM, point, prm)
    assert abs(_p(phases, point)) == pytest.approx(NEGATIVE_FOCUS_PRESSURE_PA, rel=1e-3)
    full = synthesize("focus", GEOM, point)
    for d in (500e-6, 700e-6):
        model = make_force_model("partial-wave", Particle(PDMS, d), RIG.medium, GEOM.frequency_hz)
        eq, ok = find_equilibrium(GEOM, phases, point, model, A, 8e-3)
        assert ok and 1e-3 < eq[2] - point[2] < 3e-3, (d, eq - point)
        assert np.all(model.stiffness(GEOM, phases, eq[None], A)[0] > 0)
        _, ok_full = find_equilibrium(GEOM, full, point, model, A, 8e-3)
        assert not ok_full


@pytest.mark.parametrize("bad", [0, 0.0, -0.1, 1.5, float("nan"), True, "0.5", None])
def test_level_is_validated(bad: object) -> None:
    with pytest.raises(TrapError, match=r"parameter 'level' = "):
        synthesize("vortex", GEOM, POINTS[0], {"level": bad})


def test_pressure_param_is_validated_and_clamped() -> None:
    p = POINTS[0]
    with pytest.raises(TrapError, match=r"'pressure_pa'.*only a focus"):
        drive_params("vortex", GEOM, p, {"pressure_pa": 5e4}, A)
    with pytest.raises(TrapError, match="both given"):
        drive_params("focus", GEOM, p, {"pressure_pa": 5e4, "level": 0.5}, A)
    with pytest.raises(TrapError, match=r"'pressure_pa' = -1"):
        drive_params("focus", GEOM, p, {"pressure_pa": -1}, A)
    assert drive_params("focus", GEOM, p, {"pressure_pa": 1e8}, A) == {"level": 1.0}
    assert drive_params("vortex", GEOM, p, {"charge": 2}, A) == {"charge": 2}


def test_controller_plans_a_driven_focus_for_negative_contrast_under_partial_wave() -> None:
    cfg = ControllerConfig()
    assert cfg.trap_params("negative", "partial-wave") == {"pressure_pa": 53e3}
    assert cfg.trap_params("negative", "gorkov") == {}
    assert cfg.trap_params("positive", "partial-wave") == {"level": 0.135}
    assert cfg.trap_params("positive", "gorkov") == {}
    assert planned_trap("negative", "partial-wave")[0] == "focus"
    assert contrast_of(PDMS, RIG.medium) == "negative"
    assert contrast_of(PS, RIG.medium) == "positive"
    with pytest.raises(ValueError, match="contrast"):
        planned_trap("neutral", "gorkov")


def test_hologram_places_the_driven_focus_below_the_target() -> None:
    """Rest compensation with the drive's own (stored) table: the focus goes ~2 mm below the
    commanded rest point, and the phases are the driven focus's at that centre."""
    b = HologramBuilder(PW_RIG)
    target = np.array([0.023, 0.025, 0.040])
    prm = {"pressure_pa": NEGATIVE_FOCUS_PRESSURE_PA}
    holo = b.build(m.TrapCommand(trap_id=1, kind="focus", position_m=target,
                                 params={**prm, "rest_material": "PDMS"}))
    centre = b.last_centre_m
    assert centre is not None and 1.2e-3 < target[2] - centre[2] < 3.5e-3
    assert np.allclose(centre, RestCompensator(PW_RIG, GEOM).centre_for_rest(
        "focus", PDMS, target, params=prm))
    # the driven focus's levels: its carrier in whole phase steps (tests/test_acoustics_levelled)
    expect = synthesize_levels("focus", GEOM, centre, drive_params(
        "focus", GEOM, centre, prm, A), holo.bits)
    assert np.array_equal(holo.levels, GEOM.as_grid(expect))
    with pytest.raises(CommandRefusedError, match=r"parameter 'level' = 2"):
        b.build(m.TrapCommand(trap_id=2, kind="focus", position_m=target, params={"level": 2}))
    assert params_key({"pressure_pa": 53000}) == '{"pressure_pa": 53000.0}'


def test_trapreport_drives_the_trap_with_the_given_params() -> None:
    """tools.trapreport --params goes through the same drive_params: the focus's |p| at the
    command is the asked focal pressure, and Gor'kov's lift scales by level² (F ∝ |p|²)."""
    from tools.trapreport import evaluate

    pos = np.array([0.023, 0.025, 0.0375])
    model = make_force_model("gorkov", Particle(PDMS, 500e-6), RIG.medium, GEOM.frequency_hz)
    full, _ = evaluate(RIG, GEOM, "focus", pos, [model], A)
    rows, _ = evaluate(RIG, GEOM, "focus", pos, [model], A, 0.0, {"pressure_pa": 53e3})
    assert rows[0]["p_centre_pa"] == pytest.approx(53e3, rel=1e-3)
    level = 53e3 / full[0]["p_centre_pa"]
    assert rows[0]["lift_ratio"] == pytest.approx(full[0]["lift_ratio"] * level**2, rel=2e-3)


def test_carrying_speed_follows_the_planned_traps_softness() -> None:
    """Under the partial-wave model the planned traps' softest stiffness (≈ 19 µN/m) sets the
    drag-limited speed v: 3πμd v (1 + 0.15 Re^0.687) = K δ, ≈ 0.75 mm/s for the 400 µm design
    particle and δ = 0.15 mm (Stokes 0.76), instead of the Gor'kov octahedron's ~3.7 mm/s."""
    from services.controller.carry import drag_limited_speed_m_s

    cfg = ControllerConfig()
    k_pw = cfg.move_stiffness_n_m("vortex", "partial-wave")
    assert k_pw == cfg.move_stiffness_n_m("focus", "partial-wave") == 1.9e-5
    assert cfg.move_stiffness_n_m("focus", "gorkov") == cfg.move_stiffness_focus_n_m
    v = drag_limited_speed_m_s(k_pw, cfg.move_allowed_lag_m, cfg.move_design_diameter_m,
                               RIG.medium.density_kg_m3, RIG.medium.viscosity_pa_s)
    stokes = k_pw * cfg.move_allowed_lag_m / (3 * math.pi * RIG.medium.viscosity_pa_s
                                              * cfg.move_design_diameter_m)
    assert 0.9 * stokes < v <= stokes and 6e-4 < v < 8e-4  # Re ≈ 0.3: ~6 % below Stokes
