"""``python -m tools.holo``: write the phase-only hologram of one trap as a .npy file.

    python -m tools.holo --trap octahedron --at 25,25,40 --unit mm --out octa.npy

The file holds the ny × nx phases in radians (float64, [iy, ix] = element order
i = iy * nx + ix, see :mod:`common.acoustics.geometry`). ``--param name=value`` passes trap
parameters (numbers, or JSON for lists, e.g. ``--param 'nulls_m=[[0,0,0]]'``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common.acoustics import TRAP_KINDS, ArrayGeometry, TrapError, pressure, synthesize
from common.rig import ConfigError, load_rig

UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}


def parse_point(text: str, unit: str) -> np.ndarray:
    """'X,Y,Z' in ``unit`` -> (3,) metres; errors name the flag and the value."""
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError as exc:
        raise ValueError(f"--at {text!r}: expected three numbers X,Y,Z") from exc
    if len(vals) != 3:
        raise ValueError(f"--at {text!r}: expected three numbers X,Y,Z, got {len(vals)}")
    return np.array(vals) * UNITS[unit]


def parse_param(text: str) -> tuple[str, Any]:
    """'name=value' with value read as JSON (numbers, lists, strings fall back to text)."""
    if "=" not in text:
        raise ValueError(f"--param {text!r}: expected name=value")
    name, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return name.strip(), value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.holo", description=__doc__.splitlines()[0])
    ap.add_argument("--trap", required=True, choices=list(TRAP_KINDS))
    ap.add_argument("--at", required=True, help="trap position X,Y,Z in {C_T}")
    ap.add_argument("--unit", default="m", choices=list(UNITS), help="unit of --at (default m)")
    ap.add_argument("--out", required=True, help="output .npy file")
    ap.add_argument("--param", action="append", default=[], help="trap parameter name=value")
    ap.add_argument("--rig", default=None, help="rig TOML (default: the paper's rig)")
    args = ap.parse_args(argv)
    try:
        rig = load_rig(args.rig)
        geom = ArrayGeometry.from_rig(rig)
        pos = parse_point(args.at, args.unit)
        params = dict(parse_param(p) for p in args.param)
        phases = synthesize(args.trap, geom, pos, params)
    except (ValueError, ConfigError, TrapError) as exc:
        print(f"holo: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    np.save(out, geom.as_grid(phases).astype(np.float64))
    p_centre = abs(pressure(geom, phases, pos)[0])
    where = "inside" if rig.in_workspace(pos.tolist()) else "OUTSIDE"
    print(
        f"{args.trap} at {np.round(pos * 1e3, 3).tolist()} mm ({where} the workspace): "
        f"{geom.ny}x{geom.nx} phases -> {out}; |p| at the trap centre {p_centre / 1e3:.1f} kPa "
        f"(source_pa_m = {geom.source_pa_m})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
