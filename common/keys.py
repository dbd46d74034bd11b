"""The one place that spells Zenoh key expressions (ARCHITECTURE §4).

Layout: ``acoustrap/<rig>/<service>/[<instance>/]<topic>``; liveliness tokens under
``acoustrap/<rig>/alive/<service>/<instance>``; each process's status queryable at
``acoustrap/<rig>/<service>/<instance>/status`` (instance ``main`` for singletons) and its
clock probe at ``.../clock``. No service writes a key by hand: they ask :class:`Keys`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "acoustrap"
SINGLETON = "main"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-]+$")


def _check(kind: str, chunk: str) -> str:
    """Refuse chunks that would change the key's structure (``/``, wildcards, empties)."""
    if not isinstance(chunk, str) or not _CHUNK.match(chunk):
        raise ValueError(f"key chunk '{kind}' = {chunk!r}: use letters, digits, '_' or '-'")
    return chunk


@dataclass(frozen=True)
class Keys:
    """Key builder for one rig. ``Keys("sim").topic("camera", "detection", "H")``."""

    rig: str

    def __post_init__(self) -> None:
        _check("rig", self.rig)

    @property
    def root(self) -> str:
        """``acoustrap/<rig>``."""
        return f"{PREFIX}/{self.rig}"

    def topic(self, service: str, topic: str, instance: str | None = None) -> str:
        """A data key: ``acoustrap/<rig>/<service>/[<instance>/]<topic>``.

        ``instance="*"`` gives a wildcard that matches every instance (for subscribers).
        """
        parts = [self.root, _check("service", service)]
        if instance is not None:
            parts.append(instance if instance == "*" else _check("instance", instance))
        parts.append(_check("topic", topic))
        return "/".join(parts)

    def alive(self, service: str | None = None, instance: str | None = None) -> str:
        """Liveliness token key; with no arguments, the wildcard over every process."""
        if service is None:
            return f"{self.root}/alive/**"
        inst = instance or SINGLETON
        if inst == "*":
            return f"{self.root}/alive/{_check('service', service)}/*"
        return f"{self.root}/alive/{_check('service', service)}/{_check('instance', inst)}"

    def status(self, service: str, instance: str | None = None) -> str:
        """Status queryable of one process (``instance="*"`` matches all of a service)."""
        return self.topic(service, "status", instance or SINGLETON)

    def all_status(self) -> str:
        """Selector that reaches every process's status queryable."""
        return f"{self.root}/*/*/status"

    def clock(self, service: str, instance: str | None = None) -> str:
        """Clock-probe queryable (round-trip time and clock offset estimation)."""
        return self.topic(service, "clock", instance or SINGLETON)

    def all_clocks(self) -> str:
        """Selector over every process's clock probe."""
        return f"{self.root}/*/*/clock"

    def everything(self) -> str:
        """``acoustrap/<rig>/**``: every key of the rig (recorder, visualiser)."""
        return f"{self.root}/**"

    @staticmethod
    def parse_alive(key: str) -> tuple[str, str, str]:
        """``acoustrap/<rig>/alive/<service>/<instance>`` → (rig, service, instance)."""
        parts = str(key).split("/")
        if len(parts) != 5 or parts[0] != PREFIX or parts[2] != "alive":
            raise ValueError(f"not a liveliness key: {key!r}")
        return parts[1], parts[3], parts[4]


# The topics of the loop, named once. Services use these with Keys.topic().
class Topic:
    """Topic names (the last key chunk) used by the loop's services."""

    FRAME = "frame"  # simulator/<cam>/frame, CameraFrame
    ROI = "roi"  # simulator/<cam>/roi, RoiRequest (camera service → its simulated camera)
    DETECTION = "detection"  # camera/<cam>/detection, Detection
    PREVIEW = "preview"  # camera/<cam>/preview, Preview (JPEG)
    STATE = "state"  # locator/state, ParticleState; controller/state, ControllerState
    PREDICTION = "prediction"  # locator/prediction, Prediction
    CALIBRATION = "calibration"  # calibration/calibration, Calibration
    TRAP = "trap"  # controller/trap, TrapCommand
    COMMAND = "command"  # controller/command, ControllerCommand (operator)
    HEARTBEAT = "heartbeat"  # controller/heartbeat, Heartbeat
    PHASES = "phases"  # hologram/phases, Hologram
    APPLIED = "applied"  # gateway/applied, Applied
    SENDING = "sending"  # gateway/sending, Sending (a transfer began)
    ARRAY = "array"  # fpga/array, ArrayState
    ESTIMATE = "estimate"  # timing/estimate, TimingEstimate
    TRUTH = "truth"  # simulator/truth, SimTruth
