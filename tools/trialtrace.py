"""One drop as time series, for a person to look at: ``python -m tools.trials ... --trace-dir DIR``.

The trial record says *how far* the particle rested from the target after the hold; when that
figure is off, the question is *why* (a correction that overshot, a particle still creeping
when it was sampled, a locator bias, a trap that moved the particle sideways), and that is in
the time series, not in the summary. Per drop the runner writes ``DIR/trial-<n>-seed-<s>.json``:

- ``truth``: the simulator's particle, one row per frame trigger: t (s since the drop), trigger
  id, x, y, z (m), vx, vy, vz (m/s), the trap id on the array and whether it is on;
- ``states``: the locator's states: t (s, capture time), trigger id, x, y, z, vx, vy, vz,
  cameras ("HV", "H", "V"), held;
- ``traps``: the trap commands of the drop in the order seen: t (s, when the runner saw it),
  trap id, kind, x, y, z (m), params;
- ``transitions``: the controller's states: t (s), state, reason.

The truth is the twin's (no service of the loop reads it, ARCHITECTURE §7); the locator's error
per trigger is ``states[i] − truth`` of the same trigger id. Plain JSON, so a notebook, a
spreadsheet or ``jq`` reads it without this project's code.

``python -m tools.trialtrace DIR_OR_FILES... [--trials F.json] [--every-s 0.25] [--json OUT]``
reads them back and prints, per drop, the two views the sessions' investigations needed:

- **hold**: from the first "holding" on, the trap commands (when, where) and the true particle
  every ``--every-s`` for 3 s, with its error per axis from the target (the trial record's
  ``target_position_m``, given ``--trials``; else from the holding trap's point);
- **carry** (a drop with a move): the trap's steps between "moving" and the next "holding":
  how many, their period and length (median, p10, p90, largest) and the distance made good in
  each second (mm/s), which says whether the carry was at its step ceiling, ramping up or
  held back by the governor.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m


def _t(t_ns: int, t0_ns: int) -> float:
    return round((t_ns - t0_ns) * 1e-9, 4)


def _xyz(v: Any) -> list[float]:
    return [float(x) for x in v]


def trace_document(t0_ns: int, truths: Iterable[m.SimTruth],
                   states: Iterable[m.ParticleState],
                   traps: Iterable[tuple[int, m.TrapCommand]],
                   transitions: Iterable[tuple[int, str, str]]) -> dict[str, Any]:
    """The drop's time series (module docstring); times in s since ``t0_ns`` (the drop's wall
    clock, ns). ``traps`` are (seen at ns, command); ``transitions`` (at ns, state, reason)."""
    return {
        "t0_ns": int(t0_ns),
        "columns": {
            "truth": ["t_s", "trigger_id", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s",
                      "array_trap_id", "array_enabled"],
            "states": ["t_s", "trigger_id", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s",
                       "cameras", "held"],
            "traps": ["t_s", "trap_id", "kind", "x_m", "y_m", "z_m", "params"],
            "transitions": ["t_s", "state", "reason"],
        },
        "truth": [[_t(t.t_ns, t0_ns), int(t.trigger_id), *_xyz(t.position_m),
                   *_xyz(t.velocity_m_s), int(t.array_trap_id), bool(t.array_enabled)]
                  for t in truths if t.present],
        "states": [[_t(s.t_ns, t0_ns), int(s.trace.trigger_id), *_xyz(s.position_m),
                    *_xyz(s.velocity_m_s), s.cameras, bool(s.held)] for s in states],
        "traps": [[_t(seen, t0_ns), int(c.trap_id), c.kind, *_xyz(c.position_m),
                   dict(c.params)] for seen, c in traps],
        "transitions": [[_t(at, t0_ns), state, reason] for at, state, reason in transitions],
    }


def write_trace(directory: Path, trial: int, seed: int, doc: dict[str, Any]) -> Path:
    """Write ``doc`` to ``directory/trial-<trial>-seed-<seed>.json`` (the folder is made);
    returns the path."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"trial-{trial}-seed-{seed}.json"
    path.write_text(json.dumps(doc, separators=(",", ":")))
    return path


# -- reading traces back -------------------------------------------------------------------
_SECTIONS = ("truth", "traps", "transitions")


def load_trace(path: Path) -> dict[str, Any]:
    """A trace written by :func:`write_trace`; ValueError naming the file and the field when it
    is not one."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable trace: {exc}") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a trace is a JSON object, got {type(doc).__name__}")
    for key in _SECTIONS:
        rows = doc.get(key)
        if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
            raise ValueError(f"{path}: field {key!r} = {str(rows)[:60]!r}: expected a list of rows")
    return doc


def _first(transitions: list[list[Any]], state: str, after_s: float = -np.inf) -> float | None:
    return next((float(t[0]) for t in transitions if t[1] == state and t[0] > after_s), None)


def hold_view(doc: dict[str, Any], target_m: np.ndarray | None = None, every_s: float = 0.25,
              span_s: float = 3.0) -> dict[str, Any] | None:
    """From the first "holding" on (None if the drop was never held): ``traps`` [(t s since
    holding, x, y, z m)] from 1 s before it, and ``truth`` [(t, x, y, z, ex, ey, ez m)] every
    ``every_s`` over ``span_s``, the error against ``target_m`` (default: where the particle
    was at holding, so the rows say how far it moved from there)."""
    t_hold = _first(doc["transitions"], "holding")
    if t_hold is None:
        return None
    traps = [(round(float(r[0]) - t_hold, 3), *map(float, r[3:6])) for r in doc["traps"]
             if float(r[0]) >= t_hold - 1.0 and float(r[0]) <= t_hold + span_s]
    truth = np.array([[float(r[0]), *map(float, r[2:5])] for r in doc["truth"]])
    if truth.size == 0:
        return {"t_holding_s": t_hold, "traps": traps, "truth": []}
    if target_m is None:
        i = int(np.argmin(np.abs(truth[:, 0] - t_hold)))
        target_m = truth[i, 1:4]
    target = np.asarray(target_m, float)
    rows = []
    for k in np.arange(0.0, span_s + 1e-9, every_s):
        i = int(np.argmin(np.abs(truth[:, 0] - (t_hold + k))))
        p = truth[i, 1:4]
        rows.append((round(float(k), 3), *map(float, p), *map(float, p - target)))
    return {"t_holding_s": t_hold, "target_m": target.tolist(), "traps": traps, "truth": rows}


def carry_view(doc: dict[str, Any]) -> dict[str, Any] | None:
    """The trap's steps between the first "moving" and the next "holding" (None without a
    carry, or with fewer than 3 steps), the first from the trap it was held in: their count,
    period and length statistics (s, m) and the distance the trap made good in each second of
    the carry (m/s)."""
    tr = doc["transitions"]
    t0 = _first(tr, "moving")
    if t0 is None:
        return None
    t1 = _first(tr, "holding", t0)
    end = np.inf if t1 is None else t1
    before = [r for r in doc["traps"] if float(r[0]) < t0][-1:]  # the trap it was held in
    steps = [r for r in doc["traps"] if t0 <= float(r[0]) <= end]
    if len(steps) < 3:
        return None
    steps = before + steps
    t = np.array([float(r[0]) for r in steps])
    p = np.array([[float(v) for v in r[3:6]] for r in steps])
    period = np.diff(t)
    length = np.linalg.norm(np.diff(p, axis=0), axis=1)

    def stats(v: np.ndarray) -> dict[str, float]:
        return {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)),
                "p90": float(np.percentile(v, 90)), "max": float(v.max())}

    per_second = []
    for k in range(int(np.ceil((t[-1] - t0) or 1.0))):
        sel = (t[1:] >= t0 + k) & (t[1:] < t0 + k + 1)
        per_second.append(float(length[sel].sum()))
    if before:  # its time is the hold's, not a step period
        period = period[1:]
    return {"t_moving_s": t0, "duration_s": None if t1 is None else t1 - t0,
            "steps": len(steps) - len(before), "period_s": stats(period),
            "step_m": stats(length),
            "speed_per_second_m_s": per_second}


def _print_views(name: str, hold: dict[str, Any] | None, carry: dict[str, Any] | None) -> None:
    print(f"== {name}")
    if hold is None:
        print("   never held")
    else:
        print(f"   holding at {hold['t_holding_s']:.2f} s; target "
              + ", ".join(f"{v * 1e3:.3f}" for v in hold.get("target_m", [])) + " mm")
        for t, x, y, z in hold["traps"]:
            print(f"   trap  {t:+6.2f} s  {x * 1e3:8.3f} {y * 1e3:8.3f} {z * 1e3:8.3f} mm")
        for t, x, y, z, ex, ey, ez in hold["truth"]:
            print(f"   {t:5.2f} s  {x * 1e3:8.3f} {y * 1e3:8.3f} {z * 1e3:8.3f} mm   error "
                  f"{ex * 1e3:+7.3f} {ey * 1e3:+7.3f} {ez * 1e3:+7.3f} mm")
    if carry is not None:
        per, st = carry["period_s"], carry["step_m"]
        took = "" if carry["duration_s"] is None else f" in {carry['duration_s']:.2f} s"
        print(f"   carry: {carry['steps']} steps{took}; period {per['median'] * 1e3:.0f} ms "
              f"(p10 {per['p10'] * 1e3:.0f}, p90 {per['p90'] * 1e3:.0f}); step "
              f"{st['median'] * 1e6:.0f} µm (p90 {st['p90'] * 1e6:.0f}, max {st['max'] * 1e6:.0f})")
        print("   made good per second: " + "  ".join(
            f"{v * 1e3:.2f}" for v in carry["speed_per_second_m_s"]) + " mm/s")


_NAME = re.compile(r"trial-(\d+)-seed-(\d+)\.json$")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.trialtrace", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="+", type=Path, help="trace files or --trace-dir folders")
    ap.add_argument("--trials", type=Path, default=None,
                    help="the runner's --json, for each drop's target")
    ap.add_argument("--every-s", type=float, default=0.25)
    ap.add_argument("--json", type=Path, default=None, help="write the views here")
    args = ap.parse_args(argv)
    if not args.every_s > 0:
        ap.error(f"--every-s = {args.every_s}: must be > 0")
    files = sorted(f for p in args.paths
                   for f in (p.glob("trial-*-seed-*.json") if p.is_dir() else [p]))
    targets: dict[tuple[int, int], np.ndarray] = {}
    if args.trials is not None:
        try:
            for t in json.loads(args.trials.read_text())["trials"]:
                if t.get("target_position_m") is not None:
                    targets[(int(t["trial"]), int(t["seed"]))] = np.asarray(
                        t["target_position_m"], float)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"--trials {args.trials}: not a trial runner's JSON: {exc}", file=sys.stderr)
            return 2
    out = {}
    for f in files:
        try:
            doc = load_trace(f)
        except ValueError as exc:
            print(exc, file=sys.stderr)
            return 2
        key = _NAME.search(f.name)
        target = targets.get((int(key[1]), int(key[2]))) if key else None
        hold, carry = hold_view(doc, target, args.every_s), carry_view(doc)
        _print_views(f.name, hold, carry)
        out[f.name] = {"hold": hold, "carry": carry}
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
