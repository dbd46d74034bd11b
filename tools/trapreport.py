"""``python -m tools.trapreport --json FILE --png DIR``: does each trap hold each particle?

For every trap kind × particle (PS 400 µm, PS 520 µm, PDMS 500 µm, PDMS 700 µm) × force model
(``--force-models``, default both: ``gorkov``, valid for ka ≪ 1 only, and ``partial-wave``,
valid at these particles' ka = 2-3.4; docs/acoustics.md §2, §9) at a grid of positions over
``rig.workspace`` (``--grid`` per axis, corners included), side by side:

- holds: a stable equilibrium under gravity within 2 mm of the commanded position (it may lie
  off the trap's centre: e.g. PS beside a focus, PDMS in a lobe of a twin trap) or, failing
  that, under the partial-wave force, one found from the lowest axially stable point up to
  ``--above`` mm above the command (that force lifts these spheres well above a focus or vortex;
  :func:`common.acoustics.trapmetrics.find_equilibrium`);
- stiffness K_x, K_y, K_z = −∂F_a/∂x_a at the commanded point (N/m; in the table) and at the
  equilibrium under gravity (JSON ``stiffness_n_m``, only where the particle is held);
- equilibrium offset from the commanded position (Newton on F_acoustic − W e_z = 0; where
  the particle is not held, the last iterate, shown as "-" in the table);
- lift = peak upward acoustic force on the line below the commanded point / net weight;
- |p| at the commanded point and at the trap's foci (octahedron vertices; the focus itself;
  the ring maximum of vortex and twin).

``--params JSON`` drives every trap with those parameters (``level``, or a focus's
``pressure_pa``: :func:`common.acoustics.traps.drive_params`, at the report's element amplitude),
e.g. ``--kinds focus --params '{"pressure_pa": 53000}'`` for the planned PDMS focus
(docs/acoustics.md §9.9).

Writes the JSON, prints the headline table (the workspace centre) and a summary, and, with
``--png``, pressure-amplitude slices XOY and XOZ through the trap at the workspace centre for
every kind (like the paper's Figs. 3-4), drawn with OpenCV.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.acoustics import (
    PDMS,
    PS,
    TRAP_KINDS,
    ArrayGeometry,
    Particle,
    pressure,
    synthesize,
)
from common.acoustics.forcemodel import FORCE_MODELS, ForceModel, make_force_model
from common.acoustics.rest import ABOVE_M
from common.acoustics.trapmetrics import assess_hold
from common.acoustics.traps import (
    PAPER_OCTAHEDRON_DIAMETER_M,
    TrapError,
    drive_params,
    octahedron_vertices,
    tuned_octahedron,
)
from common.rig import RigConfig, load_rig

PARTICLES = [
    Particle(PS, 400e-6),
    Particle(PS, 520e-6),
    Particle(PDMS, 500e-6),
    Particle(PDMS, 700e-6),
]


def foci_points(kind: str, pos: np.ndarray) -> np.ndarray:
    """Where the trap's high-pressure lobes are meant to be (for |p| at the foci)."""
    if kind == "focus":
        return pos[None, :]
    if kind in ("octahedron", "octahedron-paper", "ib"):
        d = tuned_octahedron(pos[2])[0] if kind == "octahedron" else PAPER_OCTAHEDRON_DIAMETER_M
        return octahedron_vertices(pos, d)
    # vortex, twin: search the ring around the axis in the trap's plane
    r = np.linspace(0.15e-3, 0.9e-3, 16)
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)
    return (pos[None, None, :] + r[None, :, None] * dirs[:, None, :]).reshape(-1, 3)


def evaluate(
    rig: RigConfig,
    geom: ArrayGeometry,
    kind: str,
    pos: np.ndarray,
    models: list[ForceModel],
    amplitude: float | None = None,
    above_m: float = 0.0,
    params: dict[str, Any] | None = None,
) -> tuple[list[dict[str, Any]], float]:
    """Every model (one per particle and force model) for one trap driven with ``params``
    at one position at element amplitude ``amplitude`` (Pa·m; None: the rig's); returns
    (rows, synthesis time s)."""
    t0 = time.perf_counter()
    prm = drive_params(kind, geom, pos, params, geom.source_pa_m if amplitude is None
                       else amplitude)
    phases = synthesize(kind, geom, pos, prm)
    t_synth = time.perf_counter() - t0
    p_c = float(abs(pressure(geom, phases, pos, amplitude)[0]))
    p_f = np.abs(pressure(geom, phases, foci_points(kind, pos), amplitude))
    if kind in ("vortex", "twin"):
        p_f = np.array([p_f.max()])
    rows = []
    for model in models:
        part = model.particle
        # Gor'kov has no travelling-wave force: its equilibria lie within 2 mm (rest.ABOVE_M)
        r = assess_hold(geom, phases, pos, model, amplitude,
                        above_m if model.name == "partial-wave" else ABOVE_M[model.name])
        assert r.stiffness_command_n_m is not None
        k_cmd = r.stiffness_command_n_m
        rows.append(
            {
                "kind": kind,
                "particle": part.label,
                "model": model.name,
                "position_m": [float(v) for v in pos],
                "holds": r.holds,
                "stiffness_commanded_n_m": [float(v) for v in k_cmd],
                "stiffness_n_m": [float(v) for v in r.stiffness_n_m] if r.holds else None,
                "equilibrium_offset_m": [float(v) for v in r.offset_m],
                "lift_ratio": r.lift_ratio,
                "net_weight_n": part.net_weight_n(rig.medium),
                "p_centre_pa": p_c,
                "p_foci_pa": [float(v) for v in p_f],
            }
        )
    return rows, t_synth


# -- pictures ----------------------------------------------------------------------------
def _panel(
    mag_kpa: np.ndarray,
    extent_mm: tuple[float, float, float, float],
    vmax: float,
    xlabel: str,
    ylabel: str,
    title: str,
    scale: int = 5,
) -> np.ndarray:
    """One slice as a BGR image with axes, ticks (mm) and a title. ``mag_kpa[row, col]`` has
    rows along the vertical axis (increasing upwards) and columns along the horizontal."""
    img = np.clip(mag_kpa / vmax, 0, 1)
    img8 = (np.flipud(img) * 255).astype(np.uint8)
    img8 = cv2.resize(
        img8, (img8.shape[1] * scale, img8.shape[0] * scale), interpolation=cv2.INTER_CUBIC
    )
    col = cv2.applyColorMap(img8, cv2.COLORMAP_JET)
    h, w = col.shape[:2]
    ml, mb, mt, mr = 70, 55, 35, 15
    canvas = np.full((h + mt + mb, w + ml + mr, 3), 255, np.uint8)
    canvas[mt : mt + h, ml : ml + w] = col
    font = cv2.FONT_HERSHEY_SIMPLEX
    x0, x1, y0, y1 = extent_mm
    for v in np.arange(np.ceil(x0), np.floor(x1) + 1e-9, 1.0 if x1 - x0 <= 8 else 2.0):
        px = ml + round((v - x0) / (x1 - x0) * (w - 1))
        cv2.line(canvas, (px, mt + h), (px, mt + h + 5), (0, 0, 0), 1)
        cv2.putText(canvas, f"{v:g}", (px - 12, mt + h + 20), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for v in np.arange(np.ceil(y0), np.floor(y1) + 1e-9, 1.0 if y1 - y0 <= 8 else 2.0):
        py = mt + h - 1 - round((v - y0) / (y1 - y0) * (h - 1))
        cv2.line(canvas, (ml - 5, py), (ml, py), (0, 0, 0), 1)
        cv2.putText(canvas, f"{v:g}", (ml - 45, py + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        canvas, xlabel, (ml + w // 2 - 30, mt + h + 45), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    cv2.putText(canvas, ylabel, (5, mt - 10), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (ml, 20), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def _colourbar(height: int, vmax: float) -> np.ndarray:
    bar = np.linspace(255, 0, height - 90).astype(np.uint8)[:, None].repeat(20, axis=1)
    col = cv2.applyColorMap(bar, cv2.COLORMAP_JET)
    canvas = np.full((height, 110, 3), 255, np.uint8)
    canvas[35 : 35 + col.shape[0], 10:30] = col
    font = cv2.FONT_HERSHEY_SIMPLEX
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = 35 + round((1 - frac) * (col.shape[0] - 1))
        cv2.putText(canvas, f"{frac * vmax:.0f}", (34, y + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "|p| kPa", (5, 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def slices_png(
    geom: ArrayGeometry, kind: str, pos: np.ndarray, out: Path, step_m: float = 1e-4,
    params: dict[str, Any] | None = None,
) -> dict[str, float]:
    """XOY and XOZ slices of |p| through ``pos`` for ``kind`` (driven with ``params``);
    writes ``out``; returns peaks."""
    phases = synthesize(kind, geom, pos, drive_params(kind, geom, pos, params,
                                                      geom.source_pa_m))
    ax = np.arange(-3e-3, 3e-3 + 1e-12, step_m)
    az = np.arange(-6e-3, 6e-3 + 1e-12, step_m)
    gx, gy = np.meshgrid(ax, ax, indexing="xy")  # rows: y, cols: x
    xoy = np.column_stack([pos[0] + gx.ravel(), pos[1] + gy.ravel(), np.full(gx.size, pos[2])])
    hx, hz = np.meshgrid(ax, az, indexing="xy")  # rows: z, cols: x
    xoz = np.column_stack([pos[0] + hx.ravel(), np.full(hx.size, pos[1]), pos[2] + hz.ravel()])
    m_xy = np.abs(pressure(geom, phases, xoy)).reshape(gx.shape) / 1e3
    m_xz = np.abs(pressure(geom, phases, xoz)).reshape(hx.shape) / 1e3
    vmax = float(max(m_xy.max(), m_xz.max()))
    mm = 1e3
    p1 = _panel(
        m_xy,
        (pos[0] * mm - 3, pos[0] * mm + 3, pos[1] * mm - 3, pos[1] * mm + 3),
        vmax,
        "x (mm)",
        "y (mm)",
        f"{kind}: XOY at z = {pos[2] * mm:.1f} mm",
    )
    p2 = _panel(
        m_xz,
        (pos[0] * mm - 3, pos[0] * mm + 3, pos[2] * mm - 6, pos[2] * mm + 6),
        vmax,
        "x (mm)",
        "z (mm)",
        f"XOZ at y = {pos[1] * mm:.1f} mm",
        scale=5,
    )
    h = max(p1.shape[0], p2.shape[0])

    def pad(img: np.ndarray) -> np.ndarray:
        return np.vstack([img, np.full((h - img.shape[0], img.shape[1], 3), 255, np.uint8)])

    img = np.hstack([pad(p1), pad(p2), _colourbar(h, vmax)])
    cv2.imwrite(str(out), img)
    return {"xoy_peak_kpa": float(m_xy.max()), "xoz_peak_kpa": float(m_xz.max())}


# -- main --------------------------------------------------------------------------------
def _headline(results: list[dict[str, Any]], centre: np.ndarray) -> list[dict[str, Any]]:
    """Print the rows at the workspace centre, both models of one trap and particle together."""
    hdr = (
        f"{'trap':17s} {'particle':12s} {'model':12s} {'holds':5s} {'Kx mN/m':>9s} "
        f"{'Ky mN/m':>9s} {'Kz mN/m':>9s} {'K at equilibrium mN/m':>24s} "
        f"{'offset µm (x,y,z)':>22s} {'lift/W':>8s} {'|p|c kPa':>9s} {'|p|foci kPa':>12s}"
    )
    print(hdr)
    headline = [r for r in results if np.allclose(r["position_m"], centre)]
    headline.sort(key=lambda r: (r["kind"], r["particle"], r["model"]))
    for r in headline:
        k = np.array(r["stiffness_commanded_n_m"]) * 1e3
        off = np.array(r["equilibrium_offset_m"]) * 1e6
        held = r["holds"]
        where = f"{off[0]:7.0f},{off[1]:6.0f},{off[2]:7.0f}" if held else f"{'-':>22s}"
        ke = (", ".join(f"{1e3 * v:7.3g}" for v in r["stiffness_n_m"]) if held
              else f"{'-':>24s}")
        print(
            f"{r['kind']:17s} {r['particle']:12s} {r['model']:12s} {'yes' if held else 'no':5s} "
            f"{k[0]:9.3f} {k[1]:9.3f} {k[2]:9.4f} {ke:>24s} {where} "
            f"{r['lift_ratio']:8.2f} {r['p_centre_pa'] / 1e3:9.1f} "
            f"{np.mean(r['p_foci_pa']) / 1e3:12.1f}"
        )
    return headline


def _summary(
    results: list[dict[str, Any]], kinds: list[str], names: list[str], n_pos: int
) -> list[dict[str, Any]]:
    """Print and return, per trap × particle × model, the holding region over the grid."""
    summary = []
    print(f"\nover {n_pos} positions in the workspace:")
    print(
        f"{'trap':17s} {'particle':12s} {'model':12s} {'holds':>9s} {'min lift/W':>10s} "
        f"{'min Kcmd mN/m':>13s} {'max |offset| µm, held':>22s}"
    )
    for kind in kinds:
        for part in PARTICLES:
            for name in names:
                rs = [r for r in results if r["kind"] == kind and r["particle"] == part.label
                      and r["model"] == name]
                n_hold = sum(r["holds"] for r in rs)
                min_lift = min(r["lift_ratio"] for r in rs)
                min_k = min(min(r["stiffness_commanded_n_m"]) for r in rs)
                held = [float(np.linalg.norm(r["equilibrium_offset_m"])) for r in rs
                        if r["holds"]]
                max_off = max(held) if held else float("nan")
                summary.append(
                    {
                        "kind": kind,
                        "particle": part.label,
                        "model": name,
                        "holds": n_hold,
                        "positions": len(rs),
                        "held_at_m": [r["position_m"] for r in rs if r["holds"]],
                        "min_lift_ratio": min_lift,
                        "min_stiffness_n_m": min_k,
                        "max_offset_m_held": None if np.isnan(max_off) else max_off,
                    }
                )
                print(
                    f"{kind:17s} {part.label:12s} {name:12s} {n_hold:4d}/{len(rs):<4d} "
                    f"{min_lift:10.2f} {min_k * 1e3:13.4f} {max_off * 1e6:22.0f}"
                )
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.trapreport", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--json", required=True, help="write the full report here")
    ap.add_argument("--png", default=None, help="directory for the pressure-slice PNGs")
    ap.add_argument("--grid", type=int, default=3, help="positions per workspace axis (≥ 1)")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--kinds", default=",".join(TRAP_KINDS), help="comma-separated trap kinds")
    ap.add_argument("--force-models", default=",".join(FORCE_MODELS),
                    help="comma-separated force models, shown side by side")
    ap.add_argument("--amplitude", type=float, default=None,
                    help="element amplitude Pa·m (default: the rig's array.source_pa_m)")
    ap.add_argument("--params", default="", help="drive parameters as JSON for every trap "
                    "(level; a focus's pressure_pa)")
    ap.add_argument("--above", type=float, default=ABOVE_M["partial-wave"] * 1e3,
                    help="partial-wave: also look for an equilibrium up to this far above the "
                         "command (mm; 0: only within 2 mm of it; Gor'kov: within 2 mm)")
    args = ap.parse_args(argv)
    if args.grid < 1:
        print(f"trapreport: --grid = {args.grid}: must be ≥ 1", file=sys.stderr)
        return 2
    kinds = [k for k in args.kinds.split(",") if k]
    bad = [k for k in kinds if k not in TRAP_KINDS]
    if bad:
        print(
            f"trapreport: --kinds: unknown kind {bad[0]!r} (known: {', '.join(TRAP_KINDS)})",
            file=sys.stderr,
        )
        return 2
    names = [k for k in args.force_models.split(",") if k]
    bad = [k for k in names if k not in FORCE_MODELS]
    if bad or not names:
        print(f"trapreport: --force-models: unknown model {bad[0] if bad else ''!r} "
              f"(known: {', '.join(FORCE_MODELS)})", file=sys.stderr)
        return 2
    if not (args.amplitude is None or args.amplitude > 0) or not args.above >= 0:
        print(f"trapreport: --amplitude = {args.amplitude!r}, --above = {args.above!r}: "
              "the amplitude must be > 0 and --above ≥ 0", file=sys.stderr)
        return 2
    try:
        params = json.loads(args.params) if args.params else {}
        if not isinstance(params, dict):
            raise ValueError("expected a JSON object")
    except ValueError as exc:
        print(f"trapreport: --params = {args.params!r}: {exc}", file=sys.stderr)
        return 2
    rig = load_rig(args.rig)
    geom = ArrayGeometry.from_rig(rig)
    amp = geom.source_pa_m if args.amplitude is None else float(args.amplitude)
    for kind in kinds:
        try:
            synthesize(kind, geom, 0.5 * (np.array(rig.workspace.min_m)
                                         + np.array(rig.workspace.max_m)),
                       drive_params(kind, geom, rig.workspace.max_m, params, amp))
        except TrapError as exc:
            print(f"trapreport: --params: {exc}", file=sys.stderr)
            return 2
    models = [make_force_model(n, part, rig.medium, geom.frequency_hz)
              for part in PARTICLES for n in names]
    lo, hi = np.array(rig.workspace.min_m), np.array(rig.workspace.max_m)
    centre = 0.5 * (lo + hi)
    fr = [0.5] if args.grid == 1 else list(np.linspace(0, 1, args.grid))
    positions = [centre] + [
        lo + (hi - lo) * np.array(f)
        for f in itertools.product(fr, fr, fr)
        if not np.allclose(f, 0.5)
    ]
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    synth_ms: dict[str, float] = {}
    n_total = len(kinds) * len(positions)
    done = 0
    for kind in kinds:
        times = []
        for pos in positions:
            rows, ts = evaluate(rig, geom, kind, pos, models, amp, args.above * 1e-3, params)
            results += rows
            times.append(ts)
            done += 1
            print(
                f"\r[{done}/{n_total}] {kind:17s} at {np.round(pos * 1e3, 1).tolist()} mm "
                f"({time.perf_counter() - t0:.0f} s)",
                end="",
                file=sys.stderr,
                flush=True,
            )
        synth_ms[kind] = float(np.median(times) * 1e3)
    print(file=sys.stderr)

    print(
        f"\nforce models {', '.join(names)} (Gor'kov assumes ka ≪ 1; ka = "
        f"{PARTICLES[0].ka(geom):.1f}-{PARTICLES[3].ka(geom):.1f} here), element amplitude "
        f"{amp} Pa·m, trap at the workspace centre {np.round(centre * 1e3, 2).tolist()} mm"
    )
    headline = _headline(results, centre)
    summary = _summary(results, kinds, names, len(positions))
    pictures = {}
    if args.png:
        out_dir = Path(args.png)
        out_dir.mkdir(parents=True, exist_ok=True)
        for kind in kinds:
            path = out_dir / f"{kind}.png"
            pictures[kind] = {"file": str(path),
                              **slices_png(geom, kind, centre, path, params=params)}
            print(f"wrote {path}", file=sys.stderr)
    report = {
        "models": names,
        "note": "Gor'kov: ka << 1 assumed (particles here have ka = 2-3.4); partial-wave: any "
                "ka (docs/acoustics.md §9); gravity -z",
        "rig": rig.name,
        "source_pa_m": amp,
        "params": params,
        "above_m": args.above * 1e-3,
        "workspace_m": [list(rig.workspace.min_m), list(rig.workspace.max_m)],
        "positions_m": [[float(v) for v in p] for p in positions],
        "synthesis_ms_median": synth_ms,
        "headline_centre": headline,
        "summary": summary,
        "results": results,
        "pictures": pictures,
        "elapsed_s": time.perf_counter() - t0,
    }
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {args.json} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
