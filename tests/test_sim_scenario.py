"""Scenario files: every shipped one loads; bad keys and values are refused by name."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.rig import ConfigError, load_rig
from services.simulator.scenario import SCENARIO_DIR, load_scenario, scenario_from_dict
from services.simulator.twin import particle_of

RIG = load_rig()


@pytest.mark.parametrize(
    ("name", "material", "diameter_m"),
    [
        ("example", "PS", 400e-6),
        ("ps400", "PS", 400e-6),
        ("ps520", "PS", 520e-6),
        ("pdms500", "PDMS", 500e-6),
        ("pdms700", "PDMS", 700e-6),
    ],
)
def test_shipped_scenarios_load(name: str, material: str, diameter_m: float) -> None:
    sc = load_scenario(SCENARIO_DIR / f"{name}.toml", RIG)
    assert sc.particle.material == material
    assert sc.particle.diameter_m == pytest.approx(diameter_m)
    assert particle_of(sc).material.name == material


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"particle": {"colour": "red"}}, "unknown field 'particle.colour'"),
        ({"speed": 3}, "unknown field 'speed'"),
        ({"streaming": {"enable": True}}, "unknown field 'streaming.enable'"),
        ({"particle": {"material": "glass"}}, "'particle.material' = 'glass'"),
        ({"particle": {"diameter_m": -1e-4}}, "'particle.diameter_m' = -0.0001"),
        ({"particle": {"diameter_m": "big"}}, "'particle.diameter_m' = 'big'"),
        ({"physics": {"dt_s": 0.01}}, "'physics.dt_s' = 0.01"),
        ({"imaging": {"frame_drop_rate": 1.5}}, "'imaging.frame_drop_rate' = 1.5"),
        ({"imaging": {"debris": 2.5}}, "'imaging.debris' = 2.5"),
        ({"hydrophone": {"axis": [0.3, 0.3, -0.9]}}, "'hydrophone.axis' = [0.3, 0.3, -0.9]"),
        ({"release": {"z_m": [0.05]}}, "'release.z_m'"),
        ({"release": {"z_m": [0.05, 0.07]}}, "'release.z_m' = [0.05, 0.07]: must lie inside"),
        ({"release": {"x_m": [0.03, 0.02]}}, "'release.x_m' = [0.03, 0.02]: low exceeds high"),
        ({"release": {"vz_m_s": [-2.0, 0.0]}}, "'release.vz_m_s[0]' = -2.0"),
        ({"flow": {"velocity_m_s": [0, 0, 1.0]}}, "'flow.velocity_m_s[2]' = 1.0"),
        ({"hydrophone": {"rotation_rad": [0, 0, 1.0]}}, "'hydrophone.rotation_rad[2]' = 1.0"),
        ({"seed": -1}, "'seed' = -1"),
        ({"particle": {"density_kg_m3": 1100.0}}, "'particle.density_kg_m3' = 1100.0: only"),
        ({"particle": {"material": "custom"}}, "'particle.density_kg_m3' = 0.0"),
        (
            {"particle": {"material": "custom", "density_kg_m3": 1e3, "c_l_m_s": 1000.0,
                          "c_t_m_s": 1000.0}},
            "'particle.c_t_m_s' = 1000.0",
        ),
        (
            {"streaming": {"beam_radius_m": 0.01, "outer_radius_m": 0.005}},
            "'streaming.outer_radius_m' = 0.005",
        ),
    ],
)
def test_bad_scenarios_are_refused_naming_the_key(table: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        scenario_from_dict(table, RIG, "test.toml")
    assert needle in str(err.value)
    assert str(err.value).startswith("test.toml")


def test_bad_file_names_file_and_key(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[particle]\nmaterial = \"PS\"\nradius_m = 2e-4\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.toml.*unknown field 'particle\.radius_m'"):
        load_scenario(p, RIG)
    p.write_text("seed = [", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(p, RIG)


def test_custom_material_and_overrides() -> None:
    sc = scenario_from_dict(
        {"particle": {"material": "custom", "density_kg_m3": 1200.0, "c_l_m_s": 1800.0}}, RIG
    )
    particle = particle_of(sc)
    assert particle.material.density_kg_m3 == 1200.0
    # fluid-like: κ = 1/(ρ c²)
    assert particle.material.compressibility_1_pa == pytest.approx(1.0 / (1200.0 * 1800.0**2))
    sc = load_scenario(SCENARIO_DIR / "ps400.toml", RIG, ["seed=9", "streaming.enabled=true"])
    assert sc.seed == 9 and sc.streaming.enabled
    with pytest.raises(ConfigError, match=r"'physics\.dt_s' = 1\.0"):
        load_scenario(SCENARIO_DIR / "ps400.toml", RIG, ["physics.dt_s=1.0"])
