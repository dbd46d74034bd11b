"""``python -m tools.drivelevel [--json FILE]``: the phase-only drive level, checked with the
project's propagator and force models.

A trap at drive level ℓ is the trap's phases plus the checkerboard carrier s_i δ,
s_i = (−1)^(ix+iy), δ = arccos ℓ (:mod:`common.acoustics.traps`): the field is
p = cos δ · p_trap + i sin δ · p_checker, p_checker being the trap's phases times the
checkerboard, steered into four grating lobes at sin θ = λ/(d√2) along the diagonals. This
tool measures, at the rig's element amplitude:

1. **focal pressure vs δ** (``levels``): |p(P)| / |p_full(P)| at several focus positions P,
   against cos δ, and |p_checker(P)| / |p_full(P)|, the bound on the difference;
2. **where the diverted power goes** (``lobes``): the pressure maximum in the plane of the
   focus (its position against the grating-equation prediction P + z tan θ (±1, ±1)/√2), and
   the largest |p| in rings around the focus's vertical at several heights;
3. **does it push a particle near the axis** (``push``): the partial-wave force on PDMS
   500/700 µm and PS 400/520 µm under the level-ℓ focus against an ideal focus whose element
   amplitude is ℓ × A (what amplitude control would give), along the fall path from 2 mm below
   P up to z = 55 mm and at random points within 3 mm of the vertical: max |ΔF| / W;
4. **PDMS equilibria vs focal pressure** (``equilibria``): for focus depths ``--depths`` and
   focal pressures ``--pressures`` (kPa), PDMS 500 and 700 µm as fluid spheres (ρ = c = 1030)
   and, with ``--elastic``, as elastic spheres (c_L 1030, c_T 30 m/s, Sylgard's shear modulus
   ~1 MPa): the stable equilibrium F = W e_z searched from the focus and from every axial
   crossing up to 8 mm above it (:func:`common.acoustics.trapmetrics.find_equilibrium`), its
   height above the focus and K_x, K_z there;
5. with ``--vortex``, **PS in a charge-1 vortex vs its level** (``vortex``): the same search,
   up to 20 mm above the vortex's focus, for PS 400 and 520 µm at depths ``--vortex-depths``
   and levels ``--vortex-levels``.

The physics is in docs/acoustics.md §9.9.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common.acoustics import PDMS, PS, ArrayGeometry, Material, Particle, pressure, synthesize
from common.acoustics.forcemodel import make_force_model
from common.acoustics.trapmetrics import find_equilibrium
from common.acoustics.traps import apply_level, checkerboard, level_lobe_angle_rad
from common.rig import RigConfig, load_rig

POSITIONS_MM = ([25.0, 25.0, 40.0], [30.0, 28.0, 35.0], [10.0, 12.0, 25.0], [37.0, 39.0, 48.0])
DELTAS_DEG = (0.0, 30.0, 60.0, 80.0, 85.0, 87.0, 88.0, 89.0)
PDMS_ELASTIC = Material.elastic("PDMS", 1030.0, 1030.0, 30.0)


def levels(geom: ArrayGeometry, amplitude: float) -> list[dict[str, Any]]:
    """Focal pressure ratio vs δ at :data:`POSITIONS_MM`."""
    rows = []
    for pmm in POSITIONS_MM:
        p = 1e-3 * np.array(pmm)
        ph = synthesize("focus", geom, p)
        full = abs(pressure(geom, ph, p[None], amplitude)[0])
        chk = abs(pressure(geom, ph + checkerboard(geom) * math.pi / 2, p[None], amplitude)[0])
        for deg in DELTAS_DEG:
            lv = math.cos(math.radians(deg))
            got = abs(pressure(geom, apply_level(geom, ph, lv), p[None], amplitude)[0]) / full
            rows.append({"position_mm": pmm, "delta_deg": deg, "cos_delta": lv, "ratio": got,
                         "checker_over_full": chk / full, "full_kpa": full / 1e3})
    return rows


def lobes(geom: ArrayGeometry, amplitude: float, level: float) -> list[dict[str, Any]]:
    """The diverted power's maxima for a focus at the workspace centre, level ``level``."""
    p = np.array([0.025, 0.025, 0.040])
    ph = apply_level(geom, synthesize("focus", geom, p), level)
    theta = level_lobe_angle_rad(geom)
    rows = []
    for z in (0.025, 0.040, 0.055):
        xs = np.linspace(-0.02, 0.07, 181)
        gx, gy = np.meshgrid(xs, xs)
        pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
        mag = np.abs(pressure(geom, ph, pts, amplitude))
        r = np.hypot(gx.ravel() - p[0], gy.ravel() - p[1])
        rings = {f"{lo}-{lo + 2}": float(mag[(r >= lo * 1e-3) & (r < (lo + 2) * 1e-3)].max())
                 for lo in (0, 2, 4, 6, 8, 10, 12, 16, 20)}
        i = int(np.argmax(np.where(r > 4e-3, mag, 0.0)))
        rows.append({"z_mm": z * 1e3, "lobe_max_kpa": float(mag[i]) / 1e3,
                     "lobe_at_mm": [float(pts[i, 0]) * 1e3, float(pts[i, 1]) * 1e3],
                     "predicted_offset_mm": z * math.tan(theta) / math.sqrt(2) * 1e3,
                     "ring_max_kpa": {k: v / 1e3 for k, v in rings.items()}})
    return rows


def _particles() -> list[Particle]:
    return [Particle(PDMS, 500e-6), Particle(PDMS, 700e-6), Particle(PS, 400e-6),
            Particle(PS, 520e-6)]


def push(rig: RigConfig, geom: ArrayGeometry, amplitude: float, level: float,
         seed: int = 1) -> list[dict[str, Any]]:
    """max |F_level − F_ideal| / W near the focus's vertical, per position and particle."""
    rng = np.random.default_rng(seed)
    rows = []
    for pmm in POSITIONS_MM:
        p = 1e-3 * np.array(pmm)
        ph = synthesize("focus", geom, p)
        phl = apply_level(geom, ph, level)
        zs = np.arange(p[2] - 2e-3, 0.0551, 1e-3)
        axis = np.stack([np.full(zs.size, p[0]), np.full(zs.size, p[1]), zs], axis=1)
        cyl = np.stack([p[0] + rng.uniform(-3e-3, 3e-3, 30), p[1] + rng.uniform(-3e-3, 3e-3, 30),
                        rng.uniform(p[2] - 2e-3, p[2] + 8e-3, 30)], axis=1)
        pts = np.vstack([axis, cyl])
        for part in _particles():
            model = make_force_model("partial-wave", part, rig.medium, geom.frequency_hz)
            w = part.net_weight_n(rig.medium)
            f_lvl = model.force(geom, phl, pts, amplitude)
            f_ideal = model.force(geom, ph, pts, amplitude * level)
            err = np.linalg.norm(f_lvl - f_ideal, axis=1) / w
            rows.append({"position_mm": pmm, "particle": part.label,
                         "max_dF_over_W_path": float(err[:zs.size].max()),
                         "max_dF_over_W_cylinder": float(err[zs.size:].max()),
                         "max_F_over_W": float(np.linalg.norm(f_ideal, axis=1).max() / w)})
    return rows


def equilibria(rig: RigConfig, geom: ArrayGeometry, amplitude: float, depths_mm: list[float],
               pressures_kpa: list[float], elastic: bool) -> list[dict[str, Any]]:
    """PDMS equilibria above a focus at each depth and focal pressure."""
    mats = [("fluid", PDMS)] + ([("elastic", PDMS_ELASTIC)] if elastic else [])
    rows = []
    for z in depths_mm:
        p = np.array([0.025, 0.025, 1e-3 * z])
        ph = synthesize("focus", geom, p)
        full = abs(pressure(geom, ph, p[None], amplitude)[0])
        for label, mat in mats:
            for d in (500e-6, 700e-6):
                model = make_force_model("partial-wave", Particle(mat, d), rig.medium,
                                         geom.frequency_hz)
                for pk in pressures_kpa:
                    a_eff = amplitude * min(1.0, 1e3 * pk / full)
                    eq, ok = find_equilibrium(geom, ph, p, model, a_eff, 8e-3)
                    k = model.stiffness(geom, ph, eq[None], a_eff)[0]
                    ok = bool(ok and np.all(k > 0))
                    rows.append({"depth_mm": z, "sphere": label, "diameter_um": d * 1e6,
                                 "pressure_kpa": pk, "element_pa_m": a_eff, "stable": ok,
                                 "height_mm": float(eq[2] - p[2]) * 1e3 if ok else None,
                                 "k_x_uN_m": float(k[0]) * 1e6 if ok else None,
                                 "k_z_uN_m": float(k[2]) * 1e6 if ok else None})
                print(f"z {z:4.1f} mm {label} {d * 1e6:.0f} µm: " + " ".join(
                    f"{r['pressure_kpa']:.0f}:" + (f"{r['height_mm']:+.2f}" if r["stable"]
                                                   else "—")
                    for r in rows[-len(pressures_kpa):]), flush=True)
    return rows


def vortex(rig: RigConfig, geom: ArrayGeometry, amplitude: float, depths_mm: list[float],
           levels_: list[float]) -> list[dict[str, Any]]:
    """PS equilibria above a charge-1 vortex at each depth and drive level."""
    rows = []
    for z in depths_mm:
        p = np.array([0.025, 0.025, 1e-3 * z])
        for d in (400e-6, 520e-6):
            model = make_force_model("partial-wave", Particle(PS, d), rig.medium,
                                     geom.frequency_hz)
            for lv in levels_:
                ph = synthesize("vortex", geom, p, {"level": lv})
                eq, ok = find_equilibrium(geom, ph, p, model, amplitude, 20e-3)
                k = model.stiffness(geom, ph, eq[None], amplitude)[0]
                ok = bool(ok and np.all(k > 0))
                rows.append({"depth_mm": z, "diameter_um": d * 1e6, "level": lv, "stable": ok,
                             "height_mm": float(eq[2] - p[2]) * 1e3 if ok else None,
                             "k_x_uN_m": float(k[0]) * 1e6 if ok else None,
                             "k_z_uN_m": float(k[2]) * 1e6 if ok else None})
            print(f"vortex z {z:4.1f} mm PS {d * 1e6:.0f} µm: " + " ".join(
                f"{r['level']:g}:" + (f"{r['height_mm']:+.2f} ({r['k_x_uN_m']:.0f}/"
                                      f"{r['k_z_uN_m']:.0f})" if r["stable"] else "—")
                for r in rows[-len(levels_):]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.drivelevel",
                                 description=__doc__.splitlines()[0] if __doc__ else "")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--level", type=float, default=0.04, help="level for the lobe/push checks")
    ap.add_argument("--depths", type=float, nargs="+", default=[25.0, 30.0, 35.0, 40.0, 45.0],
                    help="focus depths for the equilibria, mm")
    ap.add_argument("--pressures", type=float, nargs="+",
                    default=[35.0, 40.0, 43.0, 48.0, 53.0, 58.0, 63.0, 66.0, 70.0],
                    help="focal pressures for the equilibria, kPa")
    ap.add_argument("--vortex", action="store_true", help="also PS in a vortex vs its level")
    ap.add_argument("--vortex-depths", type=float, nargs="+", default=[30.0, 40.0, 46.0])
    ap.add_argument("--vortex-levels", type=float, nargs="+",
                    default=[0.09, 0.12, 0.135, 0.18, 0.25, 0.5, 1.0])
    ap.add_argument("--elastic", action="store_true", help="also PDMS as an elastic sphere")
    ap.add_argument("--skip", default="", help="comma list of parts to skip: levels,lobes,"
                    "push,equilibria")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not 0.0 < args.level <= 1.0:
        print(f"drivelevel: --level = {args.level}: must satisfy 0 < level ≤ 1", file=sys.stderr)
        return 2
    rig = load_rig(args.rig)
    geom = ArrayGeometry.from_rig(rig)
    amp = rig.array.source_pa_m
    skip = set(args.skip.split(","))
    doc: dict[str, Any] = {"source_pa_m": amp, "level": args.level,
                           "lobe_angle_deg": math.degrees(level_lobe_angle_rad(geom))}
    print(f"grating-equation lobe angle: {doc['lobe_angle_deg']:.2f}° (diagonals)")
    if "levels" not in skip:
        doc["levels"] = levels(geom, amp)
        for r in doc["levels"]:
            print(f"P {r['position_mm']} mm δ {r['delta_deg']:4.0f}°: |p|/|p_full| "
                  f"{r['ratio']:.5f}, cos δ {r['cos_delta']:.5f}, |p_checker|/|p_full| "
                  f"{r['checker_over_full']:.1e}")
    if "lobes" not in skip:
        doc["lobes"] = lobes(geom, amp, args.level)
        for r in doc["lobes"]:
            print(f"z {r['z_mm']:.0f} mm: lobe max {r['lobe_max_kpa']:.0f} kPa at "
                  f"{np.round(r['lobe_at_mm'], 1).tolist()} mm (predicted ±"
                  f"{r['predicted_offset_mm']:.1f} mm in x and y); ring maxima kPa "
                  + ", ".join(f"{k}: {v:.1f}" for k, v in r["ring_max_kpa"].items()))
    if "push" not in skip:
        doc["push"] = push(rig, geom, amp, args.level)
        for r in doc["push"]:
            print(f"P {r['position_mm']} mm {r['particle']}: max |ΔF|/W path "
                  f"{r['max_dF_over_W_path']:.4f}, cylinder {r['max_dF_over_W_cylinder']:.4f} "
                  f"(max |F|/W {r['max_F_over_W']:.1f})")
    if "equilibria" not in skip:
        doc["equilibria"] = equilibria(rig, geom, amp, args.depths, args.pressures, args.elastic)
    if args.vortex:
        doc["vortex"] = vortex(rig, geom, amp, args.vortex_depths, args.vortex_levels)
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
