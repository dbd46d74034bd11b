"""``python -m tools.holdmap --scenario FILE --json FILE [--rrd FILE]``: where in the
workspace does the planned trap catch and hold the scenario's particle (issue 17, part 2)?

For every position of a grid over the workspace's x-y footprint (``--radii`` mm from the
array axis along each of ``--azimuths`` degrees, those inside ``[workspace]``; at
``--depths`` mm), the trap the controller plans for the particle's contrast
(:func:`common.acoustics.plan.planned_trap`: PS under the partial-wave force → charge-1 vortex
at level 0.135), or ``--kind``/``--params``, is placed by the rest table
(:class:`common.acoustics.rest.RestCompensator`) so that the particle should rest on the
target, in the in-process twin (:class:`services.simulator.twin.Twin`, 1 kHz, no cameras):

- **hold**: released 1 mm above the target at −10 mm/s (as ``tools.twinhold``), 5 s;
- **catch**: released at ``--catch-from-mm`` (default the workspace's top, 50 mm) over the
  target at the particle's terminal velocity (:func:`tools.twinhold.terminal_speed_m_s`), for
  the fall time plus 4 s;

**held** = off the bottom and moved < 50 µm in the last second (``tools.twinhold``'s test).
Per position it reports the rest offset from the target (m, and lateral/vertical), the
stiffness K_a = −∂F_a/∂x_a at rest (N/m, the twin's own field through the force model),
the static equilibrium (:func:`common.acoustics.trapmetrics.find_equilibrium`, searched up to
20 mm above the trap centre) and, when not held, a reason: *fell* (reached the array face),
*pushed up* (left the workspace's top), *escaped sideways*, *circling* (in the water, still
moving), each with the static facts (lift F_z/W above the centre, K at the static
equilibrium).

``--variants JSON`` re-tries the positions the planned trap failed with other drives (e.g.
``[{"kind": "vortex", "params": {"level": 0.09}}, {"kind": "vortex", "params":
{"charge": 2, "level": 0.135}}]``; their rest tables are computed on first use, a few CPU-s).
``--carry X,Y,Z`` (mm, repeatable) carries a particle held at each such start to the axis at
the same depth (``--carry X,Y,Z:X2,Y2,Z2``: to that point instead) in trap steps of
``v · --carry-period-s`` at each of ``--carry-speeds`` mm/s
(the rest table re-places the trap at every step, as ``services/controller/carry.py`` does)
and reports whether it was kept, its largest lag and the drag-limited speed
(:func:`services.controller.carry.drag_limited_speed_m_s`) that the start's stiffness gives.

Prints one line per run as it finishes, a table at the end, writes ``--json`` and, with
``--rrd``, a Rerun recording of the map (targets coloured by outcome, rest points, lines
target → rest, the workspace box). ``--jobs`` worker processes (default 1; run under ``nice``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.acoustics.forcemodel import FORCE_MODELS, make_force_model
from common.acoustics.gorkov import MATERIALS
from common.acoustics.plan import contrast_of, planned_trap
from common.acoustics.rest import RestCompensator
from common.acoustics.trapmetrics import find_equilibrium
from common.acoustics.traps import drive_params, synthesize
from common.rig import RigConfig, load_rig
from services.controller.carry import drag_limited_speed_m_s
from services.controller.config import ControllerConfig
from services.simulator.scenario import load_scenario
from services.simulator.twin import Twin
from tools.twinhold import terminal_speed_m_s

HELD_MOVE_M = 5e-5  # held: moved less than this over the last second (tools.twinhold)
ZONE_M = 1.2e-3  # the controller's on-target zone (tools.twinhold --zone)
SIDEWAYS_M = 3e-3  # farther than this from the target's vertical: escaped sideways
UP_1MM = np.array([0.0, 0.0, 1e-3])  # a hold run starts 1 mm above the target (m)
ABOVE_M = 20e-3  # static equilibrium searched this far above the trap centre (rest.ABOVE_M)


@dataclass(frozen=True)
class Job:
    """One run: ``mode`` "hold", "catch" or "carry"; target (m); trap kind and params;
    for carry the end target (m), speed (m/s) and update period (s)."""

    mode: str
    target_m: tuple[float, float, float]
    kind: str
    params: dict[str, Any]
    label: str
    end_m: tuple[float, float, float] | None = None
    speed_m_s: float = 0.0
    period_s: float = 0.09


class Bench:
    """One twin, its rest tables and its force model (one per worker process)."""

    def __init__(self, rig: RigConfig, scenario: str, scenario_set: list[str]) -> None:
        self.rig = rig
        self.tw = Twin(rig, load_scenario(Path(scenario), rig,
                                          ["physics.dt_s=0.001", *scenario_set]))
        self.comp = RestCompensator(rig, self.tw.geom)
        # the rest table the loop places with: the particle's own material when it is a named
        # one, else the one the controller names for its contrast (rest_material_*)
        mat = self.tw.particle.material
        named = ControllerConfig().rest_material(contrast_of(mat, rig.medium))
        self.material = MATERIALS.get(mat.name) or MATERIALS[str(named)]
        self.model = make_force_model(self.tw.field.force_model, self.tw.particle,
                                      rig.medium, self.tw.geom.frequency_hz)
        self.weight_n = float(-self.tw.body.net_weight_n[2])
        self.v_terminal_m_s = terminal_speed_m_s(self.tw)

    def place(self, kind: str, params: dict[str, Any], target: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """(trap centre m, phases rad, synthesize params) that rest the particle on
        ``target`` by the rest table, applied to the twin."""
        centre = self.comp.centre_for_rest(kind, self.material, target, params=params or None)
        prm = drive_params(kind, self.tw.geom, centre, params, self.rig.array.source_pa_m)
        phases = synthesize(kind, self.tw.geom, centre, prm)
        self.tw.apply_phases(phases)
        return centre, phases, prm

    def stiffness(self, phases: np.ndarray, x: np.ndarray) -> np.ndarray:
        """K_a = −∂F_a/∂x_a (3,) N/m at ``x`` under the twin's element amplitude."""
        _, jac = self.model.force_and_jacobian(self.tw.geom, phases, x,
                                               self.tw.field.amplitude_pa_m)
        return -np.diag(jac)

    def statics(self, phases: np.ndarray, centre: np.ndarray, target: np.ndarray
                ) -> dict[str, Any]:
        """Static facts under the trap: the stable equilibrium (if any) up to 20 mm above the
        centre with its stiffness, and the largest F_z/W on the target's vertical from the
        centre to 20 mm above it (< 1: the trap cannot lift the particle there)."""
        amp = self.tw.field.amplitude_pa_m
        eq, ok = find_equilibrium(self.tw.geom, phases, centre, self.model, amp, ABOVE_M)
        zs = centre[2] + np.linspace(0.0, ABOVE_M, 81)
        pts = np.column_stack([np.full_like(zs, target[0]), np.full_like(zs, target[1]), zs])
        fz = self.model.force(self.tw.geom, phases, pts, amp)[:, 2]
        return {"static_stable": bool(ok), "static_eq_m": eq.tolist(),
                "static_k_n_m": self.stiffness(phases, eq).tolist(),
                "lift_max_over_w": float(np.max(fz) / self.weight_n)}

    def follow(self, seconds: float) -> tuple[np.ndarray, float, bool, bool]:
        """Step the twin ``seconds``; (final position m, motion over the last second m,
        on the bottom, left the workspace's top)."""
        tw = self.tw
        top = self.rig.workspace.max_m[2]
        tw.step(int((seconds - 1.0) / tw.dt_s))
        before = tw.truth().position_m.copy()
        tw.step(int(1.0 / tw.dt_s))
        t = tw.truth()
        return (t.position_m.copy(), float(np.linalg.norm(t.position_m - before)),
                t.on_bottom, bool(t.at_surface or t.position_m[2] > top + 2e-3))

    def run(self, job: Job) -> dict[str, Any]:
        """One hold, catch or carry run (module doc); returns its JSON row."""
        c0 = time.process_time()
        target = np.array(job.target_m)
        centre, phases, prm = self.place(job.kind, job.params, target)
        row: dict[str, Any] = {"mode": job.mode, "label": job.label, "kind": job.kind,
                               "params": job.params, "target_m": target.tolist(),
                               "centre_m": centre.tolist(), "level": float(prm.get("level", 1))}
        if job.mode == "carry":
            assert job.end_m is not None
            row.update(self.carry(job, target, np.array(job.end_m)))
            row["cpu_s"] = time.process_time() - c0
            return row
        if job.mode == "hold":
            start, vz, seconds = target + UP_1MM, -0.01, 5.0
        else:
            top = self.rig.workspace.max_m[2] if job.end_m is None else job.end_m[2]
            start = np.array([target[0], target[1], top])
            vz = -self.v_terminal_m_s
            seconds = (top - target[2]) / self.v_terminal_m_s + 4.0
        self.tw.drop(start, np.array([0.0, 0.0, vz]))
        final, moved, bottom, up = self.follow(seconds)
        off = final - target
        held = (not bottom) and moved < HELD_MOVE_M
        row.update({"start_m": start.tolist(), "seconds": seconds, "final_m": final.tolist(),
                    "held": held, "moved_last_s_m": moved,
                    "rest_offset_m": off.tolist(), "rest_distance_m": float(np.linalg.norm(off)),
                    "rest_lateral_m": float(np.hypot(off[0], off[1])),
                    "on_target": held and float(np.linalg.norm(off)) <= ZONE_M,
                    "k_rest_n_m": self.stiffness(phases, final).tolist()})
        row.update(self.statics(phases, centre, target))
        row["reason"] = "" if held else reason(row, bottom, up)
        row["cpu_s"] = time.process_time() - c0
        return row

    def carry(self, job: Job, start: np.ndarray, end: np.ndarray) -> dict[str, Any]:
        """Hold at ``start`` (3 s), then move the target towards ``end`` in steps of
        speed × period, re-placing the trap each step; settle 3 s at the end."""
        tw = self.tw
        tw.drop(start + UP_1MM, np.array([0.0, 0.0, -0.01]))
        tw.step(int(3.0 / tw.dt_s))
        k0 = self.stiffness(self.tw.field.phases, tw.truth().position_m)
        offset0 = tw.truth().position_m - start
        length = float(np.linalg.norm(end - start))
        n_steps = max(1, math.ceil(length / (job.speed_m_s * job.period_s)))
        per = round(job.period_s / tw.dt_s)
        lag = 0.0
        for i in range(1, n_steps + 1):
            tgt = start + (end - start) * min(1.0, i / n_steps)
            self.place(job.kind, job.params, tgt)
            for _ in range(per):
                tw.step(1)
                t = tw.truth()
                if t.on_bottom:
                    break
                lag = max(lag, float(np.linalg.norm(t.position_m - tgt - offset0)))
            if tw.truth().on_bottom:
                break
        final, moved, bottom, up = self.follow(3.0)
        off = final - end
        kept = (not bottom) and (not up) and moved < HELD_MOVE_M and float(
            np.linalg.norm(off)) < 2 * ZONE_M
        med = self.rig.medium
        k_lat = float(min(k0[0], k0[1]))
        return {"end_m": end.tolist(), "speed_m_s": job.speed_m_s, "period_s": job.period_s,
                "step_m": length / n_steps, "kept": kept, "max_lag_m": lag,
                "final_m": final.tolist(), "end_distance_m": float(np.linalg.norm(off)),
                "k_start_n_m": k0.tolist(),
                "drag_limit_m_s_at_0p3mm": drag_limited_speed_m_s(
                    max(k_lat, 0.0), 3e-4, self.tw.particle.diameter_m, med.density_kg_m3,
                    med.viscosity_pa_s)}


def reason(row: dict[str, Any], bottom: bool, up: bool) -> str:
    """Why a run was not held, from where it ended and the trap's statics."""
    k = row["static_k_n_m"]
    facts = (f"lift max {row['lift_max_over_w']:.2f} W above the centre; static "
             + (f"equilibrium stable, K {k[0] * 1e6:.0f}/{k[1] * 1e6:.0f}/{k[2] * 1e6:.0f} µN/m"
                if row["static_stable"] else
                f"equilibrium none (last K {k[0] * 1e6:.0f}/{k[1] * 1e6:.0f}/"
                f"{k[2] * 1e6:.0f} µN/m)"))
    if bottom:
        what = "fell to the array"
    elif up:
        what = "pushed up out of the workspace"
    elif row["rest_offset_m"][2] < -SIDEWAYS_M:
        what = "fell through the trap (still sinking)"
    elif row["rest_lateral_m"] > SIDEWAYS_M:
        what = "escaped sideways"
    else:
        what = "circling/drifting"
    return f"{what}: {facts}"


_BENCH: Bench | None = None


def _init(rig: RigConfig, scenario: str, scenario_set: list[str]) -> None:
    global _BENCH
    _BENCH = Bench(rig, scenario, scenario_set)


def _work(job: Job) -> dict[str, Any]:
    assert _BENCH is not None
    return _BENCH.run(job)


def footprint_targets(rig: RigConfig, radii_mm: list[float], azimuths_deg: list[float],
                      depths_mm: list[float], corners: bool = False,
                      points_mm: list[tuple[float, float]] | None = None
                      ) -> list[tuple[str, np.ndarray]]:
    """(label, target m) at each radius along each azimuth from the array axis, at each depth,
    kept when inside the workspace (r = 0 once per depth); with ``corners`` also the four
    corners of the workspace's x-y footprint, and each (x, y) of ``points_mm``."""
    axis = np.array([rig.array.nx, rig.array.ny]) * rig.array.pitch_m / 2
    lo, hi = np.asarray(rig.workspace.min_m), np.asarray(rig.workspace.max_m)
    extra = [tuple(1e-3 * np.asarray(p)) for p in (points_mm or [])]
    if corners:
        extra += [(x, y) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]
    out = []
    for z in depths_mm:
        for x, y in extra:
            d = np.array([x, y]) - axis
            out.append((f"({1e3 * x:g}, {1e3 * y:g}) r{1e3 * np.hypot(*d):.1f} z{z:g}",
                        np.array([x, y, 1e-3 * z])))
        for r in radii_mm:
            for az in ([0.0] if r == 0 else azimuths_deg):
                xy = axis + 1e-3 * r * np.array([math.cos(math.radians(az)),
                                                 math.sin(math.radians(az))])
                p = np.array([xy[0], xy[1], 1e-3 * z])
                if np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9):
                    out.append((f"r{r:g}@{az:g}° z{z:g}", p))
    return out


def line(row: dict[str, Any]) -> str:
    """One progress line."""
    t = np.array(row["target_m"]) * 1e3
    head = (f"{row['mode']:5s} {row['kind']}{json.dumps(row['params'])} "
            f"({t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}) mm")
    if row["mode"] == "carry":
        return (f"{head} → {np.round(np.array(row['end_m']) * 1e3, 1).tolist()} at "
                f"{row['speed_m_s'] * 1e3:.1f} mm/s: {'kept' if row['kept'] else 'LOST'}, max "
                f"lag {row['max_lag_m'] * 1e3:.2f} mm, {row['cpu_s']:.1f} CPU-s")
    k = np.array(row["k_rest_n_m"]) * 1e6
    return (f"{head}: {'held' if row['held'] else 'NOT held'}, rest offset "
            f"{np.round(np.array(row['rest_offset_m']) * 1e3, 2).tolist()} mm, K "
            f"{k[0]:.0f}/{k[1]:.0f}/{k[2]:.0f} µN/m, {row['cpu_s']:.1f} CPU-s"
            + (f" — {row['reason']}" if row["reason"] else ""))


def table(rows: list[dict[str, Any]]) -> str:
    """The map as text: one line per position, hold and catch side by side."""
    by: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for r in rows:
        if r["mode"] in ("hold", "catch"):
            by.setdefault((r["label"], json.dumps([r["kind"], r["params"]])), {})[r["mode"]] = r
    out = ["position (x, y, z mm)        trap                         hold  offset(mm)  "
           "K_lat/K_z µN/m  catch  offset(mm)"]
    for (_, trap), d in by.items():
        h, c = d.get("hold"), d.get("catch")
        ref = h or c
        assert ref is not None
        t = np.round(np.array(ref["target_m"]) * 1e3, 1).tolist()

        def cell(r: dict[str, Any] | None) -> tuple[str, str]:
            if r is None:
                return "-", "-"
            return ("yes" if r["held"] else "NO"), f"{r['rest_distance_m'] * 1e3:.2f}"
        hs, ho = cell(h)
        cs, co = cell(c)
        k = np.array(ref["k_rest_n_m"]) * 1e6
        out.append(f"{t!s:28s} {trap[:28]:28s} {hs:5s} {ho:10s}  "
                   f"{min(k[0], k[1]):5.0f}/{k[2]:5.0f}    {cs:6s} {co}")
    return "\n".join(out)


def log_rerun(doc: dict[str, Any], path: Path) -> None:
    """The map in a Rerun recording (mm): targets coloured held+caught (green), held only
    (yellow), caught only (orange), neither (red); rest points and target → rest lines per
    mode; carries as lines; the workspace box."""
    import rerun as rr

    rec = rr.RecordingStream("acoustrap_holdmap")
    rec.save(str(path))
    lo, hi = (np.asarray(doc["workspace_m"][i]) * 1e3 for i in (0, 1))
    rec.log("holdmap/workspace", rr.Boxes3D(centers=[(lo + hi) / 2], half_sizes=[(hi - lo) / 2],
                                             colors=[(120, 120, 120)]), static=True)
    groups: dict[str, dict[str, dict[str, Any]]] = {}
    for r in doc["rows"]:
        if r["mode"] in ("hold", "catch"):
            key = f"{r['kind']}_{'_'.join(f'{k}{v}' for k, v in r['params'].items())}"
            groups.setdefault(key, {}).setdefault(r["label"], {})[r["mode"]] = r
    for key, by in groups.items():
        pts, cols, labels = [], [], []
        for label, d in by.items():
            ref = d.get("hold") or d.get("catch")
            assert ref is not None
            h = d.get("hold", {}).get("held", False)
            c = d.get("catch", {}).get("held", False)
            pts.append(np.array(ref["target_m"]) * 1e3)
            cols.append((40, 200, 60) if h and c else (230, 210, 40) if h else
                        (240, 140, 30) if c else (220, 40, 40))
            labels.append(f"{label} hold {'yes' if h else 'no'} catch {'yes' if c else 'no'}")
        base = f"holdmap/{key}"
        rec.log(f"{base}/targets", rr.Points3D(pts, colors=cols, labels=labels, radii=0.35),
                static=True)
        for mode in ("hold", "catch"):
            rows = [d[mode] for d in by.values() if mode in d]
            if not rows:
                continue
            fin = [np.array(r["final_m"]) * 1e3 for r in rows]
            tgt = [np.array(r["target_m"]) * 1e3 for r in rows]
            rec.log(f"{base}/{mode}/rest", rr.Points3D(fin, radii=0.2), static=True)
            rec.log(f"{base}/{mode}/offset", rr.LineStrips3D(
                [[a, b] for a, b in zip(tgt, fin, strict=True)]), static=True)
    for i, r in enumerate(x for x in doc["rows"] if x["mode"] == "carry"):
        rec.log(f"holdmap/carry/{i}", rr.LineStrips3D(
            [[np.array(r["target_m"]) * 1e3, np.array(r["end_m"]) * 1e3]],
            colors=[(40, 200, 60) if r["kept"] else (220, 40, 40)],
            labels=[f"{r['speed_m_s'] * 1e3:.1f} mm/s {'kept' if r['kept'] else 'lost'}"]),
            static=True)
    rec.flush()


def build_jobs(args: argparse.Namespace, rig: RigConfig, kind: str,
               params: dict[str, Any]) -> list[Job]:
    """The hold and catch runs of the grid, then the carries."""
    jobs: list[Job] = []
    catch_top = None if args.catch_from_mm is None else (0.0, 0.0, 1e-3 * args.catch_from_mm)
    points = [tuple(float(v) for v in t.split(",")) for t in args.points]
    for label, p in footprint_targets(rig, args.radii, args.azimuths, args.depths,
                                      args.corners, points):
        t = (float(p[0]), float(p[1]), float(p[2]))
        for mode in args.modes:
            jobs.append(Job(mode, t, kind, params, label, end_m=catch_top if mode == "catch"
                            else None))
    axis = np.array([rig.array.nx, rig.array.ny]) * rig.array.pitch_m / 2
    for text in args.carry:
        start_text, _, end_text = text.partition(":")
        x, y, z = (1e-3 * float(v) for v in start_text.split(","))
        end = ((float(axis[0]), float(axis[1]), z) if not end_text
               else tuple(1e-3 * float(v) for v in end_text.split(",")))
        for v in args.carry_speeds:
            jobs.append(Job("carry", (x, y, z), kind, params, f"carry {text}",
                            end_m=end, speed_m_s=1e-3 * v, period_s=args.carry_period_s))
    return jobs


def run_jobs(jobs: list[Job], rig: RigConfig, args: argparse.Namespace
             ) -> list[dict[str, Any]]:
    """Run ``jobs`` on ``args.jobs`` processes (1: in this one), printing each as it ends."""
    rows: list[dict[str, Any]] = []
    init = (rig, args.scenario, args.scenario_set)
    if args.jobs <= 1:
        _init(*init)
        results = map(_work, jobs)
        for i, row in enumerate(results, 1):
            rows.append(row)
            print(f"[{i}/{len(jobs)}] {line(row)}", flush=True)
        return rows
    with ProcessPoolExecutor(args.jobs, initializer=_init, initargs=init) as ex:
        for i, row in enumerate(ex.map(_work, jobs), 1):
            rows.append(row)
            print(f"[{i}/{len(jobs)}] {line(row)}", flush=True)
    return rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The whole map (and variants, carries); returns the JSON document."""
    rig = load_rig(args.rig)
    if args.force_model:
        rig = replace(rig, array=replace(rig.array, force_model=args.force_model))
    probe = Bench(rig, args.scenario, args.scenario_set)
    kind, params = (args.kind, json.loads(args.params)) if args.kind else planned_trap(
        contrast_of(probe.material, rig.medium), rig.array.force_model)
    c0 = time.process_time()
    rows = run_jobs(build_jobs(args, rig, kind, params), rig, args)
    variants = json.loads(args.variants) if args.variants else []
    failed = [r for r in rows if r["mode"] in ("hold", "catch") and not r["held"]]
    vjobs = [Job(r["mode"], tuple(r["target_m"]), v["kind"], v.get("params", {}), r["label"],
                 end_m=None if r["mode"] == "hold" or args.catch_from_mm is None else
                 (0.0, 0.0, 1e-3 * args.catch_from_mm))
             for v in variants for r in failed]
    if vjobs:
        print(f"variants: {len(variants)} drive(s) at the {len(failed)} failed run(s)")
        rows += run_jobs(vjobs, rig, args)
    return {"scenario": args.scenario, "particle": {
                "material": probe.material.name, "diameter_m": probe.tw.particle.diameter_m},
            "kind": kind, "params": params, "force_model": rig.array.force_model,
            "workspace_m": [list(rig.workspace.min_m), list(rig.workspace.max_m)],
            "terminal_speed_m_s": probe.v_terminal_m_s, "net_weight_n": probe.weight_n,
            "rows": rows, "cpu_s_parent": time.process_time() - c0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.holdmap",
                                 description=__doc__.splitlines()[0] if __doc__ else "")
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--rig", default=None)
    ap.add_argument("--force-model", default=None, choices=FORCE_MODELS)
    ap.add_argument("--scenario-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--kind", default="", help="trap kind (default: the planned one)")
    ap.add_argument("--params", default="{}", help="drive params JSON with --kind")
    ap.add_argument("--radii", type=float, nargs="*", default=[0, 4, 8, 12, 16, 20],
                    help="mm from the array axis")
    ap.add_argument("--azimuths", type=float, nargs="+", default=[0, 90, 45, 180, 225],
                    help="degrees from +x")
    ap.add_argument("--depths", type=float, nargs="+", default=[30.0, 37.5, 45.0], help="mm")
    ap.add_argument("--corners", action="store_true",
                    help="also the four corners of the workspace's x-y footprint")
    ap.add_argument("--points", action="append", default=[], metavar="X,Y",
                    help="also this x-y position (mm; repeatable)")
    ap.add_argument("--modes", nargs="+", default=["hold", "catch"], choices=["hold", "catch"])
    ap.add_argument("--catch-from-mm", type=float, default=None,
                    help="release height of a catch (default: the workspace's top)")
    ap.add_argument("--variants", default="", help="JSON list of {kind, params} for failures")
    ap.add_argument("--carry", action="append", default=[], metavar="X,Y,Z[:X,Y,Z]",
                    help="carry from this held point (mm) to the axis at its depth, or to "
                         "the point after ':'")
    ap.add_argument("--carry-speeds", type=float, nargs="+", default=[1.0, 3.0, 10.0],
                    help="mm/s")
    ap.add_argument("--carry-period-s", type=float, default=0.09,
                    help="one trap step per this period (t_trans, ~11 POH/s)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", required=True, type=Path)
    ap.add_argument("--rrd", type=Path, default=None)
    args = ap.parse_args(argv)
    doc = run(args)
    print(table(doc["rows"]))
    for mode in ("hold", "catch"):
        rs = [r for r in doc["rows"] if r["mode"] == mode and r["kind"] == doc["kind"]
              and r["params"] == doc["params"]]
        if rs:
            print(f"{mode}: {sum(r['held'] for r in rs)}/{len(rs)} held")
    args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    if args.rrd:
        log_rerun(doc, args.rrd)
        print(f"rerun recording: {args.rrd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
