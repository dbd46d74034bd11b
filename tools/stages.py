"""Where the loop's time goes: per-stage durations from the traces of ``Applied`` events.

Every message that descends from a camera trigger carries the trigger's trace, and each stage
adds its stamp (docs/timing.md). The gateway's ``Applied`` ends the chain, so its trace holds
the whole way of one trap command: ``capture`` → ``readout_end`` → ``transfer_end`` (the
camera model's sensor readout and GigE transfer, with a timed camera model) → ``simulator``
(published when the camera would deliver it) → ``camera_rx`` (the frame reached the camera
service) → ``camera`` (detection published) → ``locator`` → ``controller`` (trap command) →
``hologram`` → ``gateway`` (hologram received) → ``can_tx`` (first frame handed to the bus) →
``commit`` (every board confirmed). A pair of cameras leaves two stamps per camera stage;
the later one counts (the locator waits for both). :class:`StageLog` collects one sample per
interval per ``Applied`` and, for the CAN part, the wire-time model of the same hologram
(:func:`common.can.simbus.model_transfer_s`), so the emulated bus is held to the model.

Used by the trial runner (``tools/trials.py``: per-stage medians and p90 in its JSON and
summary) and ``python -m tools.bench loop``.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from itertools import pairwise
from typing import Any

import numpy as np

from common import messages as m
from common.can import protocol as p
from common.can.simbus import model_transfer_s
from common.can.wiretime import BusTiming
from common.rig import RigConfig

#: The stamps of a trap command's way, in order.
STAGES = ("capture", "readout_end", "transfer_end", "simulator", "camera_rx", "camera",
          "locator",
          "controller", "hologram", "gateway", "can_tx", "commit")
#: What a real rig would not have, per interval (the rest runs as it would on the rig).
SIMULATED = {
    "capture → simulator": "rendering the images (a camera exposes and reads out instead)",
    "transfer_end → simulator": "rendering late for the camera model's delivery time",
    "simulator → camera": "the frame's way over Zenoh shared memory (a camera driver "
                          "delivers instead); the detection in it is real work",
    "simulator → camera_rx": "the frame's way over Zenoh shared memory (a camera driver "
                             "delivers instead)",
    "can_tx → commit": "the emulated bus (FPGA emulator + Python CAN server)",
}
#: Sample names besides the intervals.
MODEL = "can_tx → commit, wire model"
EXCESS = "can_tx → commit over the model"
TOTAL = "capture → commit"


def interval_name(a: str, b: str) -> str:
    return f"{a} → {b}"


def stage_times(trace: m.Trace) -> dict[str, int]:
    """Per stage of :data:`STAGES`, the latest stamp's time (ns, wall clock)."""
    out: dict[str, int] = {}
    for s in trace.stamps:
        if s.stage in STAGES:
            out[s.stage] = max(out.get(s.stage, s.t_ns), s.t_ns)
    out.setdefault("capture", trace.capture_ns)
    return out


def intervals_s(trace: m.Trace) -> dict[str, float]:
    """Durations between consecutive stages present in ``trace`` (s), and the total."""
    t = stage_times(trace)
    present = [s for s in STAGES if s in t]
    out = {interval_name(a, b): (t[b] - t[a]) * 1e-9 for a, b in pairwise(present)}
    if "commit" in t:
        out[TOTAL] = (t["commit"] - t["capture"]) * 1e-9
    return out


class StageLog:
    """Samples of every interval from ``Applied`` events (thread-safe: Zenoh callbacks).

    ``on_hologram`` remembers the levels of the last holograms by trap id, so that each
    committed hologram's CAN interval is compared with its own wire-time model."""

    def __init__(self, rig: RigConfig | None = None, keep: int = 256) -> None:
        self.lock = threading.Lock()
        self.samples: dict[str, list[float]] = {}
        self._to_model: list[tuple[float, np.ndarray, int]] = []  # (measured, levels, bits)
        self._models: list[tuple[float, float]] = []  # (model s, measured / model − 1)
        self._holograms: OrderedDict[int, tuple[np.ndarray, int]] = OrderedDict()
        self._keep = keep
        self._rig: tuple[p.Tiling, p.FrameFormat, BusTiming] | None = None
        if rig is not None:
            self.configure(rig)

    def configure(self, rig: RigConfig) -> None:
        """The rig whose bus the model describes."""
        self._rig = (p.Tiling.from_rig(rig), p.FrameFormat(fd=rig.can.fd),
                     BusTiming(rig.can.nominal_bitrate,
                               rig.can.data_bitrate if rig.can.fd else None))

    def begin(self) -> None:
        """Forget the samples (a new trial)."""
        with self.lock:
            self.samples, self._to_model, self._models = {}, [], []

    def on_hologram(self, holo: m.Hologram) -> None:
        with self.lock:
            self._holograms[holo.trap_id] = (holo.levels, holo.bits)
            while len(self._holograms) > self._keep:
                self._holograms.popitem(last=False)

    def on_applied(self, applied: m.Applied) -> None:
        if not applied.ok or applied.trace is None:
            return
        got = intervals_s(applied.trace)
        can = got.get(interval_name("can_tx", "commit"))
        with self.lock:
            holo = self._holograms.get(applied.trap_id)
            for k, v in got.items():
                self.samples.setdefault(k, []).append(v)
            if holo is not None and can is not None and applied.enabled:
                self._to_model.append((can, *holo))

    def snapshot(self) -> dict[str, list[float]]:
        """The samples so far, with the wire model of every committed hologram (computed
        here, not in the Zenoh callback: the runner should not load the machine it measures)."""
        with self.lock:
            out = {k: list(v) for k, v in self.samples.items()}
            todo, self._to_model = self._to_model, []
        if self._rig is not None:
            for can, levels, bits in todo:
                _, cycle = model_transfer_s(*self._rig, levels, bits)
                self._models.append((cycle, can / cycle - 1.0))
        if self._models:
            out[MODEL] = [c for c, _ in self._models]
            out[EXCESS] = [e for _, e in self._models]
        return out


def summarise(per_trial: list[dict[str, list[float]]]) -> dict[str, dict[str, Any]]:
    """Pooled over the trials: median, p90 and count of every sample name, in loop order."""
    pooled: dict[str, list[float]] = {}
    for samples in per_trial:
        for k, v in samples.items():
            pooled.setdefault(k, []).extend(v)
    order = [interval_name(a, b) for a, b in pairwise(STAGES)] + [TOTAL, MODEL, EXCESS]
    names = [k for k in order if k in pooled] + sorted(set(pooled) - set(order))
    return {
        k: {"median": float(np.median(pooled[k])), "p90": float(np.percentile(pooled[k], 90)),
            "count": len(pooled[k]), "simulated": SIMULATED.get(k, "")}
        for k in names
    }


def format_lines(summary: dict[str, dict[str, Any]]) -> list[str]:
    """The breakdown as text lines (ms; the excess in %), marking what a real rig lacks."""
    if not summary:
        return ["per stage: no committed hologram with a trace"]
    lines = [f"per stage, from the Applied traces ({max(s['count'] for s in summary.values())}"
             " samples): median / p90"]
    for k, s in summary.items():
        if k == EXCESS:
            val = f"{s['median'] * 100:+7.1f} % / {s['p90'] * 100:+6.1f} %"
        else:
            val = f"{s['median'] * 1e3:7.1f} / {s['p90'] * 1e3:6.1f} ms"
        mark = f"   [simulated: {s['simulated']}]" if s["simulated"] else ""
        lines.append(f"  {k:<34} {val}{mark}")
    return lines
