"""Pair camera H and camera V detections of the same trigger (``trace.trigger_id``).

A group is complete once both cameras have reported on its trigger (a detection or an
explicit miss, ``found=False``). A group that waits longer than ``timeout_s`` (a dropped
frame, a camera that is down) is released with what it has, so one camera alone still
reaches the tracker. Groups are released in trigger order; a detection for a trigger older
than the last one released is late, and is refused (the tracker cannot go back in time),
unless it was captured after that one: then the trigger source restarted its count (a
simulator restart) and the pairer starts over.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class Group:
    """Detections of one trigger, by camera ("H", "V"); ``first_ns``: when the first arrived."""

    trigger_id: int
    capture_ns: int
    first_ns: int
    detections: dict[str, Any] = field(default_factory=dict)

    def found(self) -> dict[str, Any]:
        """Only the detections that saw the particle (and say where)."""
        return {
            cam: d
            for cam, d in self.detections.items()
            if d.found and d.u is not None and d.v is not None
        }


class Pairer:
    """Collects detections into per-trigger groups and releases them in trigger order."""

    def __init__(self, timeout_s: float = 0.2, cameras: tuple[str, ...] = ("H", "V")) -> None:
        if not 0.0 < timeout_s <= 60.0:
            raise ValueError(f"field 'pair_timeout_s' = {timeout_s!r}: must lie in (0, 60]")
        self.timeout_ns = int(timeout_s * 1e9)
        self.cameras = cameras
        self.pending: dict[int, Group] = {}
        self.last_released = -1
        self.last_capture_ns = -1
        self.late = 0
        self.duplicates = 0
        self.restarts = 0

    def add(self, detection: Any, now_ns: int) -> list[Group]:
        """Add one Detection; return the groups it completes (and older ones it overtakes)."""
        tid = int(detection.trace.trigger_id)
        capture = int(detection.trace.capture_ns)
        if tid <= self.last_released:
            if capture > self.last_capture_ns:
                # An older id captured later: the trigger source restarted its count.
                self.restarts += 1
                self.pending.clear()
                self.last_released = -1
            else:
                self.late += 1
                return []
        group = self.pending.get(tid)
        if group is None:
            group = Group(tid, int(detection.trace.capture_ns), now_ns)
            self.pending[tid] = group
        if detection.camera in group.detections:
            self.duplicates += 1
        group.detections[detection.camera] = detection
        if all(cam in group.detections for cam in self.cameras):
            # Release everything up to this trigger: older groups will not complete now.
            return self._release_through(tid)
        return self.expire(now_ns)

    def expire(self, now_ns: int) -> list[Group]:
        """Release groups that waited longer than the timeout (and those older than them)."""
        stale = [tid for tid, g in self.pending.items() if now_ns - g.first_ns > self.timeout_ns]
        if not stale:
            return []
        return self._release_through(max(stale))

    def _release_through(self, tid: int) -> list[Group]:
        ready = sorted(t for t in self.pending if t <= tid)
        out = [self.pending.pop(t) for t in ready]
        self.last_released = max(self.last_released, tid)
        for g in out:
            self.last_capture_ns = max(self.last_capture_ns, g.capture_ns)
        return out
