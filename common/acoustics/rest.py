"""Where a held particle comes to rest in a trap, and placing a trap so it rests on target.

Under gravity a particle does not rest at a trap's geometric centre but where the radiation
force balances its net weight: in the Gor'kov model PS in the tuned octahedral trap rests
about 0.27 mm below the centre, PDMS in a focus a few tens of µm above the focal point. The
paper notes the PS deviation "can further be improved by customising the octahedral trap per
particle". :class:`RestCompensator` does this: it tabulates, once per (trap kind, material),
the equilibrium offset over the workspace depth on the array axis, and places a trap's centre
at ``target − offset(z)`` so that the particle rests at ``target``.

The force comes from a :class:`common.acoustics.forcemodel.ForceModel` named by
``force_model`` (``"gorkov"`` by default, or ``"partial-wave"``). Under Gor'kov the force and
the weight both scale with the particle's volume, so the offset does not depend on the
diameter, only on the material (ka ≪ 1 model); under the partial-wave force (valid at the
particles' ka = 2-3.4) it does, so a table is made for one diameter (``diameter_m``, default
:data:`REFERENCE_DIAMETER_M`). With ``above_m`` > 0 the equilibrium may lie up to that far above
the trap centre (the partial-wave force lifts a ka ≈ 2-3 sphere well above a focus or a vortex;
:func:`common.acoustics.trapmetrics.find_equilibrium`). On hardware a table is a starting point
to calibrate, not a measurement.

A table is also made for one set of drive parameters (``params``: a trap's ``level`` or a
focus's ``pressure_pa``, :mod:`common.acoustics.traps`), because a trap driven below full level
rests a particle elsewhere; the parameters are resolved per depth by
:func:`common.acoustics.traps.drive_params` at the rig's element amplitude (a focus at a fixed
``pressure_pa`` has the same focal pressure at every depth). No params: full level.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.acoustics.forcemodel import FORCE_MODELS, make_force_model
from common.acoustics.geometry import ArrayGeometry
from common.acoustics.gorkov import MATERIALS, Material, Particle
from common.acoustics.trapmetrics import find_equilibrium
from common.acoustics.traps import drive_params, synthesize
from common.rig import RigConfig, load_rig

REFERENCE_DIAMETER_M = 500e-6  # under Gor'kov any diameter gives the same offset
# How far above the trap centre the partial-wave equilibrium is looked for: that force lifts a
# ka ≈ 2-3 sphere 4-10 mm above a vortex's focus and PDMS 12-18 mm above the octahedron's
# centre at 50 Pa·m (docs/acoustics.md §9.8). Gor'kov has no travelling-wave force and its
# equilibria lie within 2 mm, so it searches there only. Depths per table: the partial-wave
# offsets vary faster with depth, so it samples more of them.
ABOVE_M = {"gorkov": 0.0, "partial-wave": 20e-3}
SAMPLES = {"gorkov": 7, "partial-wave": 13}
DriveParams = dict[str, float] | None  # a table's drive parameters (module doc); None: full
TABLES_FILE = Path(__file__).with_name("rest_tables.json")  # written by ``main`` below
CACHE_ENV = "ACOUSTRAP_CACHE_DIR"  # where computed tables are kept between starts
LOG = logging.getLogger(__name__)


def default_cache_file() -> Path:
    """Where a service keeps the tables it had to compute (a rig whose measured amplitude or
    geometry no stored table fits): ``$ACOUSTRAP_CACHE_DIR/rest_tables.json``, else
    ``$XDG_CACHE_HOME/acoustrap/…``, else ``~/.cache/acoustrap/…``. A partial-wave table costs
    ~10 CPU-s, so a hologram service started with a calibration file would otherwise spend a
    minute at every start."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]) / "rest_tables.json"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "acoustrap" / "rest_tables.json"


def table_entry(force_model: str, kind: str, material: str, diameter_m: float,
                fingerprint: dict[str, Any], params: DriveParams, depths_m: np.ndarray,
                offsets_m: np.ndarray) -> dict[str, Any]:
    """One table as the tables file and the cache store it."""
    pkey = params_key(params)
    return {"force_model": force_model, "kind": kind, "material": material,
            "diameter_m": float(diameter_m), "rig": fingerprint,
            **({"params": json.loads(pkey)} if pkey else {}),
            "depth_m": np.asarray(depths_m).tolist(), "offset_m": np.asarray(offsets_m).tolist()}


TableKey = tuple[str, str, float, str]  # (kind, material name, diameter m, params_key)


def table_key(kind: str, material: str, diameter_m: float, params: DriveParams) -> TableKey:
    """How a table is looked up: in memory, in the tables file and in the cache."""
    return (kind, material, float(diameter_m), params_key(params))


def rig_fingerprint(rig: RigConfig, samples: int, above_m: float) -> dict[str, Any]:
    """What a stored table depends on besides (model, kind, material, diameter): the array,
    the medium, the workspace, the number of depths and the search height."""
    a, med, ws = rig.array, rig.medium, rig.workspace
    return {
        "array": [a.nx, a.ny, a.pitch_m, a.element_size_m, a.element_shape, a.frequency_hz,
                  a.source_pa_m],
        "medium": [med.density_kg_m3, med.sound_speed_m_s],
        "workspace_m": [list(ws.min_m), list(ws.max_m)],
        "samples": samples,
        "above_m": above_m,
    }


class RestCompensator:
    """Equilibrium offsets of a trap kind for a material, tabulated over depth (m)."""

    def __init__(
        self,
        rig: RigConfig,
        geom: ArrayGeometry,
        samples: int | None = None,
        force_model: str | None = None,
        tables_file: Path | None = TABLES_FILE,
        cache_file: Path | None = None,
    ) -> None:
        """``force_model``: None takes the rig's ``array.force_model``; ``samples`` (depths per
        table): None takes the model's :data:`SAMPLES`. Tables are read from
        ``tables_file`` (made by ``python -m common.acoustics.rest``) and ``cache_file`` where
        one matches the model, kind, material, diameter and :func:`rig_fingerprint`, computed
        otherwise; a computed table is added to ``cache_file`` (None: kept in memory only).
        A cache that cannot be read is ignored with a warning (it is recomputed, and rewritten
        whole on the next store)."""
        self.rig = rig
        self.geom = geom
        self.force_model = rig.array.force_model if force_model is None else force_model
        if self.force_model not in FORCE_MODELS:
            raise ValueError(f"force_model = {self.force_model!r}: must be one of "
                             f"{', '.join(FORCE_MODELS)}")
        self.samples = SAMPLES[self.force_model] if samples is None else int(samples)
        self.above_m = ABOVE_M[self.force_model]
        self._tables: dict[TableKey, tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()
        self.fingerprint = json.loads(json.dumps(
            rig_fingerprint(self.rig, self.samples, self.above_m)))
        self.cache_file = cache_file
        self._stored = self._read(tables_file)
        if cache_file is not None:
            try:
                self._stored.update(self._read(cache_file))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                LOG.warning("rest-table cache %s unreadable, ignored: %s", cache_file, exc)

    def _read(self, path: Path | None
              ) -> dict[TableKey, tuple[np.ndarray, ...]]:
        """The stored tables that fit this rig and model (an absent file: none)."""
        if path is None or not path.exists():
            return {}
        doc = json.loads(path.read_text(encoding="utf-8"))
        fp = self.fingerprint
        out: dict[TableKey, tuple[np.ndarray, ...]] = {}
        for t in doc.get("tables", []):
            if t["force_model"] == self.force_model and t["rig"] == fp:
                key = table_key(t["kind"], t["material"], t["diameter_m"], t.get("params"))
                out[key] = (
                    np.array(t["depth_m"], dtype=float),
                    np.array(t["offset_m"], dtype=float).reshape(-1, 3),
                )
        return out

    def depths_m(self) -> np.ndarray:
        """The trap-centre depths a table samples: the workspace's z range, extended down by
        the search height (a centre below the workspace lifts a particle into it)."""
        lo, hi = self.rig.workspace.min_m[2], self.rig.workspace.max_m[2]
        return np.linspace(max(lo - self.above_m, 5e-3), hi, self.samples)

    def _axis_point(self, z_m: float) -> np.ndarray:
        lo, hi = self.rig.workspace.min_m, self.rig.workspace.max_m
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z_m])

    def table(
        self, kind: str, material: Material, diameter_m: float = REFERENCE_DIAMETER_M,
        params: DriveParams = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(depths (S,), offsets (S, 3)) for ``kind`` driven with ``params`` (module doc) and
        a ``material`` sphere of ``diameter_m``; computed on first use (about a second under
        Gor'kov, a few under the partial-wave force) — call :meth:`prepare` at start-up to
        keep it off the loop's path.
        Depths where no stable equilibrium exists are left out."""
        key = table_key(kind, material.name, diameter_m, params)
        with self._lock:
            if key in self._tables:
                return self._tables[key]
            if key in self._stored:
                depths_s, offsets_s = self._stored[key]
                self._tables[key] = (depths_s, offsets_s)
                return self._tables[key]
        model = make_force_model(self.force_model, Particle(material, diameter_m),
                                 self.rig.medium, self.geom.frequency_hz)
        depths, offsets = [], []
        for z in self.depths_m():
            centre = self._axis_point(float(z))
            prm = drive_params(kind, self.geom, centre, params, self.rig.array.source_pa_m)
            phases = synthesize(kind, self.geom, centre, prm)
            eq, ok = find_equilibrium(self.geom, phases, centre, model, None, self.above_m)
            if ok:
                depths.append(float(z))
                offsets.append(eq - centre)
        result = (np.array(depths), np.array(offsets).reshape(-1, 3))
        with self._lock:
            self._tables[key] = result
            if self.cache_file is not None:
                self._store(table_entry(self.force_model, kind, material.name, diameter_m,
                                        self.fingerprint, params, *result))
        return result

    def _store(self, entry: dict[str, Any]) -> None:
        """Add ``entry`` to the cache file (replacing the same table), written atomically; a
        cache that cannot be written is logged and left (the table stays in memory)."""
        path = self.cache_file
        assert path is not None

        def ident(t: dict[str, Any]) -> tuple[Any, ...] | None:
            """Which table ``t`` is (None: one this code cannot read, kept as it is)."""
            try:
                return (t.get("force_model"), t.get("rig"), table_key(
                    str(t.get("kind")), str(t.get("material")), float(t["diameter_m"]),
                    t.get("params")))
            except (KeyError, TypeError, ValueError):
                return None

        try:
            doc: dict[str, Any] = {}
            if path.exists():
                try:
                    doc = json.loads(path.read_text(encoding="utf-8"))
                except ValueError:
                    doc = {}
                if not (isinstance(doc, dict) and isinstance(doc.get("tables", []), list)):
                    doc = {}
            kept = [t for t in doc.get("tables", []) if isinstance(t, dict)
                    and ident(t) != ident(entry)]
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"note": "rest-offset tables computed by a service "
                                               "(common.acoustics.rest); safe to delete",
                                       "tables": [*kept, entry]}) + "\n", encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:
            LOG.warning("rest-table cache %s not written: %s", path, exc)

    def prepare(self, kinds: tuple[str, ...], materials: tuple[Material, ...],
                driven: tuple[tuple[str, Material, dict[str, float]], ...] = (),
                progress: Callable[[str, int, int, float, bool], None] | None = None) -> None:
        """Tabulate each (kind, material, params) of ``driven`` now (the planned traps, first),
        then every (kind, material) pair at full level. ``progress(what, i, n, seconds,
        computed)`` after each table (computed: not read from a file)."""
        jobs: list[tuple[str, Material, DriveParams]] = [
            *((k, mat, prm) for k, mat, prm in driven),
            *((k, mat, None) for k in kinds for mat in materials)]
        for i, (kind, mat, prm) in enumerate(jobs, 1):
            key = table_key(kind, mat.name, REFERENCE_DIAMETER_M, prm)
            computed = key not in self._tables and key not in self._stored
            t0 = time.monotonic()
            self.table(kind, mat, params=prm)
            if progress is not None:
                progress(f"{kind}/{mat.name} {params_key(prm) or 'full level'}", i, len(jobs),
                         time.monotonic() - t0, computed)

    def offset(
        self, kind: str, material: Material, z_m: float, diameter_m: float = REFERENCE_DIAMETER_M,
        params: DriveParams = None,
    ) -> np.ndarray:
        """Rest offset (3,) m at depth ``z_m`` (linear in z, clamped at the table's ends);
        zero when the trap holds the material nowhere on the axis."""
        depths, offsets = self.table(kind, material, diameter_m, params)
        if depths.size == 0:
            return np.zeros(3)
        return np.array([np.interp(z_m, depths, offsets[:, a]) for a in range(3)])

    def centre_for_rest(
        self,
        kind: str,
        material: Material,
        target_m: np.ndarray,
        diameter_m: float = REFERENCE_DIAMETER_M,
        params: DriveParams = None,
    ) -> np.ndarray:
        """The trap centre (3,) m that makes ``material`` rest at ``target_m`` under the trap
        driven with ``params``: solves c + offset(c_z) = target by fixed-point iteration
        (offset varies slowly with z)."""
        target = np.asarray(target_m, dtype=float)
        centre = target.copy()
        for _ in range(3):
            centre = target - self.offset(kind, material, float(centre[2]), diameter_m, params)
        return centre


def params_key(params: DriveParams) -> str:
    """The canonical text of a table's drive parameters ("" for none: full level)."""
    if not params:
        return ""
    return json.dumps({k: float(v) for k, v in sorted(params.items())}, sort_keys=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m common.acoustics.rest [--rig FILE] [--force-model M] [--kinds K,..]
    [--materials PS,PDMS] [--params JSON] [--out FILE]``: compute the rest-offset tables from
    the model and store them (replacing the stored entries of the same model, kind, material,
    drive parameters and rig). ``--params '{"pressure_pa": 53000}'``: tables for traps driven
    so (:mod:`common.acoustics.traps`); default: full level."""
    ap = argparse.ArgumentParser(prog="python -m common.acoustics.rest",
                                 description=main.__doc__.splitlines()[0] if main.__doc__ else "")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--force-model", default=None, choices=FORCE_MODELS,
                    help="default: the rig's array.force_model")
    ap.add_argument("--kinds", default="focus,octahedron,vortex")
    ap.add_argument("--materials", default="PS,PDMS")
    ap.add_argument("--out", default=str(TABLES_FILE))
    ap.add_argument("--params", default="", help="drive parameters as JSON, e.g. "
                    "'{\"pressure_pa\": 53000}' or '{\"level\": 0.04}' (default: full level)")
    ap.add_argument("--skip-stored", action="store_true",
                    help="leave out the pairs the file already holds for this model and rig")
    args = ap.parse_args(argv)
    try:
        drive = json.loads(args.params) if args.params else None
        if drive is not None and not (isinstance(drive, dict) and all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in drive.values())):
            raise ValueError("expected a JSON object of numbers")
    except ValueError as exc:
        print(f"rest: --params = {args.params!r}: {exc}", file=sys.stderr)
        return 2
    pkey = params_key(drive)
    rig = load_rig(args.rig)
    geom = ArrayGeometry.from_rig(rig)
    out = Path(args.out)
    comp = RestCompensator(rig, geom, force_model=args.force_model, tables_file=None)
    doc = json.loads(out.read_text(encoding="utf-8")) if out.exists() else {}
    fp = json.loads(json.dumps(rig_fingerprint(rig, comp.samples, comp.above_m)))
    pairs = [(k, x) for k in args.kinds.split(",") if k for x in args.materials.split(",") if x]
    bad = [x for _, x in pairs if x not in MATERIALS]
    if bad:
        print(f"rest: --materials: {bad[0]!r} is not one of {', '.join(MATERIALS)}",
              file=sys.stderr)
        return 2
    if args.skip_stored:
        stored = {(t["kind"], t["material"]) for t in doc.get("tables", [])
                  if t["force_model"] == comp.force_model and t["rig"] == fp
                  and params_key(t.get("params")) == pkey}
        pairs = [pair for pair in pairs if pair not in stored]
    # entries of an older key format (other fingerprint fields) can never match: dropped
    kept = [t for t in doc.get("tables", []) if set(t["rig"]) == set(fp) and not (
        t["force_model"] == comp.force_model and t["rig"] == fp
        and params_key(t.get("params")) == pkey and (t["kind"], t["material"]) in pairs)]
    new = []
    for kind, name in pairs:
        depths, offsets = comp.table(kind, MATERIALS[name], params=drive)
        print(f"{comp.force_model} {kind} {name} {pkey or 'full level'}: held at "
              f"{depths.size}/{comp.samples} depths; offsets z "
              f"{np.round(offsets[:, 2] * 1e3, 2).tolist()} mm", flush=True)
        new.append(table_entry(comp.force_model, kind, name, REFERENCE_DIAMETER_M, fp, drive,
                               depths, offsets))
    doc = {"note": "rest-offset tables: equilibrium under gravity − trap centre on the axis "
                   "through the workspace centre, per trap-centre depth; made by "
                   "python -m common.acoustics.rest (do not edit by hand)",
           "tables": kept + new}
    out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
