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
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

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
