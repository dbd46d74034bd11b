"""``python -m tools.twinhold --scenario FILE [--kind K] [--force-model M] --json FILE``: where
does the twin hold a particle, without the loop?

For each target on a grid (the i-th of the n ``--radii`` mm from the array axis at azimuth
360° i/n, at ``--depths`` mm), the trap ``--kind`` is placed by the rest table
(:class:`common.acoustics.rest.RestCompensator`, the rig's force model or ``--force-model``)
so that the scenario's particle should rest on the target; the particle is released 1 mm
above the target at −10 mm/s into the in-process twin (:class:`services.simulator.twin.Twin`,
1 kHz physics, the same force model, no cameras) and followed for ``--seconds``. A drop counts
as **held** when the particle is off the bottom and moved less than 50 µm over the last second;
**on target** when it is also within ``--zone`` mm of the target (the controller's zone). The
physics alone: no localisation, latency or re-placement (``tools.trials`` measures those).

``--planned`` takes the trap kind and drive the controller would place for the particle's
contrast under the force model (:mod:`common.acoustics.plan`: e.g. PDMS under the partial-wave
force gets a focus at ``pressure_pa`` 53 kPa); ``--params JSON`` gives drive parameters by
hand (``level``, ``pressure_pa``; :mod:`common.acoustics.traps`). The rest table and the
pressure → level conversion use the rig's element amplitude (the planning model), the twin
the scenario's (``--scenario-set array.amplitude_scale=0.7`` studies an array that is weaker
than planned). ``--drop-mm H --vz terminal`` releases the particle H mm above the target at
its terminal velocity (F_drag(v) = W, Schiller-Naumann) instead of 1 mm at −10 mm/s: a falling
particle arriving at the trap.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.acoustics.forcemodel import FORCE_MODELS
from common.acoustics.gorkov import MATERIALS
from common.acoustics.plan import contrast_of, planned_trap
from common.acoustics.rest import RestCompensator
from common.acoustics.traps import TRAP_KINDS, drive_params, synthesize
from common.rig import load_rig
from services.simulator.scenario import load_scenario
from services.simulator.twin import Twin


def terminal_speed_m_s(tw: Twin) -> float:
    """The particle's settling speed (m/s, > 0 sinking): β(v) v = W with the twin's
    Schiller-Naumann drag β (fixed point, converges in a few iterations at Re ≲ 20)."""
    w = float(-tw.body.net_weight_n[2])
    v = 0.0
    for _ in range(50):
        v = w / tw.body.drag_coefficient_n_s_m(v)
    return v


def run(args: argparse.Namespace) -> dict[str, object]:
    """Every drop of the grid; returns the JSON document."""
    rig = load_rig(args.rig)
    if args.force_model:
        rig = replace(rig, array=replace(rig.array, force_model=args.force_model))
    tw = Twin(rig, load_scenario(Path(args.scenario), rig,
                                 ["physics.dt_s=0.001", *args.scenario_set]))
    comp = RestCompensator(rig, tw.geom)
    material = MATERIALS[tw.particle.material.name]
    kind = args.kind
    params: dict[str, float] = json.loads(args.params) if args.params else {}
    if args.planned:
        kind, params = planned_trap(contrast_of(material, rig.medium), rig.array.force_model)
    vz = -terminal_speed_m_s(tw) if args.vz == "terminal" else float(args.vz)
    axis = np.array([rig.array.nx, rig.array.ny]) * rig.array.pitch_m / 2
    rows = []
    for z_mm in args.depths:
        for i, r_mm in enumerate(args.radii):
            az = 2.0 * math.pi * i / max(1, len(args.radii))
            target = np.array([axis[0] + 1e-3 * r_mm * math.cos(az),
                               axis[1] + 1e-3 * r_mm * math.sin(az), 1e-3 * z_mm])
            centre = comp.centre_for_rest(kind, material, target, params=params or None)
            prm = drive_params(kind, tw.geom, centre, params, rig.array.source_pa_m)
            tw.apply_phases(synthesize(kind, tw.geom, centre, prm))
            tw.drop(target + np.array([0.0, 0.0, 1e-3 * args.drop_mm]), np.array([0.0, 0.0, vz]))
            c0 = time.process_time()
            tw.step(int((args.seconds - 1.0) / tw.dt_s))
            before = tw.truth().position_m.copy()
            tw.step(int(1.0 / tw.dt_s))
            t = tw.truth()
            held = (not t.on_bottom) and float(np.linalg.norm(t.position_m - before)) < 5e-5
            dev = float(np.linalg.norm(t.position_m - target))
            rows.append({
                "target_m": target.tolist(), "radius_mm": r_mm, "centre_m": centre.tolist(),
                "level": float(prm.get("level", 1.0)),
                "final_m": t.position_m.tolist(), "held": held,
                "on_target": held and dev <= 1e-3 * args.zone, "deviation_m": dev,
                "cpu_s": time.process_time() - c0,
            })
            print(f"z {z_mm:5.1f} mm, r {r_mm:4.1f} mm: {'held' if held else 'not held'}, "
                  f"{dev * 1e3:.3f} mm from the target, rests at "
                  f"{np.round(t.position_m * 1e3, 2).tolist()} mm", flush=True)
    return {"scenario": args.scenario, "kind": kind, "params": params,
            "force_model": rig.array.force_model, "source_pa_m": rig.array.source_pa_m,
            "amplitude_scale": tw.scenario.array.amplitude_scale, "drop_mm": args.drop_mm,
            "vz_m_s": vz, "seconds": args.seconds, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.twinhold",
                                 description=__doc__.splitlines()[0] if __doc__ else "")
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--kind", default="vortex", choices=sorted(TRAP_KINDS))
    ap.add_argument("--force-model", default=None, choices=FORCE_MODELS,
                    help="default: the rig's array.force_model")
    ap.add_argument("--planned", action="store_true",
                    help="the controller's trap and drive for the particle's contrast")
    ap.add_argument("--params", default="", help="drive parameters as JSON (level, pressure_pa)")
    ap.add_argument("--scenario-set", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override, e.g. array.amplitude_scale=0.7 (repeatable)")
    ap.add_argument("--drop-mm", type=float, default=1.0, help="release height above the target")
    ap.add_argument("--vz", default="-0.01", help="release speed m/s, or 'terminal'")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--depths", type=float, nargs="+", default=[30.0, 37.5, 45.0], help="mm")
    ap.add_argument("--radii", type=float, nargs="+", default=[0.0, 4.0, 8.0, 8.0], help="mm")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--zone", type=float, default=1.2, help="on-target radius, mm")
    ap.add_argument("--json", required=True, type=Path)
    args = ap.parse_args(argv)
    if args.seconds < 2.0:
        print(f"twinhold: --seconds = {args.seconds}: must be ≥ 2", file=sys.stderr)
        return 2
    doc = run(args)
    rows = doc["rows"]
    assert isinstance(rows, list)
    held = sum(r["held"] for r in rows)
    on = sum(r["on_target"] for r in rows)
    print(f"held {held}/{len(rows)}, on target {on}/{len(rows)}")
    args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
